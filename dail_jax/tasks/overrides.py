"""The action-override protocol: programmed actions applied on top of ANY action source.

The evaluator (``evaluation.core.Evaluator``) calls :func:`task_override` once per task and
applies the result inside its scan; a task opts in with ``programmed_override()`` (KnotTying's
release and final tie, in ``tasks/knot_tying.py`` next to ``programmed_release``). The protocol
lives in the tasks layer so that tasks define their overrides without importing the evaluator.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp
import numpy as np

from dail_jax.sim import constants as C


class ActionOverride:
    """Task-provided programmed actions applied on top of ANY action source (the paper's KnotTying
    release and final tie). A task opts in by defining ``programmed_override() -> ActionOverride``.

    ``switches`` names the runtime on/off flags (passed to every call, so switching does not
    recompile); ``init`` gives one world's carry; ``apply`` edits one world's (action (14,),
    close (2,)) and returns the new carry; ``events`` maps the final carry to per-world int32
    "first step it fired" (-1 = never), reported per episode.
    """

    switches: tuple[str, ...] = ()

    @property
    def switch_defaults(self) -> dict:
        """Each switch's value when a call does not give it; its type (bool or float) is the switch's."""
        return {k: True for k in self.switches}

    def init(self, env_state, task_state):
        raise NotImplementedError

    def apply(self, on: dict, env_state, task_state, carry, action, close):
        raise NotImplementedError

    def events(self, carry) -> dict:
        return {}


@dataclasses.dataclass(frozen=True)
class ComposedOverride(ActionOverride):
    """Several overrides applied in order (e.g. release, then the final tie)."""

    parts: tuple

    @property
    def switches(self):
        return tuple(s for p in self.parts for s in p.switches)

    @property
    def switch_defaults(self):
        return {k: v for p in self.parts for k, v in p.switch_defaults.items()}

    def init(self, env_state, task_state):
        return tuple(p.init(env_state, task_state) for p in self.parts)

    def apply(self, on, env_state, task_state, carry, action, close):
        new = []
        for p, c in zip(self.parts, carry):
            action, close, c = p.apply(on, env_state, task_state, c, action, close)
            new.append(c)
        return action, close, tuple(new)

    def events(self, carry):
        out = {}
        for p, c in zip(self.parts, carry):
            out.update(p.events(c))
        return out


@dataclasses.dataclass(frozen=True)
class IdlePartnerOverride(ActionOverride):
    """The paper's distraction made a knob: with ``idle_partner`` on, a scripted partner drives the
    arm the task calls idle (``Task.idle_arms``) with the experts' idle motion (``Task.idle_offset``)
    at ``idle_scale`` times the default demonstrations' offsets and amplitudes (``config.idle`` at
    scale 1), whatever the policy outputs for that arm; the policy still reads that arm's states.
    A waiting arm rests about its home pose, gripper open; an arm that finished with an object
    keeps it closed about its hold pose, without tilting (as the experts). Off (the default), the
    policy drives both arms. Event: the first step the partner drove an arm."""

    task: Any = None

    @property
    def switches(self):
        return ("idle_partner", "idle_scale")

    @property
    def switch_defaults(self):
        return {"idle_partner": False, "idle_scale": 1.0}

    def init(self, env_state, task_state):
        return {
            "idle": jnp.zeros((2,), bool),
            "anchor": jnp.zeros((2, 3), jnp.float32),
            "fired": jnp.full((), -1, jnp.int32),
        }

    def apply(self, on, env_state, task_state, carry, action, close):
        task = self.task
        cfg = task.config
        idle, holding, anchor_now = task.idle_arms(env_state, task_state)
        idle = idle & on["idle_partner"]
        new = idle & ~carry["idle"]
        anchor = jnp.where(new[:, None], anchor_now, carry["anchor"])
        dp, de = task.idle_offset(task_state, on["idle_scale"])
        eul0 = jnp.broadcast_to(jnp.asarray(C.HOME_EULER, jnp.float32), (2, 3))
        tgt_eul = jnp.where(holding[:, None], eul0, eul0 + de)
        grip = jnp.where(holding, C.GRIPPER_CLOSE_CMD_DEG, cfg.get("open_deg", C.GRIPPER_OPEN_DEG))
        a, c = task.move_action(
            env_state,
            anchor + dp,
            tgt_eul,
            grip,
            holding.astype(jnp.float32),
            cfg.idle.max_dpos,
            cfg.idle.max_drot,
        )
        action = jnp.where(idle[:, None], a.reshape(2, 7), action.reshape(2, 7)).reshape(14)
        close = jnp.where(idle, c, close)
        fired = jnp.where(
            (carry["fired"] < 0) & jnp.any(idle), env_state.step, carry["fired"]
        ).astype(jnp.int32)
        return action, close, {"idle": idle, "anchor": anchor, "fired": fired}

    def events(self, carry):
        return {"idle_partner": carry["fired"]}


def switch_values(defaults: dict, given: dict | None) -> dict:
    """One call's override switches: each given value in its switch's type, the default otherwise.
    Keys this evaluator does not have are ignored, so one dict serves every task's evaluator."""
    out = {}
    for k, d in defaults.items():
        v = (given or {}).get(k, d)
        out[k] = (
            np.asarray(bool(v))
            if isinstance(d, (bool, np.bool_))
            else np.asarray(float(v), np.float32)
        )
    return out


def task_override(task) -> ActionOverride | None:
    """The task's programmed actions (``programmed_override``), then, for a task with an idle arm,
    the distraction partner (off unless switched on)."""
    hook = getattr(task, "programmed_override", None)
    parts = [hook()] if callable(hook) else []
    if getattr(task, "HAS_IDLE_ARM", False):
        parts.append(IdlePartnerOverride(task=task))
    parts = [p for p in parts if p is not None]
    if not parts:
        return None
    return parts[0] if len(parts) == 1 else ComposedOverride(tuple(parts))
