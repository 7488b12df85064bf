"""Shuffled mini-batches of single steps, streamed from an HDF5 demonstration file.

The loader keeps an index of (episode, t) pairs and reads only the image frames
a batch needs, so RAM use does not grow with the dataset. Order is a pure
function of (seed, epoch); the train/validation split is by episode, as in the
paper (90/10), so no validation frame shares an episode with a training frame.

Batch interface (what training code consumes)::

    image          (B, H, W, 3) uint8
    state          (B, 22) float32
    gaze           (B, 2) float32
    action         (B, 14) float32
    gripper_close  (B, 2) float32   0/1
    subtask        (B,) int32       -1 = none/done
"""

from __future__ import annotations

import os
import queue
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Iterator, Sequence

import numpy as np

from dail_jax.data.episode import DatasetError
from dail_jax.data.hdf5 import Dataset, open_dataset

BATCH_KEYS = ("image", "state", "gaze", "action", "gripper_close", "subtask")


def split_episodes(
    num_episodes: int, seed: int = 0, val_fraction: float = 0.1
) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic split of episode ids into (train, val), both sorted.

    val gets round(val_fraction * n) episodes (at least 1 when n >= 2 and val_fraction > 0).
    """
    if not 0.0 <= val_fraction < 1.0:
        raise DatasetError(f"val_fraction must be in [0, 1), got {val_fraction}")
    n = int(num_episodes)
    n_val = int(round(val_fraction * n))
    if val_fraction > 0 and n >= 2:
        n_val = max(n_val, 1)
    n_val = min(n_val, max(n - 1, 0))
    perm = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5B117])).permutation(n)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def _subtask_steps(ds: Dataset, episodes: Sequence[int], subtask: str | None) -> list[np.ndarray]:
    """Per episode, the step indices to use. For a subtask: whole episodes recorded for that
    subtask (attribute subtask_name, KnotTying) or else the steps labelled with it."""
    out = []
    k = ds.meta.subtask_index(subtask) if subtask is not None else None
    for e in episodes:
        T = int(ds.episode_lengths[e])
        if k is None:
            out.append(np.arange(T))
            continue
        name = ds.episode_attrs(e)["subtask_name"]
        if name:
            out.append(np.arange(T) if name == subtask else np.arange(0))
        else:
            out.append(np.flatnonzero(ds.lowdim(e)["subtask"] == k))
    return out


class BatchLoader:
    """Iterate shuffled batches of one split.

    split: "train", "val" or "all" (split by episode with `seed`/`val_fraction`).
    subtask: only yield steps of this subtask (see :func:`_subtask_steps`).
    drop_last: drop the final short batch (fixed shapes for jit); with
    drop_last=False and shuffle=False/True every step appears exactly once per epoch.
    prefetch: batches read ahead by a background thread (0 = read inline).
    num_workers: threads inflating image chunks (default min(8, cpu count); 0/1 = inline).
    """

    def __init__(
        self,
        dataset: Dataset | str,
        batch_size: int,
        *,
        split: str = "train",
        seed: int = 0,
        val_fraction: float = 0.1,
        subtask: str | None = None,
        shuffle: bool = True,
        drop_last: bool = True,
        prefetch: int = 2,
        num_workers: int | None = None,
        with_index: bool = False,
    ):
        self.ds = open_dataset(dataset) if isinstance(dataset, str) else dataset
        if batch_size < 1:
            raise DatasetError(f"batch_size must be >= 1, got {batch_size}")
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.shuffle, self.drop_last, self.prefetch, self.with_index = (
            shuffle,
            drop_last,
            int(prefetch),
            with_index,
        )
        workers = min(8, os.cpu_count() or 1) if num_workers is None else int(num_workers)
        self._pool = (
            ThreadPoolExecutor(workers, thread_name_prefix="dail_jax-inflate")
            if workers > 1
            else None
        )
        train, val = split_episodes(self.ds.num_episodes, seed, val_fraction)
        if split == "train":
            self.episodes = train
        elif split == "val":
            self.episodes = val
        elif split == "all":
            self.episodes = np.arange(self.ds.num_episodes)
        else:
            raise DatasetError(f"split must be 'train', 'val' or 'all', got '{split}'")
        steps = _subtask_steps(self.ds, self.episodes, subtask)
        self.index = (
            np.concatenate(
                [np.stack([np.full(len(s), e), s], axis=1) for e, s in zip(self.episodes, steps)]
                or [np.zeros((0, 2))]
            )
            .astype(np.int64)
            .reshape(-1, 2)
        )
        if len(self.index) == 0:
            raise DatasetError(
                f"{self.ds.path}: split '{split}'"
                + (f" subtask '{subtask}'" if subtask else "")
                + " has no steps"
            )
        if drop_last and len(self.index) < self.batch_size:
            raise DatasetError(
                f"{self.ds.path}: split '{split}' has {len(self.index)} steps, "
                f"fewer than batch_size {batch_size} (use drop_last=False or a smaller batch)"
            )

    @property
    def num_steps(self) -> int:
        return len(self.index)

    def __len__(self) -> int:
        """Batches per epoch."""
        n = self.num_steps
        return n // self.batch_size if self.drop_last else -(-n // self.batch_size)

    def order(self, epoch: int) -> np.ndarray:
        """Row order of `self.index` for this epoch (pure function of seed, epoch)."""
        if not self.shuffle:
            return np.arange(self.num_steps)
        return np.random.default_rng(
            np.random.SeedSequence([self.seed, int(epoch), 0xBA7C4])
        ).permutation(self.num_steps)

    def gather(self, pairs: np.ndarray) -> dict[str, np.ndarray]:
        """Batch for explicit (episode, t) rows; images are read per episode in one call."""
        B = len(pairs)
        state = np.empty((B, 22), np.float32)
        gaze = np.empty((B, 2), np.float32)
        action = np.empty((B, 14), np.float32)
        close = np.empty((B, 2), np.float32)
        sub = np.empty((B,), np.int32)
        eps = pairs[:, 0]
        image = self.ds.frames(eps, pairs[:, 1], executor=self._pool)
        for e in np.unique(eps):
            rows = np.flatnonzero(eps == e)
            ts = pairs[rows, 1]
            ld = self.ds.lowdim(int(e))
            state[rows] = ld["state"][ts]
            gaze[rows] = ld["gaze"][ts]
            action[rows] = ld["action"][ts]
            close[rows] = ld["gripper_close"][ts]
            sub[rows] = ld["subtask"][ts]
        out = {
            "image": image,
            "state": state,
            "gaze": gaze,
            "action": action,
            "gripper_close": close,
            "subtask": sub,
        }
        if self.with_index:
            out["episode_index"] = eps.astype(np.int32)
            out["frame_index"] = pairs[:, 1].astype(np.int32)
        return out

    def _batches(self, epoch: int) -> Iterator[dict[str, np.ndarray]]:
        order = self.order(epoch)
        for b in range(len(self)):
            yield self.gather(self.index[order[b * self.batch_size : (b + 1) * self.batch_size]])

    def epoch(self, epoch: int = 0) -> Iterator[dict[str, np.ndarray]]:
        """One pass over the split, read ahead by `prefetch` batches in a thread."""
        if self.prefetch <= 0:
            yield from self._batches(epoch)
            return
        yield from prefetch(self._batches(epoch), self.prefetch, "dail_jax-prefetch")

    def close(self) -> None:
        """Stop the inflate threads (the dataset stays open; it may be shared)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        """Endless: epochs 0, 1, 2, ... each with its own shuffle."""
        e = 0
        while True:
            yield from self.epoch(e)
            e += 1


def prefetch(it: Iterator, size: int = 2, name: str = "dail_jax-prefetch") -> Iterator:
    """Run ``it`` in a daemon thread, ``size`` items ahead; errors re-raise in the consumer.

    Why a stop flag: a consumer that stops early (closes the generator) must not leave the
    thread blocked on a full queue, still holding dataset reads.
    """
    q: queue.Queue = queue.Queue(maxsize=size)
    stop = threading.Event()
    done = object()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work():
        try:
            for x in it:
                if not put(x):
                    return
            put(done)
        except BaseException as e:  # surfaced in the consumer
            put(e)

    th = threading.Thread(target=work, daemon=True, name=name)
    th.start()
    try:
        while True:
            item = q.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        th.join(timeout=5)
