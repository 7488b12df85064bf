"""FK contract: MJCF flange pose in the base frame == UR5 DH FK (< 1 mm, < 0.1 deg)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from dail_jax.sim import build_assets
from dail_jax.sim import constants as C
from dail_jax.sim import kinematics as K
from dail_jax.sim import mujoco_cpu


@pytest.fixture(scope="module")
def model():
    return mujoco_cpu.load_model(C.PICK_XML)


def _angle(r):
    return np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))


@pytest.mark.parametrize("arm", C.ARMS)
def test_flange_matches_dh_fk(model, arm):
    d = mujoco.MjData(model)
    adr = mujoco_cpu.arm_qpos_adr(model, arm)
    rng = np.random.default_rng(0 if arm == "left" else 1)
    worst_mm, worst_deg = 0.0, 0.0
    for _ in range(100):
        q = rng.uniform(-np.pi, np.pi, 6)
        d.qpos[adr] = q
        mujoco.mj_kinematics(model, d)
        t_mj = mujoco_cpu.site_pose_in_body(model, d, f"{arm}_flange", f"{arm}_base")
        t_dh = K.ur5_fk(q)
        worst_mm = max(worst_mm, 1000 * np.linalg.norm(t_mj[:3, 3] - t_dh[:3, 3]))
        worst_deg = max(worst_deg, _angle(t_mj[:3, :3].T @ t_dh[:3, :3]))
    assert worst_mm < 1.0 and worst_deg < 0.1, (worst_mm, worst_deg)


@pytest.mark.parametrize("arm", C.ARMS)
def test_tcp_world_and_home(model, arm):
    """tcp_fk_world (base placement + TCP offset) agrees with MuJoCo; home is where constants say."""
    d = mujoco_cpu.home_data(model)
    s = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"{arm}_tcp")
    t = K.tcp_fk_world(arm, C.HOME_Q[arm])
    np.testing.assert_allclose(d.site_xpos[s], t[:3, 3], atol=1e-6)
    np.testing.assert_allclose(d.site_xmat[s].reshape(3, 3), t[:3, :3], atol=1e-6)
    np.testing.assert_allclose(t[:3, 3], C.HOME_TCP_POS[arm], atol=5e-4)
    np.testing.assert_allclose(t[:3, :3], K.euler_to_mat(C.HOME_EULER), atol=1e-3)


def test_jnp_fk_equals_numpy():
    q = np.random.default_rng(3).uniform(-3, 3, 6)
    t_np = K.tcp_fk_world("right", q)
    t_j = jax.jit(lambda q: K.tcp_fk_world("right", q, jnp))(jnp.asarray(q, jnp.float32))
    np.testing.assert_allclose(np.asarray(t_j), t_np, atol=1e-5)


def test_euler_roundtrip_and_convention():
    rng = np.random.default_rng(4)
    for _ in range(50):
        e = np.array(
            [rng.uniform(-np.pi, np.pi), rng.uniform(-1.5, 1.5), rng.uniform(-np.pi, np.pi)]
        )
        r = K.euler_to_mat(e)
        np.testing.assert_allclose(K.mat_to_euler(r), e, atol=1e-9)
        # R = Rz(g) Ry(b) Rx(a): a pure alpha is a rotation about world x.
    r = K.euler_to_mat(np.array([0.3, 0.0, 0.0]))
    np.testing.assert_allclose(r @ np.array([1.0, 0, 0]), [1, 0, 0], atol=1e-12)
    s = K.pose_to_arm_state(np.zeros(3), K.euler_to_mat(np.array([0.1, -0.2, 0.3])), 12.0)
    p, e, g = K.arm_state_to_pose(s)
    np.testing.assert_allclose(e, [0.1, -0.2, 0.3], atol=1e-9)
    assert g == 12.0


def test_generated_arm_files_in_sync():
    for path, text in build_assets.generated_files().items():
        with open(path) as f:
            assert f.read() == text, f"{path} is stale: run python -m dail_jax.sim.build_assets"
