"""MJX's forward kinematics in few operations, and ``mjx.step`` with it.

Why: ``mjx.kinematics`` is written a scalar at a time (``u[0] * v[0] - ...``) and traced once per
group of bodies of each tree depth, so on the dual-UR5 scenes it is 5,487 of ``vmap(mjx.step)``'s
12,492 StableHLO operations and about half of its compile time on a 2-core CPU
(docs/EVALUATION.md, "Compile time"). Here each tree depth is one vectorised pass whose
quaternion products and rotations are small contractions with constant tensors
(``precision=HIGHEST``, so GPUs do not round them to TF32): 872 operations instead of 5,890 on
Pick for the same quantities, equal to MJX's up to float32 rounding (tests/test_fast_kinematics.py).

Covered: JAX-backend models in which every body has at most one joint (hinge, slide, ball or
free), which is every scene of this project; others fall back to ``mjx.kinematics``.
``step(m, d)`` is ``mjx.step(m, d)`` with this kinematics in place of MJX's: while it traces,
MJX's position stage calls ``kinematics`` below (through a thread-local switch, so other threads
tracing plain ``mjx.step`` at the same time are unaffected).
"""

from __future__ import annotations

import threading

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import math as mjx_math
from mujoco.mjx._src import smooth as mjx_smooth

_HI = jax.lax.Precision.HIGHEST
_FREE, _BALL, _SLIDE, _HINGE = (int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_BALL),
                                int(mujoco.mjtJoint.mjJNT_SLIDE), int(mujoco.mjtJoint.mjJNT_HINGE))


def _quat_mul_np(u, v):
  """MJX's quaternion product (math.quat_mul), on numpy: bilinear, so its basis products give
  the constant tensor ``_QMUL``."""
  return np.array([u[0] * v[0] - u[1] * v[1] - u[2] * v[2] - u[3] * v[3],
                   u[0] * v[1] + u[1] * v[0] + u[2] * v[3] - u[3] * v[2],
                   u[0] * v[2] - u[1] * v[3] + u[2] * v[0] + u[3] * v[1],
                   u[0] * v[3] + u[1] * v[2] - u[2] * v[1] + u[3] * v[0]])


def _mat_of_outer_np(q):
  """MJX's quat_to_mat as a linear map of the outer product ``q`` (4, 4)."""
  return np.array([
      [q[0, 0] + q[1, 1] - q[2, 2] - q[3, 3], 2 * (q[1, 2] - q[0, 3]), 2 * (q[1, 3] + q[0, 2])],
      [2 * (q[1, 2] + q[0, 3]), q[0, 0] - q[1, 1] + q[2, 2] - q[3, 3], 2 * (q[2, 3] - q[0, 1])],
      [2 * (q[1, 3] - q[0, 2]), 2 * (q[2, 3] + q[0, 1]), q[0, 0] - q[1, 1] - q[2, 2] + q[3, 3]]])


_EYE4 = np.eye(4)
_QMUL = np.stack([_quat_mul_np(a, b) for a in _EYE4 for b in _EYE4])  # (16, 4)
_QMAT = np.stack([_mat_of_outer_np(np.outer(a, b)) for a in _EYE4 for b in _EYE4]).reshape(16, 9)


def _outer(u, v):
  return (u[..., :, None] * v[..., None, :]).reshape(u.shape[:-1] + (16,))


def quat_mul(u, v):
  """Quaternion products over leading axes, (..., 4) x (..., 4) -> (..., 4)."""
  return jnp.matmul(_outer(u, v), jnp.asarray(_QMUL, u.dtype), precision=_HI)


def quat_to_mat(q):
  """Rotation matrices of quaternions, (..., 4) -> (..., 3, 3) (MJX's formula, not normalised)."""
  return jnp.matmul(_outer(q, q), jnp.asarray(_QMAT, q.dtype), precision=_HI).reshape(q.shape[:-1] + (3, 3))


def _apply(mat, v):
  return jnp.einsum("...ij,...j->...i", mat, v, precision=_HI)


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


def kinematics(m: mjx.Model, d: mjx.Data) -> mjx.Data:
  """``mjx.kinematics(m, d)`` for models ``supported`` covers (else MJX's own)."""
  if not supported(m):
    return _MJX_KINEMATICS(m, d)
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

  order, poss, quats, jnt_order, anchors, axes = [], [], [], [], [], []
  prev_pos = prev_quat = None
  for ids, where in _levels(m):
    if where is None:  # the world
      pos, quat = _take(m.body_pos, ids).astype(dtype), _take(m.body_quat, ids).astype(dtype)
    else:
      pp, pq = _take(prev_pos, where), _take(prev_quat, where)
      pos = pp + _apply(quat_to_mat(pq), _take(m.body_pos, ids))
      quat = quat_mul(pq, _take(m.body_quat, ids))
    jid = body_jnt[ids]
    has = jid >= 0
    if has.any():
      j = np.where(has, jid, 0)
      typ = np.where(has, jnt_type[j], -1)
      jpos, jaxis = _take(m.jnt_pos, j), _take(m.jnt_axis, j)
      rot = quat_to_mat(quat)
      anchor = _apply(rot, jpos) + pos
      axis = _apply(rot, jaxis)
      is_free, is_ball = typ == _FREE, typ == _BALL
      is_hinge, is_slide = typ == _HINGE, typ == _SLIDE
      q_scalar = _take(qpos, qadr[j]) - _take(m.qpos0, qadr[j])
      if (is_ball | is_free).any():  # their unit quaternions, rows of `unit`
        joint_quat = _take(unit, row_of_quat_jnt[j])
      new_quat, new_pos, turned = quat, pos, is_hinge | is_ball
      if turned.any():  # rotation about the joint's anchor, not the body's origin
        local = joint_quat
        if is_hinge.any():
          half = 0.5 * q_scalar
          hinge = jnp.concatenate([jnp.cos(half)[:, None], jaxis * jnp.sin(half)[:, None]], axis=-1)
          local = jnp.where(is_ball[:, None], joint_quat, hinge) if is_ball.any() else hinge
        new_quat = jnp.where(turned[:, None], quat_mul(quat, local), quat)
        new_pos = jnp.where(turned[:, None], anchor - _apply(quat_to_mat(new_quat), jpos), pos)
      if is_slide.any():
        new_pos = jnp.where(is_slide[:, None], pos + axis * q_scalar[:, None], new_pos)
      if is_free.any():
        free_pos = _take(qpos, qadr[j][:, None] + np.arange(3))
        new_pos = jnp.where(is_free[:, None], free_pos, new_pos)
        new_quat = jnp.where(is_free[:, None], joint_quat, new_quat)
        anchor = jnp.where(is_free[:, None], free_pos, anchor)
        axis = jnp.where(is_free[:, None], jnp.asarray([0.0, 0.0, 1.0], dtype), axis)
      pos, quat = new_pos, new_quat
      jnt_order.append(jid[has])
      anchors.append(_take(anchor, np.nonzero(has)[0]))
      axes.append(_take(axis, np.nonzero(has)[0]))
    order.append(ids)
    poss.append(pos)
    quats.append(quat)
    prev_pos, prev_quat = pos, quat

  to_body = np.argsort(np.concatenate(order))
  xpos = _take(jnp.concatenate(poss), to_body)
  xquat = _take(jnp.concatenate(quats), to_body)
  if m.njnt:
    to_jnt = np.argsort(np.concatenate(jnt_order))
    xanchor, xaxis = _take(jnp.concatenate(anchors), to_jnt), _take(jnp.concatenate(axes), to_jnt)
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
      jnp.split(frame_pos, cut), jnp.split(frame_mat, cut))
  d = d.replace(qpos=qpos, xanchor=xanchor, xaxis=xaxis, xpos=xpos, xquat=xquat, xmat=xmat,
                xipos=xipos, ximat=ximat)
  if m.ngeom:
    d = d.replace(geom_xpos=geom_xpos, geom_xmat=geom_xmat)
  if m.nsite:
    d = d.replace(site_xpos=site_xpos, site_xmat=site_xmat)
  return d


# ------------------------------------------------------------ mjx.step with it
_MJX_KINEMATICS = getattr(mjx_smooth.kinematics, "mjx_original", mjx_smooth.kinematics)
_switch = threading.local()


def _dispatch(m, d):
  """What MJX's position stage calls: ours while ``step`` traces on this thread, else MJX's
  (``kinematics`` itself hands models it does not cover to MJX's)."""
  return (kinematics if getattr(_switch, "on", False) else _MJX_KINEMATICS)(m, d)


_dispatch.mjx_original = _MJX_KINEMATICS
mjx_smooth.kinematics = _dispatch  # forward.fwd_position looks it up at call time


def step(m: mjx.Model, d: mjx.Data) -> mjx.Data:
  """``mjx.step(m, d)`` with ``kinematics`` as its first position stage."""
  was = getattr(_switch, "on", False)
  _switch.on = True
  try:
    return mjx.step(m, d)
  finally:
    _switch.on = was
