"""The model evaluator whose scan records every control step of every world (``RecordingEvaluator``):
the closed-loop trace (``evaluation.trace``, ``python -m experiments.diagnose trace``) and DAgger's
collection (``evaluation.dagger``) both run it, so one compiled program serves the two.

At each step it records what the policy saw and did, what the scripted expert would command from
the same state, the detectors and metrics at that state, and, after the step, what was executed
and how the episode stands. What is executed is the policy's action or, with probability
``which`` / 100 per world and step, the expert's (DAgger's beta, Ross et al.'s mixture; 0 for a
trace): ``which`` is a runtime argument, so every mixture is the same program.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dail_jax.evaluation.core import Evaluator, Starts, run_recorded


class RecordingEvaluator(Evaluator):
    """Records per step, before the step: ``images`` (head_left), ``arm``, ``operator_gaze`` (the
    task's synthetic gaze), the policy's ``gaze``, ``policy_action`` and ``policy_close``, the
    expert's ``expert_action`` and ``expert_close``, ``subtask``, ``qpos``, ``qvel``, each subtask's
    ``condition`` (the detector), ``latched`` and ``counted`` flags and ``metric/NAME``; after the
    step: the ``executed`` action and close signal (``executed_close``), and ``latched_after``,
    ``counted_after`` and ``failed_after``."""

    def _program(self, params, norm, carry, keys, switches, which):
        task, v = self.task, jax.vmap
        beta = which.astype(jnp.float32) / 100.0

        def body(carry, t):
            s, ts, oc = carry
            ts, g_synth, img, arm = self._sense(s, ts)
            action, close, gaze = self._act_model(params, norm, img, arm, g_synth)
            expert_action, expert_close = v(task.expert)(s, ts, keys[:, t])
            u = v(lambda k: jax.random.uniform(jax.random.fold_in(k, 0xDA)))(keys[:, t])
            use_expert = (u < beta)[:, None]
            executed = jnp.where(use_expert, expert_action, action)
            executed_close = jnp.where(use_expert, expert_close, close)
            rec = {
                "images": img,
                "arm": arm,
                "operator_gaze": g_synth,
                "gaze": gaze,
                "policy_action": action,
                "policy_close": close,
                "expert_action": expert_action,
                "expert_close": expert_close,
                "subtask": v(task.current_subtask)(ts),
                "qpos": s.data.qpos,
                "qvel": s.data.qvel,
                "condition": v(task.detect)(s, ts),
                "latched": ts.achieved,
                "counted": ts.success,
                **{f"metric/{k}": x for k, x in v(task.metrics)(s, ts).items()},
            }
            s, ts, oc = self._advance(switches, s, ts, oc, executed, executed_close)
            rec.update(
                executed=executed,
                executed_close=executed_close,
                latched_after=ts.achieved,
                counted_after=ts.success,
                failed_after=s.failed,
            )
            return (s, ts, oc), rec

        last, rec = jax.lax.scan(body, carry, jnp.arange(self.steps, dtype=jnp.int32))
        return self._for_finish(last), rec


def record(
    task,
    ckpt: dict,
    starts: Starts,
    *,
    steps: int | None = None,
    beta_percent: int = 0,
    gaze_source: str = "model",
) -> dict:
    """Closed loop of ``ckpt`` (inputs.load_checkpoint) from ``starts`` in one call, the expert's
    action executed at ``beta_percent`` % of the steps; -> {name: (worlds, steps, ...) numpy array}
    with ``RecordingEvaluator``'s names."""
    ev = RecordingEvaluator(
        task, "model", model_config=ckpt["config"], steps=steps, gaze_source=gaze_source
    )
    return run_recorded(ev, ckpt, starts, which=int(beta_percent))
