"""Model registry: ``get_model(name, config)`` -> a pair of pure functions.

Every model is ``init(key) -> params`` and ``apply(params, ...) -> dict``
over an explicit parameter pytree (Flax linen modules used functionally, no
mutable collections), so training, evaluation, attention analysis and export
all call the same ``apply``.

Policies (``transformer``, ``baseline``, ``baseline_gap``):
    apply(params, crop, state, *, train=False, rng=None, return_attention=False)
    crop (B, c, c, 3) float in [0, 1]; state (B, 22) normalised
    -> {"action": (B, 14), "gripper_logit": (B, 2)[, "attention": (L, B, heads, 23, 23)]}
Gaze (``gaze_mdn``):
    apply(params, image, grippers) -> {"mu", "sigma", "rho", "log_p"}

``config`` is the full run config (``config.model``, ``config.gaze``,
``config.dataset.image_size``). A baseline hidden width of 0 means "solve
for the width that gives the Transformer's parameter count" for the
config's task and crop size. Every policy has a dropout rate in the config
(``policy_dropout``: ``model.dropout`` for the Transformer,
``model.baseline_dropout`` / ``model.baseline_gap_dropout``), active only with
``train=True`` and an rng.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from dail_jax.models import baseline, baseline_gap, gaze_mdn, transformer
from dail_jax.models.init import host_init
from dail_jax.models.transformer import ACTION_DIM, GRIPPER_DIM, STATE_DIM

POLICY_NAMES = ("transformer", "baseline", "baseline_gap")
MODEL_NAMES = POLICY_NAMES + ("gaze_mdn",)


class Model(NamedTuple):
    name: str
    module: Any
    init: Callable
    apply: Callable


def _count(tree) -> int:
    return int(sum(x.size for x in jax.tree_util.tree_leaves(tree)))


def param_count(params) -> int:
    """Number of scalars in a parameter pytree (works on ShapeDtypeStructs)."""
    return _count(params)


def _policy_shapes(module, crop_size: int) -> int:
    crop = jax.ShapeDtypeStruct((1, crop_size, crop_size, 3), jnp.float32)
    state = jax.ShapeDtypeStruct((1, STATE_DIM), jnp.float32)
    shapes = jax.eval_shape(lambda c, s: module.init(jax.random.PRNGKey(0), c, s), crop, state)
    return _count(shapes["params"])


@functools.lru_cache(maxsize=64)
def _matched_hidden(kind: str, model_items: tuple, crop_size: int) -> int:
    """Smallest-error hidden width for a baseline to match the Transformer's count."""
    mcfg = dict(model_items)
    ns = _NS(mcfg)
    target = _policy_shapes(transformer.module_from_config(ns), crop_size)
    make = baseline.module_from_config if kind == "baseline" else baseline_gap.module_from_config

    def count(h):
        return _policy_shapes(make(ns, h), crop_size)

    # The count is a polynomial of degree <= 2 in the width (linear for baseline,
    # quadratic for baseline_gap): fit it exactly through three widths, solve, round.
    c1, c2, c3 = count(1), count(2), count(3)
    a = (c3 - 2 * c2 + c1) / 2.0
    b = (c2 - c1) - 3.0 * a
    c = c1 - a - b - target
    if a == 0:
        root = -c / b
    else:
        root = (-b + math.sqrt(b * b - 4 * a * c)) / (2 * a)
    cands = {max(1, math.floor(root)), max(1, math.ceil(root))}
    return min(sorted(cands), key=lambda h: abs(count(h) - target))


class _NS:
    """Attribute view of a plain dict, for the module_from_config helpers."""

    def __init__(self, d):
        self.__dict__.update(d)

    def get(self, k, default=None):
        return self.__dict__.get(k, default)


def _model_items(mcfg) -> tuple:
    keys = (
        "conv_channels",
        "norm",
        "d_model",
        "num_layers",
        "num_heads",
        "d_ff",
        "dropout",
        "mlp_hidden",
        "dtype",
    )
    return tuple((k, tuple(mcfg[k]) if k == "conv_channels" else mcfg[k]) for k in keys)


def resolved_hidden(name: str, config) -> int:
    """The hidden width a baseline will use (config value, or the matched one if 0)."""
    m = config.model
    h = int(m.baseline_hidden if name == "baseline" else m.baseline_gap_hidden)
    if h > 0:
        return h
    return _matched_hidden(name, _model_items(m), int(m.crop_size))


# The config field that holds each policy's dropout rate (applied in training only).
DROPOUT_FIELDS = {
    "transformer": "dropout",
    "baseline": "baseline_dropout",
    "baseline_gap": "baseline_gap_dropout",
}


def policy_dropout(name: str, config) -> float:
    """A policy's dropout rate; a config saved before the baselines had the field means 0."""
    return float(config.model.get(DROPOUT_FIELDS[name], 0.0))


def _policy(name: str, module, crop_size: int) -> Model:
    def init(key):
        crop = jax.ShapeDtypeStruct((1, crop_size, crop_size, 3), jnp.float32)
        state = jax.ShapeDtypeStruct((1, STATE_DIM), jnp.float32)
        return host_init(module, key, crop, state)

    def apply(params, crop, state, *, train=False, rng=None, return_attention=False):
        rngs = {"dropout": rng} if (train and rng is not None) else None
        if train and rng is None and getattr(module, "dropout", 0.0) > 0:
            raise ValueError("train=True with dropout > 0 needs an rng")
        return module.apply(
            {"params": params},
            crop,
            state,
            train=train,
            return_attention=return_attention,
            rngs=rngs,
        )

    return Model(name, module, init, apply)


def _gaze(config) -> Model:
    g = dict(config.gaze)
    g.setdefault("norm", config.model.norm)
    g.setdefault("dtype", config.model.dtype)
    module = gaze_mdn.module_from_config(_NS(g))
    size = int(config.dataset.image_size)

    def init(key):
        img = jax.ShapeDtypeStruct((1, size, size, 3), jnp.float32)
        return host_init(module, key, img, jax.ShapeDtypeStruct((1, 2), jnp.float32))

    def apply(params, image, grippers):
        return module.apply({"params": params}, image, grippers)

    return Model("gaze_mdn", module, init, apply)


def get_model(name: str, config) -> Model:
    """Build a model by name from the run config (see module docstring)."""
    if name == "gaze_mdn":
        return _gaze(config)
    m = config.model
    crop = int(m.crop_size)
    if name == "transformer":
        return _policy(name, transformer.module_from_config(m), crop)
    if name == "baseline":
        return _policy(
            name,
            baseline.module_from_config(
                m, resolved_hidden(name, config), policy_dropout(name, config)
            ),
            crop,
        )
    if name == "baseline_gap":
        return _policy(
            name,
            baseline_gap.module_from_config(
                m, resolved_hidden(name, config), policy_dropout(name, config)
            ),
            crop,
        )
    raise ValueError(f"unknown model {name!r}; valid: {', '.join(MODEL_NAMES)}")


def count_model_params(name: str, config) -> int:
    """Parameter count of a model without allocating it (jax.eval_shape)."""
    model = get_model(name, config)
    if name == "gaze_mdn":
        s = int(config.dataset.image_size)
        args = (
            jax.ShapeDtypeStruct((1, s, s, 3), jnp.float32),
            jax.ShapeDtypeStruct((1, 2), jnp.float32),
        )
    else:
        c = int(config.model.crop_size)
        args = (
            jax.ShapeDtypeStruct((1, c, c, 3), jnp.float32),
            jax.ShapeDtypeStruct((1, STATE_DIM), jnp.float32),
        )
    shapes = jax.eval_shape(lambda *a: model.module.init(jax.random.PRNGKey(0), *a), *args)
    return _count(shapes["params"])


__all__ = [
    "get_model",
    "count_model_params",
    "param_count",
    "resolved_hidden",
    "policy_dropout",
    "Model",
    "POLICY_NAMES",
    "MODEL_NAMES",
    "STATE_DIM",
    "ACTION_DIM",
    "GRIPPER_DIM",
]
