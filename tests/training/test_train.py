"""Training: overfitting, checkpoint round trips, SIGKILL / SIGINT resume, TensorBoard scalars,
NaN stop, config errors, sharding.

CPU compile time dominates; the tests share the smoke config (so the
persistent XLA cache in .jax_cache serves the subprocesses too) and keep
step counts small.
"""

import dataclasses
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
import time

import jax
import numpy as np
import pytest
from tensorboardX.proto.event_pb2 import Event, SessionLog

from dail_jax import tasks
from dail_jax.training.config import (
    ConfigError,
    load_config,
    parse_command_line,
    run_task,
    run_task_config,
    task_config,
    upgrade_config,
)
from dail_jax.models.pipeline import make_infer
from dail_jax.training import loop as train
from dail_jax.training.data import Split, open_train_data

from _helpers import ROOT, SMOKE, smoke
from _helpers import cpu_env as _env


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def _same(a, b):
    la, lb = _leaves(a), _leaves(b)
    return len(la) == len(lb) and all(
        x.shape == y.shape and np.array_equal(x, y) for x, y in zip(la, lb)
    )


# ----------------------------------------------------------------------------- learning


@pytest.mark.slow
def test_small_model_overfits_two_episodes():
    # 3 synthetic episodes -> the 90/10 episode split keeps 2 for training (24 steps).
    cfg = smoke(
        **{
            "dataset.synthetic.num_episodes": 3,
            "model.d_model": 32,
            "model.mlp_hidden": 128,
            "optim.lr": 3e-3,
            "optim.schedule": "cosine",
        }
    )
    data = open_train_data(cfg)
    assert data.train.num_steps == 2 * cfg.dataset.synthetic.episode_len
    steps, bs = 250, cfg.train.batch_size_per_device
    par = train.Parallel.over()
    tx = train.make_optimizer(cfg, steps)
    train_step, _ = train.compile_steps(cfg, tx, par, steps)
    state = par.put_replicated(train.init_state(cfg, data, tx))
    batches = train._train_batches(data, cfg.seed, 0, data.train.num_steps // bs, bs, bs, 0)
    hist = []
    for _ in range(steps):
        state, m = train_step(state, par.put_batch(next(batches)))
        hist.append(m)
    hist = jax.device_get(hist)
    pol = np.array([h["policy"] for h in hist])
    nll = np.array([h["gaze_nll"] for h in hist])
    first, last = pol[:5].mean(), pol[-20:].mean()
    print(f"overfit: policy loss {first:.3f} -> {last:.3f} ({first / last:.1f}x)")
    assert first / last >= 10.0, (first, last)
    assert nll[-20:].mean() < nll[:5].mean() - 1.0, (nll[:5].mean(), nll[-20:].mean())
    assert int(state["step"]) == steps


# ----------------------------------------------------------------------------- checkpoints


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    """6 steps of the smoke config: 4 steps per epoch -> epoch-end checkpoint at 4, final at 6."""
    wd = str(tmp_path_factory.mktemp("run_a"))
    cfg = smoke(**{"train.max_steps": 6})
    return cfg, wd, train.run(cfg, wd)


@pytest.mark.slow
def test_checkpoint_holds_full_state_and_restores_bit_identical(first_run):
    cfg, wd, summary = first_run
    assert summary["step"] == 6 and summary["best_step"] == 4
    state, meta = train.restore_checkpoint(wd, which="latest")
    assert set(state) == {"params", "opt_state", "step", "rng", "norm"}
    assert int(state["step"]) == 6
    live = jax.device_get(summary["state"])
    assert _same(state, live)  # params, optimizer state, rng, norm: bit for bit
    assert meta["dataset"]["name"] == "synthetic/pick" and len(meta["dataset"]["hash"]) == 16
    assert meta["config"]["model"]["name"] == "transformer" and meta["step"] == 6
    np.testing.assert_array_equal(
        np.asarray(meta["norm"]["state_std"], np.float32), state["norm"]["state_std"]
    )
    # Same outputs from the restored params through the shared inference function.
    infer = jax.jit(
        make_infer(train.config_from_meta(meta)), compiler_options=train.FAST_COMPILE_OPTIONS
    )
    s = cfg.dataset.image_size
    img = np.random.default_rng(0).integers(0, 256, (2, s, s, 3), dtype=np.uint8)
    left, right = np.zeros((2, 10), np.float32), np.ones((2, 10), np.float32)
    a = infer(state["params"], img, left, right, state["norm"])
    b = infer(live["params"], img, left, right, live["norm"])
    for k in ("gaze", "action", "gripper_logit"):
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))
    best, best_meta = train.restore_checkpoint(wd, which="best")
    assert int(best["step"]) == 4 and np.isfinite(best_meta["val"]["loss"])
    assert os.path.isfile(os.path.join(wd, "config.json"))
    assert any(f.startswith("events") for f in os.listdir(os.path.join(wd, "tb")))


@pytest.mark.slow
def test_gaze_and_policy_trained_apart_equal_the_joint_run(first_run, tmp_path):
    """train.parts: the gaze network and the policy trained in two runs of the same seed are, bit
    for bit, the joint run's (disjoint params, own losses, per-parameter RAdam, the same batches),
    which is what lets experiments.reproduce train one gaze network for all its models."""
    cfg, wd, summary = first_run
    g_dir, p_dir = str(tmp_path / "gaze"), str(tmp_path / "policy")
    gaze = train.run(smoke(**{"train.max_steps": 6, "train.parts": "gaze"}), g_dir)
    pol = train.run(
        smoke(**{"train.max_steps": 6, "train.parts": "policy", "train.gaze_from": g_dir}), p_dir
    )
    joint = jax.device_get(summary["state"]["params"])
    g, p = jax.device_get(gaze["state"]["params"]), jax.device_get(pol["state"]["params"])
    assert _same(g["gaze"], joint["gaze"]) and _same(p["policy"], joint["policy"])
    assert _same(p["gaze"], g["gaze"])  # frozen
    data = open_train_data(cfg)
    fresh = train.init_state(cfg, data, train.make_optimizer(cfg, 6))["params"]
    assert _same(g["policy"], fresh["policy"]) and not _same(g["gaze"], fresh["gaze"])
    assert "gaze_nll" in gaze["train"] and "policy" not in gaze["train"]
    assert "policy" in pol["train"] and "gaze_nll" not in pol["train"]
    # the gaze network must have been trained, on the same demonstrations
    for src, other, msg in (
        (p_dir, {}, "did not train its gaze"),
        (g_dir, {"dataset.synthetic.num_episodes": 7}, "other demonstrations"),
    ):
        with pytest.raises(train.TrainConfigError, match=msg):
            train.run(
                smoke(
                    **{
                        "train.max_steps": 2,
                        "train.parts": "policy",
                        "train.gaze_from": src,
                        **other,
                    }
                ),
                str(tmp_path / "refused"),
            )


@pytest.fixture(scope="module")
def straight_8(tmp_path_factory):
    """An uninterrupted 8-step run (two epochs) of the smoke config: the reference for resumes."""
    s = train.run(smoke(**{"train.max_steps": 8}), str(tmp_path_factory.mktemp("straight_8")))
    return dict(s, state=jax.device_get(s["state"]))


@pytest.mark.slow
def test_same_seed_same_run_and_resume_continues(first_run, straight_8, tmp_path):
    cfg, wd, summary = first_run
    again = train.run(smoke(**{"train.max_steps": 6}), str(tmp_path / "b"))
    assert _same(
        jax.device_get(again["state"]["params"]), jax.device_get(summary["state"]["params"])
    )
    # Resume the first run for two more steps == an uninterrupted 8-step run.
    resumed = train.run(smoke(**{"train.max_steps": 8}), wd)
    assert resumed["step"] == straight_8["step"] == 8
    assert _same(jax.device_get(resumed["state"]), straight_8["state"])


@pytest.mark.slow
def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path):
    cfg = smoke(**{"train.max_steps": 12, "train.checkpoint_every": 2, "train.log_every": 1})
    data = open_train_data(cfg)
    calls = {"n": 0}

    def poisoned(rows, gather=data.train.gather):
        calls["n"] += 1
        b = gather(rows)
        if calls["n"] > 5:  # batches from the 6th on carry a NaN action
            b["action"] = b["action"].copy()
            b["action"][0, 0] = np.nan
        return b

    bad = dataclasses.replace(data, train=Split(data.train.num_steps, poisoned))
    with pytest.raises(
        train.TrainingDiverged, match=r"loss became nan at step 6; last good checkpoint: step 4"
    ):
        train.run(cfg, str(tmp_path), data=bad)
    state, _ = train.restore_checkpoint(str(tmp_path), which="latest")
    assert int(state["step"]) == 4
    assert all(np.all(np.isfinite(x)) for x in _leaves(state["params"]))


def _truncate_arrays(step_dir: str) -> None:
    """Damage a checkpoint step as a full disk would: every array data file cut to 10 bytes."""
    for r, _, fs in os.walk(os.path.join(step_dir, "state")):
        for f in fs:
            if os.path.basename(r) == "d":
                with open(os.path.join(r, f), "r+b") as fh:
                    fh.truncate(10)


@pytest.mark.slow
def test_damaged_latest_checkpoint_is_one_line_and_deleting_it_resumes(tmp_path):
    wd = str(tmp_path / "run")
    train.run(smoke(**{"train.max_steps": 2, "train.checkpoint_every": 1}), wd)
    latest = os.path.join(wd, "checkpoints", "latest")
    assert _steps(latest) == [1, 2]
    _truncate_arrays(os.path.join(latest, "2"))
    with pytest.raises(train.CheckpointError) as e:
        train.run(smoke(**{"train.max_steps": 3}), wd)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(
        f"checkpoint step 2 in {latest} is incomplete or corrupt: delete it to resume from step 1 ("
    )
    with pytest.raises(
        train.CheckpointError,
        match="step 2 .* incomplete or corrupt: delete it or pass --which best",
    ):
        train.restore_checkpoint(wd, which="latest")
    shutil.rmtree(os.path.join(latest, "2"))
    assert train.run(smoke(**{"train.max_steps": 3}), wd)["step"] == 3


# ----------------------------------------------------------------------------- SIGKILL, SIGINT


def _steps(d):
    return sorted(int(n) for n in os.listdir(d) if n.isdigit()) if os.path.isdir(d) else []


def _scalars(tb_dir: str, tag: str) -> dict:
    """{step: value} of ``tag`` as TensorBoard shows it: the events files in name (= time) order,
    a restart marker (SessionLog.START at step S) hiding what earlier files logged at steps >= S,
    a torn last record (kill -9 mid-write) ignored. A step shown twice fails."""
    shown: dict = {}
    for name in sorted(os.listdir(tb_dir)):
        data = open(os.path.join(tb_dir, name), "rb").read()
        pos = 0
        while pos + 12 <= len(data):  # TFRecord: u64 length, u32 crc, payload, u32 crc
            (n,) = struct.unpack("<Q", data[pos : pos + 8])
            if pos + 16 + n > len(data):
                break
            ev = Event.FromString(data[pos + 12 : pos + 12 + n])
            pos += 16 + n
            if ev.HasField("session_log") and ev.session_log.status == SessionLog.START:
                shown = {s: v for s, v in shown.items() if s < ev.step}
            for v in ev.summary.value:
                if v.tag == tag:
                    assert ev.step not in shown, (tag, ev.step)
                    shown[ev.step] = v.simple_value
    return shown


@pytest.mark.slow
def test_sigkill_mid_epoch_resumes_from_last_checkpoint(tmp_path):
    wd = str(tmp_path / "killed")
    latest = os.path.join(wd, "checkpoints", "latest")
    base = [
        sys.executable,
        "-m",
        "experiments.train",
        "--config",
        SMOKE,
        "--workdir",
        wd,
        "--config.train.checkpoint_every=2",
        "--config.train.progress=false",
        "--config.train.num_epochs=1000",
    ]
    p = subprocess.Popen(
        base, cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    try:
        deadline = time.time() + 150
        # 4 steps per epoch: a checkpoint at step 4k+2 is a mid-epoch one.
        while not any(s % 4 == 2 and s > 4 for s in _steps(latest)):
            assert p.poll() is None, p.stderr.read().decode()[-2000:]
            assert time.time() < deadline, "no mid-epoch checkpoint within 150 s"
            time.sleep(0.05)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGKILL)
            p.wait()
        p.stderr.close()
    assert p.returncode == -signal.SIGKILL
    last = _steps(latest)[-1]
    target = last + 3
    r = subprocess.run(
        base + [f"--config.train.max_steps={target}"],
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"resumed from checkpoint at step {last}" in r.stderr
    assert f"done: step {target}" in r.stdout
    assert _steps(latest)[-1] == target
    resumed, _ = train.restore_checkpoint(wd, which="latest")
    assert int(resumed["step"]) == target
    # TensorBoard: every scalar up to the last checkpoint survived the kill (flushed before each
    # checkpoint), the resumed run logged the rest, none twice. Logged every 2 steps, at each
    # epoch end (4 steps) and at the final step; validated at each epoch end.
    tb = os.path.join(wd, "tb")
    assert sorted(_scalars(tb, "train/loss")) == sorted(set(range(2, target + 1, 2)) | {target})
    assert sorted(_scalars(tb, "val/loss")) == list(range(4, target + 1, 4))
    # (That a resumed run equals an uninterrupted one bit for bit is checked in-process in
    # test_same_seed_same_run_and_resume_continues and across processes after SIGINT below.)


def _catches(pid: int, signum: int) -> bool:
    """Whether process ``pid`` has a handler for ``signum`` (Linux: SigCgt in /proc/PID/status)."""
    with open(f"/proc/{pid}/status") as f:
        caught = next(int(ln.split()[1], 16) for ln in f if ln.startswith("SigCgt:"))
    return bool(caught >> (signum - 1) & 1)


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads /proc/PID/status")
@pytest.mark.slow
def test_sigint_checkpoints_the_step_and_the_same_command_resumes(tmp_path, straight_8):
    """Ctrl-C: the current step finishes and is checkpointed, one line says where, exit 130;
    rerunning the same command ends where an uninterrupted run ends, with the same losses."""
    wd = str(tmp_path / "run")
    cmd = [
        sys.executable,
        "-m",
        "experiments.train",
        "--config",
        SMOKE,
        "--workdir",
        wd,
        "--config.train.progress=false",
        "--config.train.max_steps=8",
    ]
    p = subprocess.Popen(
        cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        deadline = time.time() + 120
        while not _catches(p.pid, signal.SIGTERM):  # train.StopSignals installed: the loop starts
            assert p.poll() is None and time.time() < deadline, (
                p.stderr.read()[-2000:] if p.poll() is not None else "slow"
            )
            time.sleep(0.02)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, err[-2000:]
    last = err.strip().splitlines()[-1]
    step = _steps(os.path.join(wd, "checkpoints", "latest"))[-1]
    assert 1 <= step < 8 and "done" not in out
    assert (
        last
        == f"interrupted at step {step}; latest checkpoint {step}; rerun the same command to resume"
    )
    r = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"resumed from checkpoint at step {step}" in r.stderr and "done: step 8" in r.stdout
    state, _ = train.restore_checkpoint(wd, which="latest")
    assert _same(state, straight_8["state"])  # params, optimiser state, rng: bit for bit
    # TensorBoard: the interrupted run's scalars up to its checkpoint, then the resumed run's; a
    # logged value is the mean since the previous log, so they equal the uninterrupted run's from
    # the resumed run's second log on (its first averages fewer steps).
    losses = _scalars(os.path.join(wd, "tb"), "train/loss")
    want = {h["step"]: h["loss"] for h in straight_8["history"]}
    assert sorted(losses) == sorted(set(want) | {step})
    same = [k for k in sorted(want) if k > min(k for k in want if k > step)]
    np.testing.assert_allclose([losses[k] for k in same], [want[k] for k in same], rtol=1e-6)
    val = _scalars(os.path.join(wd, "tb"), "val/loss")  # a whole validation pass: no window
    assert sorted(val) == [4, 8]
    np.testing.assert_allclose(val[8], straight_8["val"]["loss"], rtol=1e-6)


@pytest.mark.slow
def test_sigterm_in_process_raises_after_a_checkpoint_and_restores_handlers(tmp_path):
    """Library use: SIGTERM during run() -> TrainingInterrupted after the step's checkpoint; the
    caller's handlers are back afterwards."""
    cfg = smoke(**{"train.max_steps": 8, "train.data_on_device": "no"})
    data = open_train_data(cfg)
    calls = {"n": 0}

    def signalling(rows, gather=data.train.gather):
        calls["n"] += 1
        if calls["n"] == 2:  # while the loader prepares the second batch
            os.kill(os.getpid(), signal.SIGTERM)
        return gather(rows)

    mine = lambda signum, frame: None  # noqa: E731
    old = signal.signal(signal.SIGTERM, mine)
    try:
        with pytest.raises(train.TrainingInterrupted) as e:
            train.run(
                cfg,
                str(tmp_path),
                data=dataclasses.replace(data, train=Split(data.train.num_steps, signalling)),
            )
        assert signal.getsignal(signal.SIGTERM) is mine
    finally:
        signal.signal(signal.SIGTERM, old)
    assert (
        e.value.signum == signal.SIGTERM
        and 1 <= e.value.step < 8
        and e.value.checkpoint == e.value.step
    )
    assert _steps(os.path.join(str(tmp_path), "checkpoints", "latest"))[-1] == e.value.step


# ----------------------------------------------------------------------------- config errors


def test_config_typo_gives_one_line_error_listing_keys():
    with pytest.raises(ConfigError) as e:
        parse_command_line(["--config", SMOKE, "--config.optim.lrr=3e-4"])
    msg = str(e.value)
    assert "\n" not in msg and "optim.lrr" in msg and "lr" in msg and "warmup_steps" in msg
    with pytest.raises(
        ConfigError, match="valid keys: dataset, gaze, loss, model, optim, seed, task, train"
    ):
        parse_command_line(["--config", SMOKE, "--config.optimm.lr=1"])
    with pytest.raises(ConfigError, match="bad value 'fast' for optim.lr"):
        parse_command_line(["--config", SMOKE, "--config.optim.lr=fast"])
    cfg, extra = parse_command_line(
        [
            "--config",
            SMOKE,
            "--config.optim.lr=3e-4",
            "--config.model.conv_channels=(4,8)",
            "--workdir",
            "/x",
        ]
    )
    assert cfg.optim.lr == 3e-4 and cfg.model.conv_channels == (4, 8) and extra == {"workdir": "/x"}


def test_task_config_nests_in_the_run_config_and_takes_overrides():
    """``--config.task.KEY=VALUE`` reaches the task the run's closed loop is built with; a typo
    under task is the usual one-line error; KnotTying's subtask dataset sets the task's range."""
    cfg, _ = parse_command_line(["--config", SMOKE, "--config.task.episode_steps=100"])
    assert cfg.task.name == "pick" and cfg.task.episode_steps == 100
    tcfg = run_task_config(cfg)
    assert "name" not in tcfg and "name" in cfg.task  # a copy, without the name
    default = tasks.default_config("pick")
    default.episode_steps = 100
    assert tcfg == default
    task = run_task(cfg)
    assert task.name == "pick" and task.config.episode_steps == 100
    with pytest.raises(ConfigError) as e:
        parse_command_line(["--config", SMOKE, "--config.task.episode_step=100"])
    msg = str(e.value)
    assert "\n" not in msg and "unknown config key 'task.episode_step'" in msg
    assert "valid keys in task:" in msg and "episode_steps" in msg
    with pytest.raises(ConfigError, match="bad value 'long' for task.episode_steps"):
        parse_command_line(["--config", SMOKE, "--config.task.episode_steps=long"])
    with pytest.raises(ConfigError, match="task.name is the config's task .'pick'.; for another"):
        parse_command_line(["--config", SMOKE, "--config.task.name=box_push"])
    assert parse_command_line(["--config", SMOKE, "--config.task.name=pick"])[0].task.name == "pick"
    knot = load_config(os.path.join(ROOT, "experiments", "configs", "knot_tying.py:pull_out,smoke"))
    assert knot.task.init_subtask == "pick_up"  # the run's subtask applies where the task is built
    k = run_task_config(knot)
    assert (k.init_subtask, k.last_subtask) == ("pull_out", "pull_out")
    assert run_task_config(knot, subtask=False).init_subtask == "pick_up"


def test_task_config_files_set_the_papers_values_and_refuse_a_bad_arg_in_one_line():
    """experiments/configs/<task>.py is the one source of a task's run config: the paper's MLP
    width per task (200; KnotTying 400), the dataset name, a KnotTying run's subtask, the model and
    the scale its arg chose (applied last); a bad arg is a one-line ConfigError."""
    widths = {"pick": 200, "box_push": 200, "change_hands": 200}
    for name, width in widths.items():
        c = task_config(name)
        assert (c.task.name, c.dataset.name, c.model.mlp_hidden) == (name, name, width)
        assert c.model.name == "transformer" and c.dataset.image_size == 256
    knot = task_config("knot_tying", "grasp,baseline")
    assert knot.model.mlp_hidden == 400 and knot.model.name == "baseline"
    assert (knot.dataset.name, knot.dataset.subtask) == ("knot_tying/grasp", "grasp")
    full = task_config("knot_tying", "full")
    assert full.dataset.name == "knot_tying/full" and full.dataset.subtask is None
    cpu = task_config("pick", "cpu,baseline_gap")
    assert cpu.dataset.image_size == 64 and cpu.model.name == "baseline_gap"
    bad = {
        "knot_tying": "needs exactly one dataset, e.g. knot_tying.py:pick_up",
        "knot_tying:grasp,full": "needs exactly one dataset",
        "pick:smoke,cpu": "pick one scale: smoke or cpu",
        "pick:baseline,transformer": "pick one model, got baseline, transformer",
        "pick:tiny": "unknown config argument 'tiny'; valid: smoke, cpu, transformer",
    }
    for spec, msg in bad.items():
        name, _, arg = spec.partition(":")
        with pytest.raises(ConfigError, match=msg) as e:
            task_config(name, arg)
        assert "\n" not in str(e.value)


def test_a_config_saved_with_the_task_as_a_string_upgrades_and_compares_equal():
    """Checkpoints written before the task config nested hold ``"task": "pick"``: read, they are
    the task's default config plus its name, and an unchanged config resumes with no change."""
    now = json.loads(smoke().to_json_best_effort())
    old = dict(now, task="pick")
    assert upgrade_config(old)["task"] == now["task"] and upgrade_config(now) is now
    assert train.config_changes(old, now) == []
    cfg = train.config_from_meta({"config": old})
    assert cfg == train.config_from_meta({"config": now}) and cfg.task.name == "pick"
    assert run_task_config(cfg) == tasks.default_config("pick")
    now["task"]["episode_steps"] = 60  # a task field the old run did not have is a change
    assert train.config_changes(old, now) == ["task.episode_steps (110 -> 60)"]


@pytest.mark.slow
def test_a_run_saved_with_the_task_as_a_string_resumes_and_evaluates(tmp_path):
    """A run directory of the older layout (checkpoint meta and config.json with ``"task":
    "pick"``) resumes with the same config and loads for evaluation as before."""
    from dail_jax.evaluation import inputs

    wd = str(tmp_path / "run")
    train.run(smoke(**{"train.max_steps": 2}), wd)
    rewritten = 0
    for root, _, files in os.walk(os.path.join(wd, "checkpoints")):
        if os.path.basename(root) == "meta" and "metadata" in files:
            path = os.path.join(root, "metadata")
            meta = json.load(open(path))
            meta["config"]["task"] = "pick"
            json.dump(meta, open(path, "w"))
            rewritten += 1
    doc = json.load(open(os.path.join(wd, "config.json")))
    json.dump(dict(doc, task="pick"), open(os.path.join(wd, "config.json"), "w"))
    assert rewritten >= 1
    _, meta = train.restore_checkpoint(wd, which="latest")
    assert meta["config"]["task"] == "pick"
    ck = inputs.load_checkpoint(wd, "pick", which="latest")
    assert ck["config"].task.name == "pick"
    assert run_task_config(ck["config"]) == tasks.default_config("pick")
    s = train.run(smoke(**{"train.max_steps": 4}), wd)  # not refused as a changed config
    assert s["step"] == 4 and not os.path.exists(os.path.join(wd, "config_changes.jsonl"))


def test_cli_typo_exit_code_and_single_line():
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "experiments.train",
            "--config",
            SMOKE,
            "--config.train.num_epoch=3",
            "--workdir",
            "/tmp/unused",
        ],
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown config key 'train.num_epoch'" in lines[0]
    assert "num_epochs" in lines[0]


# ----------------------------------------------------------------------------- sharding


def _three_steps(ndev: int, per_device: int) -> dict:
    """3 train steps + a validation pass of the smoke config on the first ``ndev`` devices."""
    cfg = smoke(**{"train.batch_size_per_device": per_device})
    data = open_train_data(cfg)
    par = train.Parallel.over(jax.devices()[:ndev])
    tx = train.make_optimizer(cfg, 8)
    ts, es = train.compile_steps(cfg, tx, par, 8)
    st = par.put_replicated(train.init_state(cfg, data, tx))
    gbs = per_device * ndev
    it = train._train_batches(data, 0, 0, data.train.num_steps // gbs, gbs, gbs, 0)
    losses = []
    for _ in range(3):
        b = par.put_batch(next(it))
        assert len(b["image"].sharding.device_set) == ndev
        assert b["image"].addressable_shards[0].data.shape[0] == per_device
        st, m = ts(st, b)
        losses.append(float(m["loss"]))
    ev = train.evaluate(es, st["params"], st["norm"], data, par, per_device)
    leaves = [np.asarray(x, np.float64) for x in jax.tree_util.tree_leaves(st["params"])]
    return {
        "losses": losses,
        "val": ev["loss"],
        "param_sum": float(sum(np.abs(x).sum() for x in leaves)),
    }


_MULTI = textwrap.dedent("""
    import json, sys, jax
    assert jax.device_count() == 4, jax.devices()
    sys.path[:0] = ["tests", "tests/training"]  # as pytest does: _helpers and the test by name
    from test_train import _three_steps
    print("RESULT " + json.dumps(_three_steps(4, 2)))
""")


@pytest.mark.slow
def test_data_parallel_over_4_devices_matches_single_device():
    # 4 forced CPU devices x 2 per device (subprocess) vs 1 device x 8 (here): same global batch.
    r = subprocess.run(
        [sys.executable, "-c", _MULTI],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
        env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=4"),
    )
    assert r.returncode == 0, r.stderr[-3000:]
    four = json.loads([ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")][0][7:])
    one = _three_steps(1, 8)
    np.testing.assert_allclose(four["losses"], one["losses"], rtol=2e-5)
    np.testing.assert_allclose(four["val"], one["val"], rtol=2e-5)
    np.testing.assert_allclose(four["param_sum"], one["param_sum"], rtol=1e-5)
    assert one["losses"][0] != one["losses"][-1]  # it trained


# ----------------------------------------------------------------------------- real dataset files


@pytest.mark.slow
def test_trains_from_dail_jax_data_hdf5(tmp_path, monkeypatch):
    from dail_jax.data import DatasetMeta, Episode, write_dataset
    from dail_jax.training.data import synthetic_episode

    rng = np.random.default_rng(0)
    eps = []
    for i in range(4):
        e = synthetic_episode(rng, 12, 64)
        T = len(e["state"])
        eps.append(
            Episode(
                images=e["image"],
                state=e["state"],
                gaze=e["gaze"],
                action=e["action"],
                gripper_close=e["gripper_close"].astype(np.uint8),
                subtask=np.zeros(T, np.int8),
                success=np.ones(1, bool),
                seed=i,
                initial_qpos=np.zeros(3),
                initial_qvel=np.zeros(3),
            )
        )
    path = str(tmp_path / "pick.h5")
    write_dataset(path, DatasetMeta(task="pick", subtask_names=("pick",), image_size=(64, 64)), eps)
    monkeypatch.chdir(
        tmp_path
    )  # a relative dataset.path is stored absolute (config.json, checkpoints)
    cfg = smoke(**{"dataset.path": "pick.h5", "train.max_steps": 4})
    data = open_train_data(cfg)
    assert (data.train.num_steps, data.val.num_steps) == (36, 12)  # 3 + 1 episodes of 12 steps
    b = data.train.gather(np.array([0, 5, 13]))
    assert b["image"].dtype == np.uint8 and b["image"].shape == (3, 64, 64, 3)
    assert b["gripper_close"].dtype == np.float32 and b["state"].shape == (3, 22)
    summary = train.run(cfg, str(tmp_path / "run"), data=data)
    assert summary["step"] == 4 and np.isfinite(summary["val"]["loss"])
    _, meta = train.restore_checkpoint(str(tmp_path / "run"), which="best")
    assert meta["dataset"] == {"name": "pick", "hash": data.hash}
    assert meta["config"]["dataset"]["path"] == path
    assert json.load(open(tmp_path / "run" / "config.json"))["dataset"]["path"] == path
    # A wrong image size is a one-line config error, not a crash deep in jit.
    with pytest.raises(ConfigError, match="dataset.image_size"):
        open_train_data(smoke(**{"dataset.path": path, "dataset.image_size": 128}))


# ----------------------------------------------------------------------------- data on the device


@pytest.mark.slow
def test_device_resident_data_and_gradient_accumulation_match_the_host_loader(tmp_path):
    """train.data_on_device=yes gathers the same rows inside the step as the host loader does
    (same params); 2 accumulated batches of 4 take the step one batch of 8 takes."""

    def params_after(name, **kw):
        cfg = smoke(**{"train.max_steps": 4, "train.batch_size_per_device": 8, **kw})  # one epoch
        s = train.run(cfg, str(tmp_path / name))
        return s, [
            np.asarray(x, np.float64) for x in jax.tree_util.tree_leaves(s["state"]["params"])
        ]

    host, p_host = params_after("host", **{"train.data_on_device": "no"})
    dev, p_dev = params_after("dev", **{"train.data_on_device": "yes"})
    acc, p_acc = params_after(
        "acc",
        **{
            "train.data_on_device": "yes",
            "train.batch_size_per_device": 4,
            "train.grad_accum_steps": 2,
        },
    )
    for a, b in zip(p_host, p_dev):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(host["val"]["loss"], dev["val"]["loss"], rtol=1e-6)
    for a, b in zip(p_host, p_acc):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    init = train.init_state(smoke(), open_train_data(smoke()), train.make_optimizer(smoke(), 3))[
        "params"
    ]
    moved = [
        float(np.abs(np.asarray(a) - b).max())
        for a, b in zip(jax.tree_util.tree_leaves(init), p_host)
    ]
    assert max(moved) > 1e-4  # it trained
    _, meta = train.restore_checkpoint(str(tmp_path / "acc"), which="latest")
    assert meta["global_batch"] == 8 and meta["grad_accum_steps"] == 2
    with pytest.raises(ValueError, match="data_on_device"):
        train.run(smoke(**{"train.data_on_device": "maybe"}), str(tmp_path / "bad"))


@pytest.mark.slow
def test_max_seconds_stops_with_a_checkpoint_and_resumes(tmp_path):
    wd = str(tmp_path / "run")
    s = train.run(smoke(**{"train.max_steps": 40, "train.max_seconds": 1e-3}), wd)
    assert s["step"] == 1 < s["total_steps"]  # the time was up after the first step
    _, meta = train.restore_checkpoint(wd, which="latest")
    assert meta["step"] == 1
    assert train.run(smoke(**{"train.max_steps": 3}), wd)["step"] == 3  # continues from step 1


def test_device_data_is_copied_once_per_train_data_and_freed_with_it():
    par = train.Parallel.over(None)
    data = open_train_data(smoke())
    first = train.device_data(data, par)
    assert train.device_data(data, par)[0] is first[0]  # the next run on the same data: no copy
    other = open_train_data(smoke())
    assert train.device_data(other, par)[0] is not first[0]
    del other  # the TrainData's end frees the copy
    assert train._ON_DEVICE == {}


@pytest.mark.slow
def test_val_every_validates_and_checkpoints_at_its_steps_not_at_epoch_ends(tmp_path):
    wd = str(tmp_path / "run")
    # smoke: 4 steps per epoch; validation (and its checkpoints) every 3 steps and at the last
    over = {"train.max_steps": 7, "train.val_every": 3, "train.checkpoint_every": 100}
    train.run(smoke(**over, **{"train.keep_latest": 10}), wd)
    assert sorted(_scalars(os.path.join(wd, "tb"), "val/loss")) == [3, 6, 7]
    assert _steps(os.path.join(wd, "checkpoints", "latest")) == [3, 6, 7]
    _, meta = train.restore_checkpoint(wd, which="latest")
    assert meta["epoch"] == 1 and np.isfinite(meta["val"]["loss"])  # step 7 is in epoch 1
    with pytest.raises(ValueError, match="val_every"):
        train.run(smoke(**{"train.val_every": -1}), str(tmp_path / "bad"))


@pytest.mark.slow
def test_resume_refuses_a_changed_config_before_restoring(tmp_path):
    """A different optim.lr on resume: one line naming it, checked before the restore; with
    train.allow_config_change it continues and is recorded; config.json is never rewritten."""
    wd = str(tmp_path / "run")
    train.run(smoke(**{"train.max_steps": 2}), wd)
    before = open(os.path.join(wd, "config.json")).read()
    with pytest.raises(ValueError, match=r"optim\.lr") as e:
        train.run(smoke(**{"train.max_steps": 4, "optim.lr": 0.5}), wd)
    assert "\n" not in str(e.value) and "allow_config_change" in str(e.value)
    with pytest.raises(ValueError, match=r"model\.d_model"):  # readable, not orbax's tree mismatch
        train.run(smoke(**{"train.max_steps": 4, "model.d_model": 32}), wd)
    s = train.run(
        smoke(**{"train.max_steps": 4, "optim.lr": 0.5, "train.allow_config_change": True}), wd
    )
    assert s["step"] == 4
    assert open(os.path.join(wd, "config.json")).read() == before
    rec = [json.loads(x) for x in open(os.path.join(wd, "config_changes.jsonl"))]
    assert rec[0]["step"] == 2 and "optim.lr" in rec[0]["changes"][0]


def test_config_changes_reads_fields_a_checkpoint_predates_as_their_old_value():
    """A checkpoint saved before the baselines had a dropout field ran without dropout: resuming
    it with the default (0) is no change, with dropout on it is one."""
    now = {"model": {"dropout": 0.1, "baseline_dropout": 0.0, "baseline_gap_dropout": 0.0}}
    saved = {"model": {"dropout": 0.1}}
    assert train.config_changes(saved, now) == []
    now["model"]["baseline_dropout"] = 0.2
    assert train.config_changes(saved, now) == ["model.baseline_dropout (0.0 -> 0.2)"]
