"""MJX's tree passes -- kinematics, com_pos, camlight, crb, com_vel, passive, rne -- and its
position integration in few operations, and ``mjx.step`` with them.

Why: MJX writes these stages a scalar at a time (``u[0] * v[0] - ...``) and traces them once per
group of bodies of each tree depth (``scan.body_tree``), so on the dual-UR5 scenes they were
about 8,000 of ``vmap(mjx.step)``'s 12,492 StableHLO operations, and XLA's compile time follows
the operations (docs/EVALUATION.md, "Compile time"). Here:
- the kinematics applies every body's joint in its own frame at once, then composes the poses
  down the tree with one small pass per depth; quaternion products and rotations are small
  contractions with constant tensors;
- every sum over a subtree or down from the root (subtree centres of mass, composite inertias,
  velocities, accelerations, forces, gravity compensation) is one product with a constant 0/1
  matrix of the tree;
- per-dof and per-body formulas are written over all dofs or bodies at once.
Products with constants (the tree's matrices, quaternion tables, model rotations) are broadcast
multiply-adds, not dots: inside a vmap a dot with a constant is a GEMM to XLA:GPU, autotuned shape
by shape and possibly in TF32 at jax's default precision; the one einsum left is at
``precision=HIGHEST``.
The results equal MJX's up to float32 rounding (tests/sim/test_fast_mjx.py); Pick's
``vmap(mjx.step)`` is 5,688 operations.

Covered: JAX-backend models in which every body has at most one joint (hinge, slide, ball or
free), which is every scene of this project; ``passive`` also needs no tendons, no fluid forces
and no springs on ball or free joints, ``camlight`` only cameras fixed to their bodies. Other
models go to MJX's own stages. ``step(m, d)`` is ``mjx.step(m, d)`` with these stages in place of
MJX's: while it traces, MJX's modules call them (through a thread-local switch, so other threads
tracing plain ``mjx.step`` at the same time are unaffected).

The dispatchers go onto MJX's modules when ``install()`` runs -- ``Env`` calls it for
``fast_mjx=True`` and ``step`` on its first call -- not at import. This module reaches into MJX's
private ``_src`` modules, so ``install()`` first checks that the installed mujoco-mjx is a minor
version the equality tests passed on (``TESTED_MJX``; pyproject.toml pins the same range).
"""

from __future__ import annotations

import importlib.metadata
import threading

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import forward as mjx_forward
from mujoco.mjx._src import math as mjx_math
from mujoco.mjx._src import passive as mjx_passive
from mujoco.mjx._src import smooth as mjx_smooth
from mujoco.mjx._src import support as mjx_support
from mujoco.mjx._src import types as mjx_types

_HI = jax.lax.Precision.HIGHEST
_FREE, _BALL, _SLIDE, _HINGE = (
    int(mujoco.mjtJoint.mjJNT_FREE),
    int(mujoco.mjtJoint.mjJNT_BALL),
    int(mujoco.mjtJoint.mjJNT_SLIDE),
    int(mujoco.mjtJoint.mjJNT_HINGE),
)


def _quat_mul_np(u, v):
    """MJX's quaternion product (math.quat_mul), on numpy: bilinear, so its basis products give
    the constant tensor ``_QMUL``."""
    return np.array(
        [
            u[0] * v[0] - u[1] * v[1] - u[2] * v[2] - u[3] * v[3],
            u[0] * v[1] + u[1] * v[0] + u[2] * v[3] - u[3] * v[2],
            u[0] * v[2] - u[1] * v[3] + u[2] * v[0] + u[3] * v[1],
            u[0] * v[3] + u[1] * v[2] - u[2] * v[1] + u[3] * v[0],
        ]
    )


def _mat_of_outer_np(q):
    """MJX's quat_to_mat as a linear map of the outer product ``q`` (4, 4)."""
    return np.array(
        [
            [
                q[0, 0] + q[1, 1] - q[2, 2] - q[3, 3],
                2 * (q[1, 2] - q[0, 3]),
                2 * (q[1, 3] + q[0, 2]),
            ],
            [
                2 * (q[1, 2] + q[0, 3]),
                q[0, 0] - q[1, 1] + q[2, 2] - q[3, 3],
                2 * (q[2, 3] - q[0, 1]),
            ],
            [
                2 * (q[1, 3] - q[0, 2]),
                2 * (q[2, 3] + q[0, 1]),
                q[0, 0] - q[1, 1] - q[2, 2] + q[3, 3],
            ],
        ]
    )


_EYE4 = np.eye(4)
_QMUL = np.stack([_quat_mul_np(a, b) for a in _EYE4 for b in _EYE4])  # (16, 4)
_QMAT = np.stack([_mat_of_outer_np(np.outer(a, b)) for a in _EYE4 for b in _EYE4]).reshape(16, 9)


def _outer(u, v):
    o = u[..., :, None] * v[..., None, :]
    return o.reshape(o.shape[:-2] + (16,))


def _by_const(mat, x):
    """``mat @ x`` over the leading axis of ``x`` (n, ...) for a constant ``mat`` (k, n) -- the
    tree's 0/1 matrices (subtree sums, sums down from the root) and per-body incidences -- as a
    broadcast product summed: full float32 and an elementwise fusion. As a dot, a traced operand
    times a constant is a GEMM to XLA:GPU (the world axis of a vmap is its rows), which it
    compiles with Triton and autotunes shape by shape; these are a few dozen tiny ones per step."""
    mat = np.asarray(mat, x.dtype)
    return (mat.reshape(mat.shape + (1,) * (x.ndim - 1)) * x[None]).sum(1)


def _contract(outer, table):
    """``outer @ table`` over the last axis, ``table`` a constant (numpy for numpy inputs)."""
    if isinstance(outer, np.ndarray):
        return (outer @ table).astype(outer.dtype)
    return (outer[..., :, None] * jnp.asarray(table, outer.dtype)).sum(-2)


def quat_mul(u, v):
    """Quaternion products over leading axes, (..., 4) x (..., 4) -> (..., 4)."""
    return _contract(_outer(u, v), _QMUL)


def quat_to_mat(q):
    """Rotation matrices of quaternions, (..., 4) -> (..., 3, 3) (MJX's formula, not normalised)."""
    return _contract(_outer(q, q), _QMAT).reshape(q.shape[:-1] + (3, 3))


def _apply(mat, v):
    """``mat @ v`` over leading axes, as ``_by_const`` (either side may be a model constant)."""
    return (mat * v[..., None, :]).sum(-1)


def _static(x):
    """``x`` as numpy if it is concrete (the model's arrays, closed over), else None (a tracer)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def _take(x, idx):
    """``x[idx]`` for static indices: a numpy constant when ``x`` is concrete, else one clipped
    gather (``x[idx]`` adds index-normalisation ops to every gather)."""
    x_np = _static(x)
    if x_np is not None:
        return x_np[idx]
    return jnp.take(x, idx, axis=0, mode="clip")


def _model_array(x, dtype):
    """A model array as numpy of ``dtype`` when concrete (constants), else the traced array."""
    x_np = _static(x)
    return x.astype(dtype) if x_np is None else x_np.astype(dtype)


def _concat_model(m, names, dtype):
    """The model arrays ``names`` concatenated along axis 0."""
    parts = [getattr(m, n) for n in names]
    statics = [_static(p) for p in parts]
    if all(p is not None for p in statics):
        return np.concatenate(statics).astype(dtype)
    return jnp.concatenate(parts).astype(dtype)


def supported(m: mjx.Model) -> bool:
    """True if ``kinematics`` covers ``m``: the JAX backend, every body with at most one joint."""
    if getattr(m, "impl", None) not in (None, mjx.Impl.JAX):
        return False
    jnt_bodyid = np.asarray(m.jnt_bodyid)
    return bool(np.all(np.bincount(jnt_bodyid, minlength=m.nbody) <= 1))


def _covers(fn=None, *, also=None):
    """``fn`` for models ``supported`` covers (and ``also(m)``, a stage's own condition), MJX's
    stage of the same name for the others: the one place a stage falls back."""
    if fn is None:
        return lambda f: _covers(f, also=also)

    def stage(m, d, *args, **kwargs):
        ours = supported(m) and (also is None or also(m))
        return (fn if ours else _MJX[fn.__name__])(m, d, *args, **kwargs)

    stage.__name__, stage.__qualname__, stage.__doc__ = fn.__name__, fn.__qualname__, fn.__doc__
    return stage


def _levels(m):
    """Bodies by tree depth (static, numpy): [(body ids, index of each one's parent in the
    previous depth's ids)], the world alone at depth 0."""
    parent = np.asarray(m.body_parentid)
    depth = np.zeros(m.nbody, np.int64)
    for b in range(1, m.nbody):
        depth[b] = depth[parent[b]] + 1
    levels, prev = [], None
    for k in range(int(depth.max()) + 1):
        ids = np.nonzero(depth == k)[0]
        where = None if prev is None else np.searchsorted(prev, parent[ids])
        levels.append((ids, where))
        prev = ids
    return levels


@_covers
def kinematics(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """``mjx.kinematics(m, d)``."""
    dtype = d.qpos.dtype
    jnt_type = np.asarray(m.jnt_type)
    jnt_bodyid = np.asarray(m.jnt_bodyid)
    qadr = np.asarray(m.jnt_qposadr)
    body_jnt = np.full(m.nbody, -1)
    body_jnt[jnt_bodyid] = np.arange(m.njnt)

    # free and ball joints' quaternions, normalised once with MJX's own function
    quat_jnt = np.nonzero((jnt_type == _FREE) | (jnt_type == _BALL))[0]
    quat_adr = qadr[quat_jnt] + np.where(jnt_type[quat_jnt] == _FREE, 3, 0)
    quat_idx = quat_adr[:, None] + np.arange(4)
    qpos = d.qpos
    unit = None
    if len(quat_jnt):
        unit = jax.vmap(mjx_math.normalize)(_take(qpos, quat_idx))
        qpos = qpos.at[quat_idx.reshape(-1)].set(unit.reshape(-1))
    row_of_quat_jnt = np.full(max(m.njnt, 1), 0)
    row_of_quat_jnt[quat_jnt] = np.arange(len(quat_jnt))

    # each body's transform relative to its parent with its joint applied, for all bodies at once:
    # a turn (hinge, ball) about the joint's anchor, a move (slide) along its axis
    nb = m.nbody
    has = body_jnt >= 0
    j = np.maximum(body_jnt, 0)
    typ, qadr_b = np.full(nb, -1), np.zeros(nb, int)
    typ[has], qadr_b[has] = jnt_type[body_jnt[has]], qadr[body_jnt[has]]
    is_hinge, is_slide, is_ball, is_free = typ == _HINGE, typ == _SLIDE, typ == _BALL, typ == _FREE
    body_pos, body_quat = _model_array(m.body_pos, dtype), _model_array(m.body_quat, dtype)
    jpos = jaxis = np.zeros((nb, 3), dtype)
    if m.njnt:
        jpos, jaxis = _model_array(m.jnt_pos, dtype)[j], _model_array(m.jnt_axis, dtype)[j]
    if (is_hinge | is_slide).any():
        q_scalar = _take(qpos, qadr_b) - _take(m.qpos0, qadr_b)
    turn = jnp.broadcast_to(jnp.asarray([1.0, 0.0, 0.0, 0.0], dtype), (nb, 4))
    if is_hinge.any():
        half = 0.5 * q_scalar
        hinge = jnp.concatenate([jnp.cos(half)[:, None], jaxis * jnp.sin(half)[:, None]], axis=-1)
        turn = jnp.where(is_hinge[:, None], hinge, turn)
    if (is_ball | is_free).any():  # their unit quaternions, rows of `unit`
        joint_quat = _take(unit, row_of_quat_jnt[j])
        if is_ball.any():
            turn = jnp.where(is_ball[:, None], joint_quat, turn)
    turned = is_hinge | is_ball
    shift = jnp.where(turned[:, None], jpos - _apply(quat_to_mat(turn), jpos), 0.0)
    if is_slide.any():
        shift = shift + jnp.where(is_slide[:, None], jaxis * q_scalar[:, None], 0.0)
    local_pos = body_pos + _apply(quat_to_mat(body_quat), shift)
    local_quat = quat_mul(jnp.asarray(body_quat), turn)
    if is_free.any():  # a free body's pose is its qpos (MuJoCo puts free joints on the top level)
        free_pos = _take(qpos, qadr_b[:, None] + np.arange(3))

    # down the tree one depth at a time; with each body's pose also its frame before the joint
    # ("pre"), which the joint's anchor and axis are in (as in MJX)
    order, poss, quats, pre_poss, pre_quats = [], [], [], [], []
    prev_pos = prev_quat = None
    for ids, where in _levels(m):
        if where is None:  # the world
            pos, quat = jnp.asarray(body_pos[ids]), jnp.asarray(body_quat[ids])
            pre_pos, pre_quat = pos, quat
        else:
            pp, pq = _take(prev_pos, where), _take(prev_quat, where)
            offsets = jnp.stack(
                [
                    jnp.broadcast_to(jnp.asarray(body_pos[ids]), (len(ids), 3)),
                    _take(local_pos, ids),
                ],
                1,
            )
            rots = jnp.stack(
                [
                    jnp.broadcast_to(jnp.asarray(body_quat[ids]), (len(ids), 4)),
                    _take(local_quat, ids),
                ],
                1,
            )
            moved = pp[:, None] + _apply(quat_to_mat(pq)[:, None], offsets)
            turned_q = quat_mul(pq[:, None], rots)
            pre_pos, pos, pre_quat, quat = moved[:, 0], moved[:, 1], turned_q[:, 0], turned_q[:, 1]
            free = is_free[ids]
            if free.any():
                pos = jnp.where(free[:, None], _take(free_pos, ids), pos)
                quat = jnp.where(free[:, None], _take(joint_quat, ids), quat)
        order.append(ids)
        poss.append(pos)
        quats.append(quat)
        pre_poss.append(pre_pos)
        pre_quats.append(pre_quat)
        prev_pos, prev_quat = pos, quat

    to_body = np.argsort(np.concatenate(order))
    xpos = _take(jnp.concatenate(poss), to_body)
    xquat = _take(jnp.concatenate(quats), to_body)
    if m.njnt:
        jb = np.concatenate(order)
        pre_row = np.argsort(jb)[jnt_bodyid]  # each joint's body's row in the per-depth arrays
        pre_pos_j = _take(jnp.concatenate(pre_poss), pre_row)
        pre_rot_j = quat_to_mat(_take(jnp.concatenate(pre_quats), pre_row))
        xanchor = pre_pos_j + _apply(pre_rot_j, _model_array(m.jnt_pos, dtype))
        xaxis = _apply(pre_rot_j, _model_array(m.jnt_axis, dtype))
        free_j = jnt_type == _FREE
        if free_j.any():
            xanchor = jnp.where(free_j[:, None], _take(xpos, jnt_bodyid), xanchor)
            xaxis = jnp.where(free_j[:, None], jnp.asarray([0.0, 0.0, 1.0], dtype), xaxis)
    else:
        xanchor = xaxis = jnp.zeros((0, 3), dtype)
    if m.nmocap:  # as MJX does: mocap poses replace the tree's afterwards
        mocap = np.asarray(m.body_mocapid) >= 0
        xpos = xpos.at[mocap].set(d.mocap_pos)
        xquat = xquat.at[mocap].set(jax.vmap(mjx_math.normalize)(d.mocap_quat))
    xmat = quat_to_mat(xquat)

    # inertial frames, geoms and sites: one local-to-global pass over all of them
    owners = [np.arange(m.nbody), np.asarray(m.geom_bodyid), np.asarray(m.site_bodyid)]
    owner = np.concatenate(owners)
    local_pos = _concat_model(m, ("body_ipos", "geom_pos", "site_pos"), dtype)
    local_quat = _concat_model(m, ("body_iquat", "geom_quat", "site_quat"), dtype)
    world_quat = _take(xquat, owner)
    frame_pos = _take(xpos, owner) + _apply(quat_to_mat(world_quat), local_pos)
    frame_mat = quat_to_mat(quat_mul(world_quat, local_quat))
    cut = np.cumsum([len(o) for o in owners])[:2]
    (xipos, geom_xpos, site_xpos), (ximat, geom_xmat, site_xmat) = (
        jnp.split(frame_pos, cut),
        jnp.split(frame_mat, cut),
    )
    d = d.replace(
        qpos=qpos,
        xanchor=xanchor,
        xaxis=xaxis,
        xpos=xpos,
        xquat=xquat,
        xmat=xmat,
        xipos=xipos,
        ximat=ximat,
    )
    if m.ngeom:
        d = d.replace(geom_xpos=geom_xpos, geom_xmat=geom_xmat)
    if m.nsite:
        d = d.replace(site_xpos=site_xpos, site_xmat=site_xmat)
    return d


# ---------------------------------------------- the tree passes after the kinematics
# MJX walks the body tree once per depth (scan.body_tree) for subtree sums and for sums down
# from the root. On a fixed tree both are one matrix product with a constant 0/1 matrix:
# _subtree(m)[i, j] = 1 if body j is in body i's subtree (itself included).


def _subtree(m):
    parent = np.asarray(m.body_parentid)
    sub = np.eye(m.nbody)
    for b in range(m.nbody - 1, 0, -1):  # parents come before children in MuJoCo's body order
        sub[parent[b]] += sub[b]
    return sub


def _motion_cross(u, v):
    """math.motion_cross over leading axes."""
    return jnp.concatenate(
        [
            jnp.cross(u[..., :3], v[..., :3]),
            jnp.cross(u[..., 3:], v[..., :3]) + jnp.cross(u[..., :3], v[..., 3:]),
        ],
        axis=-1,
    )


def _motion_cross_force(v, f):
    """math.motion_cross_force over leading axes."""
    return jnp.concatenate(
        [
            jnp.cross(v[..., :3], f[..., :3]) + jnp.cross(v[..., 3:], f[..., 3:]),
            jnp.cross(v[..., :3], f[..., 3:]),
        ],
        axis=-1,
    )


_TRI = np.array([[0, 3, 4], [3, 1, 5], [4, 5, 2]])  # cinert's packed symmetric 3x3 (MJX's order)


def _inert_mul(i, v):
    """math.inert_mul over leading axes: cinert (..., 10) times motion (..., 6)."""
    inr, pos, mass = i[..., _TRI], i[..., 6:9], i[..., 9:10]
    ang = _apply(inr, v[..., :3]) + jnp.cross(pos, v[..., 3:])
    return jnp.concatenate([ang, mass * v[..., 3:] - jnp.cross(pos, v[..., :3])], axis=-1)


def _dofs(m):
    """Static per-dof facts: body, joint, and how its motion axis is found (``_dof_axes``)."""
    jnt_type = np.asarray(m.jnt_type)
    dof_jnt, dof_body = np.asarray(m.dof_jntid), np.asarray(m.dof_bodyid)
    typ = jnt_type[dof_jnt]
    first = np.asarray(m.jnt_dofadr)[dof_jnt]
    k = np.arange(m.nv) - first  # the dof's place within its joint
    free_trans = (typ == _FREE) & (k < 3)
    body_axis = ((typ == _FREE) & (k >= 3)) | (typ == _BALL)  # column of the body's rotation
    col = np.where((typ == _FREE) & ~free_trans, k - 3, np.where(free_trans | body_axis, k, 0))
    return dict(
        jnt=dof_jnt,
        body=dof_body,
        free_trans=free_trans,
        body_axis=body_axis,
        slide=typ == _SLIDE,
        col=col,
    )


def _dof_axes(m, d, dofs):
    """(nv, 3) world axis of each dof: the joint axis (hinge, slide), a column of the body's
    rotation (ball and a free joint's turns), a world axis (a free joint's moves)."""
    dtype = d.xpos.dtype
    cols = jnp.swapaxes(d.xmat, -1, -2).reshape(-1, 3)  # row b*3+c: column c of body b
    table = jnp.concatenate([cols, d.xaxis, jnp.eye(3, dtype=dtype)])
    nb3, nj = 3 * m.nbody, m.njnt
    idx = np.where(
        dofs["body_axis"],
        dofs["body"] * 3 + dofs["col"],
        np.where(dofs["free_trans"], nb3 + nj + dofs["col"], nb3 + dofs["jnt"]),
    )
    return _take(table, idx)


@_covers
def com_pos(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """``smooth.com_pos``: subtree centres of mass, cinert and cdof."""
    dtype = d.xipos.dtype
    sub = _subtree(m)
    mass = _model_array(m.body_mass, dtype)
    m_col = jnp.asarray(mass)[:, None]
    sub_mass = (
        (sub @ mass).astype(dtype) if isinstance(mass, np.ndarray) else _by_const(sub, m_col)[:, 0]
    )
    sub_pos = _by_const(sub, d.xipos * m_col)
    light = (sub_mass < mujoco.mjMINVAL)[:, None]
    subtree_com = jnp.where(
        light, d.xipos, sub_pos / jnp.maximum(sub_mass, mujoco.mjMINVAL)[:, None]
    )
    root_com = _take(subtree_com, np.asarray(m.body_rootid))

    # inertia about the body's offset from its tree's centre of mass (parallel axes), packed
    off = d.xipos - root_com
    rot_inert = jnp.einsum(
        "bij,bj,bkj->bik",
        d.ximat,
        jnp.asarray(_model_array(m.body_inertia, dtype)),
        d.ximat,
        precision=_HI,
    )
    shift = (
        jnp.sum(off * off, -1)[:, None, None] * jnp.eye(3, dtype=dtype)
        - off[:, :, None] * off[:, None, :]
    )
    full = rot_inert + shift * m_col[:, :, None]
    cinert = jnp.concatenate(
        [full[:, [0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]], off * m_col, m_col], axis=-1
    )
    d = d.tree_replace({"subtree_com": subtree_com, "_impl.cinert": cinert})

    # motion dofs about the tree's centre of mass: [axis, axis x offset] for turns, [0, axis] for moves
    dofs = _dofs(m)
    axis = _dof_axes(m, d, dofs)
    offset = _take(root_com, dofs["body"]) - _take(d.xanchor, dofs["jnt"])
    moves = dofs["free_trans"] | dofs["slide"]
    turn = jnp.concatenate([axis, jnp.cross(axis, offset)], axis=-1)
    move = jnp.concatenate([jnp.zeros_like(axis), axis], axis=-1)
    cdof = jnp.where(moves[:, None], move, turn) if moves.any() else turn
    return d.tree_replace({"cdof": cdof})


def _body_of_dofs(m, dtype):
    """(nbody, nv) 0/1: which dofs each body carries."""
    inc = np.zeros((m.nbody, m.nv))
    inc[np.asarray(m.dof_bodyid), np.arange(m.nv)] = 1
    return inc.astype(dtype)


def _per_body(m, x):
    """(nv, k) per-dof rows summed per body -> (nbody, k)."""
    return _by_const(_body_of_dofs(m, x.dtype), x)


@_covers
def crb(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """``smooth.crb``: composite inertias and the mass matrix (MJX's ``make_m``)."""
    crb_body = _by_const(_subtree(m), d._impl.cinert).at[0].set(0.0)
    crb_cdof = _inert_mul(_take(crb_body, np.asarray(m.dof_bodyid)), d.cdof)
    qm = mjx_support.make_m(m, crb_cdof, d.cdof, m.dof_armature)
    return d.tree_replace({"_impl.crb": crb_body, "_impl.M": qm})


@_covers
def com_vel(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """``smooth.com_vel``: body velocities cvel and cdof_dot."""
    dofs = _dofs(m)
    moved = d.cdof * d.qvel[:, None]  # (nv, 6)
    own = _per_body(m, moved)
    strict = _subtree(m).T - np.eye(m.nbody)  # [i, j] = 1 if j is a proper ancestor of i
    parent_vel = _by_const(strict, own)
    cvel = parent_vel + own
    base = _take(parent_vel, dofs["body"])  # what a dof's motion is crossed with
    ft = dofs["free_trans"]
    if ft.any():  # a free joint's turns see its own translation too
        same = (dofs["jnt"][:, None] == dofs["jnt"][None, :]) & ~ft[:, None] & ft[None, :]
        base = base + _by_const(same, moved)
    cdof_dot = _motion_cross(base, d.cdof)
    if ft.any():
        cdof_dot = jnp.where(ft[:, None], 0.0, cdof_dot)
    return d.tree_replace({"cvel": cvel, "cdof_dot": cdof_dot})


@_covers
def rne(m: mjx.Model, d: mjx.Data, flg_acc: bool = False) -> mjx.Data:
    """``smooth.rne``: qfrc_bias by recursive Newton-Euler (``flg_acc`` adds cdof * qacc)."""
    dtype = d.qvel.dtype
    acc = d.cdof_dot * d.qvel[:, None]
    if flg_acc:
        acc = acc + d.cdof * d.qacc[:, None]
    sub = _subtree(m)
    cacc = _by_const(sub.T, _per_body(m, acc))  # sums down from the root, itself included
    if not m.opt.disableflags & mjx_types.DisableBit.GRAVITY:
        cacc = cacc + jnp.concatenate(
            [jnp.zeros(3, dtype), -jnp.asarray(_model_array(m.opt.gravity, dtype))]
        )
    cinert = d._impl.cinert
    loc = _inert_mul(cinert, cacc) + _motion_cross_force(d.cvel, _inert_mul(cinert, d.cvel))
    cfrc = _by_const(sub, loc)
    qfrc_bias = jnp.sum(d.cdof * _take(cfrc, np.asarray(m.dof_bodyid)), axis=-1)
    return d.replace(qfrc_bias=qfrc_bias)


def _passive_supported(m):
    flags = m.opt.disableflags
    if m.ntendon or flags & (mjx_types.DisableBit.SPRING | mjx_types.DisableBit.DAMPER):
        return False
    if getattr(m.opt._impl, "has_fluid_params", False):
        return False
    stiff = _static(m.jnt_stiffness)
    turned = np.isin(np.asarray(m.jnt_type), (_FREE, _BALL))
    return stiff is not None and not np.any(stiff[turned])  # quaternion springs: MJX's own


@_covers(also=_passive_supported)
def passive(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """``passive.passive`` for models without tendons, fluid or quaternion springs (else MJX's):
    joint springs and dampers, and gravity compensation as one subtree sum."""
    dtype = d.qvel.dtype
    dofs = _dofs(m)
    jnt_type = np.asarray(m.jnt_type)
    linear = np.isin(jnt_type[dofs["jnt"]], (_HINGE, _SLIDE))
    qadr = np.asarray(m.jnt_qposadr)[dofs["jnt"]]  # hinge and slide: one qpos per dof
    stiff = np.where(linear, _static(m.jnt_stiffness)[dofs["jnt"]], 0.0)
    qfrc = -jnp.asarray(_model_array(m.dof_damping, dtype)) * d.qvel
    if np.any(stiff):
        spring = -stiff * (_take(d.qpos, qadr) - _take(_model_array(m.qpos_spring, dtype), qadr))
        qfrc = jnp.where(linear, spring, 0.0) + qfrc
    gravcomp = jnp.zeros(m.nv, dtype)
    if m.flg_gravcomp and not m.opt.disableflags & mjx_types.DisableBit.GRAVITY:
        weight = _model_array(m.body_mass, dtype) * _model_array(m.body_gravcomp, dtype)
        force = (
            -jnp.asarray(_model_array(m.opt.gravity, dtype))[None, :] * jnp.asarray(weight)[:, None]
        )
        arm = d.xipos - _take(d.subtree_com, np.asarray(m.body_rootid))
        wrench = _by_const(_subtree(m), jnp.concatenate([jnp.cross(arm, force), force], axis=-1))
        gravcomp = jnp.sum(d.cdof * _take(wrench, dofs["body"]), axis=-1)
        keep = 1 - _model_array(m.jnt_actgravcomp, dtype)[dofs["jnt"]]
        qfrc = qfrc + gravcomp * keep
    return d.replace(qfrc_passive=qfrc, qfrc_gravcomp=gravcomp)


def _cameras_fixed(m):
    return m.ncam > 0 and not np.any(np.asarray(m.cam_mode) != int(mjx_types.CamLightType.FIXED))


@_covers(also=_cameras_fixed)
def camlight(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """``smooth.camlight`` for cameras fixed to their bodies (else MJX's)."""
    body = np.asarray(m.cam_bodyid)
    quat = _take(d.xquat, body)
    dtype = d.xpos.dtype
    cam_xpos = _take(d.xpos, body) + _apply(
        quat_to_mat(quat), jnp.asarray(_model_array(m.cam_pos, dtype))
    )
    cam_xmat = quat_to_mat(quat_mul(quat, jnp.asarray(_model_array(m.cam_quat, dtype))))
    return d.replace(cam_xpos=cam_xpos, cam_xmat=cam_xmat)


@_covers
def _advance(m: mjx.Model, d: mjx.Data, act_dot, qacc, qvel=None) -> mjx.Data:
    """``forward._advance`` (what every MJX integrator ends with): positions integrated over all
    joints at once, quaternions by MJX's own ``quat_integrate``."""
    act = mjx_forward._next_activation(m, d, act_dot)
    dt = m.opt.timestep
    d = d.replace(qvel=d.qvel + qacc * dt)
    qvel = d.qvel if qvel is None else qvel
    jnt_type = np.asarray(m.jnt_type)
    qadr, vadr = np.asarray(m.jnt_qposadr), np.asarray(m.jnt_dofadr)
    lin_q, lin_v, quat_q, quat_v = [], [], [], []
    for j, typ in enumerate(jnt_type):
        moves = (
            1 if typ in (_HINGE, _SLIDE) else 3 if typ == _FREE else 0
        )  # a free joint moves, then turns
        lin_q.append(qadr[j] + np.arange(moves))
        lin_v.append(vadr[j] + np.arange(moves))
        if typ in (_FREE, _BALL):
            quat_q.append(qadr[j] + moves + np.arange(4))
            quat_v.append(vadr[j] + moves + np.arange(3))
    lin_q = np.concatenate(lin_q) if lin_q else np.zeros(0, int)
    lin_v = np.concatenate(lin_v) if lin_v else np.zeros(0, int)
    parts, order = [_take(d.qpos, lin_q) + dt * _take(qvel, lin_v)], [lin_q]
    if quat_q:
        quat_q, quat_v = np.stack(quat_q), np.stack(quat_v)
        turned = jax.vmap(mjx_math.quat_integrate, in_axes=(0, 0, None))(
            _take(d.qpos, quat_q), _take(qvel, quat_v), dt
        )
        parts.append(turned.reshape(-1))
        order.append(quat_q.reshape(-1))
    qpos = _take(jnp.concatenate(parts), np.argsort(np.concatenate(order)))
    return d.replace(qacc_warmstart=d.qacc, act=act, qpos=qpos, time=d.time + dt)


# ------------------------------------------------------------ mjx.step with them
# (module, name) of each MJX stage replaced above; forward.fwd_position / fwd_velocity and the
# integrators look them up on their modules at call time, so a dispatcher put there is what
# mjx.step calls.
_STAGES = {
    "kinematics": mjx_smooth,
    "com_pos": mjx_smooth,
    "camlight": mjx_smooth,
    "crb": mjx_smooth,
    "com_vel": mjx_smooth,
    "rne": mjx_smooth,
    "passive": mjx_passive,
    "_advance": mjx_forward,
}
_MJX = {
    name: getattr(getattr(mod, name), "mjx_original", getattr(mod, name))
    for name, mod in _STAGES.items()
}
_switch = threading.local()
_installed = False
_install_lock = threading.Lock()

# mujoco-mjx minor versions whose private stages (the names in _STAGES, their signatures and the
# fields they write) tests/sim/test_fast_mjx.py found equal to the ones here.
TESTED_MJX = ((4, 2),)


class UntestedMJXError(RuntimeError):
    """The installed mujoco-mjx is not a version this module was tested with."""


def _mjx_version() -> str:
    try:
        return importlib.metadata.version("mujoco-mjx")
    except importlib.metadata.PackageNotFoundError:  # a source build of mujoco with mjx inside
        return mujoco.__version__


def check_version(version: str | None = None) -> None:
    """Raise ``UntestedMJXError`` unless ``version`` (default: the installed mujoco-mjx) is in
    ``TESTED_MJX``: on another MJX the private stages replaced here may differ silently."""
    version = _mjx_version() if version is None else version
    try:
        minor = tuple(int(p) for p in version.split(".")[:2])
    except ValueError:
        minor = None
    if minor not in TESTED_MJX:
        tested = ", ".join(f"{a}.{b}.x" for a, b in TESTED_MJX)
        raise UntestedMJXError(
            f"dail_jax.sim.fast_mjx replaces private MJX stages and is tested with mujoco-mjx {tested}, "
            f"not {version}: install the pinned versions (pip install -e .) or turn it off with the "
            f"task config's fast_mjx=False (Env(fast_mjx=False)) to use MJX's own stages"
        )


def install() -> None:
    """Put the dispatchers on MJX's modules, once (idempotent, thread-safe); checks the MJX
    version first, so nothing is patched on an untested one. Plain ``mjx.step`` is unchanged by
    it: the dispatchers call MJX's own stages unless ``step`` is tracing on the same thread."""
    global _installed
    with _install_lock:
        if _installed:
            return
        check_version()
        for name in _STAGES:
            _install(name, globals()[name])
        _installed = True


def _install(name, ours):
    """Put on MJX's module a dispatcher for stage ``name``: ours while ``step`` traces on this
    thread, else MJX's own (ours hands models it does not cover to MJX's itself)."""
    theirs = _MJX[name]

    def dispatch(m, d, *args, **kwargs):
        return (ours if getattr(_switch, "on", False) else theirs)(m, d, *args, **kwargs)

    dispatch.mjx_original = theirs
    dispatch.__name__ = dispatch.__qualname__ = f"{name}_dispatch"
    setattr(_STAGES[name], name, dispatch)


def step(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """``mjx.step(m, d)`` with the stages above in place of MJX's (models ``supported`` covers)."""
    install()
    was = getattr(_switch, "on", False)
    _switch.on = True
    try:
        return mjx.step(m, d)
    finally:
        _switch.on = was
