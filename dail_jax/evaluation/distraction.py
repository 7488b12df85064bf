"""Success vs. the idle arm's distraction: the paper's claim made measurable.

The paper's thesis is that self-attention lets a dual-arm policy ignore the arm that is not
working. Here a scripted partner (``tasks.overrides.IdlePartnerOverride``) drives that arm with
the experts' idle motion at K times the default demonstrations' amplitude, while the policy drives
the working arm and reads both arms' states. A policy that ignores the idle arm keeps its success
as K grows; one that reads it degrades. K = 1 is what the demonstrations held; K = 0 holds the
idle arm still.

Every checkpoint is compiled once; K is a runtime switch, so the sweep costs one compile per model
configuration, and every (model, K) runs on the same initial positions. Reported per model and K:
each subtask's scored success with its Wilson 95 % interval; per model the paired change from the
reference K (the first K of the list, or 1 when listed) to each other K; per K the paired
difference of every model against the first; and per pair of models the difference of their
changes ("the first model loses N points less"), with a 95 % interval from the per-position
differences (normal approximation over the shared positions). Also one row with the partner off
(the policy drives both arms, as ``experiments.evaluate``).

    python -m experiments.distraction --task pick --checkpoint runs/pick/transformer \\
        --checkpoint runs/pick/baseline --scales 0,1,2,4 --num-episodes 1024 --seed 1000 --out DIR

Writes DIR/distraction.json, distraction.md and distraction.png (success vs. K, one panel per
subtask, one line per model).
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from dail_jax import io
from dail_jax.evaluation import stats
from dail_jax.evaluation import inputs
from dail_jax.evaluation import plots, report
from dail_jax.evaluation.core import EvalError, Evaluator, device_info
from dail_jax.training.config import take_overrides
from dail_jax.evaluation.run import (
    Policy,
    _evaluator_key,
    _labels,
    check_args,
    check_partner,
    cli_starts,
    eval_task,
    guarded_main,
)

RESULTS = "distraction.json"
is_sweep_dir = io.has_files(RESULTS)
DEFAULT_SCALES = (0.0, 1.0, 2.0, 4.0)
OFF = "off"  # the row without the partner: the policy drives both arms


def check_out(out: str, force: bool = False) -> str:
    return io.check_output(out, own=is_sweep_dir, force=force, tool="experiments.distraction")


def mean_ci(d, z: float = 1.959963984540054) -> dict:
    """Mean of per-position paired differences with a normal-approximation 95 % interval."""
    d = np.asarray(d, np.float64)
    n = d.size
    if n == 0:
        return {"diff": float("nan"), "ci95": [float("nan")] * 2, "n": 0}
    m = float(d.mean())
    half = z * float(d.std(ddof=1)) / math.sqrt(n) if n > 1 else float("nan")
    return {"diff": m, "ci95": [m - half, m + half], "n": int(n)}


def reference_scale(scales) -> float:
    return 1.0 if 1.0 in scales else float(scales[0])


def sweep(
    task,
    policies: list[Policy],
    starts,
    seeds,
    scales,
    *,
    steps=None,
    chunk=None,
    progress=True,
    devices=None,
    gaze_source: str = "model",
) -> tuple[dict, dict]:
    """Run every policy at every scale (and once with the partner off) on the same starts.

    Returns (results, achieved): ``achieved[label][scale or OFF]`` is the (N, S) bool of scored
    successes, for paired statistics beyond the report's."""
    scales = [float(k) for k in scales]
    check_partner(task.name, True, scales)
    evaluators, blocks, achieved = {}, [], {}
    t0 = time.perf_counter()
    for p in policies:
        key = _evaluator_key(p)
        if key not in evaluators:
            evaluators[key] = Evaluator(
                task,
                p.source,
                model_config=p.checkpoint["config"] if p.checkpoint else None,
                steps=steps,
                devices=devices,
                gaze_source=gaze_source,
            )
        ev = evaluators[key]
        params = p.checkpoint["params"] if p.checkpoint else None
        norm = p.checkpoint["norm"] if p.checkpoint else None
        rows, ach = [], {}
        for k in [None] + scales:
            sw = {"idle_partner": k is not None, "idle_scale": 0.0 if k is None else k}
            name = OFF if k is None else f"K={k:g}"
            out, _, timing = ev.run(
                params,
                norm,
                starts,
                sw,
                chunk=chunk,
                progress=progress,
                desc=f"{p.label} {name}",
                source=p.source,
            )
            s = report.summarize(task, out, seeds)
            rows.append(
                {
                    "scale": OFF if k is None else k,
                    "subtasks": s["subtasks"],
                    "all": s["all"],
                    "failure_counts": s["failure_counts"],
                    "compile_s": timing["compile_s"],
                    "run_s": timing["run_s"],
                }
            )
            ach[OFF if k is None else k] = np.asarray(out["achieved"], bool)
        achieved[p.label] = ach
        blocks.append(
            {
                "label": p.label,
                "policy": p.source,
                "checkpoint": p.checkpoint["path"] if p.checkpoint else None,
                "checkpoint_step": p.checkpoint["step"] if p.checkpoint else None,
                "model": p.checkpoint["config"].model.name if p.checkpoint else None,
                "rows": rows,
            }
        )
    names = list(task.subtask_names) + ["all"]
    col = lambda a, j: a.all(-1) if j == len(task.subtask_names) else a[:, j]
    ref = reference_scale(scales)
    changes = {}
    for b in blocks:
        a = achieved[b["label"]]
        changes[b["label"]] = {
            f"K={k:g}": {
                n: stats.paired_difference(col(a[k], j), col(a[ref], j))
                for j, n in enumerate(names)
            }
            for k in scales
            if k != ref
        }
    versus, interaction = [], []
    first = blocks[0]["label"]
    for b in blocks[1:]:
        a, o = achieved[first], achieved[b["label"]]
        versus.append(
            {
                "a": first,
                "b": b["label"],
                "by_scale": {
                    (OFF if k == OFF else f"K={k:g}"): {
                        n: stats.paired_difference(col(a[k], j), col(o[k], j))
                        for j, n in enumerate(names)
                    }
                    for k in [OFF] + scales
                },
            }
        )
        interaction.append(
            {
                "a": first,
                "b": b["label"],
                "by_scale": {
                    f"K={k:g}": {
                        n: mean_ci(
                            (col(a[k], j).astype(int) - col(a[ref], j))
                            - (col(o[k], j).astype(int) - col(o[ref], j))
                        )
                        for j, n in enumerate(names)
                    }
                    for k in scales
                    if k != ref
                },
            }
        )
    results = {
        "task": task.name,
        "scales": scales,
        "reference_scale": ref,
        "num_episodes": len(seeds),
        "steps": next(iter(evaluators.values())).steps,
        "gaze_source": gaze_source,
        "idle_config": task.config.idle.to_dict(),
        "device": device_info(devices),
        "models": blocks,
        "change_from_reference": changes,
        "versus_first": versus,
        "change_difference": interaction,
        "wall_time_s": time.perf_counter() - t0,
    }
    return results, achieved


def _pct(x) -> str:
    return f"{100 * x:.1f}"


def markdown(results: dict, initial_positions: dict | None = None) -> str:
    subs = list(results["models"][0]["rows"][0]["subtasks"]) + ["all"]
    ref = results["reference_scale"]
    ip = initial_positions or {}
    L = [
        f"# Distraction sweep: {results['task']}",
        "",
        f"{results['num_episodes']} initial positions ({ip.get('source', 'given')}"
        + (f", sampler seed {ip['seed']}" if "seed" in ip else "")
        + f"), {results['steps']} control steps, "
        f"the same for every row; gaze from the {results['gaze_source']}. K: the scripted partner drives the idle "
        f"arm at K times the default demonstrations' idle motion (0 = held still); 'off': the policy drives both "
        f"arms. Device: {results['device'].get('platform')} x{results['device'].get('count')}.",
        "",
        "| model | K | " + " | ".join(subs) + " |",
        "|---|---|" + "---|" * len(subs),
    ]
    for b in results["models"]:
        for r in b["rows"]:
            cells = []
            for s in subs:
                v = r["all"] if s == "all" else r["subtasks"][s]
                cells.append(
                    f"{_pct(v['success_rate'])} % [{_pct(v['ci95'][0])}, {_pct(v['ci95'][1])}]"
                )
            k = r["scale"] if r["scale"] == OFF else f"{r['scale']:g}"
            L.append(f"| {b['label']} | {k} | " + " | ".join(cells) + " |")
    L += ["", f"Change from K = {ref:g} (paired, Newcombe 95 % CI, points):", ""]
    L += ["| model | K | " + " | ".join(subs) + " |", "|---|---|" + "---|" * len(subs)]
    for lb, by in results["change_from_reference"].items():
        for k, d in by.items():
            L.append(
                f"| {lb} | {k[2:]} | "
                + " | ".join(
                    f"{100 * d[s]['diff']:+.1f} [{100 * d[s]['ci95'][0]:+.1f}, {100 * d[s]['ci95'][1]:+.1f}]"
                    for s in subs
                )
                + " |"
            )
    if results["change_difference"]:
        L += [
            "",
            f"Difference of the changes from K = {ref:g} (first model's change minus the other's; > 0: the "
            "first model loses less; mean of per-position differences, 95 % CI, points):",
            "",
        ]
        L += ["| models | K | " + " | ".join(subs) + " |", "|---|---|" + "---|" * len(subs)]
        for e in results["change_difference"]:
            for k, d in e["by_scale"].items():
                L.append(
                    f"| {e['a']} − {e['b']} | {k[2:]} | "
                    + " | ".join(
                        f"{100 * d[s]['diff']:+.1f} [{100 * d[s]['ci95'][0]:+.1f}, {100 * d[s]['ci95'][1]:+.1f}]"
                        for s in subs
                    )
                    + " |"
                )
    return "\n".join(L) + "\n"


def plot(path: str, results: dict) -> None:
    """Success vs. K, one panel per subtask, one line per model with Wilson whiskers; the partner-off
    rate as a hollow marker left of K = 0."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    subs = list(results["models"][0]["rows"][0]["subtasks"])
    scales = results["scales"]
    fig, axes = plt.subplots(
        1, len(subs), figsize=(3.0 * len(subs) + 0.6, 2.8), dpi=150, squeeze=False
    )
    off_x = min(scales) - 0.6 * (max(scales) - min(scales) or 1.0) / max(len(scales), 2)
    for ax, s in zip(axes[0], subs):
        for i, b in enumerate(results["models"]):
            color = plots.PALETTE[i % len(plots.PALETTE)]
            rows = [r for r in b["rows"] if r["scale"] != OFF]
            x = np.array([r["scale"] for r in rows])
            y = np.array([100 * r["subtasks"][s]["success_rate"] for r in rows])
            lo = np.array([100 * r["subtasks"][s]["ci95"][0] for r in rows])
            hi = np.array([100 * r["subtasks"][s]["ci95"][1] for r in rows])
            ax.errorbar(
                x,
                y,
                yerr=np.clip(np.stack([y - lo, hi - y]), 0, None),
                color=color,
                marker="o",
                ms=3,
                capsize=2,
                lw=1.2,
                label=b["label"],
            )
            off = next(r for r in b["rows"] if r["scale"] == OFF)
            ax.plot(
                [off_x],
                [100 * off["subtasks"][s]["success_rate"]],
                marker="o",
                mfc="none",
                color=color,
                ms=4,
            )
        ax.set_title(s.replace("_", " ").title(), fontsize=9)
        ax.set_xlabel("idle-arm motion K (× demonstrations')", fontsize=8)
        ax.set_xticks([off_x] + list(scales))
        ax.set_xticklabels(["off"] + [f"{k:g}" for k in scales], fontsize=7)
        ax.set_ylim(0, 105)
        ax.yaxis.grid(True, linestyle=":", linewidth=0.6)
        for side in ("top", "right"):
            ax.spines[side].set_visible(False)
    axes[0][0].set_ylabel("Success rate (%)")
    axes[0][-1].legend(fontsize=7, frameon=False)
    fig.suptitle(
        f"{results['task']}: success vs. the idle arm's motion ({results['num_episodes']} positions)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def parse_scales(text: str) -> list[float]:
    try:
        scales = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise EvalError(
            f"--scales must be comma-separated numbers, e.g. 0,1,2,4; got {text!r}"
        ) from None
    if not scales:
        raise EvalError("--scales is empty; e.g. --scales 0,1,2,4")
    if len(set(scales)) != len(scales):
        raise EvalError(f"--scales repeats a value: {text!r}")
    return scales


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.distraction",
        description="Closed-loop success vs. the idle arm's distraction: a scripted partner drives the idle arm "
        "at K times the demonstrations' idle motion, the policy drives the working arm "
        "(docs/EVALUATION.md, 'Distraction').",
        epilog="example: python -m experiments.distraction --task pick --checkpoint runs/pick/transformer "
        "--checkpoint runs/pick/baseline --scales 0,1,2,4 --num-episodes 1024 --seed 1000 --out results/distraction. "
        "--config.task.KEY=VALUE (repeatable) edits the task config the episodes run with (the first "
        "checkpoint's), as in experiments.evaluate, e.g. --config.task.episode_steps=150.",
    )
    p.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        required=True,
        help="training run directory (repeat: all models on the SAME initial positions)",
    )
    p.add_argument("--task", required=True, help="a task with an idle arm: pick | change_hands")
    p.add_argument(
        "--scales",
        default=",".join(f"{k:g}" for k in DEFAULT_SCALES),
        help="comma-separated K values (default 0,1,2,4)",
    )
    p.add_argument(
        "--num-episodes", type=int, default=1024, help="initial positions (default 1024)"
    )
    p.add_argument(
        "--seed",
        type=int,
        default=1000,
        help="sampler seed of the random initial positions (default 1000)",
    )
    p.add_argument(
        "--steps", type=int, default=None, help="control steps per episode (default: the task's)"
    )
    p.add_argument(
        "--chunk-size",
        type=int,
        default=None,
        help="worlds per compiled call (default: from memory)",
    )
    p.add_argument("--gaze-source", default="model", choices=("model", "true"))
    p.add_argument(
        "--which", default="best", choices=("best", "latest"), help="checkpoint to restore"
    )
    p.add_argument(
        "--out",
        required=True,
        help="output directory (replaces only a previous sweep's unless --force)",
    )
    p.add_argument("--force", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    return p


def run_cli(argv) -> dict:
    argv, overrides = take_overrides(sys.argv[1:] if argv is None else argv, "task")
    args = build_parser().parse_args(argv)
    scales = parse_scales(args.scales)
    check_args(args, check_out=check_out)
    check_partner(args.task, True, scales)
    ckpts = [inputs.load_checkpoint(c, args.task, None, args.which) for c in args.checkpoint]
    task = eval_task(args.task, ckpts, overrides)
    policies = [Policy("model", lb, ck) for lb, ck in zip(_labels(args.checkpoint), ckpts)]
    starts, seeds, _, ip = cli_starts(
        task, "random", int(args.num_episodes), args.seed, None, 0, 0.0, ""
    )
    results, _ = sweep(
        task,
        policies,
        starts,
        seeds,
        scales,
        steps=args.steps,
        chunk=args.chunk_size,
        progress=not args.no_progress,
        gaze_source=args.gaze_source,
    )
    results["initial_positions"] = ip
    check_out(args.out, args.force)
    with io.AtomicDir(args.out) as tmp:
        report.write_json(tmp.path(RESULTS), results)
        with open(tmp.path("distraction.md"), "w") as f:
            f.write(markdown(results, ip))
        plot(tmp.path("distraction.png"), results)
    return results


def summary_lines(results: dict) -> list[str]:
    out = []
    for b in results["models"]:
        cells = []
        for r in b["rows"]:
            k = "off" if r["scale"] == OFF else f"K={r['scale']:g}"
            cells.append(
                k + " " + "/".join(f"{100 * v['success_rate']:.0f}" for v in r["subtasks"].values())
            )
        out.append(f"{b['label']}: " + ", ".join(cells) + " (% per subtask)")
    out.append(f"wall {results['wall_time_s']:.0f} s")
    return out


def main(argv=None) -> int:
    return guarded_main(run_cli, summary_lines, argv)
