"""CLI of the diagnostics of a failing policy (``python -m experiments.diagnose``)."""

from __future__ import annotations

import argparse
import os
import json

import numpy as np

from dail_jax import io, tasks
from dail_jax.runtime import guard
from dail_jax.data import open_dataset
from dail_jax.evaluation import inputs, offline, replay, trace
from dail_jax.evaluation.core import EvalError
from dail_jax.training.config import task_name
from dail_jax.training.data import open_train_data


USAGE = """Diagnostics of a failing policy (docs/TRAINING.md, "Why a policy fails").

    # do the recorded labels redo the demonstrations through the evaluator's action path?
    python -m experiments.diagnose replay --dataset data/pick.h5 --episodes 64
    python -m experiments.diagnose replay --dataset data/pick.h5 --which action --checkpoint runs/pick/t
    # open-loop errors on the validation frames (gaze px, action per dim, gripper accuracy)
    python -m experiments.diagnose open-loop --checkpoint runs/pick/t
    # closed loop with the true gaze instead of the MDN's: python -m experiments.evaluate ... --gaze-source true
    # where, closed loop, the policy leaves the demonstrations: per-step records of 8 fresh worlds
    python -m experiments.diagnose trace --checkpoint runs/pick/t --episodes 8 --seed 1000 --npz trace.npz
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.diagnose",
        description=USAGE.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=USAGE,
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser(
        "replay", help="replay recorded actions closed loop and compare the successes"
    )
    r.add_argument("--dataset", required=True, help="HDF5 demonstrations (docs/DATASET.md)")
    r.add_argument(
        "--episodes", type=int, default=64, help="first N episodes (default 64; 0 = all)"
    )
    r.add_argument(
        "--which",
        default="executed",
        choices=replay.WHICH,
        help="executed: what the generator ran (must reproduce the recording); "
        "action: the clean labels, open loop; realised: s_{t+1} - s_t, open loop",
    )
    r.add_argument(
        "--checkpoint",
        default=None,
        help="normalise and map back with this run's statistics, as a model's output is",
    )
    r.add_argument("--steps", type=int, default=None, help="control steps (default: the task's)")
    o = sub.add_parser(
        "open-loop", help="gaze / action / gripper errors of a checkpoint on its dataset's frames"
    )
    o.add_argument("--checkpoint", required=True, help="training run directory")
    o.add_argument("--split", default="val", choices=("val", "train"))
    o.add_argument(
        "--frames", type=int, default=2048, help="frames evaluated, evenly spaced (default 2048)"
    )
    o.add_argument("--which", default="best", choices=("best", "latest"))
    t = sub.add_parser(
        "trace",
        help="per-step closed-loop records of a few worlds, with the expert's action at "
        "every state the policy visits",
    )
    t.add_argument("--checkpoint", required=True, help="training run directory")
    t.add_argument(
        "--episodes", type=int, default=8, help="worlds, from fresh initial positions (default 8)"
    )
    t.add_argument(
        "--seed",
        type=int,
        default=1000,
        help="initial-position sampler seed (default 1000, as evaluate's reports)",
    )
    t.add_argument("--steps", type=int, default=None, help="control steps (default: the task's)")
    t.add_argument(
        "--gaze-source",
        default="model",
        choices=("model", "true"),
        help="crop at the MDN's gaze (model) or at the operator gaze (true)",
    )
    t.add_argument("--which", default="best", choices=("best", "latest"))
    t.add_argument(
        "--npz",
        default=None,
        help="write every per-step record (worlds x steps x ...) to this .npz "
        "(replaces only a previous trace unless --force)",
    )
    for q in (r, o, t):
        q.add_argument(
            "--json",
            default=None,
            help="also write the numbers to this JSON file (replaces only a "
            "previous diagnose JSON unless --force)",
        )
        q.add_argument(
            "--force",
            action="store_true",
            help="replace --json even if it is not a previous diagnose JSON",
        )
    return p


# the key naming the diagnostic in every --json this CLI writes (its overwrite marker)
MARKER = "diagnose"


def _is_diagnose_json(path: str) -> bool:
    with open(path) as f:
        doc = json.load(f)
    return isinstance(doc, dict) and MARKER in doc


def check_args(args) -> None:
    """Values and the --json path, before any dataset is read or program compiled."""
    if args.cmd in ("replay", "trace") and args.steps is not None and args.steps < 1:
        raise EvalError(
            f"--steps must be >= 1, got {args.steps} (leave it out for the task's episode length)"
        )
    if args.cmd == "open-loop" and args.frames < 1:
        raise EvalError(f"--frames must be >= 1, got {args.frames}")
    if args.cmd == "trace":
        if args.episodes < 1:
            raise EvalError(f"--episodes must be >= 1, got {args.episodes}")
        if args.npz:
            if not args.npz.endswith(".npz"):
                raise EvalError(f"--npz {args.npz!r} must end in .npz")
            io.check_output(
                args.npz,
                own=_is_trace_npz,
                kind="file",
                force=args.force,
                flag="--npz",
                tool="experiments.diagnose",
            )
    if args.json:
        io.check_output(
            args.json,
            own=_is_diagnose_json,
            kind="file",
            force=args.force,
            flag="--json",
            tool="experiments.diagnose",
        )


def _replay(args) -> dict:
    with open_dataset(args.dataset) as ds:
        name, n = ds.meta.task, ds.num_episodes
    norm = None
    if args.checkpoint:
        norm = inputs.load_checkpoint(args.checkpoint, name)["norm"]
    k = n if args.episodes <= 0 else min(args.episodes, n)
    res = replay.replay(
        tasks.get_task(name),
        args.dataset,
        range(k),
        which=args.which,
        norm=norm,
        steps=args.steps,
        progress=True,
    )
    for j, s in enumerate(res["subtasks"]):
        print(
            f"{s}: recorded {100 * res['rate_recorded'][j]:.1f}%, replayed {100 * res['rate_replayed'][j]:.1f}%, "
            f"agree on {int(res['agree'][:, j].sum())}/{k} episodes"
        )
    return {
        "which": res["which"],
        "episodes": k,
        "subtasks": list(res["subtasks"]),
        "rate_recorded": [float(x) for x in res["rate_recorded"]],
        "rate_replayed": [float(x) for x in res["rate_replayed"]],
        "agree": [int(x) for x in res["agree"].sum(0)],
    }


def _open_loop(args) -> dict:
    ck = inputs.load_checkpoint(args.checkpoint, _task_of(args.checkpoint), which=args.which)
    res = offline.open_loop(
        ck, open_train_data(ck["config"]), split=args.split, max_frames=args.frames
    )
    for line in offline.format_open_loop(res):
        print(line)
    return res


def _is_trace_npz(path: str) -> bool:
    try:
        with np.load(path) as z:
            return TRACE_MARKER in z.files
    except (OSError, ValueError):
        return False


TRACE_MARKER = "trace_of"  # the array naming the checkpoint in every --npz (its overwrite marker)


def _trace(args) -> dict:
    name = _task_of(args.checkpoint)
    task = tasks.get_task(name)
    ck = inputs.load_checkpoint(args.checkpoint, name, which=args.which)
    starts, _ = inputs.random_starts(task, args.seed, args.episodes)
    rec = trace.trace(task, ck, starts, steps=args.steps, gaze_source=args.gaze_source)
    summary = trace.summarize(task, rec, image_size=int(ck["config"].dataset.image_size))
    for line in trace.format_summary(summary) + trace.aggregate(summary):
        print(line)
    if args.npz:
        with io.atomic_file(args.npz) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(
                    f,
                    **{TRACE_MARKER: np.asarray(os.path.abspath(args.checkpoint))},
                    **{k.replace("/", "."): x for k, x in rec.items()},
                )
    return {
        "checkpoint": os.path.abspath(args.checkpoint),
        "seed": args.seed,
        "gaze_source": args.gaze_source,
        "worlds": summary,
    }


def _task_of(run_dir: str) -> str:
    """The task a training run (config.json) or a pretrained copy (pretrained.json) was trained on."""
    for name, get in (
        ("config.json", task_name),
        ("pretrained.json", lambda d: task_name(d["config"])),
    ):
        path = os.path.join(run_dir, name)
        if os.path.isfile(path):
            with open(path) as f:
                return get(json.load(f))
    raise EvalError(
        f"{run_dir} has neither config.json nor pretrained.json; pass a training --workdir or a "
        f"pretrained checkpoint"
    )


def main(argv=None) -> int:
    return guard(_main, argv)  # a bad value, path or checkpoint: one line, exit 2


def _main(argv) -> int:
    args = build_parser().parse_args(argv)
    check_args(args)
    res = {"replay": _replay, "open-loop": _open_loop, "trace": _trace}[args.cmd](args)
    if args.json:
        io.write_text(args.json, json.dumps({MARKER: args.cmd, **res}, indent=1))
    return 0
