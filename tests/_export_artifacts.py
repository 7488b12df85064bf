"""Shared, session-cached smoke artifacts for tests/deploy/test_export.py and tests/deploy/test_deploy.py.

Exporting costs ~10 s (StableHLO) / ~20 s (ONNX) on this CPU, so each format is built once
per pytest session under the session's base temp dir and reused by both test files.
"""

from __future__ import annotations

import os

import jax
import numpy as np

from dail_jax.training.config import task_config


def smoke_config(task: str = "pick"):
    return task_config(task, "smoke")


def smoke_params(cfg):
    from dail_jax.models import get_model

    return {
        "gaze": get_model("gaze_mdn", cfg).init(jax.random.PRNGKey(0)),
        "policy": get_model(cfg.model.name, cfg).init(jax.random.PRNGKey(1)),
    }


def smoke_norm():
    """Non-trivial statistics (so that a missing (de)normalisation in the graph would show)."""
    rng = np.random.default_rng(3)
    state_mean = np.concatenate(
        [
            [0.5, 0.5],
            [0.4, 0.2, 0.25, -1, 0, 1, 0, 1, 0, 30],
            [0.4, -0.2, 0.25, -1, 0, 1, 0, 1, 0, 30],
        ]
    ).astype(np.float32)
    state_std = np.concatenate(
        [[0.1, 0.1], np.tile([0.05, 0.05, 0.05, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 20], 2)]
    )
    return {
        "state_mean": state_mean,
        "state_std": state_std.astype(np.float32),
        "action_mean": (rng.normal(size=14) * 1e-3).astype(np.float32),
        "action_std": np.abs(rng.normal(size=14) * 0.5 + 1.0).astype(np.float32),
    }


def artifact(tmp_path_factory, fmt: str) -> str:
    """Path of the session's smoke artifact (transformer, with attention rollout) in ``fmt``."""
    from dail_jax.deploy.export import export_policy

    out = os.path.join(str(tmp_path_factory.getbasetemp()), "artifacts", fmt)
    if not os.path.isfile(os.path.join(out, "metadata.json")):
        cfg = smoke_config()
        export_policy(cfg, smoke_params(cfg), smoke_norm(), out, fmt, attention=True)
    return out
