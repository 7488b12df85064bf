"""Label replay: recorded episodes re-run through the evaluator's action path.

The first check of docs/TRAINING.md's "Why a policy fails": if a policy that outputs exactly the
recorded labels cannot redo the demonstrations, no trained model can, and the fault is in the
conventions shared by the data and the evaluator (action layout, units, normalisation, gripper
close), not in learning.

Each episode restarts from its stored ``initial_qpos``/``initial_qvel`` (as
``--initial-positions dataset``), and the evaluator's ``replay`` source feeds its recorded
actions, step by step, through the path a model's output takes (normalised with the
checkpoint's statistics and mapped back when ``norm`` is given, then the programmed override,
the Cartesian controller and the physics). The detectors score it as any policy.

``which="executed"`` replays what the generator sent to the controller (label + injected
noise): this must reproduce the recording (same physics, same actions). ``which="action"``
replays the clean labels open loop: where noise was injected the world drifts from the
recording, so it measures how much a perfect-but-blind imitation of the labels can do.
``which="realised"`` replays the paper's labels a_t = s_{t+1} - s_t (``data.realised_action``,
what ``dataset.label=realised`` trains on) as commands, open loop likewise.
"""

from __future__ import annotations

import numpy as np

from dail_jax.data import open_dataset, realised_action
from dail_jax.evaluation import inputs
from dail_jax.evaluation.core import EvalError, Evaluator

WHICH = ("executed", "action", "realised")


def recorded_actions(ds, ids, steps: int, which: str = "executed") -> dict:
    """{"action": (N, steps, 14), "close": (N, steps, 2), "length": (N,)}; past an episode's end
    the action is 0 (hold still) and the close signal keeps its last value."""
    if which not in WHICH:
        raise EvalError(f"unknown replay source {which!r}; valid: {', '.join(WHICH)}")
    n = len(ids)
    act = np.zeros((n, steps, 14), np.float32)
    close = np.zeros((n, steps, 2), np.float32)
    length = np.zeros((n,), np.int64)
    for j, i in enumerate(ids):
        low = ds.lowdim(int(i))
        a = {
            "executed": lambda: ds.executed_action(int(i)),
            "action": lambda: low["action"],
            "realised": lambda: realised_action(low["state"]),
        }[which]()
        c = np.asarray(low["gripper_close"], np.float32)
        t = min(len(a), steps)
        act[j, :t] = a[:t]
        close[j, :t] = c[:t]
        close[j, t:] = c[t - 1]
        length[j] = t
    return {"action": act, "close": close, "length": length}


def replay(
    task,
    path: str,
    episodes=None,
    *,
    which: str = "executed",
    norm=None,
    steps: int | None = None,
    progress: bool = False,
) -> dict:
    """Replay episodes of the dataset at ``path`` (default: all) closed loop in the evaluator.

    Returns {"episodes", "recorded_success" (N, S), "replayed_success" (N, S), "agree" (N, S),
    "rate_recorded", "rate_replayed" (S,), "subtasks"}."""
    ds = open_dataset(path)
    try:
        if ds.meta.task != task.name:
            raise EvalError(f"dataset {path} is for task {ds.meta.task!r}, not {task.name!r}")
        ids = np.arange(ds.num_episodes) if episodes is None else np.asarray(episodes, np.int64)
        steps = int(task.episode_steps if steps is None else steps)
        if steps < 1:
            raise EvalError(f"steps must be >= 1, got {steps} (None: the task's episode length)")
        starts, _ = inputs.episode_starts(task, ds, ids)
        rec = recorded_actions(ds, ids, steps, which)
        recorded = np.stack([np.asarray(ds.episode_attrs(int(i))["success"], bool) for i in ids])
    finally:
        ds.close()
    ev = Evaluator(task, "replay", steps=steps)
    out, _, _ = ev.run(
        {"action": rec["action"], "close": rec["close"]},
        norm,
        starts,
        progress=progress,
        desc=f"replay {which}",
    )
    got = np.asarray(out["achieved"], bool)
    return {
        "episodes": ids,
        "subtasks": task.subtask_names,
        "recorded_success": recorded,
        "replayed_success": got,
        "agree": recorded == got,
        "rate_recorded": recorded.mean(0),
        "rate_replayed": got.mean(0),
        "which": which,
        "steps": steps,
    }
