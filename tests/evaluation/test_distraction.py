"""The distraction partner (evaluation.core.IdlePartnerOverride) and its sweep: the partner drives
only the arm the task calls idle, at the commanded amplitude, leaves the policy's action alone when
switched off, and the sweep's statistics pair the same positions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dail_jax import tasks
from dail_jax.evaluation import core, distraction
from dail_jax.sim import constants as C

STEPS = 25


@pytest.fixture(scope="module")
def pick():
    return tasks.get_task("pick")


def _roll(task, on):
    """One Pick world per entry of ``on`` (batched switches), zero policy, STEPS control steps under
    the partner; returns the TCP positions (B, T, 2, 3) and the actions after the override."""
    part = core.IdlePartnerOverride(task=task)
    env = task.env
    b = len(on["idle_partner"])
    s, ts = jax.vmap(task.reset)(jnp.stack([jax.random.PRNGKey(3)] * b))
    c = jax.vmap(part.init)(s, ts)

    def one(on, s, ts, c):
        action, close, c = part.apply(
            on, s, ts, c, jnp.zeros((14,), jnp.float32), jnp.zeros((2,), jnp.float32)
        )
        ctrl = env.control(s.data, action, close)
        s = env.settle(s, env.substeps(s.data, ctrl))
        return s, task.update(s, ts), c, action

    def body(carry, _):
        s, ts, c = carry
        s, ts, c, a = jax.vmap(one)(on, s, ts, c)
        pos, _ = jax.vmap(env.tcp_poses)(s.data)
        return (s, ts, c), (pos, a)

    _, (pos, actions) = jax.jit(lambda s, ts, c: jax.lax.scan(body, (s, ts, c), None, STEPS))(
        s, ts, c
    )
    return np.swapaxes(np.asarray(pos), 0, 1), np.swapaxes(np.asarray(actions), 0, 1)


@pytest.mark.slow
def test_partner_drives_only_the_idle_arm_at_its_amplitude(pick):
    on = {
        "idle_partner": jnp.array([False, True, True]),
        "idle_scale": jnp.array([1.0, 0.0, 3.0], jnp.float32),
    }
    pos, actions = _roll(pick, on)
    assert not actions[0].any()  # off: the policy's (zero) action passes unchanged
    # the apple is never lifted, so the left arm works all episode: the partner leaves it alone
    assert not actions[1:, :, :7].any()
    home = np.asarray(C.HOME_TCP_POS[C.ARMS[1]])
    tail = pos[:, -8:, 1]  # the right arm's last steps
    # K = 0: the right arm is brought to home and rests; K = 3: it sits off home and keeps moving
    assert np.linalg.norm(tail[1, -1] - home) < 0.01
    assert np.abs(np.diff(tail[1], axis=0)).max() < 1e-3
    assert np.linalg.norm(tail[2, -1] - home) > 0.02
    assert np.linalg.norm(np.diff(tail[2], axis=0), axis=-1).mean() > 1e-3
    # outward only: at rest about its offset pose the right arm is further right than home
    assert (tail[2, :, 1] < home[1]).all()


@pytest.mark.slow
def test_pick_idle_arm_switches_when_the_apple_is_lifted(pick):
    s, ts = pick.reset(jax.random.PRNGKey(0))
    idle, holding, _ = pick.idle_arms(s, ts)
    assert idle.tolist() == [False, True] and not holding.any()
    idle, holding, anchor = pick.idle_arms(s, ts.replace(achieved=jnp.array([True, False])))
    assert idle.tolist() == [True, False] and holding.tolist() == [True, False]
    assert float(anchor[0, 2]) == pytest.approx(
        pick.config.lift_z
    )  # the apple is held at the lift height


def test_evaluator_has_the_partner_switches_only_for_tasks_with_an_idle_arm(pick):
    ev = core.Evaluator(pick, "zero", steps=1)
    assert ev.switch_defaults == {"idle_partner": False, "idle_scale": 1.0}
    sw = core.switch_values(
        ev.switch_defaults, {"idle_partner": 1, "idle_scale": 2, "release": False}
    )
    assert (
        sw["idle_partner"].dtype == bool
        and sw["idle_scale"].dtype == np.float32
        and "release" not in sw
    )
    assert tasks.has_idle_arm("change_hands") and not tasks.has_idle_arm("box_push")


def test_sweep_statistics_pair_the_same_positions():
    d = distraction.mean_ci(np.array([1, 0, 0, 1, -1, 0, 1, 0]))
    assert d["diff"] == pytest.approx(0.25) and d["ci95"][0] < 0.25 < d["ci95"][1]
    assert (
        distraction.reference_scale([0.0, 1.0, 4.0]) == 1.0
        and distraction.reference_scale([0.0, 2.0]) == 0.0
    )
    with pytest.raises(core.EvalError, match="comma-separated"):
        distraction.parse_scales("0,one")
    with pytest.raises(core.EvalError, match=">= 0"):
        distraction.sweep(tasks.get_task("pick"), [], None, [], [-1.0])


def test_cli_refuses_a_task_without_an_idle_arm_in_one_line(capsys, tmp_path):
    rc = distraction.main(
        ["--task", "box_push", "--checkpoint", str(tmp_path), "--out", str(tmp_path / "o")]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no idle arm" in err[0]
    assert not (tmp_path / "o").exists()
