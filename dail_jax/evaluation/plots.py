"""Figures and videos: success.png (grouped bars with Wilson whiskers) and gaze-annotated MP4s."""

from __future__ import annotations

import numpy as np

from dail_jax.data import video

# One colour per model, in the order given (colour-blind-safe palette, Wong 2011).
PALETTE = ("#0072B2", "#E69F00", "#009E73", "#CC79A7", "#56B4E9", "#D55E00", "#F0E442", "#000000")


def success_plot(path: str, task_name: str, models: list[dict]) -> None:
    """Grouped bars per subtask (paper Figs. 'Success rate on <task>'), one colour per model, with
    95% Wilson intervals as whiskers; y in percent."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    subs = list(models[0]["subtasks"])
    k = len(models)
    width = 0.8 / k
    x = np.arange(len(subs))
    fig, ax = plt.subplots(figsize=(max(3.2, 1.3 * len(subs) + 1.0), 2.8), dpi=150)
    for i, m in enumerate(models):
        rate = np.array([100 * m["subtasks"][s]["success_rate"] for s in subs])
        lo = np.array([100 * m["subtasks"][s]["ci95"][0] for s in subs])
        hi = np.array([100 * m["subtasks"][s]["ci95"][1] for s in subs])
        pos = x - 0.4 + width * (i + 0.5)
        ax.bar(pos, rate, width * 0.92, color=PALETTE[i % len(PALETTE)], label=m["label"], zorder=2)
        yerr = np.clip(np.stack([rate - lo, hi - rate]), 0.0, None)  # float round-off at 0 / 100 %
        ax.errorbar(
            pos, rate, yerr=yerr, fmt="none", ecolor="black", elinewidth=0.8, capsize=2.5, zorder=3
        )
    ax.set_xticks(x)
    ax.set_xticklabels([s.replace("_", " ").title() for s in subs])
    ax.set_ylim(0, 105)
    ax.set_ylabel("Success rate (%)")
    n = models[0]["num_episodes"]
    ax.set_title(
        f"Success rate on {task_name.replace('_', ' ').title()} ({n} episodes)", fontsize=9
    )
    ax.yaxis.grid(True, linestyle=":", linewidth=0.6, zorder=0)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    ax.legend(
        fontsize=7, frameon=False, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=min(k, 4)
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def draw_gaze(frames: np.ndarray, gaze: np.ndarray) -> np.ndarray:
    """Red ring at the gaze (normalised x = col/W, y = row/H) on every frame (T, H, W, 3)."""
    H = frames.shape[1]
    return video.draw_gaze(frames, gaze, max(2.0, H / 24.0), max(0.75, H / 128.0), (255, 0, 0))


def write_video(path: str, frames: np.ndarray, gaze: np.ndarray, fps: int = 10) -> None:
    """Evaluation video: red gaze ring, black padding up to 16-multiples (never resampled)."""
    video.write_mp4(path, draw_gaze(frames, gaze), fps=fps, quality=7, align="pad")
