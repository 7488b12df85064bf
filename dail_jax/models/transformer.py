"""The paper's Transformer policy (Kim et al. 2021, Sec. III-C).

Tokens: each of the 22 state scalars [gaze x, gaze y, left 10, right 10] is
concatenated with a 22-d one-hot position vector and linearly projected to
``d_model`` = 64 (the projection learns the position embedding). The image
embedding (five conv blocks on the foveated crop, then global average
pooling -> 64-d) is one more token, placed first: 23 tokens.

Encoder: ``num_layers`` = 3 post-LN encoder layers as in Vaswani et al.
(2017): ``x = LN(x + Drop(MHA(x)))``, ``x = LN(x + Drop(FFN(x)))`` with a ReLU
FFN. The paper doesn't give heads or FFN width; we take Vaswani's ratios:
8 heads (head dim 8) and d_ff = 4 d_model = 256, dropout 0.1 (configurable).
No positional encoding beyond the one-hots (the image token is distinct by
content and by its separate path).

Head: flatten (23 x 64) -> Dense(mlp_hidden: 200, 400 for knot tying) ->
ReLU -> Dense(16) = 14 continuous action values + 2 gripper-close logits.

Attention is written out (not nn.MultiHeadDotProductAttention) so the same
forward pass can return every layer's weights with the heads kept:
``(num_layers, B, num_heads, 23, 23)``, rows summing to 1.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from dail_jax.models.conv import ConvEncoder

STATE_DIM = 22
ACTION_DIM = 14
GRIPPER_DIM = 2


class SelfAttention(nn.Module):
    d_model: int
    num_heads: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        b, t, _ = x.shape
        h, dh = self.num_heads, self.d_model // self.num_heads
        if dh * h != self.d_model:
            raise ValueError(f"d_model {self.d_model} is not divisible by num_heads {h}")

        def proj(name):
            y = nn.Dense(self.d_model, dtype=self.dtype, name=name)(x)
            return y.reshape(b, t, h, dh)

        q, k, v = proj("query"), proj("key"), proj("value")
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k).astype(jnp.float32) / jnp.sqrt(float(dh))
        weights = jax.nn.softmax(logits, axis=-1)
        out = jnp.einsum("bhqk,bkhd->bqhd", weights.astype(self.dtype), v).reshape(
            b, t, self.d_model
        )
        return nn.Dense(self.d_model, dtype=self.dtype, name="out")(out), weights


class EncoderLayer(nn.Module):
    d_model: int
    num_heads: int
    d_ff: int
    dropout: float
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, train: bool):
        a, weights = SelfAttention(self.d_model, self.num_heads, self.dtype)(x)
        a = nn.Dropout(self.dropout, deterministic=not train)(a)
        x = nn.LayerNorm(dtype=self.dtype)(x + a)
        f = nn.Dense(self.d_ff, dtype=self.dtype)(x)
        f = nn.Dense(self.d_model, dtype=self.dtype)(nn.relu(f))
        f = nn.Dropout(self.dropout, deterministic=not train)(f)
        return nn.LayerNorm(dtype=self.dtype)(x + f), weights


class TransformerPolicy(nn.Module):
    conv_channels: tuple = (8, 16, 16, 32, 64)
    norm: str = "layer"
    d_model: int = 64
    num_layers: int = 3
    num_heads: int = 8
    d_ff: int = 256
    dropout: float = 0.1
    mlp_hidden: int = 200
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, crop, state, train: bool = False, return_attention: bool = False):
        b = state.shape[0]
        feat = ConvEncoder(self.conv_channels, self.norm, self.dtype)(crop)
        img = feat.mean(axis=(1, 2))  # global average pooling
        if img.shape[-1] != self.d_model:  # only when conv_channels[-1] != d_model
            img = nn.Dense(self.d_model, dtype=self.dtype, name="image_proj")(img)
        onehot = jnp.broadcast_to(jnp.eye(STATE_DIM, dtype=self.dtype), (b, STATE_DIM, STATE_DIM))
        tok_in = jnp.concatenate([state.astype(self.dtype)[..., None], onehot], axis=-1)
        tokens = nn.Dense(self.d_model, dtype=self.dtype, name="state_embed")(tok_in)
        x = jnp.concatenate([img[:, None, :].astype(self.dtype), tokens], axis=1)
        attn = []
        for i in range(self.num_layers):
            x, w = EncoderLayer(
                self.d_model,
                self.num_heads,
                self.d_ff,
                self.dropout,
                self.dtype,
                name=f"encoder_{i}",
            )(x, train)
            attn.append(w)
        x = x.reshape(b, -1)
        x = nn.relu(nn.Dense(self.mlp_hidden, dtype=self.dtype)(x))
        out = nn.Dense(ACTION_DIM + GRIPPER_DIM, dtype=self.dtype)(x).astype(jnp.float32)
        res = {"action": out[:, :ACTION_DIM], "gripper_logit": out[:, ACTION_DIM:]}
        if return_attention:
            res["attention"] = jnp.stack(attn)
        return res


def module_from_config(cfg) -> TransformerPolicy:
    """cfg: the ``model`` sub-config."""
    return TransformerPolicy(
        conv_channels=tuple(cfg.conv_channels),
        norm=str(cfg.norm),
        d_model=int(cfg.d_model),
        num_layers=int(cfg.num_layers),
        num_heads=int(cfg.num_heads),
        d_ff=int(cfg.d_ff),
        dropout=float(cfg.dropout),
        mlp_hidden=int(cfg.mlp_hidden),
        dtype=jnp.dtype(cfg.dtype),
    )
