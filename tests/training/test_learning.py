"""The learning guard: recorded demonstrations replayed through the evaluator's action path must
redo themselves, and the closed-loop learning-curve hook scores a policy inside training.

If the training targets (labels, units, normalisation, gripper close) and the evaluator's action
path disagreed, a trained policy could never succeed however well it fitted; this catches it
in seconds instead of after a training run.
"""

import json
import os
from types import SimpleNamespace

import numpy as np
import pytest

from dail_jax import tasks
from dail_jax.data import generate as demos
from dail_jax.data import compute_stats, open_dataset
from dail_jax.evaluation import core, inputs, replay, trace
from _helpers import PICK_DEMOS, PICK_DEMOS_XDIST_GROUP

pytestmark = (
    pytest.mark.slow
)  # generates demonstrations, trains, replays (pyproject.toml's slow marker)

N = PICK_DEMOS["num"]

# tests/data/test_demos.py's work unit (tests/conftest.py): that file runs first on the same worker
# and generates the same demonstrations (_helpers.PICK_DEMOS), so the rollout program ``demo_file``
# needs is already in the persistent cache.
XDIST_GROUP = PICK_DEMOS_XDIST_GROUP


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("learn") / "pick.h5")
    kw = dict(PICK_DEMOS)
    demos.generate(kw.pop("task"), kw.pop("num"), path, **kw, progress=False)
    return path


def tiny(demo_file: str) -> dict:
    """Overrides of the smoke config for a tiny policy on ``demo_file`` (16 px, one step)."""
    return {
        "dataset.path": demo_file,
        "dataset.image_size": PICK_DEMOS["image_size"],
        "model.crop_size": 8,
        "dataset.val_fraction": 0.0,
        "train.batch_size_per_device": 4,
        "train.max_steps": 1,
    }


@pytest.fixture(scope="module")
def tiny_run(demo_file, tmp_path_factory):
    """(config, workdir) of a one-step tiny policy on ``demo_file``: trace and DAgger drive it."""
    from dail_jax.training import loop as train
    from _helpers import smoke

    cfg = smoke(**tiny(demo_file))
    work = str(tmp_path_factory.mktemp("tiny") / "run")
    train.run(cfg, work)
    return cfg, work


def test_replayed_executed_actions_redo_the_recording(demo_file):
    task = tasks.get_task("pick")
    with open_dataset(demo_file) as ds:
        st = compute_stats(ds, list(range(ds.num_episodes)))
        norm = {
            k: np.asarray(getattr(st, k), np.float32)
            for k in ("state_mean", "state_std", "action_mean", "action_std")
        }
    res = replay.replay(task, demo_file, which="executed", norm=norm)
    assert res["recorded_success"].all()  # the generator keeps successful episodes only
    np.testing.assert_array_equal(res["replayed_success"], res["recorded_success"])


def test_idle_arm_moves_in_the_demonstrations(demo_file):
    """The right arm, idle while the left picks the apple, drifts (config.idle): its position std
    over the apple stretch is ~1.7 cm with the motion and ~0.45 cm with a fixed hold pose."""
    from dail_jax.data.info import arm_motion, format_summary, summarize

    rows = {(r["subtask"], r["arm"]): r for r in arm_motion(open_dataset(demo_file))}
    assert rows[("apple", "right")]["pos_cm_time"] > 1.0, rows
    assert "arm motion per subtask" in format_summary(
        summarize(open_dataset(demo_file), image_sample=4)
    )


def test_replay_source_checks_its_recording_shape(demo_file):
    task = tasks.get_task("pick")
    ev = core.Evaluator(task, "replay", steps=4)
    with open_dataset(demo_file) as ds:
        starts, _ = inputs.episode_starts(task, ds, [0, 1])
    with pytest.raises(core.EvalError, match="needs params"):
        ev.run(
            {"action": np.zeros((1, 4, 14)), "close": np.zeros((1, 4, 2))},
            None,
            starts,
            progress=False,
        )


def test_recorded_actions_hold_still_after_the_episode(demo_file):
    with open_dataset(demo_file) as ds:
        T = int(ds.episode_lengths[0])
        rec = replay.recorded_actions(ds, [0], T + 5)
        np.testing.assert_array_equal(rec["action"][0, :T], ds.executed_action(0))
        assert not rec["action"][0, T:].any()
        np.testing.assert_array_equal(
            rec["close"][0, T:], np.broadcast_to(ds.lowdim(0)["gripper_close"][-1], (5, 2))
        )
    with pytest.raises(core.EvalError, match="unknown replay source"):
        replay.recorded_actions(None, [0], 3, which="label")


def test_learning_curve_inside_training_picks_best_by_success(demo_file, tmp_path):
    from dail_jax.training import loop as train
    from dail_jax.evaluation.curve import CURVE_JSON, CURVE_PNG, LearningCurve
    from _helpers import smoke

    cfg = smoke(
        **{
            **tiny(demo_file),
            "train.max_steps": 2,
            "train.eval_every": 1,
            "train.eval_episodes": 2,
            "train.eval_steps": 3,
            "train.best_by": "success",
        }
    )
    work = str(tmp_path / "run")
    hook = LearningCurve(cfg, work)
    summary = train.run(cfg, work, closed_loop=hook)
    doc = json.load(open(os.path.join(work, CURVE_JSON)))
    assert [p["step"] for p in doc["points"]] == [0, 1, 2]  # the untrained policy, then every step
    assert set(doc["points"][0]["success"]) == {"apple", "orange"} and doc["episodes"] == 2
    assert os.path.getsize(os.path.join(work, CURVE_PNG)) > 1000
    assert summary["best_step"] in (0, 1, 2)
    # a resumed run continues the same curve file; best_by=success without a hook is refused
    again = LearningCurve(cfg, work)
    assert [p["step"] for p in again.points] == [0, 1, 2]
    with pytest.raises(ValueError, match="eval_every"):
        train.run(cfg, str(tmp_path / "other"))
    # a params-only copy for shipping loads like the run itself
    from dail_jax.evaluation import inputs

    ship = str(tmp_path / "ship")
    doc = train.save_pretrained(work, ship, which="latest", extra={"command": "test"})
    assert doc["command"] == "test" and train.is_pretrained(ship)
    a, b = (
        inputs.load_checkpoint(work, "pick", which="latest"),
        inputs.load_checkpoint(ship, "pick"),
    )
    assert a["step"] == b["step"] == 2 and a["config"].to_dict() == b["config"].to_dict()
    import jax

    for x, y in zip(jax.tree.leaves(a["params"]), jax.tree.leaves(b["params"])):
        assert np.asarray(y).dtype == np.float32  # stored as float16, read back as float32
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-3, atol=1e-4)
    os.makedirs(tmp_path / "notes")
    with pytest.raises(FileExistsError, match="not a pretrained checkpoint"):
        train.save_pretrained(work, str(tmp_path / "notes"), which="latest")


def test_trace_records_every_step_and_asks_the_expert(tiny_run, tmp_path, capsys):
    """diagnose trace: per-step records of a tiny policy closed loop, one summary line per world,
    the detectors' per-step condition consistent with the latch, and an .npz only over a trace."""
    from dail_jax.evaluation import diagnose

    _, work = tiny_run
    npz = str(tmp_path / "trace.npz")
    args = [
        "trace",
        "--checkpoint",
        work,
        "--which",
        "latest",
        "--episodes",
        "2",
        "--steps",
        "6",
        "--seed",
        "3",
    ]
    assert diagnose.main(args + ["--npz", npz]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("world ")]
    assert len(lines) == 2 and all("apple:" in ln and "orange:" in ln for ln in lines)
    assert all("gaze off by" in ln.split("orange:")[0] for ln in lines)  # the apple is attempted
    with np.load(npz) as z:
        assert z["arm"].shape == (2, 6, 20) and z["expert_action"].shape == z["action"].shape == (
            2,
            6,
            14,
        )
        assert z["condition"].shape == z["latched"].shape == (2, 6, 2)
        # the latch at step t is every detection after steps 0..t-1, i.e. the conditions seen at 1..t
        seen = np.logical_or.accumulate(z["condition"][:, 1:], axis=1)
        np.testing.assert_array_equal(z["latched"][:, 1:], seen)
        assert not z["expert_close"][:, 0].any()  # the expert does not grasp from the initial pose
        rec = {k: z[k] for k in ("arm", "condition", "counted", "close", "expert_close")}
    # the apple's gaze error is the median over its attempt, in pixels of the image
    rec["gaze"] = np.zeros((2, 6, 2))
    rec["operator_gaze"] = np.zeros((2, 6, 2))
    rec["operator_gaze"][..., 0] = [[0.25] * 5 + [0.0], [0.25] * 5 + [0.0]]  # 4 px off at 16 px
    rec["close"] = np.zeros((2, 6, 2))
    rec["close"][0, 5:, 1] = 1.0  # world 0 grasps with the right hand at step 5
    rec["condition"] = np.zeros((2, 6, 2), bool)
    rec["counted"] = np.zeros((2, 6, 2), bool)
    rec["counted"][0, 4:, 0] = rec["condition"][0, 4:, 0] = True  # world 0: the apple from step 4
    summary = trace.summarize(
        SimpleNamespace(subtask_names=("apple", "orange")), rec, image_size=16
    )
    assert summary[0]["subtasks"]["apple"]["gaze_err"] == 4.0  # steps 0..3
    assert summary[1]["subtasks"]["apple"]["gaze_err"] == 4.0  # steps 0..5: five 4s and a 0
    assert summary[0]["subtasks"]["orange"]["gaze_err"] == 4.0  # from the apple's hold to the grasp
    assert summary[1]["subtasks"]["orange"]["gaze_err"] is None  # never reached
    agg = trace.aggregate(summary)
    assert agg[1].startswith("orange: attempted in 1 of 2 worlds, held in 0, counted in 0")
    assert diagnose.main(args + ["--npz", npz]) == 0  # a previous trace is replaced
    other = tmp_path / "mine.npz"
    np.savez(other, x=np.zeros(2))
    before = other.read_bytes()
    assert diagnose.main(args + ["--npz", str(other)]) == 2 and other.read_bytes() == before
    assert "did not write" in capsys.readouterr().err


def test_dagger_collects_expert_labels_and_fine_tunes(demo_file, tiny_run, tmp_path, capsys):
    """DAgger: the policy's closed loop recorded with the expert's labels (beta = 1 executes the
    expert's action, beta = 0 the policy's), appended to the demonstrations, and a fine-tuning run
    that starts from the previous run's params and statistics; a rerun skips what is done."""
    import jax
    from dail_jax.training import loop as train
    from dail_jax.evaluation import dagger

    cfg, work = tiny_run
    task = tasks.get_task("pick")
    ck = inputs.load_checkpoint(work, "pick", which="latest")
    starts, seeds = inputs.random_starts(task, 3, 2)
    by_expert = dagger.record(task, ck, starts, steps=6, beta=1.0)
    by_policy = dagger.record(task, ck, starts, steps=6, beta=0.0)
    np.testing.assert_array_equal(by_expert["executed"], by_expert["action"])
    assert np.abs(by_policy["executed"] - by_policy["action"]).max() > 1e-4
    assert by_expert["images"].shape == (2, 6, 16, 16, 3) and by_expert["images"].dtype == np.uint8
    eps = dagger.to_episodes(task, by_policy, seeds)
    assert len(eps) == 2 and eps[0].length == 6  # nothing held: the whole episode is kept
    np.testing.assert_array_equal(eps[0].state[:, :2], eps[0].gaze)
    assert not eps[0].gripper_close[0].any()  # the expert does not grasp from the initial pose

    out = str(tmp_path / "dagger")
    args = ["--checkpoint", work, "--demos", demo_file, "--out", out, "--episodes", "2"]
    args += ["--steps", "6", "--iterations", "1", "--train-set", "train.max_steps=1"]
    args += ["--train-set", "seed=1", "--train-set", "optim.lr=1e-6"]  # seed 1 would init afresh
    assert dagger.main(args) == 0
    with open_dataset(os.path.join(out, "iter_1", "data.h5")) as ds:
        assert ds.num_episodes == N + 2
        assert ds.meta.config["dagger"][0]["episodes"] == 2
    tuned = inputs.load_checkpoint(os.path.join(out, "iter_1", "run"), "pick", which="latest")
    for k in ck["norm"]:  # the fine-tuned run keeps the statistics it was initialised with
        np.testing.assert_array_equal(tuned["norm"][k], ck["norm"][k])
    diffs = [
        float(np.abs(np.asarray(a) - np.asarray(b)).max())
        for a, b in zip(jax.tree.leaves(ck["params"]), jax.tree.leaves(tuned["params"]))
    ]
    assert 0 < max(diffs) < 1e-2  # one small step away from the source, not seed 1's init
    assert dagger.main(args) == 0
    assert "collection skipped" in capsys.readouterr().out
    with open(os.path.join(out, "iter_1", "iteration.json")) as f:
        assert json.load(f)["episodes"] == 2  # the rerun keeps what the collecting round measured
    with pytest.raises(train.TrainConfigError, match="params differ from this config's"):
        other = cfg.copy_and_resolve_references()
        other.model.d_ff, other.train.init_from = 48, work
        train.run(other, str(tmp_path / "wider"))
    (tmp_path / "file").write_text("x")
    assert dagger.main(args[:4] + ["--out", str(tmp_path / "file")]) == 2
    assert (tmp_path / "file").read_text() == "x"
