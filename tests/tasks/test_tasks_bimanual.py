"""ChangeHands and KnotTying: experts go through every subtask, detectors start false, the
programmed release fires only under its condition (and agrees with deploy.ReleaseRule), and
KnotTying's recorded actions replay through the evaluator's programmed overrides."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dail_jax import tasks
from dail_jax.data import generate as demos
from dail_jax.evaluation import replay
from dail_jax.tasks import knot_tying, rollout

B = 2


def _check_rollout(task, out):
    assert not out["failed"].any()
    np.testing.assert_array_equal(out["success"], True)
    fs = out["first_step"]
    assert (fs >= 1).all()  # nothing holds at the initial state (latched on step >= 1)
    assert not out["achieved"][:, 0].any()  # ... nor after the first step
    assert (np.diff(fs, axis=1) >= 0).all()  # subtasks in order
    for i in range(out["subtask"].shape[0]):  # labels: the first subtask not yet achieved
        sub = out["subtask"][i]
        assert sub[0] == 0 and sub[-1] == -1
        for j in range(task.num_subtasks):
            lo, hi = (fs[i, j - 1] if j else 0), fs[i, j]
            assert (sub[lo:hi] == j).all()


@pytest.fixture(scope="module")
def change_hands():
    return tasks.get_task("change_hands")


@pytest.mark.slow
def test_change_hands_expert_all_subtasks(change_hands):
    t = change_hands
    out = rollout.Rollout(t, image_size=None).run(rollout.episode_seeds(11, 0, B))
    _check_rollout(t, out)
    m = out["metrics"]
    assert (m["stem_angle_deg"] >= 0).all()
    # the right hand (not the left) holds it at the flip
    assert t.subtask_names == ("grasp", "stand_up", "regrasp", "flip")


def test_change_hands_detectors_false_at_reset(change_hands):
    """At the sampled initial states (8 worlds) no subtask holds; the banana lies on its side.
    (The state after the first physics step is checked in _check_rollout.)"""
    t = change_hands

    @jax.jit
    def f(keys):
        s, ts = jax.vmap(t.reset)(keys)
        return jax.vmap(t.detect)(s, ts), jax.vmap(t.stem_angle_deg)(s), jax.vmap(t.lowest_z)(s)

    det, ang, low = f(jax.random.split(jax.random.PRNGKey(0), 8))
    assert not np.asarray(det).any()
    np.testing.assert_allclose(np.asarray(ang), 90.0, atol=1e-3)
    np.testing.assert_allclose(np.asarray(low), 1e-4, atol=1e-4)


def test_programmed_release_rule():
    """Fires once, only with both hands closed AND the right hand right of the left by the margin."""
    from dail_jax.deploy.runtime import ReleaseRule

    def arm(y, g):
        return jnp.zeros(10).at[1].set(y).at[9].set(g)

    f = jax.jit(knot_tying.programmed_release)
    # not closed / not far enough / wrong side: no release
    for ly, ry, lg, rg in [
        (0.2, 0.0, 40.0, 10.0),
        (0.2, 0.0, 10.0, 40.0),
        (0.04, 0.0, 10.0, 10.0),
        (-0.1, 0.0, 10.0, 10.0),
        (0.0, 0.2, 10.0, 10.0),
    ]:
        o, fired, hold = f(arm(ly, lg), arm(ry, rg), jnp.bool_(False), jnp.int32(0))
        assert not bool(o) and not bool(fired) and int(hold) == 0
    # condition met: opens and stays open for hold_steps, then never again
    fired, hold = jnp.bool_(False), jnp.int32(0)
    opens = []
    for _ in range(25):
        o, fired, hold = f(arm(0.2, 10.0), arm(0.0, 10.0), fired, hold)
        opens.append(bool(o))
    assert opens == [True] * 10 + [False] * 15 and bool(fired)
    # the same as the deploy runtime's rule on a random trajectory
    rng = np.random.default_rng(0)
    rule = ReleaseRule()
    fired, hold = jnp.bool_(False), jnp.int32(0)
    for _ in range(200):
        l = np.zeros(10)
        r = np.zeros(10)
        l[1], r[1] = rng.uniform(-0.1, 0.2, 2)
        l[9], r[9] = rng.choice([5.0, 12.0, 30.0, 60.0], 2)
        o, fired, hold = f(jnp.asarray(l), jnp.asarray(r), fired, hold)
        assert bool(o) == rule(l, r)


@pytest.fixture(scope="module")
def knot():
    return tasks.get_task("knot_tying")


# KnotTying's expert rollout, built as ``data.generate`` builds it (square gaze frame, the demo
# noise, 8 px images): the replay test below then generates from the same seeds and batch, so the
# generator's compile is a persistent-cache hit and the 2 episodes it records are these.
KNOT_SEED = 5


@pytest.fixture(scope="module")
def knot_demo_rollout():
    cfg = tasks.default_config("knot_tying")
    cfg.gaze.aspect = 1.0
    t = tasks.get_task("knot_tying", cfg)
    roll = rollout.Rollout(t, image_size=8, noise=rollout.demo_noise_config())
    return t, roll.run(rollout.episode_seeds(KNOT_SEED, 0, B))


@pytest.mark.slow
def test_knot_tying_expert_all_subtasks(knot_demo_rollout):
    t, out = knot_demo_rollout
    _check_rollout(t, out)
    m = out["metrics"]
    assert m["release_fired"].all()
    # the programmed stretch pulled the hands (and the rope's ends) apart
    assert (m["hand_distance_m"] > 0.2).all() and (m["rope_end_distance_m"] > 0.2).all()


@pytest.mark.slow
def test_knot_tying_replays_its_recorded_actions_through_its_programmed_overrides(
    knot_demo_rollout, tmp_path
):
    """Label replay beyond Pick (tests/training/test_learning.py): KnotTying, the task whose
    evaluator path adds the programmed overrides (stretch, release) to the recorded actions. The
    expert episodes above recorded (8 px); what was executed, fed through the evaluator's action
    path, scores as recorded. BoxPush and ChangeHands take Pick's path (no override)."""
    path = str(tmp_path / "knot_tying.h5")
    s = demos.generate(
        "knot_tying", B, path, batch_size=B, image_size=8, seed=KNOT_SEED, progress=False
    )
    assert s.kept == s.attempted == B  # the fixture's episodes, none dropped
    res = replay.replay(tasks.get_task("knot_tying"), path, which="executed")
    assert res["recorded_success"].all()
    np.testing.assert_array_equal(res["replayed_success"], res["recorded_success"])


def test_knot_tying_detectors_false_at_reset(knot):
    t = knot

    @jax.jit
    def f(keys):
        s, ts = jax.vmap(t.reset)(keys)
        return jax.vmap(t.detect)(s, ts), s.data.qpos[
            :, t.env.object_qadr[:, None] + np.arange(3)[None]
        ]

    det, xyz = f(jax.random.split(jax.random.PRNGKey(1), 8))
    assert not np.asarray(det).any()
    # the loop lies on the table, consecutive links end to end (the connect constraints hold)
    xyz = np.asarray(xyz)
    np.testing.assert_allclose(xyz[..., 2], t.radius + 1e-4, atol=1e-6)
    gaps = np.linalg.norm(np.diff(xyz, axis=1), axis=-1)
    assert (gaps > 0.85 * t.link_len).all() and (gaps <= t.link_len + 1e-5).all()


@pytest.mark.slow
def test_knot_tying_starts_at_a_later_subtask():
    """init_subtask='pull_out': reset pre-rolls the expert; the episode starts with the knot lifted
    in the right hand and end A in the left, at step 0 with nothing achieved. (That the subtask then
    succeeds from this phase is covered by the full-task rollout above.)"""
    cfg = tasks.default_config("knot_tying")
    cfg.init_subtask = cfg.last_subtask = "pull_out"
    t = tasks.get_task("knot_tying", cfg)
    assert (
        t.subtask_names == ("pull_out",) and t.episode_steps == knot_tying.SUBTASK_STEPS["pull_out"]
    )

    @jax.jit
    def f(keys):
        s, ts = jax.vmap(t.reset)(keys)
        return ts, jax.vmap(t.detect_all)(s, ts), jax.vmap(t.detect)(s, ts)

    ts, det_all, det = f(rollout.episode_keys(rollout.episode_seeds(3, 0, B)))
    assert (np.asarray(ts.phase) == knot_tying.L_PULL).all() and (np.asarray(ts.step) == 0).all()
    np.testing.assert_array_equal(np.asarray(det_all)[:, :2], True)  # knot up, end A held
    assert not np.asarray(det).any() and not np.asarray(ts.achieved).any()
    with pytest.raises(ValueError, match="init_subtask"):
        cfg2 = tasks.default_config("knot_tying")
        cfg2.init_subtask = "tie"
        tasks.get_task("knot_tying", cfg2)


def test_knot_tying_programmed_override_by_range():
    """The evaluator's default for KnotTying is the paper's release + final tie; a range that stops
    before release_and_pick gets the release only (the tie waits on the range's LAST subtask)."""
    from dail_jax import tasks
    from dail_jax.evaluation import core

    full = core.task_override(tasks.get_task("knot_tying"))
    assert full.switches == ("release", "final_tie")
    cfg = tasks.default_config("knot_tying")
    cfg.last_subtask = "grasp"
    early = core.task_override(tasks.get_task("knot_tying", cfg))
    assert early.switches == ("release",)
    # Pick programs nothing; its override is the distraction partner alone (Pick has an idle arm)
    assert core.task_override(tasks.get_task("pick")).switches == ("idle_partner", "idle_scale")
