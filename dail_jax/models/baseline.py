"""``baseline`` of the paper (Sec. IV-B): no GAP, no Transformer.

Conv blocks on the foveated crop -> flatten (h x w x 64) -> concat with the
22-d state -> MLP with one hidden layer -> 14 actions + 2 gripper logits.
The hidden width ``baseline_hidden`` is chosen so the parameter count is
that of the Transformer policy (0 = solve for it, see models/__init__.py).
``dropout`` (config ``model.baseline_dropout``, default 0: the paper gives no
dropout for its baselines) drops each hidden layer's activations in training
only; evaluation (``train=False``) is deterministic.
``baseline_gap.BaselineGAPPolicy`` is this module with GAP and more layers.
"""

from __future__ import annotations

from typing import ClassVar

import flax.linen as nn
import jax.numpy as jnp

from dail_jax.models.conv import ConvEncoder
from dail_jax.models.transformer import ACTION_DIM, GRIPPER_DIM


class BaselinePolicy(nn.Module):
    conv_channels: tuple = (8, 16, 16, 32, 64)
    norm: str = "layer"
    hidden: int = 1500
    dtype: jnp.dtype = jnp.float32
    dropout: float = 0.0
    # Class constants (not module fields) that the GAP variant overrides.
    GAP: ClassVar[bool] = False  # global average pooling instead of flattening the feature map
    NUM_HIDDEN: ClassVar[int] = 1  # hidden Dense+ReLU layers before the 16-d output
    NAME: ClassVar[str] = "the baseline model"

    @nn.compact
    def __call__(self, crop, state, train: bool = False, return_attention: bool = False):
        if return_attention:
            raise ValueError(f"{self.NAME} has no attention weights; use model.name=transformer")
        feat = ConvEncoder(self.conv_channels, self.norm, self.dtype)(crop)
        feat = feat.mean(axis=(1, 2)) if self.GAP else feat.reshape(feat.shape[0], -1)
        x = jnp.concatenate([feat, state.astype(self.dtype)], axis=-1)
        for _ in range(self.NUM_HIDDEN):
            x = nn.relu(nn.Dense(self.hidden, dtype=self.dtype)(x))
            x = nn.Dropout(self.dropout, deterministic=not train)(x)
        out = nn.Dense(ACTION_DIM + GRIPPER_DIM, dtype=self.dtype)(x).astype(jnp.float32)
        return {"action": out[:, :ACTION_DIM], "gripper_logit": out[:, ACTION_DIM:]}


def module_from_config(cfg, hidden: int, dropout: float = 0.0) -> BaselinePolicy:
    return BaselinePolicy(
        tuple(cfg.conv_channels), str(cfg.norm), int(hidden), jnp.dtype(cfg.dtype), float(dropout)
    )
