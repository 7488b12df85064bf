"""``baseline`` of the paper (Sec. IV-B): no GAP, no Transformer.

Conv blocks on the foveated crop -> flatten (h x w x 64) -> concat with the
22-d state -> MLP with one hidden layer -> 14 actions + 2 gripper logits.
The hidden width ``baseline_hidden`` is chosen so the parameter count is
that of the Transformer policy (0 = solve for it, see models/__init__.py).
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from dail_jax.models.conv import ConvEncoder
from dail_jax.models.transformer import ACTION_DIM, GRIPPER_DIM


class BaselinePolicy(nn.Module):
    conv_channels: tuple = (8, 16, 16, 32, 64)
    norm: str = "layer"
    hidden: int = 1500
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, crop, state, train: bool = False, return_attention: bool = False):
        if return_attention:
            raise ValueError("the baseline model has no attention weights; use model.name=transformer")
        feat = ConvEncoder(self.conv_channels, self.norm, self.dtype)(crop)
        x = jnp.concatenate([feat.reshape(feat.shape[0], -1), state.astype(self.dtype)], axis=-1)
        x = nn.relu(nn.Dense(self.hidden, dtype=self.dtype)(x))
        out = nn.Dense(ACTION_DIM + GRIPPER_DIM, dtype=self.dtype)(x).astype(jnp.float32)
        return {"action": out[:, :ACTION_DIM], "gripper_logit": out[:, ACTION_DIM:]}


def module_from_config(cfg, hidden: int) -> BaselinePolicy:
    return BaselinePolicy(tuple(cfg.conv_channels), str(cfg.norm), int(hidden), jnp.dtype(cfg.dtype))
