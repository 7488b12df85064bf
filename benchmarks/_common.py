"""What every ``benchmarks/*.py`` script needs before its own imports, and its list arguments.

Imported first (``import _common``, found because Python puts the script's folder on
``sys.path``): the scripts run as ``python benchmarks/X.py`` from a checkout, installed or not, so
the checkout goes on ``sys.path``; and XLA's flags are set before JAX's first computation
(``dail_jax/runtime.py``: XLA:CPU's concurrency-optimized scheduler off, docs/BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from dail_jax import runtime  # noqa: E402

runtime.setup_xla()


def ints(s: str, minimum: int | None = None, nonempty: bool = False) -> list[int]:
    """Comma-separated integers (``''`` and empty items skipped: ``''`` is none), for argparse's
    ``type=``: a bad value is one ``error: argument --X: ...`` line."""
    try:
        out = [int(x) for x in s.split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers like 64,256, got {s!r}"
        ) from None
    if nonempty and not out:
        raise argparse.ArgumentTypeError(f"expected at least one integer, got {s!r}")
    if minimum is not None and out and min(out) < minimum:
        raise argparse.ArgumentTypeError(f"expected integers >= {minimum}, got {s!r}")
    return out


def sizes(s: str) -> list[int]:
    """``ints`` of batch or world sizes, each >= 1 (``''`` = none)."""
    return ints(s, minimum=1)


def names(s: str) -> list[str]:
    """Comma-separated names, empty items skipped."""
    return [x for x in s.split(",") if x]


def random_model(cfg) -> tuple[dict, dict]:
    """(params, norm) of a random-initialised gaze MDN and ``cfg``'s policy, with identity
    normalisation statistics: throughput, memory and latency do not depend on the weights.
    JAX is imported here, not above: this module runs before the scripts' JAX (its flags)."""
    import jax
    import numpy as np

    from dail_jax.models import get_model

    params = {
        "gaze": get_model("gaze_mdn", cfg).init(jax.random.PRNGKey(0)),
        "policy": get_model(cfg.model.name, cfg).init(jax.random.PRNGKey(1)),
    }
    norm = {
        "state_mean": np.zeros(22, np.float32),
        "state_std": np.ones(22, np.float32),
        "action_mean": np.zeros(14, np.float32),
        "action_std": np.full(14, 0.01, np.float32),
    }
    return params, norm
