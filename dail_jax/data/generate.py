"""Demonstration generation: batched expert rollouts -> HDF5 episodes (dail_jax.data writer).

Why here and not in experiments/: the CLI stays thin; tests and benchmarks call
:func:`generate` directly.

Determinism: episode i of a run has its own integer seed
(``rollout.episode_seeds(seed, i)``), batches are always full (the last one is
padded with extra seeds whose episodes are dropped), and the file is written
without a timestamp, so the same arguments give a byte-identical file.
"""

from __future__ import annotations

import dataclasses
import os
import re
import time

import jax
import numpy as np

from dail_jax import io
from dail_jax import tasks as tasks_lib
from dail_jax.data import video
from dail_jax.data import DatasetMeta, DatasetWriter, Episode
from dail_jax.data import hdf5
from dail_jax.data.hdf5 import COMPRESSIONS
from dail_jax.tasks import rollout as rollout_lib
from tqdm import tqdm


class GenerateError(ValueError):
    """Bad arguments or a run that cannot reach the requested count; one-line message."""


@dataclasses.dataclass
class Summary:
    path: str
    task: str
    kept: int
    attempted: int
    success_rate: dict
    seconds: float
    compile_seconds: float
    videos: list

    def line(self) -> str:
        rates = ", ".join(f"{k} {v:.3f}" for k, v in self.success_rate.items())
        return (
            f"{self.path}: {self.kept} episodes kept of {self.attempted} attempted "
            f"(per-subtask success {rates}) in {self.seconds:.1f} s (compile {self.compile_seconds:.1f} s)"
        )


def _check(cond, msg):
    if not cond:
        raise GenerateError(msg)


VIDEO_NAME = re.compile(r"episode_\d{6}\.mp4")


def videos_dir(out: str) -> str:
    """Where ``--video K`` puts its MP4s: ``<out without .h5>_videos/``."""
    return os.path.splitext(out)[0] + "_videos"


def _is_videos_dir(path: str) -> bool:
    """A previous run's videos directory: only episode_NNNNNN.mp4 files."""
    return os.path.isdir(path) and all(VIDEO_NAME.fullmatch(f) for f in os.listdir(path))


def check_out(out: str, video: int = 0, force: bool = False) -> None:
    """Refuse (io.OutputError, one line) an --out that is not a dataset file (and, with videos, a
    videos directory that holds other files), unless ``force``; before any work."""
    hdf5.check_out(out, force, tool="experiments.generate_demos")
    if video > 0:
        io.check_output(
            videos_dir(out),
            own=_is_videos_dir,
            force=force,
            flag="videos directory",
            tool="experiments.generate_demos",
        )


def generate(
    task: str,
    num: int,
    out: str,
    *,
    batch_size: int = 64,
    image_size: int = 256,
    seed: int = 0,
    keep_failures: bool = False,
    noise_prob: float | None = None,
    video: int = 0,
    max_attempts: int | None = None,
    progress: bool = True,
    config_overrides: dict | None = None,
    compression: str = "gzip",
    force: bool = False,
    task_config=None,
) -> Summary:
    """Roll out experts until `num` episodes are kept and write them to `out` (atomically).

    ``compression`` of the image chunks: "gzip" (smallest, the default), "lzf" (several times
    faster to inflate), "none" (fastest to read when the file fits the page cache).
    An existing ``out`` is replaced only if it is a demonstration file (or empty), or with
    ``force`` (``check_out``; checked before anything is compiled).
    ``task_config``: the task's config (default: ``tasks.default_config(task)``), which
    ``config_overrides`` ({top-level key: value}) then edit.
    """
    _check(
        task in tasks_lib.task_names(),
        f"unknown task '{task}'; choose one of {', '.join(tasks_lib.task_names())}",
    )
    _check(num >= 1, f"--num must be >= 1, got {num}")
    _check(batch_size >= 1, f"--batch-size must be >= 1, got {batch_size}")
    _check(image_size >= 8, f"--image-size must be >= 8 pixels, got {image_size}")
    _check(video >= 0, f"--video must be >= 0, got {video}")
    # checked here, not only by DatasetWriter: that opens after the rollout's compile
    _check(
        compression in COMPRESSIONS,
        f"--compression must be one of {', '.join(COMPRESSIONS)}, got '{compression}'",
    )
    out_dir = os.path.dirname(os.path.abspath(out))
    _check(
        not os.path.isdir(out),
        f"--out {out} is a directory; give a file path such as data/{task}.h5",
    )
    check_out(out, video, force)
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as e:
        raise GenerateError(f"cannot create output directory {out_dir}: {e.strerror}") from None

    cfg = (
        tasks_lib.default_config(task)
        if task_config is None
        else task_config.copy_and_resolve_references()
    )
    for k, v in (config_overrides or {}).items():
        _check(
            k in cfg,
            f"unknown {task} config key '{k}'; valid keys: {', '.join(sorted(cfg.keys()))}",
        )
        try:
            setattr(
                cfg,
                k,
                type(cfg[k])(v)
                if isinstance(cfg[k], (int, float)) and not isinstance(cfg[k], bool)
                else v,
            )
        except (TypeError, ValueError):
            raise GenerateError(
                f"config key '{k}' expects {type(cfg[k]).__name__}, got {v!r}"
            ) from None
    cfg.gaze.aspect = 1.0
    t_obj = tasks_lib.get_task(task, cfg)
    noise = rollout_lib.demo_noise_config()
    if noise_prob is not None:
        _check(0.0 <= noise_prob <= 1.0, f"--noise-prob must be in [0, 1], got {noise_prob}")
        noise.prob = float(noise_prob)
    roll = rollout_lib.Rollout(t_obj, image_size=image_size, noise=noise)
    max_attempts = int(max_attempts or max(3 * num, num + 4 * batch_size))

    meta = DatasetMeta(
        task=task,
        subtask_names=t_obj.subtask_names,
        image_size=(image_size, image_size),
        seed=seed,
        config={
            "task_config": cfg.to_dict(),
            "noise": noise.to_dict(),
            "keep_failures": keep_failures,
            "batch_size": batch_size,
            "episode_steps": roll.steps,
            "generator": "dail_jax.data.generate",
        },
    )
    t0 = time.time()
    compiled = roll._fn.lower(
        rollout_lib.episode_keys(rollout_lib.episode_seeds(seed, 0, batch_size))
    ).compile()
    t_compile = time.time() - t0
    bar = None
    if progress:
        bar = tqdm(total=num, desc=f"{task} demos", unit="ep")
    kept, attempted, succ_sum = 0, 0, np.zeros(t_obj.num_subtasks)
    videos = []
    vid_dir = videos_dir(out)
    try:
        with DatasetWriter(
            out, meta, timestamp=False, compression=compression, overwrite=force
        ) as writer:
            while kept < num:
                _check(
                    attempted < max_attempts,
                    f"only {kept} of {num} episodes succeeded in {attempted} attempts; raise --max-attempts or use --keep-failures",
                )
                seeds = rollout_lib.episode_seeds(seed, attempted, batch_size)
                traj = jax.tree.map(
                    np.asarray, jax.device_get(compiled(rollout_lib.episode_keys(seeds)))
                )
                for i in range(batch_size):
                    if kept >= num or attempted >= max_attempts:
                        break
                    attempted += 1
                    succ = traj["success"][i].astype(bool)
                    succ_sum += succ
                    if bool(traj["failed"][i]) or not (succ.all() or keep_failures):
                        continue
                    T = rollout_lib.episode_length(t_obj, traj, i)
                    ep = Episode(
                        images=traj["images"][i, :T],
                        state=traj["state"][i, :T],
                        gaze=traj["gaze"][i, :T],
                        action=traj["action"][i, :T],
                        gripper_close=(traj["close"][i, :T] > 0.5).astype(np.uint8),
                        subtask=traj["subtask"][i, :T],
                        success=succ,
                        seed=int(seeds[i]),
                        initial_qpos=traj["qpos0"][i],
                        initial_qvel=traj["qvel0"][i],
                        executed_action=traj["executed"][i, :T],
                    )
                    writer.add(ep)
                    if len(videos) < video:
                        os.makedirs(vid_dir, exist_ok=True)
                        videos.append(
                            write_video(
                                os.path.join(vid_dir, f"episode_{kept:06d}.mp4"), ep.images, ep.gaze
                            )
                        )
                    kept += 1
                    if bar is not None:
                        bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    rate = {n: float(succ_sum[j] / max(attempted, 1)) for j, n in enumerate(t_obj.subtask_names)}
    return Summary(
        path=out,
        task=task,
        kept=kept,
        attempted=attempted,
        success_rate=rate,
        seconds=time.time() - t0,
        compile_seconds=t_compile,
        videos=videos,
    )


def draw_gaze(images: np.ndarray, gaze: np.ndarray, radius: int | None = None) -> np.ndarray:
    """Copy of images (T, H, W, 3) with a green ring at each step's gaze (x = col/W, y = row/H)."""
    r = radius or max(2, images.shape[1] // 32)
    return video.draw_gaze(images, gaze, r, max(1.0, r / 4), (0, 255, 0))


def write_video(path: str, images: np.ndarray, gaze: np.ndarray, fps: int = 10) -> str:
    """MP4 of one episode with the gaze ring drawn (upscaled by pixel repetition to 16-multiples)."""
    return video.write_mp4(path, draw_gaze(images, gaze), fps=fps, quality=8, align="repeat")
