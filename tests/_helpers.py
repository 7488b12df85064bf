"""Set-up shared by several test files: the smoke config with overrides, a CPU subprocess env."""

from __future__ import annotations

import os

from dail_jax.training.config import load_config, set_override

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMOKE = os.path.join(ROOT, "experiments", "configs", "pick.py:smoke")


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
