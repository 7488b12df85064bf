"""UR5 forward kinematics and the Euler convention of docs/ARCHITECTURE.md.

Every function is written once against an array namespace ``xp`` (``numpy`` or
``jax.numpy``) so the numpy reference used by tests/CPU tools and the jnp
version used inside jit are the same code, not two copies that can drift.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from dail_jax.sim import constants as C


def _rz(t, xp):
    c, s = xp.cos(t), xp.sin(t)
    z, o = xp.zeros_like(t), xp.ones_like(t)
    return xp.stack([xp.stack([c, -s, z]), xp.stack([s, c, z]), xp.stack([z, z, o])])


def _ry(t, xp):
    c, s = xp.cos(t), xp.sin(t)
    z, o = xp.zeros_like(t), xp.ones_like(t)
    return xp.stack([xp.stack([c, z, s]), xp.stack([z, o, z]), xp.stack([-s, z, c])])


def _rx(t, xp):
    c, s = xp.cos(t), xp.sin(t)
    z, o = xp.zeros_like(t), xp.ones_like(t)
    return xp.stack([xp.stack([o, z, z]), xp.stack([z, c, -s]), xp.stack([z, s, c])])


def _mm(a, b):
    """``a @ b`` over the last two axes as a broadcast product summed, for numpy and jnp alike.

    Why not ``@``: inside a vmap over worlds, a product with a constant (a TCP offset, a base pose)
    is a GEMM to XLA:GPU, which it compiles with Triton and autotunes shape by shape, and may run in
    TF32 at jax's default precision (~1e-3 relative). As multiply-adds it is plain float32 and fuses
    into its neighbours."""
    return (a[..., :, :, None] * b[..., None, :, :]).sum(-2)


def dh_transform(theta, d, a, alpha, xp=np):
    """Standard DH link transform Rz(theta) Tz(d) Tx(a) Rx(alpha) as 4x4; for arrays of links
    (theta, d, a, alpha of one shape S) the stacked transforms, shape S + (4, 4)."""
    ct, st = xp.cos(theta), xp.sin(theta)
    ca, sa = np.cos(alpha), np.sin(alpha)
    z, o = xp.zeros_like(theta), xp.ones_like(theta)
    t = xp.stack(
        [
            xp.stack([ct, -st * ca, st * sa, a * ct]),
            xp.stack([st, ct * ca, -ct * sa, a * st]),
            xp.stack([z, z + sa, z + ca, z + d]),
            xp.stack([z, z, z, o]),
        ]
    )
    return xp.moveaxis(t, (0, 1), (-2, -1)) if t.ndim > 2 else t


def _links(q, xp):
    """The six link transforms of joint vector q, (6, 4, 4), computed at once (one trace for all
    six inside jit rather than one per joint)."""
    return dh_transform(
        q[:6], np.asarray(C.UR5_D), np.asarray(C.UR5_A), np.asarray(C.UR5_ALPHA), xp
    )


def ur5_fk(q, xp=np):
    """Flange pose (4x4) in the arm's base frame for joint vector q (6,), UR order."""
    return ur5_frames(q, xp)[-1]


FLANGE_TO_TCP = np.array(
    [[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, C.TCP_OFFSET], [0, 0, 0, 1]]
)  # Tz(TCP_OFFSET)


def base_to_world(arm: str, xp=np):
    """4x4 pose of body ``{arm}_base`` in the world frame (fixed by the scene)."""
    t = np.eye(4)
    t[:3, :3] = _rz(np.asarray(C.BASE_YAW[arm]), np)
    t[:3, 3] = C.BASE_POS[arm]
    return xp.asarray(t)


def tcp_fk_world(arm: str, q, xp=np):
    """TCP pose (4x4) in the world frame: base * DH FK * Tz(TCP_OFFSET)."""
    return _mm(_mm(base_to_world(arm, xp), ur5_fk(q, xp)), xp.asarray(FLANGE_TO_TCP))


def euler_to_mat(e, xp=np):
    """Extrinsic XYZ Euler (alpha, beta, gamma) (3,) -> R = Rz(gamma) Ry(beta) Rx(alpha)."""
    return _rz(e[2], xp) @ _ry(e[1], xp) @ _rx(e[0], xp)


def mat_to_euler(r, xp=np):
    """Inverse of euler_to_mat; beta in [-pi/2, pi/2], alpha, gamma in (-pi, pi].

    At gimbal lock (|beta| = 90 deg) alpha is set from the remaining rotation and
    gamma = 0; top-down grasps (TCP z pointing down) sit at beta = 0, far away.
    """
    sb = xp.clip(-r[..., 2, 0], -1.0, 1.0)
    beta = xp.arcsin(sb)
    alpha = xp.arctan2(r[..., 2, 1], r[..., 2, 2])
    gamma = xp.arctan2(r[..., 1, 0], r[..., 0, 0])
    return xp.stack([alpha, beta, gamma], axis=-1)


def gripper_angle_from_travel(travel, xp=np):
    """Finger travel (m, per finger) -> gripper angle g (deg); linear, 0 = pads touching."""
    return travel * (C.GRIPPER_OPEN_DEG / C.FINGER_TRAVEL)


def travel_from_gripper_angle(g, xp=np):
    return g * (C.FINGER_TRAVEL / C.GRIPPER_OPEN_DEG)


def pose_to_arm_state(pos, rot, g, xp=np):
    """(3,), (3,3), scalar -> 10-d arm state [x y z cos a sin a cos b sin b cos g sin g g]."""
    e = mat_to_euler(rot, xp)
    cs = xp.stack([xp.cos(e), xp.sin(e)], axis=-1).reshape(e.shape[:-1] + (6,))
    return xp.concatenate([pos, cs, xp.asarray(g)[..., None]], axis=-1)


def arm_state_to_pose(s, xp=np):
    """10-d arm state -> (pos (3,), euler (3,), g); inverse of pose_to_arm_state."""
    e = xp.arctan2(s[..., 4:9:2], s[..., 3:9:2])
    return s[..., :3], e, s[..., 9]


def rotation_error(r_cur, r_tgt, xp=np):
    """Axis-angle vector (world frame) rotating r_cur onto r_tgt; |.| = angle in rad."""
    re = r_tgt @ r_cur.T
    v = xp.stack([re[2, 1] - re[1, 2], re[0, 2] - re[2, 0], re[1, 0] - re[0, 1]])
    tr = re[0, 0] + re[1, 1] + re[2, 2]
    s = 0.5 * xp.sqrt(xp.sum(v * v) + 1e-20)
    ang = xp.arctan2(s, 0.5 * (tr - 1.0))
    return v * (0.5 * ang / xp.maximum(s, 1e-9))


def ur5_frames(q, xp=np):
    """The 7 DH frames 0..6 (4x4 each, base frame) for joint vector q."""
    links = _links(q, xp)
    frames = [xp.eye(4, dtype=q.dtype) if xp is jnp else np.eye(4), links[0]]
    for link in links[1:]:
        frames.append(_mm(frames[-1], link))
    return frames


def base_frame(arm, xp=np):
    """``arm``'s base pose (4x4, world): by name, or already a matrix (e.g. one row of a vmap over
    ``base_to_world`` of both arms, so one traced copy of the arm code serves both)."""
    return base_to_world(arm, xp) if isinstance(arm, str) else arm


def tcp_pose_and_jacobian(arm, q, xp=np):
    """World TCP position (3,), rotation (3,3) and geometric Jacobian (6,6).

    ``arm``: a name or its base pose (``base_frame``). Jacobian rows: linear velocity (world),
    angular velocity (world). Closed form from the DH frames (z_{i-1} x (p - p_{i-1}); z_{i-1}):
    no autodiff, no MJX kinematics pass, so it is cheap to re-evaluate inside an IK loop.
    """
    fr = ur5_frames(q, xp)
    tb = base_frame(arm, xp)
    t_tcp = _mm(fr[6], xp.asarray(FLANGE_TO_TCP))
    p = t_tcp[:3, 3]
    zs = xp.stack([f[:3, 2] for f in fr[:6]])
    ps = xp.stack([f[:3, 3] for f in fr[:6]])
    jv = xp.cross(zs, p[None, :] - ps)
    rb = tb[:3, :3]
    jac = xp.concatenate([_mm(rb, jv.T), _mm(rb, zs.T)], axis=0)
    t_w = _mm(tb, t_tcp)
    return t_w[:3, 3], t_w[:3, :3], jac


def wrap_angle(a, xp=np):
    """Wrap to (-pi, pi]: use on every Euler difference (top-down grasps sit at alpha = +-pi)."""
    return a - 2 * np.pi * xp.floor((a + np.pi) / (2 * np.pi))
