"""Env API: jit + vmap + scan rollouts, NaN isolation, determinism."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dail_jax.sim import constants as C
from dail_jax.sim import kinematics as K
from dail_jax.sim.env import Env

B, T = 8, 50


@pytest.fixture(scope="module")
def env():
    return Env(arm_q_noise=0.05, object_xy_noise=0.02)


@pytest.fixture(scope="module")
def fns(env):
    reset = jax.jit(jax.vmap(env.reset))
    roll = jax.jit(jax.vmap(env.rollout))
    return reset, roll


def _actions():
    t = np.arange(T, dtype=np.float32)[:, None, None]
    w = np.arange(B, dtype=np.float32)[None, :, None]
    a = np.zeros((T, B, 14), np.float32)
    # small circles in xy, a slow wrist roll and gripper breathing, differing per world.
    for arm in range(2):
        o = 7 * arm
        a[..., o + 0 : o + 1] = 0.01 * np.cos(0.3 * t + w)
        a[..., o + 1 : o + 2] = 0.01 * np.sin(0.3 * t + w)
        a[..., o + 2 : o + 3] = 0.005 * np.sin(0.2 * t)
        a[..., o + 5 : o + 6] = 0.03 * np.sin(0.1 * t + w)
        a[..., o + 6 : o + 7] = 3.0 * np.sin(0.25 * t)
    close = ((t[..., 0] + w[..., 0]) % 20 > 14).astype(np.float32)[..., None].repeat(2, -1)
    # vmap over worlds wants (B, T, ...).
    return jnp.asarray(a.transpose(1, 0, 2)), jnp.asarray(close.transpose(1, 0, 2))


def test_batch_rollout_finite(env, fns):
    reset, roll = fns
    s0 = reset(jax.random.split(jax.random.PRNGKey(0), B))
    a, c = _actions()
    s, arm = roll(s0, a, c)
    assert arm.shape == (B, T, 20)
    assert bool(jnp.all(jnp.isfinite(s.data.qpos))) and bool(jnp.all(jnp.isfinite(arm)))
    assert not bool(jnp.any(s.failed))
    np.testing.assert_array_equal(np.asarray(s.step), T)
    # the arms actually moved and the arm state stays a valid cos/sin encoding.
    assert float(jnp.max(jnp.abs(arm[:, -1, :3] - arm[:, 0, :3]))) > 0.01
    cs = np.asarray(arm[..., 3:9]).reshape(B, T, 3, 2)
    np.testing.assert_allclose((cs**2).sum(-1), 1.0, atol=1e-4)


def test_nan_world_frozen_and_flagged(env, fns):
    reset, roll = fns
    s0 = reset(jax.random.split(jax.random.PRNGKey(1), B))
    a, c = _actions()
    ref, _ = roll(s0, a, c)
    bad = 3
    qvel = s0.data.qvel.at[bad, 0].set(jnp.nan)
    s_nan = s0.replace(data=s0.data.replace(qvel=qvel))
    out, _ = roll(s_nan, a, c)
    failed = np.asarray(out.failed)
    assert failed[bad] and failed.sum() == 1, failed
    assert int(out.fail_reason[bad]) == C.FAIL_NONFINITE
    assert int(out.step[bad]) == 0  # frozen at its first control step
    others = np.arange(B) != bad
    np.testing.assert_array_equal(
        np.asarray(out.data.qpos)[others], np.asarray(ref.data.qpos)[others]
    )
    np.testing.assert_array_equal(np.asarray(out.fail_reason)[others], 0)


def test_same_key_bit_identical(env, fns):
    reset, roll = fns
    keys = jax.random.split(jax.random.PRNGKey(7), B)
    a, c = _actions()
    s1, _ = roll(reset(keys), a, c)
    s2, _ = roll(reset(keys), a, c)
    for x, y in zip(jax.tree.leaves(s1), jax.tree.leaves(s2)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    s3 = reset(jax.random.split(jax.random.PRNGKey(8), B))
    assert not np.array_equal(np.asarray(s3.data.qpos), np.asarray(reset(keys).data.qpos))


def test_arm_state_matches_mjx_sites(env, fns):
    reset, _ = fns
    s = reset(jax.random.split(jax.random.PRNGKey(2), B))
    arm = np.asarray(jax.vmap(env.arm_states)(s.data)).reshape(B, 2, 10)
    sid = [env.mj_model.site(n).id for n in C.TCP_SITES]
    xpos = np.asarray(s.data.site_xpos)[:, sid]
    xmat = np.asarray(s.data.site_xmat)[:, sid].reshape(B, 2, 3, 3)
    np.testing.assert_allclose(arm[..., :3], xpos, atol=1e-5)
    for b in range(B):
        for i in range(2):
            e = K.mat_to_euler(xmat[b, i].astype(np.float64))
            np.testing.assert_allclose(
                arm[b, i, 3:9].reshape(3, 2), np.stack([np.cos(e), np.sin(e)], -1), atol=1e-4
            )
    np.testing.assert_allclose(arm[..., 9], C.GRIPPER_OPEN_DEG, atol=1e-4)


@pytest.mark.slow  # compiles MJX's own step beside the env's
def test_substeps_physics_is_n_steps_and_poses_are_the_final_states(env):
    # Env.substeps runs one extra mjx.step for its position-derived fields and puts the n-th
    # step's state back: the physics must be that of n plain steps, and the poses those of the
    # final qpos (one substep stale would be off by ~velocity x 5 ms, far above the tolerance).
    # The plain steps are the env's own step function (sim.fast_mjx's, whose equality with
    # mjx.step is tests/sim/test_fast_mjx.py's), so this compares the restoring alone.
    from mujoco import mjx

    m, n = env.mjx_model, env.config.substeps
    s = env.reset(jax.random.PRNGKey(4))
    ctrl = env.control(
        s.data, jnp.asarray([0.02, -0.02, 0.01, 0, 0, 0.05, -20.0] * 2, jnp.float32), jnp.zeros(2)
    )

    def plain(d, ctrl):
        return jax.lax.scan(
            lambda d, _: (env.mjx_step(m, d), None), d.replace(ctrl=ctrl), None, length=n
        )[0]

    d_ours = jax.jit(env.substeps)(s.data, ctrl)
    d_plain = jax.jit(plain)(s.data, ctrl)
    for f in ("qpos", "qvel", "qacc_warmstart", "time", "ctrl"):
        np.testing.assert_allclose(getattr(d_ours, f), getattr(d_plain, f), atol=1e-5, err_msg=f)
    d_kin = jax.jit(lambda d: mjx.kinematics(m, d))(d_ours)
    for f in ("xpos", "xmat", "geom_xpos", "geom_xmat", "site_xpos", "site_xmat"):
        np.testing.assert_allclose(getattr(d_ours, f), getattr(d_kin, f), atol=1e-5, err_msg=f)
    moved = np.abs(np.asarray(d_ours.site_xpos) - np.asarray(d_plain.site_xpos)).max()
    assert moved > 1e-4, moved  # the plain steps' poses ARE one substep old: the test can fail


def test_targets_from_action(env):
    s = env.reset(jax.random.PRNGKey(0))
    pos, rot = env.tcp_poses(s.data)
    a = jnp.zeros(14).at[0].set(0.02).at[13].set(-10.0)
    p, r, g = env.targets_from_action(s.data, a, jnp.array([1.0, 0.0]))
    np.testing.assert_allclose(p[0], pos[0] + jnp.array([0.02, 0, 0]), atol=1e-6)
    np.testing.assert_allclose(r, rot, atol=1e-5)
    np.testing.assert_allclose(g, [C.GRIPPER_CLOSE_CMD_DEG, C.GRIPPER_OPEN_DEG - 10.0], atol=1e-4)


_STEP_32 = """
import jax, jax.numpy as jnp, numpy as np
from dail_jax import runtime, tasks
runtime.setup_xla()
from dail_jax.evaluation import inputs
task = tasks.get_task("pick")
starts, _ = inputs.random_starts(task, 0, 32)
s0, _ = jax.jit(jax.vmap(task.reset_from_init))(jax.tree.map(jnp.asarray, starts.init),
                                                 jax.random.split(jax.random.PRNGKey(0), 32))
s1 = jax.jit(jax.vmap(task.env.step))(s0, jnp.zeros((32, 14)), jnp.zeros((32, 2)))
print("FINITE", bool(np.isfinite(np.asarray(s1.data.qpos)).all()))
"""


@pytest.mark.slow  # a fresh interpreter compiles the 32-world step
def test_step_at_32_worlds_returns_on_cpu():
    # jaxlib 0.10.2's XLA:CPU concurrency-optimized scheduler left this exact call waiting forever
    # (every thread idle) at >= 32 worlds; runtime.setup_xla() turns the scheduler off. A subprocess
    # without XLA_FLAGS, so the package's own setting is what is tested; the timeout is the assertion.
    import os
    import subprocess
    import sys
    from _helpers import ROOT, cpu_env

    env = cpu_env()
    env.pop("XLA_FLAGS", None)
    r = subprocess.run(
        [sys.executable, "-c", _STEP_32],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "FINITE True" in r.stdout
    from dail_jax import runtime

    assert f"{runtime.CPU_SCHEDULER_FLAG}=false" in os.environ["XLA_FLAGS"]  # tests/conftest.py's
