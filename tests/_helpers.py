"""Set-up shared by several test files: the smoke config with overrides, a CPU subprocess env, the
Pick demonstrations that tests/data/test_demos.py and tests/training/test_learning.py generate."""

from __future__ import annotations

import os

from dail_jax.training.config import load_config, set_override

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMOKE = os.path.join(ROOT, "experiments", "configs", "pick.py:smoke")

# Pick, 3 episodes in one batch of 3 worlds, 16 px, seed 7: the generator CLI tests and the learning
# tests' demo file use these, so they compile one rollout program (their files share an xdist
# group, tests/conftest.py, and the first compile is a persistent-cache hit for the others).
PICK_DEMOS = {"task": "pick", "num": 3, "batch_size": 3, "image_size": 16, "seed": 7}
PICK_DEMOS_XDIST_GROUP = "pick_demos_3x16"


def pick_demos_cli_args() -> list[str]:
    """``PICK_DEMOS`` as ``experiments.generate_demos`` arguments (progress bar off)."""
    return [a for k, v in PICK_DEMOS.items() for a in (f"--{k.replace('_', '-')}", str(v))] + [
        "--no-progress"
    ]


def smoke(**overrides):
    """The Pick smoke config, progress bars off, with ``key=value`` overrides as on the CLI."""
    cfg = load_config(SMOKE)
    cfg.train.progress = False
    for k, v in overrides.items():
        set_override(cfg, k, str(v))
    return cfg


def cpu_env(**extra) -> dict:
    """Environment for a CLI subprocess: CPU, no GL, the suite's persistent XLA cache."""
    env = dict(os.environ)
    env.update(
        JAX_PLATFORMS="cpu",
        MUJOCO_GL="disable",
        JAX_COMPILATION_CACHE_DIR=os.environ.get(
            "JAX_COMPILATION_CACHE_DIR", os.path.join(ROOT, ".jax_cache")
        ),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1",
    )
    env.update(extra)
    return env
