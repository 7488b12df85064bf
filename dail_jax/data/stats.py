"""Normalisation statistics of state and action over the training split.

Computed streaming (per episode, merged with Chan et al.'s parallel variance
update in float64) so they never need all steps at once. They travel inside
checkpoints and exported models as a plain dict of lists (JSON; no pickle), so
a deployed policy normalises exactly as in training.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Sequence

import numpy as np

from dail_jax.data.episode import ACTION_DIM, STATE_DIM, DatasetError
from dail_jax.data.loader import split_episodes

DEFAULT_STD_FLOOR = 1e-4  # below this a dimension is treated as constant (avoid dividing by ~0)

# Per-dimension floor on the STATE std, in each quantity's own unit: gaze 0.02 (image units),
# TCP position 1 cm, cos/sin of the Euler angles 0.05 (~3 deg), gripper 1 deg. Why: an expert
# that keeps the wrist at one orientation gives the cos entries a std of ~1e-4, so a closed-loop
# tilt of 0.1 rad, harmless to the task, reached the policy as a 50-sigma input and its actions
# went wild (measured: docs/TRAINING.md, "Why a policy fails"). A floor at the scale of a
# deviation that matters keeps off-distribution states within a few sigma.
_ARM_STATE_FLOOR = [0.01] * 3 + [0.05] * 6 + [1.0]
STATE_STD_FLOOR = np.asarray([0.02, 0.02] + _ARM_STATE_FLOOR * 2, np.float64)


class RunningMoments:
    """Streaming mean/variance/min/max over rows of (N, D) arrays."""

    def __init__(self, dim: int):
        self.n = 0
        self.mean = np.zeros(dim, np.float64)
        self.m2 = np.zeros(dim, np.float64)
        self.min = np.full(dim, np.inf)
        self.max = np.full(dim, -np.inf)

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64).reshape(-1, self.mean.shape[0])
        nb = x.shape[0]
        if nb == 0:
            return
        mb = x.mean(0)
        m2b = ((x - mb) ** 2).sum(0)
        n = self.n + nb
        delta = mb - self.mean
        self.mean = self.mean + delta * (nb / n)
        self.m2 = self.m2 + m2b + delta**2 * (self.n * nb / n)
        self.n = n
        self.min = np.minimum(self.min, x.min(0))
        self.max = np.maximum(self.max, x.max(0))

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.m2 / max(self.n, 1))


@dataclasses.dataclass(frozen=True)
class NormStats:
    """Per-dimension mean/std (population std, floored at `std_floor`; the state's also at
    ``STATE_STD_FLOOR``)."""

    state_mean: np.ndarray
    state_std: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray
    std_floor: float = DEFAULT_STD_FLOOR
    num_steps: int = 0

    def __post_init__(self):
        for name, dim in (
            ("state_mean", STATE_DIM),
            ("state_std", STATE_DIM),
            ("action_mean", ACTION_DIM),
            ("action_std", ACTION_DIM),
        ):
            a = np.asarray(getattr(self, name), np.float32).reshape(-1)
            if a.shape != (dim,):
                raise DatasetError(f"NormStats.{name} has {a.shape[0]} values, expected {dim}")
            if not np.isfinite(a).all():
                raise DatasetError(f"NormStats.{name} has non-finite values")
            object.__setattr__(self, name, a)
        if (self.state_std <= 0).any() or (self.action_std <= 0).any():
            raise DatasetError("NormStats std must be > 0")

    def normalize_state(self, x):
        return (x - self.state_mean) / self.state_std

    def normalize_action(self, a):
        return (a - self.action_mean) / self.action_std

    def denormalize_action(self, a):
        return a * self.action_std + self.action_mean

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (lists of floats)."""
        return {
            "state_mean": [float(v) for v in self.state_mean],
            "state_std": [float(v) for v in self.state_std],
            "action_mean": [float(v) for v in self.action_mean],
            "action_std": [float(v) for v in self.action_std],
            "std_floor": float(self.std_floor),
            "num_steps": int(self.num_steps),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "NormStats":
        missing = [
            k for k in ("state_mean", "state_std", "action_mean", "action_std") if k not in d
        ]
        if missing:
            raise DatasetError(f"normalisation stats dict lacks {missing}")
        return cls(
            state_mean=np.asarray(d["state_mean"]),
            state_std=np.asarray(d["state_std"]),
            action_mean=np.asarray(d["action_mean"]),
            action_std=np.asarray(d["action_std"]),
            std_floor=float(d.get("std_floor", DEFAULT_STD_FLOOR)),
            num_steps=int(d.get("num_steps", 0)),
        )


def compute_stats(
    dataset,
    episodes: Sequence[int] | None = None,
    *,
    seed: int = 0,
    val_fraction: float = 0.1,
    std_floor: float = DEFAULT_STD_FLOOR,
) -> NormStats:
    """Stats over `episodes`; default: the train split of `split_episodes(n, seed, val_fraction)`."""

    if episodes is None:
        episodes, _ = split_episodes(dataset.num_episodes, seed, val_fraction)
    if len(episodes) == 0:
        raise DatasetError(f"{dataset.path}: no episodes to compute statistics over")
    s, a = RunningMoments(STATE_DIM), RunningMoments(ACTION_DIM)
    for e in episodes:
        ld = dataset.lowdim(int(e))
        s.update(ld["state"])
        a.update(ld["action"])
    return NormStats(
        state_mean=s.mean,
        state_std=np.maximum(s.std, np.maximum(std_floor, STATE_STD_FLOOR)),
        action_mean=a.mean,
        action_std=np.maximum(a.std, std_floor),
        std_floor=std_floor,
        num_steps=s.n,
    )
