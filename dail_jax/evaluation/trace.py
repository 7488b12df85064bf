"""Per-step trace of a checkpoint in closed loop, with the scripted expert asked at every state the
policy visits (``python -m experiments.diagnose trace``).

The open-loop errors (``offline``) say how well a policy fits the demonstrations' frames; the
trace says where, closed loop, it leaves them (docs/TRAINING.md, "Why a policy fails"): for a few
worlds it records each control step's arm states, the policy's action and close signals, its gaze
and the operator gaze, the task's metrics (object heights, held flags), each subtask's condition at
that step, latched and scored, and what the expert would command from the same state. ``summarize`` turns that into one line per world:
per subtask when the condition first held, when it was lost again, whether it counted and how far
the policy's gaze was from the operator gaze before its grasp, and the first step at which
the policy's close signal disagreed with the expert's; ``aggregate`` sums that over the worlds.
"""

from __future__ import annotations

import numpy as np

from dail_jax.evaluation import recorded
from dail_jax.evaluation.core import Starts


# The trace's records: RecordingEvaluator's names (before each step) under the names the summary,
# the --npz file and docs/TRAINING.md use.
_TRACE_NAMES = {
    "arm": "arm",
    "policy_action": "action",
    "policy_close": "close",
    "gaze": "gaze",
    "operator_gaze": "operator_gaze",
    "expert_action": "expert_action",
    "expert_close": "expert_close",
    "condition": "condition",
    "latched": "latched",
    "counted": "counted",
}


def trace(
    task, ckpt: dict, starts: Starts, *, steps: int | None = None, gaze_source: str = "model"
) -> dict:
    """Closed loop of ``ckpt`` (inputs.load_checkpoint) from ``starts`` in one call, the policy
    acting at every step; returns {name: (worlds, steps, ...) numpy array}: ``arm``, the policy's
    ``action``, ``close`` and ``gaze``, ``operator_gaze``, ``expert_action``, ``expert_close``,
    each subtask's ``condition``, ``latched`` and ``counted`` flags and ``metric/NAME``, all at
    the state the step starts from (``recorded.RecordingEvaluator``, the program DAgger collects
    with)."""
    rec = recorded.record(task, ckpt, starts, steps=steps, gaze_source=gaze_source)
    out = {new: rec[old] for old, new in _TRACE_NAMES.items()}
    out.update({k: x for k, x in rec.items() if k.startswith("metric/")})
    return out


def _first(mask: np.ndarray) -> int | None:
    i = np.flatnonzero(mask)
    return int(i[0]) if i.size else None


def summarize(task, rec: dict, image_size: int = 1) -> list[dict]:
    """Per world: for each subtask the step its condition first held (``first_held``), the first
    later step it no longer held (``lost``; Pick: the fruit fell or was put down), the step it
    counted (``counted``, cumulative and persistent scoring), and ``gaze_err``: the median distance
    (in pixels of an ``image_size`` image) between the policy's gaze and the operator gaze while the
    subtask was approached, i.e. from the step the previous subtask first held, if it counted (the
    first subtask: step 0), up to the policy's next grasp (a close signal rising), this one's first hold or the
    end, whichever comes first (None where the previous never counted); and the first step the
    policy's close signal disagreed with the expert's at the same state (``close_disagrees``)."""
    names = task.subtask_names
    steps = rec["arm"].shape[1]
    err = np.linalg.norm((rec["gaze"] - rec["operator_gaze"]) * float(image_size), axis=-1)
    closed = np.asarray(rec["close"]) > 0.5
    rises = np.zeros(closed.shape[:2], bool)
    rises[:, 1:] = np.any(closed[:, 1:] & ~closed[:, :-1], axis=-1)  # a grasp starts at t
    out = []
    for w in range(rec["arm"].shape[0]):
        subs, start = {}, 0
        for j, name in enumerate(names):
            held_now = np.asarray(rec["condition"][w, :, j], bool)  # the detector at each step
            first = _first(held_now)
            lost = None if first is None else _first(~held_now[first:])
            counted = _first(rec["counted"][w, :, j])
            gaze_err = None
            if start is not None:
                grasp = _first(rises[w, start + 1 :])
                end = min(
                    steps if first is None else first,
                    steps if grasp is None else start + 1 + grasp,
                )
                gaze_err = float(np.median(err[w, start : max(end, start + 1)]))
            subs[name] = {
                "first_held": first,
                "lost": None if lost is None else first + lost,
                "counted": counted,
                "gaze_err": gaze_err,
            }
            start = first if counted is not None else None  # the next approach starts at the hold
        disagree = np.any(rec["close"][w] != rec["expert_close"][w], axis=-1)
        out.append({"world": w, "subtasks": subs, "close_disagrees": _first(disagree)})
    return out


def aggregate(summary: list[dict]) -> list[str]:
    """One line per subtask over all worlds: how many reached it (the previous subtask counted),
    held and counted it, and the median of the worlds' ``gaze_err`` among those that counted it
    and those that did not: a gaze predictor that sends the grasp astray shows as a gap."""
    lines = []
    for name in summary[0]["subtasks"] if summary else ():
        d = [s["subtasks"][name] for s in summary]
        reached = [x for x in d if x["gaze_err"] is not None]
        med = lambda xs: f"{np.median(xs):.1f} px" if xs else "-"
        ok = [x["gaze_err"] for x in reached if x["counted"] is not None]
        bad = [x["gaze_err"] for x in reached if x["counted"] is None]
        lines.append(
            f"{name}: attempted in {len(reached)} of {len(d)} worlds, held in "
            f"{sum(x['first_held'] is not None for x in d)}, counted in "
            f"{sum(x['counted'] is not None for x in d)}; median gaze error before the grasp: "
            f"{med(ok)} where counted, {med(bad)} where not"
        )
    return lines


def format_summary(summary: list[dict]) -> list[str]:
    lines = []
    for s in summary:
        parts = []
        for name, d in s["subtasks"].items():
            held = (
                "never held"
                if d["first_held"] is None
                else (
                    f"held at {d['first_held']}"
                    + ("" if d["lost"] is None else f", lost at {d['lost']}")
                )
            )
            gaze = "" if d.get("gaze_err") is None else f", gaze off by {d['gaze_err']:.1f} px"
            parts.append(
                f"{name}: {held}, "
                + ("not counted" if d["counted"] is None else f"counted at {d['counted']}")
                + gaze
            )
        cd = s["close_disagrees"]
        parts.append(
            "close signal as the expert's throughout"
            if cd is None
            else f"close differs from the expert's at {cd}"
        )
        lines.append(f"world {s['world']}: " + "; ".join(parts))
    return lines
