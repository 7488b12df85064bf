"""Evaluation: expert/zero floors, determinism, NaN worlds, dataset starts, the override hook,
checkpoint errors, and a smoke-trained checkpoint end to end through the CLI.

CPU compile time dominates (one MJX program is ~1-2 min cold here, seconds from .jax_cache), so
the tests share three compiled programs: Pick scripted (expert/zero/random are one program, the
source is a runtime switch), the fake-override task, and the smoke model.
"""

import json
import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dail_jax import tasks
from dail_jax.training import loop as train
from dail_jax.data import DatasetMeta, Episode, write_dataset
from dail_jax.analysis import collect
from dail_jax.evaluation import core, dagger, distraction, inputs, report, run
from dail_jax.sim import constants as C
from dail_jax.tasks import knot_tying as knot_lib
from dail_jax.tasks import pick as pick_lib
from dail_jax.training.config import base_config

from _helpers import ROOT, cpu_env, smoke

B = 4
SEED = 124  # the clean Pick expert scores 4/4 here (with the idle arm moving it drops about 1 orange in 25: seed 123 lost one)


@pytest.fixture(scope="module")
def pick():
    return tasks.get_task("pick")


@pytest.fixture(scope="module")
def scripted(pick):
    return core.Evaluator(pick, "expert")


@pytest.fixture(scope="module")
def starts(pick):
    return inputs.random_starts(pick, SEED, B)


@pytest.fixture(scope="module")
def expert_out(scripted, starts):
    return scripted.run(None, None, starts[0], progress=False)[0]


def _same(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(
        np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True) for x, y in zip(la, lb)
    )


# ------------------------------------------------------------------------- scripted policies


@pytest.mark.slow
def test_expert_succeeds_zero_fails_same_seed_identical(pick, scripted, starts, expert_out):
    st, seeds = starts
    s = report.summarize(pick, expert_out, seeds)
    assert s["subtasks"]["apple"]["successes"] == B and s["subtasks"]["orange"]["successes"] == B
    assert s["failed_worlds"] == [] and not expert_out["failed"].any()
    assert (
        expert_out["first_step"][:, 0] < expert_out["first_step"][:, 1]
    ).all()  # apple, then orange
    lo, hi = s["subtasks"]["apple"]["ci95"]
    assert hi == 1.0 and 0.4 < lo < 0.6  # Wilson at 4/4
    again, _, timing = scripted.run(None, None, st, progress=False)
    assert _same(again, expert_out) and timing["compile_s"] == 0.0  # compiled once, same result
    zero = scripted.run(None, None, st, source="zero", progress=False)[0]
    z = report.summarize(pick, zero, seeds)
    assert all(v["successes"] == 0 for v in z["subtasks"].values())
    assert z["failure_counts"] == {"timeout": B}
    rnd = scripted.run(None, None, st, source="random", progress=False)[0]
    assert report.summarize(pick, rnd, seeds)["all"]["successes"] < B


@pytest.mark.slow
def test_nan_world_reported_and_rest_scored(pick, scripted, starts, expert_out):
    st, seeds = starts
    bad = jax.tree.map(np.array, st)
    bad.qvel[1, :] = np.nan
    out = scripted.run(None, None, bad, progress=False)[0]
    s = report.summarize(pick, out, seeds)
    assert s["failed_worlds"] == [{"episode": 1, "seed": int(seeds[1]), "reason": "nonfinite"}]
    assert out["fail_reason"][1] == C.FAIL_NONFINITE
    ok = [0, 2, 3]
    np.testing.assert_array_equal(out["achieved"][ok], True)
    np.testing.assert_array_equal(out["first_step"][ok], expert_out["first_step"][ok])
    recs = report.episode_records(pick, out, seeds, "expert")
    assert recs[1]["failure"] == "nonfinite" and recs[0]["failure"] is None
    json.dumps(report.json_clean(recs), allow_nan=False)  # NaN metrics of the broken world -> null


@pytest.mark.slow
def test_dataset_initial_positions_are_the_validation_episodes(
    pick, scripted, starts, expert_out, tmp_path
):
    st, seeds = starts
    s0, _ = jax.jit(jax.vmap(pick.reset_from_init))(
        st.init, jax.vmap(lambda k: jax.random.split(k, 4)[1])(st.key)
    )
    qpos = np.asarray(s0.data.qpos, np.float64)
    nv = pick.env.mj_model.nv
    meta = DatasetMeta(task="pick", subtask_names=pick.subtask_names, image_size=(8, 8))
    eps = [
        Episode(
            images=np.zeros((2, 8, 8, 3), np.uint8),
            state=np.zeros((2, 22)),
            gaze=np.full((2, 2), 0.5),
            action=np.zeros((2, 14)),
            gripper_close=np.zeros((2, 2), np.uint8),
            subtask=np.zeros(2, np.int8),
            success=np.ones(2, bool),
            seed=int(seeds[i]),
            initial_qpos=qpos[i],
            initial_qvel=np.zeros(nv),
        )
        for i in range(B)
    ]
    path = write_dataset(str(tmp_path / "tiny"), meta, eps)
    from dail_jax.data import split_episodes

    _, val = split_episodes(B, 0, 0.5)
    dst, dseeds, ids = inputs.dataset_starts(pick, path, B, split_seed=0, val_fraction=0.5)
    np.testing.assert_array_equal(ids, np.asarray(val)[[0, 1, 0, 1]])  # cycled
    np.testing.assert_array_equal(dseeds, seeds[ids])
    np.testing.assert_allclose(dst.init.object_qpos, st.init.object_qpos[ids], atol=1e-6)
    np.testing.assert_allclose(dst.init.arm_q, st.init.arm_q[ids], atol=1e-6)
    out = scripted.run(None, None, dst, progress=False)[0]
    np.testing.assert_array_equal(out["first_step"], expert_out["first_step"][ids])
    with pytest.raises(core.EvalError, match="is for task 'pick', not 'box_push'"):
        inputs.validation_episodes(path, "box_push", 0, 0.5)


# --------------------------------------------------------------------------- override hook


class _CloseBoth(core.ActionOverride):
    """Fake 'final tie': from step 2 on, close both hands (so the release condition arises)."""

    switches = ("final_tie",)

    def init(self, env_state, ts):
        return jnp.full((), -1, jnp.int32)

    def apply(self, on, env_state, ts, carry, action, close):
        act = on["final_tie"] & (env_state.step >= 2)
        carry = jnp.where(act & (carry < 0), env_state.step, carry).astype(jnp.int32)
        return action, jnp.where(act, jnp.ones_like(close), close), carry

    def events(self, carry):
        return {"final_tie": carry}


class FakeKnot(pick_lib.Pick):
    """Pick plus a task-provided override: the paper's release rule + a fake final tie."""

    NAME = "fake_knot"

    def programmed_override(self):
        return core.ComposedOverride(
            (_CloseBoth(), core.ReleaseOverride(env=self.env, hold_steps=100))
        )

    def metrics(self, env_state, ts):
        out = super().metrics(env_state, ts)
        g = self.env.gripper_deg(env_state.data)
        out.update(left_grip_deg=g[0], right_grip_deg=g[1])
        return out


def test_task_override_hook_release_and_switches():
    task = FakeKnot()
    st, seeds = inputs.random_starts(task, 7, 2)
    ev = core.Evaluator(task, "zero", steps=12)
    # Pick has an idle arm, so the distraction partner's switches follow the task's own (off by default)
    assert ev.switch_names == ("final_tie", "release", "idle_partner", "idle_scale")
    on = ev.run(None, None, st, {"final_tie": True, "release": True}, progress=False)[0]
    no_rel = ev.run(None, None, st, {"final_tie": True, "release": False}, progress=False)[0]
    off = ev.run(None, None, st, {"final_tie": False, "release": False}, progress=False)[0]
    m = lambda o, k: o["metrics"][k]
    # both on: hands close from step 2, once both are shut the right one is forced open (once)
    np.testing.assert_array_equal(on["events"]["final_tie"], 2)
    assert (on["events"]["release"] > 2).all() and (m(on, "right_grip_deg") > 50).all()
    assert (m(on, "left_grip_deg") < 15).all()
    # release off: right stays closed; everything off: zero policy, both hands open, nothing fired
    np.testing.assert_array_equal(no_rel["events"]["release"], -1)
    assert (m(no_rel, "right_grip_deg") < 15).all()
    np.testing.assert_array_equal(off["events"]["final_tie"], -1)
    assert (m(off, "left_grip_deg") > 50).all() and (m(off, "right_grip_deg") > 50).all()
    recs = report.episode_records(task, on, seeds, "zero")
    assert recs[0]["programmed"]["final_tie"] == 2 and recs[0]["programmed"]["release"] > 2


# ----------------------------------------------------------------------------- checkpoints


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    """Two smoke runs (seeds 0, 1) of 4 steps: same config -> one compiled evaluator for both."""
    out = []
    for seed in (0, 1):
        wd = str(tmp_path_factory.mktemp(f"run{seed}") / "transformer")
        train.run(smoke(**{"train.max_steps": 4, "seed": seed}), wd)
        out.append(wd)
    return out


def _one_line_error(capsys, argv):
    code = run.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error: "), (code, err)
    return err[0]


@pytest.mark.slow
def test_bad_inputs_give_one_line_errors(ckpts, capsys, tmp_path, monkeypatch):
    out = str(tmp_path / "o")
    msg = _one_line_error(capsys, ["--checkpoint", ckpts[0], "--task", "box_push", "--out", out])
    assert "trained for task 'pick', not 'box_push'" in msg and "--task pick" in msg
    msg = _one_line_error(
        capsys, ["--checkpoint", ckpts[0], "--task", "pick", "--model", "baseline", "--out", out]
    )
    assert "holds a 'transformer' model, not 'baseline'" in msg
    msg = _one_line_error(
        capsys, ["--checkpoint", str(tmp_path / "nope"), "--task", "pick", "--out", out]
    )
    assert "not found" in msg
    msg = _one_line_error(capsys, ["--checkpoint", ckpts[0], "--task", "pik", "--out", out])
    assert "unknown task 'pik'" in msg
    msg = _one_line_error(capsys, ["--checkpoint", ckpts[0], "--task", "pick", "--out", out])
    assert (
        "synthetic data" in msg and "--initial-positions random" in msg
    )  # no dataset to take positions from
    msg = _one_line_error(
        capsys,
        ["--checkpoint", ckpts[0], "--task", "pick", "--config.task.episode_stps=6", "--out", out],
    )
    assert "unknown config key 'task.episode_stps'" in msg and "episode_steps" in msg
    msg = _one_line_error(
        capsys,
        ["--checkpoint", ckpts[0], "--task", "pick", "--config.model.d_model=8", "--out", out],
    )
    assert "only --config.task.KEY=VALUE" in msg
    assert not os.path.exists(out)
    # the checkpoint's task config, with --config.task overrides, is the one the episodes run with
    cks = [inputs.load_checkpoint(c, "pick") for c in ckpts]
    t = run.eval_task("pick", cks, [("task.episode_steps", "60"), ("task.idle.scale", "0")])
    assert t.config.episode_steps == 60 and t.config.idle.scale == 0.0 and "name" not in t.config
    assert run.eval_task("pick", cks).config == tasks.default_config("pick")
    # params that do not fit the checkpoint's own model config (e.g. another d_model)
    real = train.restore_checkpoint

    def other_config(path, which="best"):
        state, meta = real(path, which=which)
        meta["config"]["model"]["d_model"] = 32
        return state, meta

    monkeypatch.setattr(train, "restore_checkpoint", other_config)
    with pytest.raises(core.EvalError, match="does not match its model config") as e:
        inputs.load_checkpoint(ckpts[0], "pick")
    assert "\n" not in str(e.value)


def test_cli_task_overrides_reach_the_task_the_episodes_run_with(tmp_path, monkeypatch, capsys):
    """``--config.task.KEY=VALUE`` edits the task config before the evaluator is built (here the
    scripted expert's: the task's default config)."""
    seen = {}

    def fake_evaluate(task, policies, starts, seeds, **kw):
        seen["task"], seen["steps"] = task, kw["steps"]
        raise core.EvalError("stop here")

    monkeypatch.setattr(run, "evaluate", fake_evaluate)
    argv = ["--task", "pick", "--policy", "expert", "--initial-positions", "random"]
    argv += ["--num-episodes", "2", "--out", str(tmp_path / "o"), "--no-progress"]
    assert (
        run.main(argv + ["--config.task.episode_steps=60", "--config.task.x_range", "(0.4,0.5)"])
        == 2
    )
    assert capsys.readouterr().err.strip() == "error: stop here"
    cfg = seen["task"].config
    assert cfg.episode_steps == 60 and cfg.x_range == (0.4, 0.5) and seen["steps"] is None
    assert "name" not in cfg and cfg.apple_y == tasks.default_config("pick").apple_y
    assert run.main(argv + ["--config.task.nosuch=1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown config key 'task.nosuch'; valid keys in task:" in err[0]


@pytest.mark.parametrize("cli", ["distraction", "attention", "dagger"])
def test_other_closed_loop_clis_take_task_overrides(cli, tmp_path, monkeypatch, capsys):
    """experiments.distraction, .attention and .dagger run their closed loop with the checkpoint's
    task config and ``--config.task.KEY=VALUE`` applied, as experiments.evaluate does; a typo is
    one line naming the valid keys, before anything is compiled."""
    cfg = base_config("pick", "pick")
    cfg.task.episode_steps = 77  # the checkpoint's own task config, kept unless overridden
    fake = {"path": str(tmp_path), "config": cfg, "dataset": {"path": None}, "step": 1}
    seen = {}

    def stop(task, *a, **kw):
        seen["task"] = task
        raise core.EvalError("stop here")

    monkeypatch.setattr(inputs, "load_checkpoint", lambda *a, **kw: fake)
    ck, out = ["--checkpoint", str(tmp_path)], ["--out", str(tmp_path / "o")]
    if cli == "distraction":
        monkeypatch.setattr(distraction, "sweep", stop)
        main, argv = distraction.main, ["--task", "pick", "--num-episodes", "2"] + ck + out
    elif cli == "attention":
        monkeypatch.setattr(collect, "collect_closed_loop", stop)
        argv = ["--task", "pick", "--initial-positions", "random", "--num-episodes", "2"]
        main, argv = collect.main, argv + ck + out
    else:
        demos = str(tmp_path / "demos.h5")
        monkeypatch.setattr(dagger, "is_dataset_file", lambda p: p == demos)
        monkeypatch.setattr(dagger, "collect", stop)
        main, argv = dagger.main, ["--task", "pick", "--demos", demos] + ck + out
    assert main(argv + ["--config.task.x_range=(0.4,0.5)", "--config.task.idle.scale", "0"]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == "error: stop here"
    t = seen["task"].config
    assert t.x_range == (0.4, 0.5) and t.idle.scale == 0.0 and t.episode_steps == 77
    shutil.rmtree(tmp_path / "o", ignore_errors=True)  # dagger's resumable iter_1/, begun
    assert main(argv + ["--config.task.nosuch=1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown config key 'task.nosuch'; valid keys in task:" in err[0]
    assert not (tmp_path / "o").exists()


def test_cli_exit_code_subprocess(tmp_path):
    env = cpu_env()
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "experiments.evaluate",
            "--checkpoint",
            str(tmp_path / "missing"),
            "--task",
            "pick",
            "--out",
            str(tmp_path / "o"),
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert (
        r.returncode == 2 and r.stdout == ""
    )  # MJX's warp import lines are filtered (dail_jax.runtime)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "not found" in lines[0]


@pytest.mark.slow
def test_smoke_checkpoints_end_to_end(ckpts, tmp_path, capsys):
    out = str(tmp_path / "res")
    argv = [
        "--checkpoint",
        ckpts[0],
        "--checkpoint",
        ckpts[1] + "/",
        "--task",
        "pick",
        "--num-episodes",
        "3",
        "--initial-positions",
        "random",
        "--seed",
        "5",
        "--steps",
        "6",
        "--video",
        "1",
        "--no-progress",
        "--out",
        out,
    ]
    assert run.main(argv) == 0
    files = sorted(
        os.path.relpath(os.path.join(r, f), out) for r, _, fs in os.walk(out) for f in fs
    )
    assert files == [
        "episodes.jsonl",
        "results.json",
        "success.png",
        "summary.md",
        "videos/transformer_2_ep0000.mp4",
        "videos/transformer_ep0000.mp4",
    ]
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".eval-")]  # temp dir renamed away
    res = json.load(open(os.path.join(out, "results.json")))
    assert (
        res["task"] == "pick"
        and res["policy"] == "model"
        and res["num_episodes"] == 3
        and res["seed"] == 5
    )
    assert res["checkpoint"] == os.path.abspath(ckpts[0]) and res["steps"] == 6
    assert set(res["subtasks"]) == {"apple", "orange"}
    for v in res["subtasks"].values():
        assert (
            set(v) == {"success_rate", "successes", "ci95"}
            and 0 <= v["ci95"][0] <= v["ci95"][1] <= 1
        )
    assert [m["label"] for m in res["models"]] == ["transformer", "transformer_2"]
    assert res["wall_time"]["compile_s"] > 0 and res["wall_time"]["run_s"] > 0
    assert (
        res["models"][1]["wall_time"]["compile_s"] == 0.0
    )  # same config: compiled once, params are args
    assert res["device"]["platform"] == "cpu"
    # 6 steps is far too short for a 4-step smoke model: every episode is a timeout, none NaN
    assert len(res["failed_worlds"]) == 3 and {f["reason"] for f in res["failed_worlds"]} == {
        "timeout"
    }
    assert set(res["comparison"][0]["subtasks"]) == {"apple", "orange", "all"}
    lines = open(os.path.join(out, "episodes.jsonl")).read().splitlines()
    assert len(lines) == 6
    ep = json.loads(lines[0])
    assert ep["seed"] == res["failed_worlds"][0]["seed"] and ep["initial_position"].startswith(
        "random:"
    )
    assert set(ep["subtasks"]) == {"apple", "orange"} and ep["failure"] == "timeout"
    md = open(os.path.join(out, "summary.md")).read()
    assert "| transformer_2 |" in md and "Paired comparison" in md
    assert open(os.path.join(out, "success.png"), "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    import imageio.v2 as imageio

    frames = imageio.mimread(os.path.join(out, "videos", "transformer_ep0000.mp4"))
    assert len(frames) == 6 and frames[0].shape == (64, 64, 3)
    assert "transformer (model)" in capsys.readouterr().out


def test_choose_chunk_halves_until_the_program_fits(monkeypatch):
    """The accelerator path of choose_chunk (no GPU here, so devices and memory are faked): start
    at the next power of two >= N, halve while the compiled program's bytes exceed MEMORY_FRACTION
    of the device limit, drop the programs that did not fit, keep the one that does."""

    class Dev:
        platform = "gpu"

    class Compiled:
        def __init__(self, c):
            self.c = c

    ev = object.__new__(core.Evaluator)  # only the chunk logic: no task, no compile
    ev.devices, ev._compiled, asked = [Dev()], {}, []

    def fake_compile(params, norm, starts, c):
        asked.append(c)
        ev._compiled[c] = Compiled(c)
        return ev._compiled[c]

    ev.compile = fake_compile
    monkeypatch.setattr(core, "_bytes_limit", lambda devices: 100.0)
    monkeypatch.setattr(
        core, "_program_bytes", lambda compiled: 10.0 * compiled.c
    )  # 10 bytes a world
    assert (
        ev.choose_chunk({}, {}, None, 20) == 4
    )  # 32 -> 320 B, 16 -> 160, 8 -> 80 > 60, 4 -> 40 fits
    assert asked == [32, 16, 8, 4] and list(ev._compiled) == [4]
    asked.clear()
    assert (
        ev.choose_chunk({}, {}, None, 5, chunk=3) == 3 and asked == []
    )  # a given chunk is used as is
    monkeypatch.setattr(
        core, "_bytes_limit", lambda devices: None
    )  # no memory stats: the first try
    ev._compiled.clear()
    assert ev.choose_chunk({}, {}, None, 3000) == 4096 and asked == [4096]


@pytest.mark.slow
def test_policy_in_world_chunks_same_actions_less_memory(pick):
    """The model's step in lax.map chunks of Evaluator.policy_worlds (core.map_worlds, padded when
    the batch is not a multiple) returns what one call on all worlds returns, each world's own
    outputs in its place, up to float rounding (XLA:CPU's convolutions and products round
    differently at another batch size, ~1e-7 relative), with the MDN's activations of one chunk
    live instead of all worlds' (XLA's memory_analysis); likewise with a given gaze
    (gaze_source='true')."""
    from dail_jax.models import get_model

    cfg = smoke()
    ev = core.Evaluator(pick, "model", model_config=cfg)
    params = {
        "gaze": get_model("gaze_mdn", cfg).init(jax.random.PRNGKey(0)),
        "policy": get_model(cfg.model.name, cfg).init(jax.random.PRNGKey(1)),
    }
    norm = {
        "state_mean": np.zeros(22, np.float32),
        "state_std": np.ones(22, np.float32),
        "action_mean": np.zeros(14, np.float32),
        "action_std": np.full(14, 0.01, np.float32),
    }
    n, s = 30, int(cfg.dataset.image_size)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (n, s, s, 3), dtype=np.uint8)
    arm = rng.normal(size=(n, 20)).astype(np.float32)
    g = rng.uniform(size=(n, 2)).astype(np.float32)
    for gaze_source in ("model", "true"):
        ev.gaze_source = gaze_source
        out, temp = {}, {}
        for w in (0, 8):  # 0: one call; 8: four chunks, the last padded with 2 copies of world 0
            ev.policy_worlds = w
            comp = (
                jax.jit(lambda p, r, a, gz: ev._act_model(p, norm, r, a, gz))
                .lower(params, rgb, arm, g)
                .compile()
            )
            out[w], temp[w] = comp(params, rgb, arm, g), comp.memory_analysis().temp_size_in_bytes
        np.testing.assert_allclose(
            out[8][0], out[0][0], rtol=0, atol=5e-6
        )  # action (~1e-2: action_std 0.01)
        np.testing.assert_array_equal(out[8][1], out[0][1])  # close
        np.testing.assert_allclose(out[8][2], out[0][2], rtol=0, atol=1e-5)  # gaze
        assert not np.allclose(
            out[0][0][:8], out[0][0][8:16]
        )  # the worlds differ (a mixed-up chunk would show)
        assert out[8][0].shape == (n, 14) and out[8][2].shape == (n, 2)
        if gaze_source == "model":  # (with a given gaze XLA drops the MDN: little is left to save)
            assert temp[8] < 0.5 * temp[0], temp
    np.testing.assert_array_equal(out[8][2], g)  # the given gaze is the crop's


@pytest.mark.slow
def test_episode_ends_run_on_the_host_unless_the_reset_steps_the_physics(
    pick, scripted, starts, expert_out
):
    """The reset and the final metrics are programs of their own, on the host's CPU by default;
    on the devices they give the same episodes (here both are this CPU, so bit for bit).
    KnotTying's pre-roll to a later subtask steps the physics, so its ends stay on the devices."""
    assert scripted.ends_on_host and scripted.ends_sharding.device_set == {jax.devices("cpu")[0]}
    on_devices = core.Evaluator(pick, "expert", steps=scripted.steps, ends_on_host=False)
    out, _, _ = on_devices.run(None, None, starts[0], progress=False)
    assert _same(out, expert_out)
    assert core.Evaluator(tasks.get_task("knot_tying"), "zero", steps=1).ends_on_host
    cfg = knot_lib.default_config()
    cfg.init_subtask = "grasp"
    later = tasks.get_task("knot_tying", cfg)
    assert later.preroll_steps > 0 and not core.Evaluator(later, "zero", steps=1).ends_on_host


@pytest.mark.slow
def test_episode_ends_stay_on_the_devices_without_a_cpu_backend(pick, monkeypatch):
    devices = jax.devices

    def no_cpu(backend=None):  # as with JAX_PLATFORMS=cuda
        if backend == "cpu":
            raise RuntimeError("Unknown backend cpu")
        return devices(backend)

    monkeypatch.setattr(jax, "devices", no_cpu)
    ev = core.Evaluator(pick, "zero", steps=1)
    assert not ev.ends_on_host and ev.ends_sharding == ev.sharded


_ELSEWHERE = """
import jax
host, other = jax.devices("cpu")
jax.config.update("jax_default_device", other)  # like a GPU host: the env's arrays are not on the host's device
from dail_jax import tasks
from dail_jax.evaluation import core, inputs
task = tasks.get_task("pick")
out, _, _ = core.Evaluator(task, "zero", steps=2).run(None, None, inputs.random_starts(task, 1, 2)[0], progress=False)
print("RESULT", out["steps_run"].tolist(), out["failed"].tolist())
"""


@pytest.mark.slow
def test_evaluates_with_the_scene_on_another_device_and_simplified_constants():
    # mjx.put_model commits the scene's arrays to a device; with jax's simplified jaxpr constants
    # (constants passed as arguments) a program elsewhere -- the host-side reset on a GPU machine,
    # a mesh of several devices -- refused them ("incompatible devices") until Env made them
    # uncommitted. Two forced CPU devices stand in for host + accelerator here.
    r = subprocess.run(
        [sys.executable, "-c", _ELSEWHERE],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env=cpu_env(
            XLA_FLAGS="--xla_force_host_platform_device_count=2",
            JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS="1",
        ),
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "RESULT [2, 2] [False, False]" in r.stdout


@pytest.mark.slow
def test_bad_compiler_option_is_a_one_line_eval_error(pick):
    """compiler_options reach XLA (a misspelt one fails at compile, before anything runs) and the
    failure is one actionable line; the default is the platform's entry of COMPILER_OPTIONS."""
    assert core.Evaluator(pick, "zero", steps=1).compiler_options == core.COMPILER_OPTIONS["cpu"]
    ev = core.Evaluator(pick, "zero", steps=1, compiler_options={"xla_no_such_option": 1})
    st, _ = inputs.random_starts(pick, SEED, 1)
    with pytest.raises(core.EvalError) as err:
        ev.run(None, None, st, progress=False)
    msg = str(err.value)
    assert "\n" not in msg and "xla_no_such_option" in msg and "compiler option" in msg


def test_unknown_default_compiler_option_is_dropped_with_a_warning(pick, monkeypatch):
    # XLA renames and removes options between jax versions: a platform default it does not know
    # must not stop an evaluation (an option the caller passed still does, above).
    monkeypatch.setitem(core.COMPILER_OPTIONS, "cpu", {"xla_no_such_option": 1})
    ev = core.Evaluator(pick, "zero", steps=1)
    assert ev.compiler_options == {"xla_no_such_option": 1}
    with pytest.warns(UserWarning, match="xla_no_such_option"):
        compiled = ev._compile_lowered(jax.jit(lambda x: x + 1.0).lower(1.0))
    assert float(compiled(1.0)) == 2.0 and ev.compiler_options == {}


def test_benchmark_xla_option_parsing(monkeypatch):
    import importlib.util

    monkeypatch.syspath_prepend(
        os.path.join(ROOT, "benchmarks")
    )  # its `import _common`, as when run as a script
    spec = importlib.util.spec_from_file_location(
        "bench_evaluate", os.path.join(ROOT, "benchmarks", "evaluate.py")
    )
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    assert bench.xla_option("xla_gpu_autotune_level=0") == ("xla_gpu_autotune_level", 0)
    assert bench.xla_option("a=true") == ("a", True) and bench.xla_option("a=False") == ("a", False)
    assert bench.xla_option("a=-1.5") == ("a", -1.5)
    assert bench.xla_option("a=FUSION,WHILE") == ("a", "FUSION,WHILE")
    with pytest.raises(Exception, match="KEY=VALUE"):
        bench.xla_option("no_equals_sign")
    # --parts: names in the step's order, crop+policy spelt either way; the share sums each stage
    # once (the leaves where all ran, else the composite)
    assert bench.parts_arg("substeps,crop+policy,mdn") == ["mdn", "crop_policy", "substeps"]
    assert bench.parts_arg("all") == list(bench.PARTS) and bench.parts_arg("") == []
    with pytest.raises(Exception, match="unknown part.s. cam; valid: camera"):
        bench.parts_arg("cam")
    assert bench._summed(set(bench.PARTS)) == [
        "camera",
        "mdn",
        "crop_policy",
        "controller",
        "substeps",
        "detectors",
    ]
    assert bench._summed({"policy", "physics", "controller"}) == ["policy", "physics"]


def test_trace_step_attributes_each_op_to_its_innermost_step_scope(monkeypatch):
    """benchmarks/trace_step.py: a compiled op's part is the innermost STEP_SCOPES name in its
    op_name; the table's "inside" is the next non-JAX scopes within it."""
    import importlib.util

    monkeypatch.syspath_prepend(os.path.join(ROOT, "benchmarks"))
    spec = importlib.util.spec_from_file_location(
        "bench_trace_step", os.path.join(ROOT, "benchmarks", "trace_step.py")
    )
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)

    def step(x):
        with jax.named_scope("camera"):
            x = jnp.sin(x) * 2.0
        with jax.named_scope("policy"), jax.named_scope("mdn"), jax.named_scope("GazeMDN"):
            x = x @ x
        return x + 1.0

    text = jax.jit(step).lower(jnp.ones((8, 8))).compile().as_text()
    part, inner = bench.op_scopes(text, core.STEP_SCOPES)
    got = set(part.values())
    assert {"camera", "mdn"} <= got and "policy" not in got  # innermost wins
    assert any(inner[k] == "GazeMDN" for k, v in part.items() if v == "mdn")
    # an op_name outside every scope is "other"; an op without op_name metadata is not mapped,
    # except a fusion, which takes the label of the instructions it fuses
    p2, _ = bench.op_scopes(
        "%fused_computation.3 (param_0: f32[2]) -> f32[2] {\n"
        '  %sine.1 = f32[2] sine(%param_0), metadata={op_name="jit(f)/camera/vmap(sin)"}\n'
        "}\n"
        "ENTRY %main.9 (p: f32[2]) -> f32[2] {\n"
        '  %fusion.1 = f32[2] fusion(%p), kind=kLoop, metadata={op_name="jit(f)/while/body/add"}\n'
        "  %fusion.2 = f32[2] fusion(%fusion.1), kind=kLoop, calls=%fused_computation.3\n"
        "  ROOT %copy.2 = f32[2] copy(%fusion.2)\n"
        "}\n",
        core.STEP_SCOPES,
    )
    labels = {"sine.1": "camera", "fusion.1": "other", "fusion.2": "camera"}
    # ... each under its kernel name as well (fusion.2 -> fusion_2): a kernel inside an XLA:GPU
    # command buffer is traced under that name, not under its instruction's
    assert p2 == {**labels, **{k.replace(".", "_"): v for k, v in labels.items()}}


def test_gemm_shaped_dots_follow_xla_gpu_rule():
    """core.gemm_shaped_dots: a batched product of tiny matrices and a matrix-vector product stay
    with XLA's loop emitters; a product with an unbatched constant under a vmap is a GEMM."""
    x = jnp.ones((64, 24, 6))
    const = np.ones((24, 24), np.float32)
    text = lambda f, *a: jax.jit(jax.vmap(f)).lower(*a).as_text()
    assert core.gemm_shaped_dots(text(lambda v: jnp.einsum("ij,jk->ik", const, v), x)) == 1
    assert (
        core.gemm_shaped_dots(text(lambda a, b: a @ b, jnp.ones((64, 4, 4)), jnp.ones((64, 4, 4))))
        == 0
    )
    assert (
        core.gemm_shaped_dots(text(lambda a, v: a @ v, jnp.ones((64, 28, 28)), jnp.ones((64, 28))))
        == 0
    )
    # the same product as multiply-adds (fast_mjx's form) has no dot at all
    assert core.gemm_shaped_dots(text(lambda v: (const[:, :, None] * v[None]).sum(1), x)) == 0
    assert (
        core.gemm_shaped_dots(text(lambda v: jnp.einsum("ij,jk->ik", const, v), x), threshold=10**9)
        == 0
    )
