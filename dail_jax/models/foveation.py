"""Foveation: a batched, sub-pixel crop of the global image centred on the gaze.

Gaze follows the project convention (docs/ARCHITECTURE.md): normalised image
coordinates ``x = column / W``, ``y = row / H`` with the origin at the
top-left pixel *corner*. Pixel ``k`` covers ``[k, k+1)`` so its centre is
``k + 0.5``. Crop pixel ``i`` (of ``size``) is centred at
``gaze_px - size/2 + i + 0.5``, i.e. at fractional pixel *index*
``gaze_px - size/2 + i``; we sample it bilinearly. Consequence: a gaze on
a pixel corner gives exactly the integer slice ``[c - size/2, c + size/2)``.

Outside the image the nearest edge pixel is repeated (clamp), so the crop is
defined (and smooth in the gaze) for any gaze, including ones on or past the
border. Bilinear interpolation is separable: gather two rows, blend, then
two columns, blend — cheap gathers, no dense resampling matrices.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _sample_axis(img, coords, axis):
    """Linear interpolation of ``img`` along ``axis`` at fractional indices ``coords``."""
    n = img.shape[axis]
    lo = jnp.floor(coords)
    w = (coords - lo).astype(jnp.float32)
    lo = lo.astype(jnp.int32)
    i0 = jnp.clip(lo, 0, n - 1)
    i1 = jnp.clip(lo + 1, 0, n - 1)
    a = jnp.take(img, i0, axis=axis).astype(jnp.float32)
    b = jnp.take(img, i1, axis=axis).astype(jnp.float32)
    shape = [1] * img.ndim
    shape[axis] = coords.shape[0]
    w = w.reshape(shape)
    return a * (1.0 - w) + b * w


def crop_one(image, gaze, size: int):
    """(H, W, C) image, (2,) gaze [x, y] -> (size, size, C) float32 crop (same value range)."""
    h, w = image.shape[0], image.shape[1]
    offs = jnp.arange(size, dtype=jnp.float32) - size / 2.0
    rows = gaze[1] * h + offs
    cols = gaze[0] * w + offs
    out = _sample_axis(image, rows, 0)
    return _sample_axis(out, cols, 1)


def foveate(images, gaze, size: int = 64):
    """(B, H, W, C) images (any dtype), (B, 2) gaze -> (B, size, size, C) float32.

    Values keep the input's range (uint8 input -> floats in [0, 255]).
    """
    return jax.vmap(crop_one, in_axes=(0, 0, None))(images, gaze.astype(jnp.float32), size)
