"""Cartesian controller: IK accuracy (numpy) and closed-loop tracking in MJX (2 mm, 1 deg)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dail_jax.sim import constants as C
from dail_jax.sim import controller as ctl
from dail_jax.sim import kinematics as K
from dail_jax.sim.env import Env

B, T = 8, 30  # shared with tests/sim/test_scene.py so the compiled rollout is reused


@pytest.mark.parametrize("arm", C.ARMS)
def test_ik_converges_numpy(arm):
    rng = np.random.default_rng(11)
    for _ in range(50):
        q_t = C.HOME_Q[arm] + rng.uniform(-0.4, 0.4, 6)
        p, r, _ = K.tcp_pose_and_jacobian(arm, q_t)
        q = C.HOME_Q[arm].copy()
        for _ in range(5):  # a few control steps' worth of warm-started solves
            q = ctl.solve_ik(arm, q, p, r, xp=np)
        ep, er = ctl.pose_error(arm, q, p, r)
        assert ep < 1e-4 and er < np.radians(0.01), (ep, er)


def test_ik_jnp_matches_numpy():
    q0 = C.HOME_Q["left"]
    p, r, _ = K.tcp_pose_and_jacobian("left", q0 + 0.1)
    q_np = ctl.solve_ik("left", q0, p, r, xp=np)
    q_j = jax.jit(lambda q, p, r: ctl.solve_ik("left", q, p, r))(
        jnp.asarray(q0, jnp.float32), jnp.asarray(p, jnp.float32), jnp.asarray(r, jnp.float32)
    )
    np.testing.assert_allclose(np.asarray(q_j), q_np, atol=2e-4)


def random_targets(seed):
    """Reachable targets: FK of random joint vectors around home (both arms, B worlds)."""
    rng = np.random.default_rng(seed)
    pos = np.zeros((B, 2, 3))
    eul = np.zeros((B, 2, 3))
    for b in range(B):
        for i, arm in enumerate(C.ARMS):
            p, r, _ = K.tcp_pose_and_jacobian(arm, C.HOME_Q[arm] + rng.uniform(-0.3, 0.3, 6))
            pos[b, i], eul[b, i] = p, K.mat_to_euler(r)
    return pos, eul


@pytest.mark.slow
def test_closed_loop_reaches_targets():
    env = Env()
    pos, eul = random_targets(0)
    s0 = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), B))
    rep = lambda x: jnp.asarray(np.repeat(x[:, None], T, axis=1), jnp.float32)
    grip = jnp.full((B, T, 2), C.GRIPPER_OPEN_DEG, jnp.float32)
    s, _ = jax.jit(jax.vmap(env.rollout_to))(s0, rep(pos), rep(eul), grip)
    # measure with MuJoCo's own site poses (not the DH FK the controller uses).
    sid = [env.mj_model.site(n).id for n in C.TCP_SITES]
    xpos = np.asarray(s.data.site_xpos)[:, sid]
    xmat = np.asarray(s.data.site_xmat)[:, sid].reshape(B, 2, 3, 3).astype(np.float64)
    err_mm = 1000 * np.linalg.norm(xpos - pos, axis=-1)
    err_deg = np.array(
        [
            [
                np.degrees(np.linalg.norm(K.rotation_error(xmat[b, i], K.euler_to_mat(eul[b, i]))))
                for i in range(2)
            ]
            for b in range(B)
        ]
    )
    moved = np.linalg.norm(pos - np.asarray(s0.data.site_xpos)[:, sid], axis=-1)
    assert moved.min() > 0.03  # targets are real moves, not the start pose
    assert err_mm.max() < 2.0 and err_deg.max() < 1.0, (err_mm.max(), err_deg.max())
