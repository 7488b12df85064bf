"""Parameter initialisation on the host, with numpy, from a JAX key.

Why not ``module.init`` under jit: on CPU every ``jax.random`` draw compiles a
threefry kernel, and a model with ~40 parameter arrays takes tens of seconds
to initialise, longer than a whole smoke run. The shapes come from
``jax.eval_shape(module.init, ...)`` (no compile, no FLOPs) and the values
reproduce Flax's defaults for the layers we use (Dense/Conv kernels:
LeCun normal, i.e. truncated normal with variance 1/fan_in; biases 0;
LayerNorm scale 1), drawn with numpy from a seed derived from the key.
Deterministic: the same key gives the same params on every host.
"""

from __future__ import annotations

import hashlib

import jax
import numpy as np

# std of a standard normal truncated to [-2, 2] (Flax/JAX variance_scaling's correction).
_TRUNC_STD = 0.87962566103423978


def _seed(key, path: str) -> int:
    data = np.asarray(
        jax.random.key_data(key)
        if jax.dtypes.issubdtype(getattr(key, "dtype", np.uint32), jax.dtypes.prng_key)
        else key
    ).astype(np.uint32)
    h = hashlib.sha256(data.tobytes() + path.encode()).digest()
    return int.from_bytes(h[:8], "little")


def _value(path: str, leaf, key):
    name = path.rsplit("/", 1)[-1]
    shape, dtype = leaf.shape, leaf.dtype
    if name == "kernel":
        # Deferred on purpose: scipy.stats takes ~0.7 s to import, and every process that loads a
        # model imports this module (evaluation, export, the CLIs); only a fresh init draws.
        from scipy import stats

        fan_in = int(np.prod(shape[:-1]))
        rng = np.random.default_rng(_seed(key, path))
        z = stats.truncnorm.rvs(-2.0, 2.0, size=shape, random_state=rng)
        return (z * (np.sqrt(1.0 / fan_in) / _TRUNC_STD)).astype(dtype)
    if name == "bias":
        return np.zeros(shape, dtype)
    if name == "scale":
        return np.ones(shape, dtype)
    raise ValueError(f"no host initialiser for parameter {path!r}; add one in models/init.py")


def host_init(module, key, *example_inputs):
    """Params of ``module`` for ``example_inputs`` (shapes only matter), as numpy arrays."""
    shapes = jax.eval_shape(lambda *a: module.init(jax.random.PRNGKey(0), *a), *example_inputs)[
        "params"
    ]
    flat = jax.tree_util.tree_flatten_with_path(shapes)[0]
    treedef = jax.tree_util.tree_structure(shapes)
    vals = []
    for p, leaf in flat:
        path = "/".join(str(getattr(k, "key", k)) for k in p)
        vals.append(_value(path, leaf, key))
    return jax.tree_util.tree_unflatten(treedef, vals)
