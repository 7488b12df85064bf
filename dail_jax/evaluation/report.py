"""Scoring and the output files: results.json, episodes.jsonl, summary.md (+ plots.py's figures).

Success is the evaluator's ``achieved``: cumulative and persistent (``tasks.base.score_step``:
subtask k counts once its condition has held ``config.success_hold_steps`` consecutive steps after
subtasks 1..k-1 counted). ``latched`` (condition met at any step, each subtask on its own) is
reported beside it (per episode, and ``steps`` in results.json), never as the success rate.

Failure reasons per episode: ``nonfinite`` (the sim went NaN/Inf: ``EnvState.failed`` with
``FAIL_NONFINITE``; the world was frozen, the rest of the batch ran on), ``timeout`` (the episode
ended before every subtask succeeded), or None. Success rates count every episode (a failed
world counts as not succeeded); task metrics (BoxPush errors) are summarised over the finite
values only, with their count.
"""

from __future__ import annotations

import json
import math

import numpy as np

from dail_jax.evaluation import stats
from dail_jax.sim import constants as C

# Continuous per-episode metrics summarised as median + IQR (and compared with paired bootstrap).
TASK_METRICS = {
    "box_push": ("orientation_error_deg", "top_left_error_mm", "top_right_error_mm"),
}
FAIL_NAMES = {C.FAIL_NONFINITE: "nonfinite"}


def task_metric_names(task) -> tuple[str, ...]:
    return tuple(getattr(task, "REPORT_METRICS", TASK_METRICS.get(task.name, ())))


def _py(x):
    """numpy scalar -> JSON-able python (NaN/Inf -> None)."""
    x = np.asarray(x)
    if x.dtype == np.bool_:
        return bool(x)
    if np.issubdtype(x.dtype, np.integer):
        return int(x)
    f = float(x)
    return f if math.isfinite(f) else None


def failure_reasons(out: dict) -> list:
    failed = np.asarray(out["failed"])
    code = np.asarray(out["fail_reason"])
    done = np.asarray(out["achieved"]).all(-1)
    return [
        FAIL_NAMES.get(int(c), f"failed_{int(c)}") if f else (None if d else "timeout")
        for f, c, d in zip(failed, code, done)
    ]


def episode_records(task, out: dict, seeds, label: str, sources=None) -> list[dict]:
    names = task.subtask_names
    reasons = failure_reasons(out)
    recs = []
    mnames = sorted(out["metrics"])
    for i in range(len(seeds)):
        sub = {}
        for j, n in enumerate(names):
            ok = bool(out["achieved"][i, j])
            sub[n] = {"success": ok, "first_step": int(out["first_step"][i, j]) if ok else None}
            if "latched" in out:  # condition met at any step, order-free (not the score)
                met = bool(out["latched"][i, j])
                sub[n].update(
                    latched=met, latched_step=int(out["latched_step"][i, j]) if met else None
                )
        r = {"model": label, "episode": i, "seed": int(seeds[i])}
        if sources is not None:
            r["initial_position"] = sources[i]
        r.update(
            subtasks=sub,
            success_all=all(s["success"] for s in sub.values()),
            metrics={
                k: _py(out["metrics"][k][i])
                for k in mnames
                if not k.startswith(("success_", "first_step_"))
            },
            failure=reasons[i],
        )
        if out.get("events"):
            r["programmed"] = {
                k: (int(v[i]) if int(v[i]) >= 0 else None) for k, v in out["events"].items()
            }
        recs.append(r)
    return recs


def summarize(task, out: dict, seeds) -> dict:
    """Per-model block of results.json: subtask rates with Wilson CIs, metrics, failed worlds."""
    n = len(seeds)
    achieved = np.asarray(out["achieved"], bool)
    subs = {}
    for j, name in enumerate(task.subtask_names):
        k = int(achieved[:, j].sum())
        subs[name] = {
            "success_rate": k / n if n else float("nan"),
            "successes": k,
            "ci95": list(stats.wilson_interval(k, n)),
        }
    k_all = int(achieved.all(-1).sum())
    subs_all = {
        "success_rate": k_all / n if n else float("nan"),
        "successes": k_all,
        "ci95": list(stats.wilson_interval(k_all, n)),
    }
    metrics = {
        m: stats.median_iqr(out["metrics"][m])
        for m in task_metric_names(task)
        if m in out["metrics"]
    }
    reasons = failure_reasons(out)
    failed = [
        {"episode": i, "seed": int(seeds[i]), "reason": r}
        for i, r in enumerate(reasons)
        if r is not None
    ]
    counts = {}
    for f in failed:
        counts[f["reason"]] = counts.get(f["reason"], 0) + 1
    events = {}
    for k, v in (out.get("events") or {}).items():
        events[k] = {"fired": int((np.asarray(v) >= 0).sum())}
    return {
        "subtasks": subs,
        "all": subs_all,
        "metrics": metrics,
        "failed_worlds": failed,
        "failure_counts": counts,
        "programmed": events,
        "steps": step_summary(task, out),
    }


def step_summary(task, out: dict) -> dict:
    """Per subtask: the median control step it counted at (over the episodes where it did) and,
    where the evaluator gave them, the latched numbers (condition met at ANY step, each subtask
    on its own: not the score) with their median first step."""
    res = {}
    for j, name in enumerate(task.subtask_names):
        ok = np.asarray(out["achieved"], bool)[:, j]
        st = np.asarray(out["first_step"])[:, j]
        r = {"median_success_step": float(np.median(st[ok])) if ok.any() else None}
        if "latched" in out:
            met = np.asarray(out["latched"], bool)[:, j]
            lst = np.asarray(out["latched_step"])[:, j]
            r.update(
                latched=int(met.sum()),
                latched_rate=float(met.mean()) if len(met) else None,
                median_latched_step=float(np.median(lst[met])) if met.any() else None,
            )
        res[name] = r
    return res


def compare(task, outs: list[dict], labels: list[str]) -> list[dict]:
    """Paired comparison of every model against the first (same initial positions, same order)."""
    res = []
    a = outs[0]
    for b, lb in zip(outs[1:], labels[1:]):
        entry = {"a": labels[0], "b": lb, "subtasks": {}, "metrics": {}}
        for j, name in enumerate(task.subtask_names):
            entry["subtasks"][name] = stats.paired_difference(
                a["achieved"][:, j], b["achieved"][:, j]
            )
        entry["subtasks"]["all"] = stats.paired_difference(
            a["achieved"].all(-1), b["achieved"].all(-1)
        )
        for m in task_metric_names(task):
            if m in a["metrics"]:
                entry["metrics"][m] = stats.bootstrap_median_diff(a["metrics"][m], b["metrics"][m])
        res.append(entry)
    return res


def json_clean(obj):
    """Nested dicts/lists of numpy or python scalars -> plain JSON values (NaN/Inf -> None)."""
    if isinstance(obj, dict):
        return {k: json_clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_clean(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def _pct(x):
    return (
        "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{100 * x:.1f}%"
    )


def summary_markdown(results: dict) -> str:
    models = results["models"]
    subs = list(models[0]["subtasks"])
    lines = [
        f"# Evaluation: {results['task']}",
        "",
        f"{results['num_episodes']} episodes ({results['initial_positions']['source']} initial positions, "
        f"{results['initial_positions']['distinct']} distinct), {results['steps']} control steps, "
        f"device {results['device']['platform']} x{results['device']['count']} "
        f"({', '.join(results['device']['kinds'])}).",
        "",
        "## Success rate (95% Wilson interval)",
        "",
        "| model | policy | " + " | ".join(subs) + " | all | failed (nonfinite / timeout) |",
        "|---" * (len(subs) + 4) + "|",
    ]
    for m in models:
        cells = [
            f"{_pct(s['success_rate'])} [{_pct(s['ci95'][0])}, {_pct(s['ci95'][1])}]"
            for s in list(m["subtasks"].values()) + [m["all"]]
        ]
        fc = m["failure_counts"]
        lines.append(
            f"| {m['label']} | {m['policy']} | "
            + " | ".join(cells)
            + f" | {fc.get('nonfinite', 0)} / {fc.get('timeout', 0)} |"
        )
    if models[0]["metrics"]:
        names = list(models[0]["metrics"])
        lines += [
            "",
            "## Task metrics (median [IQR])",
            "",
            "| model | " + " | ".join(names) + " |",
            "|---" * (len(names) + 1) + "|",
        ]
        for m in models:
            cells = []
            for k in names:
                s = m["metrics"][k]
                med = s["median"]
                cells.append(
                    "n/a"
                    if med is None
                    else f"{med:.2f} [{s['iqr'][0]:.2f}, {s['iqr'][1]:.2f}] (n={s['n']})"
                )
            lines.append(f"| {m['label']} | " + " | ".join(cells) + " |")
    if results.get("comparison"):
        lines += [
            "",
            "## Paired comparison (same initial positions)",
            "",
            "Success-rate difference a - b with Newcombe's paired 95% interval; "
            "a_only / b_only = episodes only that model solved.",
            "",
            "| a | b | subtask | diff | 95% CI | a_only | b_only |",
            "|---|---|---|---|---|---|---|",
        ]
        for c in results["comparison"]:
            for name, d in c["subtasks"].items():
                lo, hi = d["ci95"]
                lines.append(
                    f"| {c['a']} | {c['b']} | {name} | {_pct(d['diff'])} | [{_pct(lo)}, {_pct(hi)}] | "
                    f"{d['a_only']} | {d['b_only']} |"
                )
            for name, d in c["metrics"].items():
                lo, hi = d["ci95"]
                f = lambda x: "n/a" if x is None else f"{x:.2f}"
                lines.append(
                    f"| {c['a']} | {c['b']} | median {name} | {f(d['diff'])} | [{f(lo)}, {f(hi)}] "
                    f"(paired bootstrap) | | |"
                )
    w = results["wall_time"]
    lines += ["", f"Wall time: compile {w['compile_s']:.1f} s, run {w['run_s']:.1f} s.", ""]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- JSON output


def write_json(path: str, obj) -> None:
    with open(path, "w") as f:
        json.dump(json_clean(obj), f, indent=2, allow_nan=False)
        f.write("\n")


def write_jsonl(path: str, records) -> None:
    with open(path, "w") as f:
        for r in records:
            f.write(json.dumps(json_clean(r), allow_nan=False) + "\n")
