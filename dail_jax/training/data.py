"""Training data for dail_jax.training.loop: one seam between the trainer and where steps come from.

The trainer needs, per split, a number of steps and a way to gather any rows;
it does its own shuffling (a pure function of ``(config.seed, epoch)``) so a
resumed run continues with exactly the batches it would have seen, and so
each host of a multi-host run can read only its own slice of a global batch.

    TrainData(name, hash, norm, train: Split, val: Split)
    Split.num_steps, Split.gather(rows) -> batch dict of numpy arrays
    Split.arrays() -> the whole split (``train.data_on_device``: put on the device once, batches
                      gathered inside the jitted step)

Two providers:
  * ``dataset.path`` set -> the HDF5 files of ``dail_jax.data`` through its
    ``BatchLoader`` (its index and ``gather``; its 90/10 episode split; its
    ``compute_stats`` over the training episodes).
  * ``dataset.path`` unset -> ``synthetic``: small procedurally generated
    episodes with exactly the real batch layout, learnable (the gaze sits on a
    coloured disk; the gaze moves when the left gripper closes), for tests,
    smoke runs and benchmarks.

Batch layout: image uint8 (B, H, W, 3), state (B, 22), gaze (B, 2) in [0, 1],
action (B, 14), gripper_close (B, 2) in {0, 1} (float32).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Callable

import numpy as np

from dail_jax.training.config import ConfigError
from dail_jax.data.stats import STATE_STD_FLOOR
from dail_jax.data.loader import split_episodes
from dail_jax.data import BatchLoader, DatasetError, compute_stats, open_dataset

TRAIN_KEYS = ("image", "state", "gaze", "action", "gripper_close")
STD_FLOOR = 1e-4  # same floors as dail_jax.data.stats


@dataclasses.dataclass(frozen=True)
class Split:
    num_steps: int
    gather: Callable[[np.ndarray], dict]

    def arrays(self, chunk: int = 4096) -> dict:
        """The whole split as one host array per key (for device-resident training data),
        gathered ``chunk`` rows at a time into preallocated arrays (peak host memory: the split
        once, not twice)."""
        out = None
        for start in range(0, self.num_steps, chunk):
            rows = np.arange(start, min(start + chunk, self.num_steps))
            b = self.gather(rows)
            if out is None:
                out = {
                    k: np.empty((self.num_steps,) + np.shape(b[k])[1:], np.asarray(b[k]).dtype)
                    for k in TRAIN_KEYS
                }
            for k in TRAIN_KEYS:
                out[k][rows] = b[k]
        return out or {}

    def nbytes(self, image_size: int) -> int:
        """Bytes of ``arrays()``: uint8 images and float32 low-dim rows."""
        return int(self.num_steps) * (int(image_size) ** 2 * 3 + 4 * (22 + 2 + 14 + 2))


@dataclasses.dataclass(frozen=True)
class TrainData:
    name: str
    hash: str
    norm: dict  # state_mean, state_std (22), action_mean, action_std (14), float32
    train: Split
    val: Split
    image_size: int


def epoch_order(seed: int, epoch: int, n: int) -> np.ndarray:
    """The training order of epoch ``epoch``: a pure function of (seed, epoch)."""
    return np.random.default_rng(
        np.random.SeedSequence([int(seed), int(epoch), 0x7EA1])
    ).permutation(n)


def _norm_from(state: np.ndarray, action: np.ndarray) -> dict:
    return {
        "state_mean": state.mean(0).astype(np.float32),
        "state_std": np.maximum(state.std(0), np.maximum(STD_FLOOR, STATE_STD_FLOOR)).astype(
            np.float32
        ),
        "action_mean": action.mean(0).astype(np.float32),
        "action_std": np.maximum(action.std(0), STD_FLOOR).astype(np.float32),
    }


# ----------------------------------------------------------------------------- synthetic


def _euler_to_state(e):
    return np.stack(
        [
            np.cos(e[..., 0]),
            np.sin(e[..., 0]),
            np.cos(e[..., 1]),
            np.sin(e[..., 1]),
            np.cos(e[..., 2]),
            np.sin(e[..., 2]),
        ],
        -1,
    )


def synthetic_episode(rng: np.random.Generator, T: int, size: int) -> dict:
    """One learnable fake episode with the real layout (see module docstring)."""
    targets = rng.uniform(0.2, 0.8, size=(2, 2))  # image positions of the two objects
    t = np.arange(T)
    switch = T // 2
    gaze = np.where((t < switch)[:, None], targets[0], targets[1]) + rng.normal(0, 0.005, (T, 2))
    gaze = np.clip(gaze, 0.0, 1.0).astype(np.float32)

    yy, xx = np.mgrid[0:size, 0:size]
    img = np.empty((size, size, 3), np.float32)
    img[..., 0] = 40 + 60 * xx / size
    img[..., 1] = 50 + 40 * yy / size
    img[..., 2] = 70
    r = max(size / 16, 1.5)
    for k, colour in enumerate(((230, 40, 40), (40, 210, 60))):
        cx, cy = targets[k] * size
        disk = (xx + 0.5 - cx) ** 2 + (yy + 0.5 - cy) ** 2 <= r * r
        img[disk] = colour
    images = np.broadcast_to(img.astype(np.uint8), (T, size, size, 3)).copy()

    arms = []
    closes = []
    for k, (y0, close_at) in enumerate(((0.3, switch), (-0.3, (3 * T) // 4))):
        start = np.array([0.4, y0, 0.3]) + rng.normal(0, 0.02, 3)
        goal = np.array([0.3 + 0.4 * targets[k, 1], 0.4 - 0.8 * targets[k, 0], 0.05])
        frac = np.clip(t / max(close_at, 1), 0, 1)[:, None]
        pos = start + (goal - start) * frac
        # smooth wrist motion (a per-episode amplitude and phase), so actions are learnable
        amp, phase = rng.uniform(0.05, 0.3, 3), rng.uniform(0, 2 * np.pi, 3)
        euler = np.array([np.pi, 0.0, 0.0]) + amp * np.sin(2 * np.pi * t[:, None] / T + phase)
        grip = np.where(t < close_at, 45.0, 5.0)
        arms.append((pos, euler, grip))
        closes.append((t >= close_at).astype(np.float32))
    state = np.concatenate(
        [gaze] + [np.concatenate([p, _euler_to_state(e), g[:, None]], -1) for p, e, g in arms], -1
    ).astype(np.float32)
    action = np.zeros((T, 14), np.float32)
    for k, (p, e, g) in enumerate(arms):
        a = np.concatenate([p, e, g[:, None]], -1)
        action[:-1, 7 * k : 7 * k + 7] = a[1:] - a[:-1]  # a_t = s_{t+1} - s_t
    return {
        "image": images,
        "state": state,
        "gaze": gaze,
        "action": action,
        "gripper_close": np.stack(closes, -1),
    }


def _split_episodes(n: int, seed: int, val_fraction: float):
    """Episode split, identical to dail_jax.data.loader.split_episodes when that is importable."""
    try:
        return split_episodes(n, seed, val_fraction)
    except ImportError:  # pragma: no cover - the data package is part of the repo
        n_val = max(int(round(val_fraction * n)), 1 if (val_fraction > 0 and n >= 2) else 0)
        perm = np.random.default_rng(seed).permutation(n)
        return np.sort(perm[n_val:]), np.sort(perm[:n_val])


NO_VAL = Split(0, lambda rows: {})  # dataset.val_fraction = 0: no validation, no "best" checkpoint


def _array_split(arrays: dict) -> Split:
    n = len(arrays["state"])
    return Split(n, lambda rows: {k: arrays[k][rows] for k in TRAIN_KEYS})


def synthetic_data(cfg) -> TrainData:
    s = cfg.dataset.synthetic
    size = int(cfg.dataset.image_size)
    n, T = int(s.num_episodes), int(s.episode_len)
    if n < 2 or T < 2:
        raise ConfigError(
            f"dataset.synthetic needs num_episodes >= 2 and episode_len >= 2, got {n}, {T}"
        )
    rng = np.random.default_rng(int(s.seed))
    eps = [synthetic_episode(rng, T, size) for _ in range(n)]
    train_ids, val_ids = _split_episodes(
        n, int(cfg.dataset.split_seed), float(cfg.dataset.val_fraction)
    )
    cat = lambda ids: {k: np.concatenate([eps[i][k] for i in ids]) for k in TRAIN_KEYS}
    train = cat(train_ids)
    val = cat(val_ids) if len(val_ids) else None
    spec = {
        "kind": "synthetic",
        "num_episodes": n,
        "episode_len": T,
        "seed": int(s.seed),
        "size": size,
    }
    h = hashlib.sha256(json.dumps(spec, sort_keys=True).encode())
    h.update(train["state"].tobytes())
    h.update(train["action"].tobytes())
    return TrainData(
        name=f"synthetic/{cfg.dataset.name}",
        hash=h.hexdigest()[:16],
        norm=_norm_from(train["state"], train["action"]),
        train=_array_split(train),
        val=_array_split(val) if val else NO_VAL,
        image_size=size,
    )


# ----------------------------------------------------------------------------- HDF5 (dail_jax.data)


def _hdf5_hash(ds) -> str:
    """sha256 over the file's metadata and every episode's low-dim arrays (images skipped: speed)."""
    h = hashlib.sha256(json.dumps(ds.meta.to_dict(), sort_keys=True, default=str).encode())
    for e in range(ds.num_episodes):
        for k, v in sorted(ds.lowdim(e).items()):
            h.update(k.encode())
            h.update(np.ascontiguousarray(v).tobytes())
    return h.hexdigest()[:16]


def hdf5_data(cfg) -> TrainData:

    d = cfg.dataset
    try:
        ds = open_dataset(d.path, label=d.get("label", "command"))
        h, w = ds.meta.image_size
        if (h, w) != (int(d.image_size), int(d.image_size)):
            raise ConfigError(
                f"{d.path} has {h}x{w} images but dataset.image_size is {d.image_size}; "
                f"pass --config.dataset.image_size={h}"
            )
        kw = dict(
            batch_size=1,
            seed=int(d.split_seed),
            val_fraction=float(d.val_fraction),
            subtask=d.subtask or None,
            shuffle=False,
            drop_last=False,
            prefetch=0,
        )
        tr = BatchLoader(ds, split="train", **kw)
        va = BatchLoader(ds, split="val", **kw) if float(d.val_fraction) > 0 else None
        stats = compute_stats(ds, tr.episodes)
    except DatasetError as e:
        raise ConfigError(str(e)) from None

    def split(loader) -> Split:
        def gather(rows):
            b = loader.gather(loader.index[np.asarray(rows)])
            return {k: b[k] for k in TRAIN_KEYS}

        return Split(loader.num_steps, gather)

    norm = {
        k: np.asarray(getattr(stats, k), np.float32)
        for k in ("state_mean", "state_std", "action_mean", "action_std")
    }
    return TrainData(
        name=d.name,
        hash=_hdf5_hash(ds),
        norm=norm,
        train=split(tr),
        val=split(va) if va is not None else NO_VAL,
        image_size=int(d.image_size),
    )


def open_train_data(cfg) -> TrainData:
    """The seam: pick the provider from ``cfg.dataset``."""
    return hdf5_data(cfg) if cfg.dataset.path else synthetic_data(cfg)
