"""Gaze-annotated H.264 videos, shared by the demo generator and the evaluator.

Both draw a ring at the normalised gaze (x = col/W, y = row/H, see ARCHITECTURE.md) and
encode with imageio-ffmpeg; they differ only in ring style and in how a frame side that is
not a multiple of 16 (H.264 macroblocks) is fixed, which the callers pass in.
"""

from __future__ import annotations

import numpy as np
from dail_jax import io


def draw_gaze(
    frames: np.ndarray, gaze: np.ndarray, radius: float, width: float, colour: tuple = (0, 255, 0)
) -> np.ndarray:
    """Copy of uint8 frames (T, H, W, 3) with a ring of ``radius`` +- ``width`` pixels at each
    step's gaze; a non-finite gaze draws nothing."""
    out = np.array(frames, np.uint8, copy=True)
    T, H, W, _ = out.shape
    yy, xx = np.mgrid[0:H, 0:W]
    for t in range(T):
        g = gaze[t]
        if not np.all(np.isfinite(g)):
            continue
        d = np.sqrt((xx + 0.5 - g[0] * W) ** 2 + (yy + 0.5 - g[1] * H) ** 2)
        out[t][np.abs(d - radius) < width] = colour
    return out


def align16(frames: np.ndarray, how: str) -> np.ndarray:
    """Frames with H and W multiples of 16: ``repeat`` pixels (upscale) or ``pad`` with black."""
    H, W = frames.shape[1:3]
    if not (H % 16 or W % 16):
        return frames
    if how == "repeat":
        k = 16 // int(np.gcd(16, np.gcd(H, W)))
        return frames.repeat(k, axis=1).repeat(k, axis=2)
    if how == "pad":
        return np.pad(frames, ((0, 0), (0, (-H) % 16), (0, (-W) % 16), (0, 0)))
    raise ValueError(f"align16: how must be 'repeat' or 'pad', got {how!r}")


def write_mp4(
    path: str, frames: np.ndarray, *, fps: int = 10, quality: int = 8, align: str = "pad"
) -> str:
    """H.264 MP4 (libx264 via imageio-ffmpeg) of uint8 frames (T, H, W, 3), written atomically."""
    import imageio.v2 as imageio

    frames = align16(frames, align)
    with io.atomic_file(
        path
    ) as tmp:  # a hidden .NAME.tmp-XXXX.mp4: the extension tells imageio the container
        with imageio.get_writer(
            tmp,
            fps=fps,
            codec="libx264",
            quality=quality,
            macro_block_size=16,
            ffmpeg_log_level="error",
        ) as w:
            for f in frames:
                w.append_data(f)
    return path
