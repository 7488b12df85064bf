"""Orchestration: policies x the same initial positions -> scored results -> output files.

``evaluate(task, policies, starts, seeds)`` is the Python entry point (tests, notebooks);
``main(argv)`` is the CLI behind ``python -m experiments.evaluate``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import ml_collections
import numpy as np

from dail_jax import io, tasks
from dail_jax.runtime import guard
from dail_jax.evaluation import inputs, plots, report
from dail_jax.evaluation.core import (
    GAZE_SOURCES,
    SOURCES,
    EvalError,
    Evaluator,
    Starts,
    device_info,
    num_worlds,
    switch_values,
)
from dail_jax.training.config import (
    apply_overrides,
    run_task,
    run_task_config,
    take_overrides,
    task_section,
)


@dataclasses.dataclass
class Policy:
    """One column of an evaluation: an action source, and for 'model' a loaded checkpoint."""

    source: str
    label: str
    checkpoint: dict | None = None  # inputs.load_checkpoint(...)


def _evaluator_key(p: Policy):
    if p.source != "model":
        return ("scripted",)
    c = p.checkpoint["config"]
    return ("model", c.model.to_json(), c.gaze.to_json(), int(c.dataset.image_size))


def evaluate(
    task,
    policies: list[Policy],
    starts: Starts,
    seeds,
    *,
    steps: int | None = None,
    switches: dict | None = None,
    chunk: int | None = None,
    video: int = 0,
    video_size: int = 128,
    progress: bool = True,
    devices=None,
    sources=None,
    seed: int | None = None,
    initial_positions: dict | None = None,
    gaze_source: str = "model",
):
    """Run every policy on the same starts. Returns (results, episode records, recordings)."""
    n = num_worlds(starts)
    evaluators: dict = {}
    blocks, outs, records, recs = [], [], [], {}
    t_all = time.perf_counter()
    for p in policies:
        key = _evaluator_key(p)
        if key not in evaluators:
            evaluators[key] = Evaluator(
                task,
                p.source,
                model_config=p.checkpoint["config"] if p.checkpoint else None,
                steps=steps,
                video=video,
                video_size=video_size,
                devices=devices,
                gaze_source=gaze_source,
            )
        ev = evaluators[key]
        params = p.checkpoint["params"] if p.checkpoint else None
        norm = p.checkpoint["norm"] if p.checkpoint else None
        out, rec, timing = ev.run(
            params,
            norm,
            starts,
            switches,
            chunk=chunk,
            progress=progress,
            desc=f"eval {p.label}",
            source=p.source,
        )
        blk = {
            "label": p.label,
            "policy": p.source,
            "checkpoint": p.checkpoint["path"] if p.checkpoint else None,
            "checkpoint_step": p.checkpoint["step"] if p.checkpoint else None,
            "model": p.checkpoint["config"].model.name if p.checkpoint else None,
            "num_episodes": n,
        }
        blk.update(report.summarize(task, out, seeds))
        eps_min = n / max(timing["run_s"], 1e-9) * 60.0
        blk["wall_time"] = dict(timing, episodes_per_minute_run=eps_min)
        blocks.append(blk)
        outs.append(out)
        records += report.episode_records(task, out, seeds, p.label, sources)
        if rec is not None:
            recs[p.label] = rec
    steps_run = next(iter(evaluators.values())).steps
    first = blocks[0]
    results = {
        "task": task.name,
        "policy": first["policy"],
        "checkpoint": first["checkpoint"],
        "num_episodes": n,
        "seed": seed,
        "steps": steps_run,
        "gaze_source": gaze_source,
        "initial_positions": initial_positions or {"source": "given", "distinct": n},
        "programmed_switches": {
            k: v.item()
            for ev in evaluators.values()
            for k, v in switch_values(ev.switch_defaults, switches).items()
        },
        "subtasks": first["subtasks"],
        "all": first["all"],
        "metrics": first["metrics"],
        "failed_worlds": first["failed_worlds"],
        "wall_time": {
            "compile_s": sum(b["wall_time"]["compile_s"] for b in blocks),
            "run_s": sum(b["wall_time"]["run_s"] for b in blocks),
            "total_s": time.perf_counter() - t_all,
        },
        "device": device_info(devices),
        "models": blocks,
        "comparison": report.compare(task, outs, [b["label"] for b in blocks])
        if len(blocks) > 1
        else [],
    }
    return results, records, recs


RESULTS_JSON = "results.json"
is_results_dir = io.has_files(
    RESULTS_JSON, "episodes.jsonl"
)  # an evaluation's --out (marker, dail_jax.io)


def check_out(out_dir: str, force: bool = False) -> str:
    """Refuse (one line) an --out that is not a previous evaluation's, unless ``force``."""
    return io.check_output(out_dir, own=is_results_dir, force=force, tool="experiments.evaluate")


def write_outputs(
    out_dir: str, task, results: dict, records: list, recordings: dict, *, force: bool = False
) -> list[str]:
    """All output files, atomically (dail_jax.io.AtomicDir). Returns the file names written.

    ``out_dir`` may be new, empty or a previous evaluation (it holds results.json); anything else
    only with ``force`` (io.OutputError otherwise, before anything is written)."""
    check_out(out_dir, force)
    with io.AtomicDir(out_dir) as tmp:
        report.write_json(tmp.path(RESULTS_JSON), results)
        report.write_jsonl(tmp.path("episodes.jsonl"), records)
        with open(tmp.path("summary.md"), "w") as f:
            f.write(report.summary_markdown(results))
        plots.success_plot(tmp.path("success.png"), task.name, results["models"])
        for label, rec in recordings.items():
            for i in range(rec["frames"].shape[0]):
                plots.write_video(
                    tmp.path(os.path.join("videos", f"{label}_ep{i:04d}.mp4")),
                    rec["frames"][i],
                    rec["gaze"][i],
                )
        return tmp.files()


# -------------------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.evaluate",
        description="Closed-loop batched evaluation of policies on thousands of initial positions "
        "(one jitted scan per chunk of worlds, sharded over all local devices).",
        epilog="example: python -m experiments.evaluate --checkpoint runs/pick/transformer --task pick "
        "--num-episodes 1024 --out results/pick_transformer/   (docs/EVALUATION.md). "
        "--config.task.KEY=VALUE (repeatable) overrides a field of the task config the episodes "
        "run with (the first checkpoint's; the task's default without one), e.g. "
        "--config.task.episode_steps=60; KnotTying one subtask: --config.task.init_subtask=grasp "
        "--config.task.last_subtask=grasp",
    )
    p.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        help="training run directory (repeat to compare models on the SAME initial positions)",
    )
    p.add_argument("--task", required=True, help="pick | box_push | change_hands | knot_tying")
    p.add_argument(
        "--policy",
        default="model",
        choices=SOURCES,
        help="model (the checkpoints), expert (scripted), random or zero (sanity floors)",
    )
    p.add_argument(
        "--num-episodes", type=int, default=1024, help="episodes (worlds) to run (default 1024)"
    )
    p.add_argument(
        "--out",
        required=True,
        help="output directory (written atomically; replaces only a previous "
        "evaluation's, i.e. one holding results.json, unless --force)",
    )
    p.add_argument(
        "--force", action="store_true", help="replace --out even if it is not a previous evaluation"
    )
    p.add_argument(
        "--initial-positions",
        default="dataset",
        choices=("dataset", "random"),
        help="dataset: the validation episodes of the checkpoint's dataset (cycled); "
        "random: fresh draws from the task sampler with --seed",
    )
    p.add_argument(
        "--dataset",
        default=None,
        help="HDF5 dataset for --initial-positions dataset "
        "(default: the first checkpoint's dataset.path)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of --initial-positions random (default 0; dataset starts keep their episodes' seeds)",
    )
    p.add_argument(
        "--steps", type=int, default=None, help="control steps per episode (default: the task's)"
    )
    p.add_argument(
        "--chunk-size",
        type=int,
        default=None,
        help="worlds per compiled call (default: CPU 64; accelerators: from device memory)",
    )
    p.add_argument(
        "--video", type=int, default=0, metavar="K", help="write videos/ of the first K episodes"
    )
    p.add_argument(
        "--video-size", type=int, default=128, help="frame side for scripted-policy videos"
    )
    p.add_argument(
        "--gaze-source",
        default="model",
        choices=GAZE_SOURCES,
        help="model: crop at the gaze MDN's prediction (default, as deployed); true: at the task's "
        "synthetic operator gaze, as in training (diagnostic: is the gaze the bottleneck?)",
    )
    p.add_argument(
        "--which", default="best", choices=("best", "latest"), help="checkpoint to restore"
    )
    p.add_argument("--model", default=None, help="refuse checkpoints whose model is not this one")
    p.add_argument(
        "--no-programmed-release",
        action="store_true",
        help="KnotTying: switch off the paper's programmed right-hand release",
    )
    p.add_argument(
        "--no-programmed-tie",
        action="store_true",
        help="KnotTying: switch off the programmed final tie",
    )
    p.add_argument(
        "--idle-partner",
        action="store_true",
        help="Pick, ChangeHands: a scripted partner drives the idle arm with the experts' idle motion "
        "(the distraction; the policy drives only the working arm)",
    )
    p.add_argument(
        "--idle-scale",
        type=float,
        default=1.0,
        metavar="K",
        help="the partner's idle motion, K times the default demonstrations' (default 1; 0 = held still)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar (logs, CI)")
    return p


def check_partner(task_name: str, partner: bool, scales) -> None:
    """One EvalError line for a distraction partner the task cannot have or a negative scale."""
    if partner and not tasks.has_idle_arm(task_name):
        have = [t for t in tasks.task_names() if tasks.has_idle_arm(t)]
        raise EvalError(
            f"task {task_name!r} has no idle arm for the distraction partner (both arms work); "
            f"tasks with one: {', '.join(have)}"
        )
    bad = [k for k in scales if not (k >= 0.0 and np.isfinite(k))]
    if bad:
        raise EvalError(f"the idle-motion scale must be a finite number >= 0, got {bad[0]}")


def _labels(paths):
    out, seen = [], {}
    for p in paths:
        b = os.path.basename(os.path.normpath(p)) or "model"
        seen[b] = seen.get(b, 0) + 1
        out.append(b if seen[b] == 1 else f"{b}_{seen[b]}")
    return out


def check_args(args, check_out=check_out) -> None:
    """Argument checks shared by the evaluate and attention CLIs (one EvalError / OutputError line
    each), before anything is loaded or compiled; ``check_out(args.out, args.force)`` checks --out."""
    if args.task not in tasks.task_names():
        raise EvalError(f"unknown task {args.task!r}; available: {', '.join(tasks.task_names())}")
    if args.num_episodes < 1:
        raise EvalError(f"--num-episodes must be >= 1, got {args.num_episodes}")
    if args.chunk_size is not None and args.chunk_size < 1:
        raise EvalError(f"--chunk-size must be >= 1, got {args.chunk_size}")
    if args.steps is not None and args.steps < 1:
        raise EvalError(
            f"--steps must be >= 1, got {args.steps} (leave it out for the task's episode length)"
        )
    check_out(args.out, args.force)


def cli_starts(
    task, mode: str, n: int, seed: int, path, split_seed: int, val_fraction: float, why: str
):
    """(starts, seeds, sources, initial_positions block) for ``--initial-positions`` random|dataset.

    ``why`` says why ``path`` may be missing; it ends the error raised when it is.
    """
    if mode == "random":
        starts, seeds = inputs.random_starts(task, seed, n)
        return (
            starts,
            seeds,
            [f"random:{int(s)}" for s in seeds],
            {"source": "random", "seed": seed, "distinct": n},
        )
    if not path:
        raise EvalError(
            f"no dataset for validation initial positions ({why}); pass --dataset PATH "
            f"or --initial-positions random --seed S"
        )
    starts, seeds, ids = inputs.dataset_starts(task, path, n, split_seed, val_fraction)
    ip = {
        "source": "dataset",
        "dataset": os.path.abspath(path),
        "distinct": int(len(np.unique(ids))),
        "split_seed": split_seed,
        "val_fraction": val_fraction,
    }
    return starts, seeds, [f"dataset:{int(i)}" for i in ids], ip


def eval_task(task_name: str, ckpts: list, overrides=()):
    """The task the episodes run with: the first checkpoint's task config (a run config's ``task``
    section; the task's default config without a checkpoint) with ``overrides`` ([("task.KEY",
    text)], ``--config.task.KEY=VALUE``) applied. The run's ``dataset.subtask`` is not applied
    (a KnotTying subtask checkpoint runs the configured range; the overrides choose another)."""
    root = (
        ckpts[0]["config"]
        if ckpts
        else ml_collections.ConfigDict({"task": task_section(task_name)})
    )
    first = run_task_config(root, False)
    for ck in ckpts[1:]:
        if run_task_config(ck["config"], False) != first:
            print(
                f"warning: {ck['path']} was trained with another {task_name} config than "
                f"{ckpts[0]['path']}; every policy runs with the first's",
                file=sys.stderr,
            )
    return run_task(apply_overrides(root, overrides), subtask=False)


def run_cli(argv) -> dict:
    argv, overrides = take_overrides(sys.argv[1:] if argv is None else argv, "task")
    args = build_parser().parse_args(argv)
    if args.video < 0:
        raise EvalError(f"--video must be >= 0, got {args.video}")
    if args.video_size < 16:
        raise EvalError(f"--video-size must be >= 16, got {args.video_size}")
    check_args(args)
    check_partner(args.task, args.idle_partner, [args.idle_scale])
    if args.policy == "replay":
        raise EvalError(
            "--policy replay replays a dataset's recorded actions: use python -m experiments.diagnose replay"
        )
    if args.policy == "model" and not args.checkpoint:
        raise EvalError(
            "--policy model needs at least one --checkpoint DIR (or use --policy expert|random|zero)"
        )
    ckpts = [inputs.load_checkpoint(c, args.task, args.model, args.which) for c in args.checkpoint]
    task = eval_task(args.task, ckpts, overrides)
    if args.policy == "model":
        policies = [Policy("model", lb, ck) for lb, ck in zip(_labels(args.checkpoint), ckpts)]
    else:
        policies = [Policy(args.policy, args.policy)]
    path = args.dataset or next((c["dataset"]["path"] for c in ckpts if c["dataset"]["path"]), None)
    cfg0 = ckpts[0]["config"] if ckpts else None
    starts, seeds, sources, ip = cli_starts(
        task,
        args.initial_positions,
        int(args.num_episodes),
        args.seed,
        path,
        int(cfg0.dataset.split_seed) if cfg0 else 0,
        float(cfg0.dataset.val_fraction) if cfg0 else 0.1,
        "the checkpoint was trained on synthetic data"
        if ckpts
        else "no --checkpoint or --dataset given",
    )
    switches = {
        "release": not args.no_programmed_release,
        "final_tie": not args.no_programmed_tie,
        "idle_partner": args.idle_partner,
        "idle_scale": args.idle_scale,
    }
    results, records, recs = evaluate(
        task,
        policies,
        starts,
        seeds,
        steps=args.steps,
        switches=switches,
        chunk=args.chunk_size,
        video=args.video,
        video_size=args.video_size,
        progress=not args.no_progress,
        sources=sources,
        seed=args.seed,
        initial_positions=ip,
        gaze_source=args.gaze_source,
    )
    write_outputs(args.out, task, results, records, recs, force=args.force)
    return results


def guarded_main(run_cli, summary, argv=None) -> int:
    """CLI shell shared with the attention CLI: ``run_cli(argv)``, then print ``summary(result)``'s
    lines, through the CLIs' error guard (dail_jax.runtime.guard): an EvalError, a refused --out or
    another expected failure becomes one ``error: ...`` line on stderr and exit status 2."""

    def body(args):
        for line in summary(run_cli(args)):
            print(line)
        return 0

    return guard(body, argv)


def summary_lines(results: dict) -> list[str]:
    out = []
    for m in results["models"]:
        rates = ", ".join(f"{k} {100 * v['success_rate']:.1f}%" for k, v in m["subtasks"].items())
        w = m["wall_time"]
        out.append(
            f"{m['label']} ({m['policy']}): {rates}; failed {m['failure_counts']}; "
            f"compile {w['compile_s']:.1f} s, run {w['run_s']:.1f} s ({w['episodes_per_minute_run']:.0f} episodes/min)"
        )
    return out


def main(argv=None) -> int:
    return guarded_main(run_cli, summary_lines, argv)
