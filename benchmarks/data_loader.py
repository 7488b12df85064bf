"""Throughput of the HDF5 writer and the batch loader on synthetic 256x256 episodes; prints a table.

    python benchmarks/data_loader.py [--episodes 20] [--steps 100] [--batch 64] [--compression gzip]

Images are smooth synthetic patterns (they compress better or worse than rendered
scenes, so file sizes are indicative only).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

import _common  # noqa: F401  first: the checkout on sys.path, XLA's flags before JAX
# isort: split

from dail_jax.data import BatchLoader, DatasetMeta, DatasetWriter, Episode, open_dataset  # noqa: E402


def episode(rng, T, H, W):
    y, x = np.mgrid[0:H, 0:W] / H
    c = rng.uniform(size=(T, 1, 1, 3))
    img = (
        255 * (0.5 + 0.4 * np.sin(2 * np.pi * (x[None, ..., None] * c * 4 + y[None, ..., None])))
    ).astype(np.uint8)
    img = np.clip(img.astype(np.int16) + rng.integers(-3, 4, img.shape), 0, 255).astype(
        np.uint8
    )  # sensor-like noise
    return Episode(
        images=img,
        state=rng.normal(size=(T, 22)),
        gaze=rng.uniform(size=(T, 2)),
        action=rng.normal(size=(T, 14)),
        gripper_close=rng.integers(0, 2, (T, 2)),
        subtask=rng.integers(-1, 2, T),
        success=[True, True],
        seed=0,
        initial_qpos=np.zeros(30),
        initial_qvel=np.zeros(28),
    )


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--batches", type=int, default=30)
    p.add_argument("--compression", default="gzip", choices=["gzip", "lzf", "none"])
    a = p.parse_args()
    rng = np.random.default_rng(0)
    eps = [episode(rng, a.steps, a.size, a.size) for _ in range(a.episodes)]
    meta = DatasetMeta(task="bench", subtask_names=("a", "b"), image_size=(a.size, a.size))
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "bench.h5")
        t = time.perf_counter()
        with DatasetWriter(path, meta, compression=a.compression) as w:
            for e in eps:
                w.add(e)
        t_write = time.perf_counter() - t
        t = time.perf_counter()
        ds = open_dataset(path)
        t_open = time.perf_counter() - t
        rows = []
        for prefetch, workers in ((0, 1), (2, 1), (2, 4), (2, 8)):
            L = BatchLoader(ds, a.batch, split="all", prefetch=prefetch, num_workers=workers)
            it = iter(L)
            next(it)
            t = time.perf_counter()
            for _ in range(a.batches):
                next(it)
            dt = (time.perf_counter() - t) / a.batches
            rows.append((prefetch, workers, dt))
        steps = a.episodes * a.steps
        size = os.path.getsize(path)
        print(f"| {a.episodes} eps x {a.steps} steps, {a.size}x{a.size}, {a.compression} | value |")
        print("|---|---|")
        print(f"| write | {steps / t_write:.0f} steps/s ({t_write:.2f} s) |")
        print(f"| file size | {size / 2**20:.1f} MiB ({size / steps / 1024:.1f} KiB/step) |")
        print(f"| open + validate | {t_open * 1e3:.0f} ms |")
        for prefetch, workers, dt in rows:
            print(
                f"| batch {a.batch}, prefetch {prefetch}, inflate workers {workers} | "
                f"{dt * 1e3:.1f} ms/batch ({a.batch / dt:.0f} steps/s) |"
            )
        print(f"(cpu count {os.cpu_count()})")
        ds.close()


if __name__ == "__main__":
    main()
