"""``baseline-GAP`` of the paper (Sec. IV-B): GAP kept, Transformer replaced.

Conv blocks -> global average pooling (64) -> concat with the 22-d state ->
five fully connected layers (four hidden of width ``baseline_gap_hidden``,
ReLU, then the 16-d output: 14 actions + 2 gripper logits). "Replaces each
Transformer encoder layer with one fully connected layer" plus the head's
layers gives five; the width is solved to match the Transformer's count.
Dropout after each hidden layer in training: config ``model.baseline_gap_dropout``
(default 0, as the paper gives none).
"""

from __future__ import annotations

from typing import ClassVar

import jax.numpy as jnp

from dail_jax.models.baseline import BaselinePolicy

NUM_FC = 5


class BaselineGAPPolicy(BaselinePolicy):
    hidden: int = 380
    GAP: ClassVar[bool] = True
    NUM_HIDDEN: ClassVar[int] = NUM_FC - 1
    NAME: ClassVar[str] = "baseline_gap"


def module_from_config(cfg, hidden: int, dropout: float = 0.0) -> BaselineGAPPolicy:
    return BaselineGAPPolicy(
        tuple(cfg.conv_channels), str(cfg.norm), int(hidden), jnp.dtype(cfg.dtype), float(dropout)
    )
