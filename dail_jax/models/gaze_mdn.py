"""Gaze predictor: a mixture density network over the 2-D gaze position.

Input: the whole global image (B, H, W, 3) float in [0, 1] and the two
gripper angles (B, 2) (normalised with the state statistics). Output: a
mixture of N bivariate Gaussians, as in the paper's Sec. III-B:
``mu`` (B, N, 2), ``sigma`` (B, N, 2) > 0, ``rho`` (B, N) in (-1, 1) and
``log_p`` (B, N) (log-softmax of the mixture logits).

Encoder: the same conv block as the policy (conv.py) applied to the global
image, then *flatten* (not GAP: gaze is a location, and averaging the feature
map would throw the location away), concatenated with the gripper angles,
one hidden layer, and a linear head with 6N outputs. The paper's figure
of this network is not in the text we have; this is our reading.

Parameterisation (why): ``mu = 0.5 + raw`` starts the means in the image
centre; ``sigma = sigma_min + softplus(raw + b0)`` with ``b0`` chosen so the
initial sigma is ~0.1 of the image, and the floor keeps the NLL bounded;
``rho = (1 - 1e-3) tanh(raw)`` stays strictly inside (-1, 1).
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from dail_jax.models.conv import ConvEncoder

RHO_MAX = 1.0 - 1e-3
_SIGMA_INIT = 0.1
_SIGMA_OFFSET = math.log(math.expm1(_SIGMA_INIT))


class GazeMDN(nn.Module):
    channels: tuple = (8, 16, 16, 32, 64)
    hidden: int = 200
    num_mixtures: int = 8
    sigma_min: float = 1e-3
    norm: str = "layer"
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, image, grippers):
        n = self.num_mixtures
        feat = ConvEncoder(self.channels, self.norm, self.dtype)(image)
        feat = feat.reshape(feat.shape[0], -1)
        x = jnp.concatenate([feat, grippers.astype(feat.dtype)], axis=-1)
        x = nn.relu(nn.Dense(self.hidden, dtype=self.dtype)(x))
        raw = nn.Dense(6 * n, dtype=self.dtype)(x).astype(jnp.float32)
        mu_raw, sig_raw, rho_raw, logit = jnp.split(raw, [2 * n, 4 * n, 5 * n], axis=-1)
        b = raw.shape[0]
        return {
            "mu": 0.5 + mu_raw.reshape(b, n, 2),
            "sigma": self.sigma_min + jax.nn.softplus(sig_raw.reshape(b, n, 2) + _SIGMA_OFFSET),
            "rho": RHO_MAX * jnp.tanh(rho_raw),
            "log_p": jax.nn.log_softmax(logit, axis=-1),
        }


def select_gaze(mdn_out):
    """Test-time gaze: the mean of the most probable component (paper Sec. III-B)."""
    k = jnp.argmax(mdn_out["log_p"], axis=-1)
    return jnp.take_along_axis(mdn_out["mu"], k[:, None, None], axis=1)[:, 0, :]


def module_from_config(cfg) -> GazeMDN:
    """cfg: the ``gaze`` sub-config (plus ``model.norm``/``dtype`` passed through)."""
    return GazeMDN(
        channels=tuple(cfg.conv_channels),
        hidden=int(cfg.hidden),
        num_mixtures=int(cfg.num_mixtures),
        sigma_min=float(cfg.sigma_min),
        norm=str(cfg.get("norm", "layer")),
        dtype=jnp.dtype(cfg.get("dtype", "float32")),
    )
