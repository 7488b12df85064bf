"""Scoring (tasks.base.score_step): cumulative and persistent, against the latched flags, on
constructed per-step condition sequences (no physics: the detectors are replaced by a schedule)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dail_jax import tasks
from dail_jax.evaluation import report
from dail_jax.tasks import base
from dail_jax.tasks import pick as pick_lib

T, HOLD = 40, 10


def _conditions(spans):
    """(T, S) bool: subtask j's condition holds on the control steps in spans[j] (1-based, inclusive)."""
    c = np.zeros((T, len(spans)), bool)
    for j, sp in enumerate(spans):
        for a, b in sp:
            c[a - 1 : b, j] = True
    return c


def _score(cond, hold=HOLD):
    """Run score_step over a (T, S) sequence -> (success, success_step, latched, latched_step)."""
    S = cond.shape[1]

    def body(carry, x):
        now, step = x
        return base.score_step(*carry, now, step, hold), None

    init = (jnp.zeros((S,), bool), jnp.full((S,), -1, jnp.int32), jnp.zeros((S,), jnp.int32))
    (succ, step, _), _ = jax.lax.scan(
        body, init, (jnp.asarray(cond), jnp.arange(1, T + 1, dtype=jnp.int32))
    )
    latched = cond.any(0)
    return np.asarray(succ), np.asarray(step), latched, np.where(latched, cond.argmax(0) + 1, -1)


def test_scoring_differs_from_latched_on_constructed_episodes():
    # A: the orange is lifted (and dropped) BEFORE the apple; the apple is then held to the end
    succ, step, latched, _ = _score(_conditions([[(15, 40)], [(2, 13)]]))
    assert latched.tolist() == [True, True] and succ.tolist() == [True, False]
    assert step.tolist() == [15 + HOLD - 1, -1]
    # B: the last condition is met for a moment (4 < HOLD steps) at the end: latched, not scored
    succ, step, latched, _ = _score(_conditions([[(1, 40)], [(34, 37)]]))
    assert latched.all() and succ.tolist() == [True, False]
    # C: a blip of the first condition does not count; its later HOLD-step hold does
    succ, step, latched, lstep = _score(_conditions([[(3, 3), (20, 40)], [(25, 40)]]))
    assert succ.all() and lstep[0] == 3 and step.tolist() == [20 + HOLD - 1, 25 + HOLD - 1]
    # D: a later condition that already persists counts at the same step as the one before it
    succ, step, _, _ = _score(_conditions([[(12, 40)], [(1, 40)]]))
    assert succ.all() and step[0] == step[1] == 12 + HOLD - 1
    # E: streaks of HOLD - 1 steps, broken by one step, never count; hold_steps=1 is cumulative only
    c = _conditions([[(1, HOLD - 1), (HOLD + 1, 2 * HOLD - 1)], [(1, 40)]])
    assert not _score(c)[0].any() and _score(c, hold=1)[0].all()


class _Scheduled(pick_lib.Pick):
    """Pick whose detectors read a fixed schedule (params = the (T, S) conditions, flattened)."""

    N_PARAMS = T * 2

    def detect(self, env_state, ts):
        return ts.params.reshape(T, 2)[ts.step] > 0.5  # ts.step = steps before this one

    def expert_transition(self, env_state, ts):
        return ts.phase, ts.memory


@pytest.fixture(scope="module")
def scheduled():
    return _Scheduled()


def test_task_update_scores_and_metrics_report_the_score(scheduled):
    """Task.update is where the score is kept: success/metrics follow score_step, achieved stays latched."""
    cond = _conditions([[(15, 40)], [(2, 13)]])  # case A above: orange before apple
    S, zero = 2, jnp.zeros((), jnp.int32)
    given = dict(
        phase=zero,
        phase_steps=zero,
        step=zero,
        memory=jnp.zeros((8,), jnp.float32),
        params=jnp.asarray(cond, jnp.float32).reshape(-1),
        achieved=jnp.zeros((S,), bool),
    )  # the rest (gaze, expert memory): unread here
    ts = base.cleared_scores(
        base.TaskState(**{f.name: given.get(f.name) for f in dataclasses.fields(base.TaskState)})
    )
    update = jax.jit(lambda ts: scheduled.update(None, ts))
    for _ in range(T):
        ts = update(ts)
    assert np.asarray(ts.achieved).tolist() == [True, True] and np.asarray(
        ts.first_step
    ).tolist() == [15, 2]
    assert np.asarray(scheduled.success(ts)).tolist() == [True, False]
    assert np.asarray(ts.success_step).tolist() == [15 + HOLD - 1, -1]
    cleared = base.cleared_scores(ts)
    assert not np.asarray(cleared.achieved).any() and not np.asarray(cleared.success).any()
    assert (np.asarray(cleared.streak) == 0).all() and (
        np.asarray(cleared.success_step) == -1
    ).all()


def test_report_rates_are_the_score_and_latched_is_beside_it(scheduled):
    out = {
        "achieved": np.array([[True, False], [True, True]]),
        "first_step": np.array([[24, -1], [20, 30]]),
        "latched": np.array([[True, True], [True, True]]),
        "latched_step": np.array([[15, 2], [11, 21]]),
        "failed": np.zeros(2, bool),
        "fail_reason": np.zeros(2, np.int32),
        "metrics": {},
    }
    s = report.summarize(scheduled, out, [0, 1])
    assert s["subtasks"]["orange"]["successes"] == 1 and s["all"]["successes"] == 1
    assert s["steps"]["orange"] == {
        "median_success_step": 30.0,
        "latched": 2,
        "latched_rate": 1.0,
        "median_latched_step": 11.5,
    }
    rec = report.episode_records(scheduled, out, [0, 1], "x")[0]
    assert rec["subtasks"]["orange"] == {
        "success": False,
        "first_step": None,
        "latched": True,
        "latched_step": 2,
    }
    assert rec["failure"] == "timeout" and not rec["success_all"]


def test_every_task_scores_with_the_documented_hold():
    """success_hold_steps comes from the base config in every task (no task field of that name
    overrides it for another purpose)."""
    for name in tasks.task_names():
        assert tasks.default_config(name).success_hold_steps == base.HOLD_STEPS == HOLD, name


# The scripted experts' median control step at which the LAST subtask counts (docs/TASKS.md,
# "The scripted experts under the scoring"); KnotTying per subtask, in its own episode.
EXPERT_MEDIAN = {"pick": 53, "box_push": 37, "change_hands": 91}
KNOT_MEDIAN = {"pick_up": 29.5, "grasp": 29.5, "pull_out": 16, "release_and_pick": 30.5}


def test_episode_budgets_leave_a_slower_policy_twice_the_experts_time():
    from dail_jax.tasks import knot_tying

    for name, med in EXPERT_MEDIAN.items():
        assert tasks.default_config(name).episode_steps >= 2 * med, name
    assert set(KNOT_MEDIAN) == set(knot_tying.ALL_SUBTASKS)
    for sub, med in KNOT_MEDIAN.items():
        assert knot_tying.SUBTASK_STEPS[sub] >= 2 * med, sub
