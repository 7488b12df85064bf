"""Per-step trace of a checkpoint in closed loop, with the scripted expert asked at every state the
policy visits (``python -m experiments.diagnose trace``).

The learning ladder's open-loop rung says how well a policy fits the demonstrations' frames; this
one says where, closed loop, it leaves them: for a few worlds it records each control step's arm
states, the policy's action and close signals, its gaze and the operator gaze, the task's metrics
(object heights, held flags), each subtask's condition at that step, latched and scored, and what
the expert would command from the same state. ``summarize`` turns that into one line per world:
per subtask when the condition first held, when it was lost again and whether it counted, and the
first step at which the policy's close signal disagreed with the expert's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dail_jax.evaluation.core import Evaluator, Starts, num_worlds, switch_values, take


class TraceEvaluator(Evaluator):
    """The model evaluator whose scan also returns the per-step records of every world."""

    def _program(self, params, norm, carry, keys, switches, which):
        task, v = self.task, jax.vmap

        def body(carry, t):
            s, ts, oc = carry
            ts, g_synth, img, arm = self._sense(s, ts)
            action, close, gaze = self._act_model(params, norm, img, arm, g_synth)
            expert_action, expert_close = v(task.expert)(s, ts, keys[:, t])
            rec = {
                "arm": arm,
                "action": action,
                "close": close,
                "gaze": gaze,
                "operator_gaze": g_synth,
                "expert_action": expert_action,
                "expert_close": expert_close,
                "condition": v(task.detect)(s, ts),
                "latched": ts.achieved,
                "counted": ts.success,
                **{f"metric/{k}": x for k, x in v(task.metrics)(s, ts).items()},
            }
            oc, ctrl = self._control(switches, s, ts, oc, action, close)
            s, ts = self._settle(s, ts, self._substeps(s.data, ctrl))
            return (s, ts, oc), rec

        last, rec = jax.lax.scan(body, carry, jnp.arange(self.steps, dtype=jnp.int32))
        return self._for_finish(last), rec


def trace(
    task, ckpt: dict, starts: Starts, *, steps: int | None = None, gaze_source: str = "model"
) -> dict:
    """Closed loop of ``ckpt`` (inputs.load_checkpoint) from ``starts`` in one call; returns
    {name: (worlds, steps, ...) numpy array} (the names of ``TraceEvaluator``'s records)."""
    ev = TraceEvaluator(
        task, "model", model_config=ckpt["config"], steps=steps, gaze_source=gaze_source
    )
    n = num_worlds(starts)
    chunk = int(np.ceil(n / ev.num_devices) * ev.num_devices)
    program = ev.compile(ckpt["params"], ckpt["norm"], starts, chunk)
    if chunk != n:  # pad with copies of the first world (a multiple of the device count)
        starts = take(starts, np.concatenate([np.arange(n), np.zeros(chunk - n, int)]))
    put = lambda x: jax.device_put(x, ev.replicated)
    _, rec = program(
        put(ckpt["params"]),
        put(ckpt["norm"]),
        starts,
        put(switch_values(ev.switch_defaults, None)),
        put(np.int32(0)),
    )
    return {k: np.swapaxes(np.asarray(x), 0, 1)[:n] for k, x in jax.device_get(rec).items()}


def _first(mask: np.ndarray) -> int | None:
    i = np.flatnonzero(mask)
    return int(i[0]) if i.size else None


def summarize(task, rec: dict) -> list[dict]:
    """Per world: for each subtask the step its condition first held (``first_held``), the first
    later step it no longer held (``lost``; Pick: the fruit fell or was put down), the step it
    counted (``counted``, cumulative and persistent scoring); and the first step the policy's
    close signal disagreed with the expert's at the same state (``close_disagrees``)."""
    names = task.subtask_names
    out = []
    for w in range(rec["arm"].shape[0]):
        subs = {}
        for j, name in enumerate(names):
            held_now = np.asarray(
                rec["condition"][w, :, j], bool
            )  # the task's detector at each step
            first = _first(held_now)
            lost = None if first is None else _first(~held_now[first:])
            subs[name] = {
                "first_held": first,
                "lost": None if lost is None else first + lost,
                "counted": _first(rec["counted"][w, :, j]),
            }
        disagree = np.any(rec["close"][w] != rec["expert_close"][w], axis=-1)
        out.append({"world": w, "subtasks": subs, "close_disagrees": _first(disagree)})
    return out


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
            parts.append(
                f"{name}: {held}, "
                + ("not counted" if d["counted"] is None else f"counted at {d['counted']}")
            )
        cd = s["close_disagrees"]
        parts.append(
            "close signal as the expert's throughout"
            if cd is None
            else f"close differs from the expert's at {cd}"
        )
        lines.append(f"world {s['world']}: " + "; ".join(parts))
    return lines
