"""A scripted two-arm fruit pick used by `make run`, tests/sim/test_scene.py and the viewer.

Not a task expert (those live in dail_jax/tasks/): a fixed open-loop schedule
of absolute TCP targets -- above the fruit, down, close, lift -- that
exercises the controller, the grippers and the contacts of the Pick scene.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from dail_jax.sim import constants as C
import jax
from dail_jax.sim import render

LIFT = 0.10


def fruit_lift_targets(obj_xy: np.ndarray, obj_z: np.ndarray, steps: int):
    """Targets for `Env.rollout_to`: left arm -> object 0, right arm -> object 1.

    obj_xy (B, 2, 2) per world and arm, obj_z (2,) resting heights. Schedule in
    control steps (scaled to `steps`, reference 30): 0-5 above, 6-15 down at the
    object centre (close from 12), 16+ lifted by LIFT.
    Returns pos (B, T, 2, 3), euler (B, T, 2, 3), gripper command (B, T, 2) deg.
    """
    b = obj_xy.shape[0]
    k = steps / 30.0
    pos = np.zeros((b, steps, 2, 3), np.float32)
    grip = np.full((b, steps, 2), C.GRIPPER_OPEN_DEG, np.float32)
    for t in range(steps):
        z = obj_z + 0.12 if t < 6 * k else obj_z if t < 16 * k else obj_z + LIFT
        pos[:, t, :, :2] = obj_xy
        pos[:, t, :, 2] = z
        if t >= 12 * k:
            grip[:, t] = C.GRIPPER_CLOSE_CMD_DEG
    eul = np.broadcast_to(C.HOME_EULER.astype(np.float32), (b, steps, 2, 3))
    return jnp.asarray(pos), jnp.asarray(eul), jnp.asarray(grip)


def object_xy_z(env, qpos: np.ndarray):
    """(B, 2, 2) xy of the first two free bodies per world and their (2,) z in world 0."""
    adr = env.object_qadr[:2]
    xy = np.stack([qpos[:, a : a + 2] for a in adr], axis=1)
    return xy, np.array([qpos[0, a + 2] for a in adr])


def make_pick_rollout(env, worlds: int, steps: int):
    """jit(vmap) rollout of the scripted pick returning (final state, qpos trajectory (B, T, nq))."""

    def one(state, pos, eul, grip):
        def body(s, tg):
            s = env.step_to(s, *tg)
            return s, s.data.qpos

        return jax.lax.scan(body, state, (pos, eul, grip))

    return jax.jit(jax.vmap(one))


def render_qpos_frames(env, qpos_traj, height: int, width: int, camera: str = C.POLICY_CAMERA):
    """RGB frames (T, H, W, 3) uint8 of one world's qpos trajectory (T, nq) with dail_jax.sim.render."""

    cam = render.Camera.create(env.mj_model, camera, height, width)
    scene = render.Scene.create(env.mj_model)
    d0 = env._data0

    def frame(q):
        d = env.kinematics(env.mjx_model, d0.replace(qpos=q))
        return render.render(cam, scene, d)[0]

    return jax.jit(lambda qs: jax.lax.map(frame, qs))(qpos_traj)
