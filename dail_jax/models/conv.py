"""The paper's convolution block and the five-block image encoder.

The paper's figure of the block is not in the text we have, so this is our
reading of Kim et al.'s gaze papers: each block is

    Conv 3x3 (stride 1) -> LayerNorm -> ReLU -> Conv 3x3 (stride 2) -> LayerNorm -> ReLU

so every block halves the resolution (64x64 crop -> 2x2 after five blocks).

Why LayerNorm and not BatchNorm: BatchNorm carries running statistics, i.e. a
mutable collection that training must thread through and that makes
train/eval outputs differ; LayerNorm (over channels, per pixel, as in
ConvNeXt) keeps every model a pure function of its parameters, so training,
evaluation, attention analysis and export share one ``apply``.
``norm='none'`` drops it (for ablations).
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax.numpy as jnp

PAPER_CHANNELS = (8, 16, 16, 32, 64)


class ConvBlock(nn.Module):
    features: int
    norm: str = "layer"
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        for stride in (1, 2):
            x = nn.Conv(
                self.features, (3, 3), strides=(stride, stride), padding="SAME", dtype=self.dtype
            )(x)
            if self.norm == "layer":
                x = nn.LayerNorm(dtype=self.dtype)(x)
            elif self.norm != "none":
                raise ValueError(f"unknown norm {self.norm!r}; use 'layer' or 'none'")
            x = nn.relu(x)
        return x


class ConvEncoder(nn.Module):
    """Five (or len(channels)) conv blocks. Returns the feature map (B, h, w, C)."""

    channels: Sequence[int] = PAPER_CHANNELS
    norm: str = "layer"
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        x = x.astype(self.dtype)
        for c in self.channels:
            x = ConvBlock(c, self.norm, self.dtype)(x)
        return x


def output_hw(size: int, num_blocks: int) -> int:
    """Spatial size after ``num_blocks`` stride-2 SAME blocks (ceil division)."""
    for _ in range(num_blocks):
        size = -(-size // 2)
    return size
