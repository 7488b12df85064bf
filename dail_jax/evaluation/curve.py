"""Closed-loop learning curves: success per subtask vs. training step, measured inside a run.

``LearningCurve(cfg, workdir)`` is the ``closed_loop`` hook of ``dail_jax.training.loop.run``: it builds
one ``Evaluator`` for the run's task and model config, draws ``train.eval_episodes`` fixed
initial positions from the task's sampler with ``train.eval_seed`` (seeds the demonstrations do
not use), compiles the closed loop once, and at every call evaluates the current params on those
same positions. Each point goes to ``workdir/learning_curve.json`` (appended, so a resumed run
continues its curve) and the figure ``workdir/learning_curve.png`` is redrawn.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from dail_jax import io
from dail_jax.evaluation import stats
from dail_jax.evaluation import inputs
from dail_jax.evaluation.core import Evaluator
from dail_jax.evaluation.plots import PALETTE
from dail_jax.training.config import run_task

CURVE_JSON = "learning_curve.json"
CURVE_PNG = "learning_curve.png"


def learning_curve_hook(cfg, workdir: str, task=None, progress: bool = False):
    """The ``closed_loop`` hook of ``train.run`` when ``train.eval_every`` > 0, else None."""
    if int(cfg.train.eval_every) <= 0:
        return None
    if not cfg.dataset.path:
        raise ValueError(
            "train.eval_every needs a real task dataset (--config.dataset.path=...); "
            "the synthetic data has no simulator to evaluate in"
        )
    return LearningCurve(cfg, workdir, task=task, progress=progress)


class LearningCurve:
    """``hook(params, norm, step) -> {"step", "success": {subtask: rate}, "mean", "ci95": {...}, ...}``."""

    def __init__(self, cfg, workdir: str, task=None, progress: bool = False):
        t = cfg.train
        # the run's task config (KnotTying: the run's subtask alone)
        self.task = task if task is not None else run_task(cfg)
        self.n = int(t.eval_episodes)
        if self.n < 1:
            raise ValueError(f"train.eval_episodes must be >= 1, got {self.n}")
        self.seed = int(t.eval_seed)
        self.workdir = workdir
        self.progress = progress
        self.evaluator = Evaluator(
            self.task,
            "model",
            model_config=cfg,
            gaze_source=str(t.eval_gaze),
            steps=int(t.get("eval_steps", 0)) or None,
        )
        self.starts, _ = inputs.random_starts(self.task, self.seed, self.n)
        self.points = self._load()

    def _load(self) -> list:
        path = os.path.join(self.workdir, CURVE_JSON)
        if os.path.isfile(path):
            with open(path) as f:
                got = json.load(f)
            if got.get("episodes") == self.n and got.get("seed") == self.seed:
                return list(got["points"])
        return []

    def __call__(self, params, norm, step: int) -> dict:
        t0 = time.perf_counter()
        out, _, timing = self.evaluator.run(
            params, norm, self.starts, progress=self.progress, desc=f"curve @{step}"
        )
        ach = np.asarray(out["achieved"], bool)
        names = self.task.subtask_names
        success = {s: float(ach[:, i].mean()) for i, s in enumerate(names)}
        ci = {
            s: [float(x) for x in stats.wilson_interval(int(ach[:, i].sum()), self.n)]
            for i, s in enumerate(names)
        }
        point = {
            "step": int(step),
            "success": success,
            "ci95": ci,
            "mean": float(np.mean(list(success.values()))),
            "all": float(np.all(ach, axis=1).mean()),
            "seconds": time.perf_counter() - t0,
            "compile_s": float(timing["compile_s"]),
        }
        self.points = [p for p in self.points if p["step"] != point["step"]] + [point]
        self.points.sort(key=lambda p: p["step"])
        self._write()
        return point

    def _write(self) -> None:
        os.makedirs(self.workdir, exist_ok=True)
        doc = {
            "task": self.task.name,
            "episodes": self.n,
            "seed": self.seed,
            "gaze_source": self.evaluator.gaze_source,
            "subtasks": list(self.task.subtask_names),
            "points": self.points,
        }
        io.write_text(os.path.join(self.workdir, CURVE_JSON), json.dumps(doc, indent=1))
        plot_curve(os.path.join(self.workdir, CURVE_PNG), doc)


def plot_curve(path: str, doc: dict, label: str | None = None) -> None:
    """Success per subtask vs. step with 95% Wilson bands (one line per subtask)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = doc["points"]
    steps = np.array([p["step"] for p in pts])
    fig, ax = plt.subplots(figsize=(4.2, 2.8), dpi=150)
    for i, s in enumerate(doc["subtasks"]):
        r = np.array([100 * p["success"][s] for p in pts])
        lo = np.array([100 * p["ci95"][s][0] for p in pts])
        hi = np.array([100 * p["ci95"][s][1] for p in pts])
        c = PALETTE[i % len(PALETTE)]
        ax.plot(steps, r, marker="o", ms=3, color=c, label=s.replace("_", " "))
        ax.fill_between(steps, lo, hi, color=c, alpha=0.15, linewidth=0)
    ax.set_ylim(0, 105)
    ax.set_xlabel("training step")
    ax.set_ylabel("closed-loop success (%)")
    title = f"{label + ': ' if label else ''}{doc['task']}, {doc['episodes']} fixed positions"
    ax.set_title(title, fontsize=8)
    ax.yaxis.grid(True, linestyle=":", linewidth=0.6)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    ax.legend(fontsize=7, frameon=False)
    fig.tight_layout()
    with io.atomic_file(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
