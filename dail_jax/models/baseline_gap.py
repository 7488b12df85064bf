"""``baseline-GAP`` of the paper (Sec. IV-B): GAP kept, Transformer replaced.

Conv blocks -> global average pooling (64) -> concat with the 22-d state ->
five fully connected layers (four hidden of width ``baseline_gap_hidden``,
ReLU, then the 16-d output: 14 actions + 2 gripper logits). "Replaces each
Transformer encoder layer with one fully connected layer" plus the head's
layers gives five; the width is solved to match the Transformer's count.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from dail_jax.models.conv import ConvEncoder
from dail_jax.models.transformer import ACTION_DIM, GRIPPER_DIM

NUM_FC = 5


class BaselineGAPPolicy(nn.Module):
    conv_channels: tuple = (8, 16, 16, 32, 64)
    norm: str = "layer"
    hidden: int = 380
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, crop, state, train: bool = False, return_attention: bool = False):
        if return_attention:
            raise ValueError("baseline_gap has no attention weights; use model.name=transformer")
        feat = ConvEncoder(self.conv_channels, self.norm, self.dtype)(crop).mean(axis=(1, 2))
        x = jnp.concatenate([feat, state.astype(self.dtype)], axis=-1)
        for _ in range(NUM_FC - 1):
            x = nn.relu(nn.Dense(self.hidden, dtype=self.dtype)(x))
        out = nn.Dense(ACTION_DIM + GRIPPER_DIM, dtype=self.dtype)(x).astype(jnp.float32)
        return {"action": out[:, :ACTION_DIM], "gripper_logit": out[:, ACTION_DIM:]}


def module_from_config(cfg, hidden: int) -> BaselineGAPPolicy:
    return BaselineGAPPolicy(tuple(cfg.conv_channels), str(cfg.norm), int(hidden), jnp.dtype(cfg.dtype))
