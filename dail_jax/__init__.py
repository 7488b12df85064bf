"""dail_jax: Transformer-based deep imitation learning for dual-arm manipulation in JAX/MJX.

Importing the package has no side effects; an entry point calls ``dail_jax.runtime.setup()``
(XLA flags, compile cache, third-party noise) before its first JAX computation.

Layout (docs/ARCHITECTURE.md), lowest layer first: ``runtime`` and ``io`` (process set-up, atomic
outputs), ``sim``, ``tasks``, ``data``, ``models``, ``training``, ``evaluation``, ``analysis``
and ``deploy``, ``reproduce``.
"""

import importlib
import warnings

__version__ = "0.1.0"

# The modules that lived at the top of the package before the subpackages, for one release:
# ``from dail_jax import train`` still works and warns (``import dail_jax.train`` does not).
MOVED = {
    "attention": "dail_jax.analysis.rollout",
    "attention_analysis": "dail_jax.analysis.collect",
    "cli": "dail_jax.runtime",
    "config": "dail_jax.training.config",
    "demos": "dail_jax.data.generate",
    "export": "dail_jax.deploy.export",
    "losses": "dail_jax.training.losses",
    "robot": "dail_jax.deploy.robot",
    "stats": "dail_jax.evaluation.stats",
    "train": "dail_jax.training.loop",
    "train_data": "dail_jax.training.data",
    "video": "dail_jax.data.video",
}


def __getattr__(name):
    if name in MOVED:
        warnings.warn(
            f"dail_jax.{name} moved to {MOVED[name]}; the old name goes in the next release",
            DeprecationWarning,
            stacklevel=2,
        )
        return importlib.import_module(MOVED[name])
    raise AttributeError(f"module 'dail_jax' has no attribute {name!r}")
