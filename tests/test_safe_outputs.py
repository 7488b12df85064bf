"""Outputs never replace what the tool did not write; one-line errors, checked before the work.

Every CLI that writes applies dail_jax.io's rule: an existing path is written over only when it is
a previous output of the same tool (its marker), empty, or with --force; otherwise one line and
exit 2, before anything is compiled, and the path is left byte-identical. Written files get
ordinary permissions (the umask's), not mkstemp's 0600 / mkdtemp's 0700.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import hashlib
import io as std_io  # dail_jax.io is `io` here
import json
import os
import runpy
import shutil
import stat
import subprocess
import sys
import warnings

import numpy as np
import pytest

from dail_jax import io, runtime
from dail_jax.training import loop as train
from dail_jax.data import DatasetMeta, Episode
from dail_jax.data.hdf5 import DatasetWriter, is_dataset_file, open_dataset, write_dataset

from _helpers import ROOT, SMOKE, cpu_env, smoke


# ----------------------------------------------------------------------------- helpers


def tree(path) -> dict:
    """relative path -> (mode, sha256) of every file and directory under (and including) ``path``."""
    path = str(path)
    if os.path.isfile(path):
        return {".": (os.stat(path).st_mode, hashlib.sha256(open(path, "rb").read()).hexdigest())}
    out = {}
    for r, ds, fs in os.walk(path):
        out[os.path.relpath(r, path)] = (os.stat(r).st_mode, None)
        for f in fs:
            p = os.path.join(r, f)
            out[os.path.relpath(p, path)] = (
                os.stat(p).st_mode,
                hashlib.sha256(open(p, "rb").read()).hexdigest(),
            )
    return out


@pytest.fixture
def user_files(tmp_path):
    """An unrelated non-empty directory and an existing non-output file, as a user might have."""
    d = tmp_path / "notes"
    (d / "sub").mkdir(parents=True)
    (d / "todo.md").write_text("buy milk\n")
    (d / "sub" / "data.bin").write_bytes(bytes(range(256)))
    f = tmp_path / "notes.txt"
    f.write_text("my notes\n")
    return str(d), str(f)


def one_error_line(capsys, *must) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    for m in must:
        assert m in err[0], (m, err[0])
    assert "Traceback" not in err[0]
    return err[0]


def refused(capsys, main, argv, target, *must):
    """``main(argv)`` exits 2 with one line and leaves ``target`` byte-identical (no temp left)."""
    before = tree(target)
    siblings = sorted(os.listdir(os.path.dirname(target)))
    assert main(argv) == 2
    line = one_error_line(capsys, *must)
    assert tree(target) == before
    assert sorted(os.listdir(os.path.dirname(target))) == siblings
    return line


NAMES = ("apple", "orange")
META = DatasetMeta(task="pick", subtask_names=NAMES, image_size=(8, 8), seed=0, config={})


def episode(seed=0, T=3):
    rng = np.random.default_rng(seed)
    return Episode(
        images=rng.integers(0, 256, (T, 8, 8, 3), dtype=np.uint8),
        state=rng.normal(size=(T, 22)),
        gaze=rng.uniform(size=(T, 2)),
        action=rng.normal(size=(T, 14)),
        gripper_close=np.zeros((T, 2), np.uint8),
        subtask=np.zeros(T, np.int8),
        success=np.ones(2, bool),
        seed=seed,
        initial_qpos=np.zeros(23),
        initial_qvel=np.zeros(21),
    )


# ----------------------------------------------------------------------------- the rule (dail_jax.io)


def test_check_output_rule(tmp_path, user_files):
    d, f = user_files
    own = io.has_files("results.json")
    assert io.check_output(str(tmp_path / "new" / "deeper"), own=own) == str(
        tmp_path / "new" / "deeper"
    )
    assert not (tmp_path / "new").exists()  # the check creates nothing
    (tmp_path / "empty").mkdir()
    io.check_output(str(tmp_path / "empty"), own=own)  # nothing to lose
    for path, what in ((d, "existing directory"), (f, "existing file")):
        with pytest.raises(io.OutputError, match=what) as e:
            io.check_output(path, own=own, tool="experiments.x")
        assert (
            "\n" not in str(e.value)
            and "--force" in str(e.value)
            and "experiments.x" in str(e.value)
        )
        io.check_output(path, own=own, force=True)
    prev = tmp_path / "prev"
    prev.mkdir()
    (prev / "results.json").write_text("{}")
    io.check_output(str(prev), own=own)
    with pytest.raises(
        io.OutputError, match="is a directory"
    ):  # never a directory replaced by a file
        io.check_output(d, own=own, kind="file", force=True)
    with pytest.raises(io.OutputError, match="not a directory"):
        io.check_output(os.path.join(f, "x"), own=own)
    with pytest.raises(io.OutputError, match="choose another --out"):
        io.check_output(d, own=own, hint="choose another --out")


def test_commit_replaces_whole_and_leaves_no_temp(tmp_path):
    out = tmp_path / "res"
    with io.AtomicDir(str(out)) as t:
        open(t.path("a/old.txt"), "w").write("old")
    with io.AtomicDir(str(out)) as t:
        open(t.path("new.txt"), "w").write("new")
    assert sorted(os.listdir(out)) == ["new.txt"] and os.listdir(tmp_path) == ["res"]
    with pytest.raises(RuntimeError):
        with io.AtomicDir(str(out)) as t:
            open(t.path("half.txt"), "w").write("x")
            raise RuntimeError("killed")
    assert sorted(os.listdir(out)) == ["new.txt"] and os.listdir(tmp_path) == ["res"]
    f = tmp_path / "x.json"
    io.write_text(str(f), "1")
    io.write_text(str(f), "2")
    assert f.read_text() == "2" and sorted(os.listdir(tmp_path)) == ["res", "x.json"]


@pytest.mark.parametrize("mask", [0o022, 0o077])
def test_written_files_follow_the_umask(tmp_path, mask):
    old = os.umask(mask)
    try:
        with io.AtomicDir(str(tmp_path / "d")) as t:
            open(t.path("sub/r.json"), "w").write("{}")
        with io.atomic_file(str(tmp_path / "f.json")) as tmp:
            open(tmp, "w").write("{}")
        h5 = write_dataset(str(tmp_path / "demo.h5"), META, [episode()], timestamp=False)
    finally:
        os.umask(old)
    readable = stat.S_IRGRP | stat.S_IROTH
    for p, is_dir in (
        (tmp_path / "d", True),
        (tmp_path / "d" / "sub" / "r.json", False),
        (tmp_path / "f.json", False),
        (h5, False),
    ):
        mode = stat.S_IMODE(os.stat(p).st_mode)
        assert mode == (0o777 if is_dir else 0o666) & ~mask, (p, oct(mode))
        if mask == 0o022:
            assert mode & readable == readable, (p, oct(mode))  # a colleague can read it


def test_dataset_writer_replaces_only_datasets(tmp_path, user_files):
    _, f = user_files
    p = str(tmp_path / "demo.h5")
    write_dataset(p, META, [episode(0)], timestamp=False)
    write_dataset(
        p, META, [episode(1), episode(2)], timestamp=False
    )  # a previous dataset: replaced
    with open_dataset(p) as ds:
        assert ds.num_episodes == 2
    assert is_dataset_file(p) and not is_dataset_file(f)
    before = tree(f)
    with pytest.raises(io.OutputError, match="did not write"):
        DatasetWriter(f, META)
    assert tree(f) == before and sorted(os.listdir(tmp_path)) == ["demo.h5", "notes", "notes.txt"]
    write_dataset(f, META, [episode(0)], overwrite=True)  # forced
    assert is_dataset_file(f)


# ----------------------------------------------------------------------------- every CLI refuses


def test_evaluate_and_attention_refuse_user_paths(capsys, user_files):
    from dail_jax.analysis import collect as aa
    from dail_jax.evaluation import run

    d, f = user_files
    base = [
        "--task",
        "pick",
        "--policy",
        "zero",
        "--initial-positions",
        "random",
        "--num-episodes",
        "1",
    ]
    for target in (d, f):
        refused(
            capsys,
            run.main,
            base + ["--out", target],
            target,
            "experiments.evaluate did not write",
            "--force",
        )
        refused(
            capsys,
            aa.main,
            ["--checkpoint", os.path.join(d, "nope"), "--task", "pick", "--out", target],
            target,
            "experiments.attention did not write",
        )


def test_steps_and_sizes_checked_before_the_work(capsys, tmp_path):
    from dail_jax.analysis import collect as aa
    from dail_jax.evaluation import diagnose, run

    out = str(tmp_path / "o")
    base = [
        "--task",
        "pick",
        "--policy",
        "zero",
        "--initial-positions",
        "random",
        "--num-episodes",
        "1",
        "--out",
        out,
    ]
    assert run.main(base + ["--steps", "0"]) == 2  # was: silently the task's default
    one_error_line(capsys, "--steps must be >= 1, got 0")
    assert run.main(base + ["--video-size", "0"]) == 2
    one_error_line(capsys, "--video-size")
    assert aa.main(["--checkpoint", "x", "--task", "pick", "--steps", "-1", "--out", out]) == 2
    one_error_line(capsys, "--steps must be >= 1")
    assert diagnose.main(["replay", "--dataset", "x.h5", "--steps", "0"]) == 2
    one_error_line(capsys, "--steps must be >= 1")
    assert not os.path.exists(out) and os.listdir(tmp_path) == []


def test_evaluator_refuses_steps_below_one():
    """Library use: steps=0 is an error, not the task's default; None is the default."""
    from dail_jax import tasks
    from dail_jax.evaluation.core import EvalError, Evaluator

    task = tasks.get_task("pick")
    for bad in (0, -3):
        with pytest.raises(EvalError, match=f"steps must be >= 1, got {bad}"):
            Evaluator(task, "zero", steps=bad)
    assert Evaluator(task, "zero", steps=None).steps == task.episode_steps
    assert Evaluator(task, "zero", steps=5).steps == 5


def test_generate_export_lerobot_diagnose_refuse_user_paths(capsys, tmp_path, user_files):
    from dail_jax.evaluation import diagnose
    from experiments import export, generate_demos, lerobot_convert

    d, f = user_files
    refused(
        capsys,
        generate_demos.main,
        ["--task", "pick", "--num", "1", "--out", f],
        f,
        "experiments.generate_demos did not write",
    )
    refused(
        capsys,
        export.main,
        ["--checkpoint", os.path.join(d, "nope"), "--out", d],
        d,
        "experiments.export did not write",
    )
    refused(
        capsys,
        export.main,
        ["--checkpoint", os.path.join(d, "nope"), "--out", f],
        f,
        "did not write",
    )
    refused(
        capsys,
        lerobot_convert.main,
        ["export", os.path.join(d, "nope.h5"), d],
        d,
        "dst",
        "did not write",
    )
    refused(capsys, lerobot_convert.main, ["import", d, f], f, "dst", "did not write")
    refused(
        capsys,
        diagnose.main,
        ["replay", "--dataset", os.path.join(d, "nope.h5"), "--json", f],
        f,
        "--json",
        "did not write",
    )


def test_generate_refuses_a_videos_dir_with_other_files(capsys, tmp_path):
    from experiments import generate_demos

    vids = tmp_path / "demo_videos"
    vids.mkdir()
    (vids / "holiday.mp4").write_bytes(b"\0" * 10)
    refused(
        capsys,
        generate_demos.main,
        ["--task", "pick", "--num", "1", "--video", "1", "--out", str(tmp_path / "demo.h5")],
        str(vids),
        "videos directory",
    )


def test_train_and_make_pretrained_refuse_user_paths(capsys, tmp_path, user_files):
    from dail_jax.training.config import main_guard
    from experiments import make_pretrained
    from experiments import train as train_cli

    d, f = user_files
    smoke = os.path.join(ROOT, "experiments", "configs", "pick.py:smoke")
    for target in (d, f):
        refused(
            capsys,
            lambda a: main_guard(train_cli.main, a),
            ["--config", smoke, "--workdir", target],
            target,
            "experiments.train did not write",
            "--workdir",
        )
    run_dir = tmp_path / "run"
    (run_dir / "checkpoints").mkdir(parents=True)
    refused(
        capsys,
        make_pretrained.main,
        ["--run", str(run_dir), "--out", d],
        d,
        "experiments.make_pretrained did not write",
        "choose another --out",
    )


@pytest.mark.parametrize(
    "override,must",
    [
        ("train.batch_size_per_device=0", "train.batch_size_per_device must be >= 1"),
        ("train.grad_accum_steps=0", "train.grad_accum_steps must be >= 1"),
        ("model.crop_size=80", "model.crop_size must be between 1 and dataset.image_size (64)"),
        ("dataset.image_size=4", "dataset.image_size must be >= 8"),
        ("train.init_from=/nope", "train.init_from must be a training --workdir"),
        ("train.init_which=first", "train.init_which must be 'best' or 'latest'"),
        ("train.parts=mdn", "train.parts must be 'all', 'gaze' or 'policy'"),
        ("train.parts=policy", "train.gaze_from must be the run or pretrained directory"),
        ("train.gaze_from=/tmp", "train.gaze_from must be '' unless train.parts=policy"),
        (
            "train.parts=gaze,train.eval_every=10",
            "train.eval_every must be 0 with train.parts=gaze",
        ),
    ],
)
def test_train_config_checked_before_the_work(capsys, tmp_path, override, must):
    from dail_jax.training.config import main_guard
    from experiments import train as train_cli

    smoke = os.path.join(ROOT, "experiments", "configs", "pick.py:smoke")
    wd = str(tmp_path / "w")
    sets = [f"--config.{o}" for o in override.split(",")]
    assert main_guard(train_cli.main, ["--config", smoke, *sets, "--workdir", wd]) == 2
    one_error_line(capsys, must)
    assert not os.path.exists(wd)


def test_train_stores_an_absolute_dataset_path(tmp_path, monkeypatch):
    from dail_jax.training.config import load_config
    from experiments import train as train_cli

    monkeypatch.chdir(tmp_path)
    cfg = load_config(os.path.join(ROOT, "experiments", "configs", "pick.py:smoke"))
    cfg.dataset.path = "data/pick.h5"
    train_cli.check_run(cfg, "runs/t")
    assert cfg.dataset.path == str(tmp_path / "data" / "pick.h5")


# ----------------------------------------------------------------------------- previous outputs, --force

RESULTS = {
    "task": "pick",
    "policy": "zero",
    "checkpoint": None,
    "num_episodes": 1,
    "seed": 0,
    "steps": 2,
    "initial_positions": {"source": "random", "seed": 0, "distinct": 1},
    "subtasks": {s: {"success_rate": 0.0, "successes": 0, "ci95": [0.0, 0.79]} for s in NAMES},
    "all": {"success_rate": 0.0, "successes": 0, "ci95": [0.0, 0.79]},
    "metrics": {},
    "wall_time": {"compile_s": 1.0, "run_s": 0.1, "total_s": 1.1},
    "device": {"platform": "cpu", "count": 1, "kinds": ["cpu"]},
    "comparison": [],
}


@pytest.fixture
def fake_evaluation(monkeypatch):
    """experiments.evaluate's CLI path (checks, --out rule, write_outputs) without the simulation."""
    from dail_jax.evaluation import run

    calls = []

    def evaluate(task, policies, starts, seeds, **kw):
        calls.append(kw)
        model = {
            "label": "zero",
            "policy": "zero",
            "num_episodes": 1,
            "subtasks": RESULTS["subtasks"],
            "all": RESULTS["all"],
            "metrics": {},
            "failure_counts": {"timeout": 1},
            "wall_time": {"compile_s": 1.0, "run_s": 0.1, "episodes_per_minute_run": 600.0},
        }
        return (
            dict(RESULTS, models=[model], run=len(calls)),
            [{"episode": 0, "run": len(calls)}],
            {},
        )

    monkeypatch.setattr(run, "evaluate", evaluate)
    monkeypatch.setattr(
        run, "cli_starts", lambda *a: (None, None, None, RESULTS["initial_positions"])
    )
    return run, calls


def test_evaluate_overwrites_its_own_output_and_forces(
    capsys, tmp_path, user_files, fake_evaluation
):
    run, calls = fake_evaluation
    d, f = user_files
    out = str(tmp_path / "res")
    argv = [
        "--task",
        "pick",
        "--policy",
        "zero",
        "--initial-positions",
        "random",
        "--num-episodes",
        "1",
        "--no-progress",
        "--out",
        out,
    ]
    assert run.main(argv) == 0
    assert run.main(argv) == 0  # a previous evaluation: replaced
    assert json.load(open(os.path.join(out, "results.json")))["run"] == 2
    assert sorted(os.listdir(out)) == [
        "episodes.jsonl",
        "results.json",
        "success.png",
        "summary.md",
    ]
    assert stat.S_IMODE(os.stat(out).st_mode) & 0o055 == 0o055  # was 0700 (mkdtemp)
    assert len(calls) == 2
    refused(capsys, run.main, argv[:-1] + [d], d, "did not write")
    assert len(calls) == 2  # refused before the evaluation ran
    for target in (d, f):  # --force replaces a directory and a file with the results directory
        assert run.main(argv[:-1] + [target, "--force"]) == 0
        assert os.path.isfile(os.path.join(target, "results.json")) and not os.path.exists(
            os.path.join(target, "todo.md")
        )
    assert sorted(os.listdir(tmp_path)) == [
        "notes",
        "notes.txt",
        "res",
    ]  # no temp or old copies left


def test_markers_of_the_other_tools(tmp_path, user_files):
    from dail_jax.analysis import collect as aa
    from dail_jax.data import generate as demos
    from dail_jax.deploy import export
    from dail_jax.data import lerobot

    d, f = user_files
    art = tmp_path / "art"
    art.mkdir()
    (art / "metadata.json").write_text(json.dumps({"format": "dail_jax.policy"}))
    export.check_out(str(art))
    (art / "metadata.json").write_text(json.dumps({"format": "something else"}))
    with pytest.raises(io.OutputError):
        export.check_out(str(art))
    att = tmp_path / "att"
    att.mkdir()
    (att / "attention.json").write_text("{}")
    aa.check_out(str(att))
    lr = tmp_path / "lr"
    (lr / "meta").mkdir(parents=True)
    for n in ("info.json", "dail_jax.json"):
        (lr / "meta" / n).write_text("{}")
    lerobot.check_export_out(str(lr))
    h5 = write_dataset(str(tmp_path / "demo.h5"), META, [episode()], timestamp=False)
    demos.check_out(h5)
    for check in (export.check_out, aa.check_out, lerobot.check_export_out):
        with pytest.raises(io.OutputError):
            check(d)
        check(d, True)
    with pytest.raises(io.OutputError):
        demos.check_out(f)
    demos.check_out(f, force=True)


# ----------------------------------------------------------------------------- the guard


def test_guard_one_line_for_expected_errors_traceback_for_bugs(capsys, monkeypatch):
    monkeypatch.delenv(runtime.DEBUG_ENV, raising=False)

    def bad_value(argv):
        raise ValueError("--x must be >= 1\nsecond line")

    def missing(argv):
        open("/nonexistent/dir/file")

    def bug(argv):
        return None + 1

    assert runtime.guard(bad_value, []) == 2
    one_error_line(capsys, "ValueError: --x must be >= 1", "--debug")
    assert runtime.guard(missing, []) == 2
    one_error_line(capsys, "/nonexistent/dir/file: No such file or directory")
    with pytest.raises(TypeError):
        runtime.guard(bug, [])
    seen = []
    assert runtime.guard(lambda a: seen.append(a) or 0, ["--a", "--debug", "b"]) == 0
    assert seen == [["--a", "b"]]  # --debug is the guard's, not the CLI's
    assert runtime.DEBUG_ENV not in os.environ  # and it does not outlive the call
    with pytest.raises(ValueError):
        runtime.guard(bad_value, ["--debug"])
    monkeypatch.setenv(runtime.DEBUG_ENV, "1")
    with pytest.raises(ValueError):
        runtime.guard(bad_value, [])


@pytest.mark.slow
def test_subprocess_refusal_is_one_line_and_changes_nothing(tmp_path, user_files):
    d, f = user_files
    before = (tree(d), tree(f))
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "experiments.evaluate",
            "--task",
            "pick",
            "--policy",
            "zero",
            "--initial-positions",
            "random",
            "--out",
            d,
        ],
        cwd=ROOT,
        env=cpu_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "did not write" in lines[0], r.stderr
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "experiments.generate_demos",
            "--task",
            "pick",
            "--num",
            "1",
            "--out",
            f,
            "--debug",
        ],
        cwd=ROOT,
        env=cpu_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert (
        r.returncode == 1 and "Traceback" in r.stderr and "OutputError" in r.stderr
    )  # --debug: the traceback
    assert (tree(d), tree(f)) == before


# ----------------------------------------------------------------------------- bad input, in subprocesses

# Each case runs one CLI as a user would (python -m ..., its own process) on bad input, in its own
# workspace: an unrelated directory notes/ and file notes.txt, and where the case names them a
# small training run ({run}) and a copy of it with truncated array files ({corrupt}). Each must
# exit with the code shown, print exactly one line on stderr ("error: ..." holding the text
# shown) and leave every file of the workspace byte-identical, with nothing added. All fail
# before anything is compiled or simulated (a few seconds each, two at a time).
BAD_INPUT = {
    # evaluate
    "evaluate --out a user's directory": (
        2,
        "did not write",
        [
            "experiments.evaluate",
            "--task",
            "pick",
            "--policy",
            "zero",
            "--initial-positions",
            "random",
            "--out",
            "{ws}/notes",
        ],
    ),
    "evaluate --out a user's file": (
        2,
        "did not write",
        [
            "experiments.evaluate",
            "--task",
            "pick",
            "--policy",
            "zero",
            "--initial-positions",
            "random",
            "--out",
            "{ws}/notes.txt",
        ],
    ),
    "evaluate --steps 0": (
        2,
        "--steps must be >= 1, got 0",
        [
            "experiments.evaluate",
            "--task",
            "pick",
            "--policy",
            "zero",
            "--initial-positions",
            "random",
            "--steps",
            "0",
            "--out",
            "{ws}/o",
        ],
    ),
    "evaluate --num-episodes 0": (
        2,
        "--num-episodes must be >= 1",
        [
            "experiments.evaluate",
            "--task",
            "pick",
            "--policy",
            "zero",
            "--initial-positions",
            "random",
            "--num-episodes",
            "0",
            "--out",
            "{ws}/o",
        ],
    ),
    "evaluate an unknown task": (
        2,
        "unknown task 'nosuch'",
        ["experiments.evaluate", "--task", "nosuch", "--policy", "zero", "--out", "{ws}/o"],
    ),
    "evaluate a missing checkpoint": (
        2,
        "not found",
        ["experiments.evaluate", "--task", "pick", "--checkpoint", "{ws}/nope", "--out", "{ws}/o"],
    ),
    "evaluate a damaged checkpoint": (
        2,
        "checkpoint step 1 in {corrupt}/checkpoints/latest is incomplete or corrupt: delete it",
        ["experiments.evaluate", "--task", "pick", "--checkpoint", "{corrupt}", "--out", "{ws}/o"],
    ),
    "evaluate a checkpoint of another task": (
        2,
        "trained for task 'pick', not 'change_hands'",
        [
            "experiments.evaluate",
            "--task",
            "change_hands",
            "--checkpoint",
            "{run}",
            "--out",
            "{ws}/o",
        ],
    ),
    "evaluate a missing dataset": (
        2,
        "nope.h5: file not found",
        [
            "experiments.evaluate",
            "--task",
            "pick",
            "--policy",
            "zero",
            "--dataset",
            "{ws}/nope.h5",
            "--out",
            "{ws}/o",
        ],
    ),
    "evaluate a dataset that is a text file": (
        2,
        "not a readable HDF5 file",
        [
            "experiments.evaluate",
            "--task",
            "pick",
            "--policy",
            "zero",
            "--dataset",
            "{ws}/notes.txt",
            "--out",
            "{ws}/o",
        ],
    ),
    # attention
    "attention --out a user's directory": (
        2,
        "experiments.attention did not write",
        ["experiments.attention", "--checkpoint", "{run}", "--task", "pick", "--out", "{ws}/notes"],
    ),
    "attention --steps -1": (
        2,
        "--steps must be >= 1",
        [
            "experiments.attention",
            "--checkpoint",
            "{run}",
            "--task",
            "pick",
            "--steps",
            "-1",
            "--out",
            "{ws}/o",
        ],
    ),
    "attention a missing checkpoint": (
        2,
        "not found",
        ["experiments.attention", "--checkpoint", "{ws}/nope", "--task", "pick", "--out", "{ws}/o"],
    ),
    # generate_demos
    "generate_demos --out a user's file": (
        2,
        "experiments.generate_demos did not write",
        ["experiments.generate_demos", "--task", "pick", "--num", "1", "--out", "{ws}/notes.txt"],
    ),
    "generate_demos --num 0": (
        2,
        "--num must be >= 1, got 0",
        ["experiments.generate_demos", "--task", "pick", "--num", "0", "--out", "{ws}/d.h5"],
    ),
    "generate_demos an unknown task": (
        2,
        "unknown task 'nosuch'",
        ["experiments.generate_demos", "--task", "nosuch", "--num", "1", "--out", "{ws}/d.h5"],
    ),
    "generate_demos --image-size 0": (
        2,
        "--image-size must be >= 8",
        [
            "experiments.generate_demos",
            "--task",
            "pick",
            "--num",
            "1",
            "--image-size",
            "0",
            "--out",
            "{ws}/d.h5",
        ],
    ),
    "generate_demos --batch-size 0": (
        2,
        "--batch-size must be >= 1",
        [
            "experiments.generate_demos",
            "--task",
            "pick",
            "--num",
            "1",
            "--batch-size",
            "0",
            "--out",
            "{ws}/d.h5",
        ],
    ),
    "generate_demos --config.task an unknown key": (
        2,
        "unknown config key 'task.nosuch'",
        [
            "experiments.generate_demos",
            "--task",
            "pick",
            "--num",
            "1",
            "--config.task.nosuch=1",
            "--out",
            "{ws}/d.h5",
        ],
    ),
    # export
    "export --out a user's directory": (
        2,
        "experiments.export did not write",
        ["experiments.export", "--checkpoint", "{run}", "--out", "{ws}/notes"],
    ),
    "export a missing checkpoint": (
        2,
        "not found",
        ["experiments.export", "--checkpoint", "{ws}/nope", "--out", "{ws}/e"],
    ),
    "export a damaged checkpoint": (
        2,
        "checkpoint step 1 in {corrupt}/checkpoints/latest is incomplete or corrupt: delete it or pass --which best",
        ["experiments.export", "--checkpoint", "{corrupt}", "--which", "latest", "--out", "{ws}/e"],
    ),
    # train
    "train --workdir a user's directory": (
        2,
        "experiments.train did not write",
        ["experiments.train", "--config", SMOKE, "--workdir", "{ws}/notes"],
    ),
    "train --workdir a user's file": (
        2,
        "experiments.train did not write",
        ["experiments.train", "--config", SMOKE, "--workdir", "{ws}/notes.txt"],
    ),
    "train a config key typo": (
        2,
        "unknown config key 'train.num_epoch'",
        [
            "experiments.train",
            "--config",
            SMOKE,
            "--config.train.num_epoch=3",
            "--workdir",
            "{ws}/w",
        ],
    ),
    "train batch_size_per_device=0": (
        2,
        "train.batch_size_per_device must be >= 1",
        [
            "experiments.train",
            "--config",
            SMOKE,
            "--config.train.batch_size_per_device=0",
            "--workdir",
            "{ws}/w",
        ],
    ),
    "train a missing config file": (
        2,
        "config file 'nope.py' not found",
        ["experiments.train", "--config", "nope.py", "--workdir", "{ws}/w"],
    ),
    "train a missing dataset": (
        1,
        "nope.h5: file not found",
        [
            "experiments.train",
            "--config",
            SMOKE,
            "--config.dataset.path={ws}/nope.h5",
            "--workdir",
            "{ws}/w",
        ],
    ),
    "train a dataset that is a text file": (
        1,
        "not a readable HDF5 file",
        [
            "experiments.train",
            "--config",
            SMOKE,
            "--config.dataset.path={ws}/notes.txt",
            "--workdir",
            "{ws}/w",
        ],
    ),
    "train resumed with another optim.lr": (
        1,
        "the workdir's run used other config values: optim.lr",
        [
            "experiments.train",
            "--config",
            SMOKE,
            "--config.optim.lr=0.5",
            "--config.train.max_steps=2",
            "--workdir",
            "{run}",
        ],
    ),
    "train resumed from a damaged checkpoint": (
        1,
        "checkpoint step 1 in {corrupt}/checkpoints/latest is incomplete or corrupt: delete it to start again",
        [
            "experiments.train",
            "--config",
            SMOKE,
            "--config.train.max_steps=2",
            "--workdir",
            "{corrupt}",
        ],
    ),
    # the others
    "make_pretrained --out a user's directory": (
        2,
        "experiments.make_pretrained did not write",
        ["experiments.make_pretrained", "--run", "{run}", "--out", "{ws}/notes"],
    ),
    "make_pretrained a damaged checkpoint": (
        2,
        "incomplete or corrupt",
        [
            "experiments.make_pretrained",
            "--run",
            "{corrupt}",
            "--which",
            "latest",
            "--out",
            "{ws}/p",
        ],
    ),
    "lerobot_convert a missing dataset": (
        1,
        "nope.h5: file not found",
        ["experiments.lerobot_convert", "export", "{ws}/nope.h5", "{ws}/lr"],
    ),
    "diagnose replay a missing dataset": (
        2,
        "nope.h5: file not found",
        ["experiments.diagnose", "replay", "--dataset", "{ws}/nope.h5"],
    ),
    "dagger a missing checkpoint": (
        2,
        "not a directory",
        [
            "experiments.dagger",
            "--checkpoint",
            "{ws}/nope",
            "--demos",
            "{ws}/nope.h5",
            "--out",
            "{ws}/dg",
        ],
    ),
    "robot_loop a missing artifact": (
        2,
        "artifact directory",
        ["experiments.robot_loop", "--artifact", "{ws}/nope"],
    ),
    "robot_loop an artifact that is a user's directory": (
        2,
        "is not an exported policy",
        ["experiments.robot_loop", "--artifact", "{ws}/notes"],
    ),
    "dataset_info a text file": (
        1,
        "not a readable HDF5 file",
        ["experiments.dataset_info", "{ws}/notes.txt"],
    ),
    "reproduce an unknown model": (
        2,
        "unknown model 'nosuch'",
        ["experiments.reproduce", "--models", "nosuch"],
    ),
}


def _truncate_arrays(run_dir: str) -> None:
    for r, _, fs in os.walk(os.path.join(run_dir, "checkpoints")):
        if os.path.basename(r) == "d":
            for f in fs:
                with open(os.path.join(r, f), "r+b") as fh:
                    fh.truncate(10)


# One case per CLI runs as its own process (the real exit status, everything it prints to stderr,
# logging included); the others run the same ``python -m`` entry in this process (``runpy``), which
# skips the ~5 s import of a fresh interpreter per case.
SUBPROCESS_CASES = {
    next(name for name, (_, _, argv) in BAD_INPUT.items() if argv[0] == module)
    for module in dict.fromkeys(argv[0] for _, _, argv in BAD_INPUT.values())
}


def _run_module_here(argv: list[str]) -> tuple[int, list[str]]:
    """``python -m argv[0] argv[1:]`` in this process: (exit status, stderr lines)."""
    err = std_io.StringIO()
    saved = sys.argv
    sys.argv = list(argv)
    try:
        with (
            contextlib.redirect_stderr(err),
            contextlib.redirect_stdout(std_io.StringIO()),
            warnings.catch_warnings(),
        ):
            # runpy warns that the CLI module is already imported (other tests import it): the
            # __main__ run executes a fresh copy of it, which is what `python -m` does
            warnings.filterwarnings(
                "ignore", message=".*found in sys.modules", category=RuntimeWarning
            )
            try:
                runpy.run_module(argv[0], run_name="__main__", alter_sys=True)
                code = 0
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        sys.argv = saved
    return code, err.getvalue().strip().splitlines()


@pytest.fixture(scope="module")
def bad_input_results(tmp_path_factory):
    """case -> (returncode, stderr lines, workspace tree before, after): the subprocess cases two
    at a time beside the in-process ones."""
    base = tmp_path_factory.mktemp("bad_input")
    run = base / "run"
    train.run(smoke(**{"train.max_steps": 1}), str(run))  # one step: a latest checkpoint, no best
    corrupt = base / "corrupt"
    shutil.copytree(run, corrupt)
    _truncate_arrays(str(corrupt))

    def prepare(name):
        _, must, argv = BAD_INPUT[name]
        ws = base / name.replace(" ", "_").replace("'", "").replace("/", "_")
        (ws / "notes" / "sub").mkdir(parents=True)
        (ws / "notes" / "todo.md").write_text("buy milk\n")
        (ws / "notes" / "sub" / "data.bin").write_bytes(bytes(range(256)))
        (ws / "notes.txt").write_text("my notes\n")
        paths = {"ws": str(ws), "run": str(ws / "run"), "corrupt": str(ws / "corrupt")}
        joined = " ".join(argv)
        for key, src in (("run", run), ("corrupt", corrupt)):
            if "{" + key + "}" in joined:
                shutil.copytree(src, paths[key])
        return ws, [a.format(**paths) for a in argv], must.format(**paths)

    def in_subprocess(name):
        ws, argv, must = prepare(name)
        before = tree(ws)
        r = subprocess.run(
            [sys.executable, "-m"] + argv,
            cwd=ROOT,
            env=cpu_env(),
            capture_output=True,
            text=True,
            timeout=180,
        )
        return name, (r.returncode, r.stderr.strip().splitlines(), before, tree(ws), must)

    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        spawned = pool.map(in_subprocess, [n for n in BAD_INPUT if n in SUBPROCESS_CASES])
        results = {}
        for name in BAD_INPUT:
            if name not in SUBPROCESS_CASES:
                ws, argv, must = prepare(name)
                before = tree(ws)
                code, err = _run_module_here(argv)
                results[name] = (code, err, before, tree(ws), must)
        results.update(spawned)
    return results


def test_bad_input_cases_are_at_least_30():
    assert len(BAD_INPUT) >= 30


@pytest.mark.parametrize("name", list(BAD_INPUT))
@pytest.mark.slow
def test_bad_input_subprocess(bad_input_results, name):
    rc, err, before, after, must = bad_input_results[name]
    assert rc == BAD_INPUT[name][0], (rc, err)
    assert len(err) == 1 and err[0].startswith("error: ") and "Traceback" not in err[0], err
    assert must in err[0], (must, err[0])
    assert (
        after == before
    )  # the user's files, and the run directories, byte-identical; nothing added
