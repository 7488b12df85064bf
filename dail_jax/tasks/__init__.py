"""Tasks: one file each (scene, sampler, subtask detectors, expert, gaze target, metrics).

``get_task(name, config=None)`` builds a task by name; ``default_config(name)``
gives its config (ml_collections) to edit before building.
"""

from __future__ import annotations

import importlib

# name -> (module, class). ChangeHands / KnotTying register here when they exist.
_REGISTRY = {
    "pick": ("dail_jax.tasks.pick", "Pick"),
    "box_push": ("dail_jax.tasks.box_push", "BoxPush"),
    "change_hands": ("dail_jax.tasks.change_hands", "ChangeHands"),
    "knot_tying": ("dail_jax.tasks.knot_tying", "KnotTying"),
}

# The paper's demonstration counts (Table I), the default for generate_demos.
PAPER_DEMO_COUNTS = {"pick": 1030, "box_push": 460, "change_hands": 256}
# KnotTying's subtasks in their order (the paper recorded and trained one dataset each), and
# their demonstration counts.
KNOT_TYING_SUBTASKS = ("pick_up", "grasp", "pull_out", "release_and_pick")
KNOT_TYING_DEMO_COUNTS = dict(zip(KNOT_TYING_SUBTASKS, (1858, 2251, 607, 1950)))


def paper_demo_count(task: str, overrides=None) -> int:
    """The paper's count for a task (KnotTying: for the subtask chosen by init_subtask == last_subtask;
    for another range, the largest subtask count, 2,251: a full episode holds every subtask once, so
    that many episodes give each subtask at least as many demonstrations as the paper had)."""
    o = overrides or {}
    if task == "knot_tying":
        sub = o.get("init_subtask")
        if sub is not None and sub == o.get("last_subtask") and sub in KNOT_TYING_DEMO_COUNTS:
            return KNOT_TYING_DEMO_COUNTS[sub]
        return max(KNOT_TYING_DEMO_COUNTS.values())
    return PAPER_DEMO_COUNTS.get(task, 100)


def task_names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def _cls(name: str):
    if name not in _REGISTRY:
        raise ValueError(f"unknown task {name!r}; available: {', '.join(_REGISTRY)}")
    mod, cls = _REGISTRY[name]
    return getattr(importlib.import_module(mod), cls)


def has_idle_arm(name: str) -> bool:
    """Whether one arm of the task waits or holds while the other works (``Task.HAS_IDLE_ARM``)."""
    return bool(_cls(name).HAS_IDLE_ARM)


def default_config(name: str):
    return _cls(name).default_config()


def get_task(name: str, config=None):
    return _cls(name)(config)
