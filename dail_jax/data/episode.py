"""One schema for demonstration episodes, shared by the writer and the reader.

An :class:`Episode` is a record of numpy arrays for one demonstration; a
:class:`DatasetMeta` describes the whole file. Both validate themselves on
construction so that a bug in a generator fails *before* anything is written,
and so that the reader can re-use exactly the same checks on what it loads.
Layouts follow the "Conventions" section of ``docs/ARCHITECTURE.md``; the
on-disk format is documented key by key in ``docs/DATASET.md``.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Mapping, Sequence

import numpy as np

import dail_jax

FORMAT_NAME = "dail_jax.demos"  # the on-disk format's name (written by dail_jax.data.generate)
FORMAT_VERSION = 1

STATE_DIM = 22  # [gaze x, gaze y, left arm 10, right arm 10]
GAZE_DIM = 2
ARM_DIM = 10
ACTION_DIM = 14  # [left: dx dy dz dα dβ dγ dg, right: same]
CLOSE_DIM = 2  # binary close per arm [left, right]
NO_SUBTASK = -1  # per-step label when no subtask is active (before/after, or done)
CONTROL_HZ = 10.0
DEFAULT_CAMERA = "head_left"

STATE_NAMES = ["gaze_x", "gaze_y"] + [
    f"{arm}_{k}"
    for arm in ("left", "right")
    for k in ("x", "y", "z", "cos_a", "sin_a", "cos_b", "sin_b", "cos_g", "sin_g", "grip_deg")
]
ACTION_NAMES = [
    f"{arm}_{k}"
    for arm in ("left", "right")
    for k in ("dx", "dy", "dz", "da", "db", "dg", "dgrip_deg")
]
CLOSE_NAMES = ["left_close", "right_close"]
# What training imitates (``dataset.label``): "command", the expert's speed-limited target delta
# (the stored ``action``); "realised", the paper's a_t = s_{t+1} - s_t from the recorded states
# (``realised_action``).
LABELS = ("command", "realised")


def realised_action(state: np.ndarray) -> np.ndarray:
    """(T, 22) recorded states -> (T, 14) realised arm-state changes in the action layout: per arm
    [dx dy dz] (m), [dα dβ dγ] (rad, wrapped to (-pi, pi]) and dg (deg) from step t to t+1; the
    last step (no next state) is 0, i.e. hold still."""
    state = np.asarray(state, np.float64)
    out = np.zeros((len(state), ACTION_DIM), np.float32)
    for k in range(2):
        s = state[:, GAZE_DIM + ARM_DIM * k : GAZE_DIM + ARM_DIM * (k + 1)]
        eul = np.arctan2(s[:, 4:9:2], s[:, 3:9:2])
        d_eul = np.diff(eul, axis=0)
        d_eul = d_eul - 2 * np.pi * np.floor((d_eul + np.pi) / (2 * np.pi))
        out[:-1, 7 * k : 7 * k + 3] = np.diff(s[:, :3], axis=0)
        out[:-1, 7 * k + 3 : 7 * k + 6] = d_eul
        out[:-1, 7 * k + 6] = np.diff(s[:, 9])
    return out


class DatasetError(ValueError):
    """A dataset (or an episode destined for one) is unusable; the message is one line."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


def _as_float(name: str, x: Any, dtype=np.float32) -> np.ndarray:
    a = np.asarray(x)
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise DatasetError(f"'{name}' has dtype {a.dtype}, expected a real number type")
    return np.ascontiguousarray(a, dtype=dtype)


def _check_shape(name: str, a: np.ndarray, shape: tuple) -> None:
    """`shape` may contain None for 'any size'."""
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise DatasetError(f"'{name}' has shape {a.shape}, expected {want}")


def _check_finite(name: str, a: np.ndarray) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        first = np.argwhere(bad)[0]
        raise DatasetError(
            f"'{name}' has {int(bad.sum())} non-finite value(s) (NaN/Inf), first at index {tuple(int(i) for i in first)}"
        )


@dataclasses.dataclass
class Episode:
    """One demonstration. T = number of control steps (10 Hz).

    images         (T, H, W, 3) uint8   RGB from ``head_left`` at step t (before the action)
    state          (T, 22) float32      [gaze x, gaze y, left arm 10, right arm 10]
    gaze           (T, 2) float32       normalised head_left image coords (x = col/W, y = row/H)
    action         (T, 14) float32      next arm state minus current (m, rad, deg): the expert's label
    gripper_close  (T, 2) uint8         binary close signal [left, right], 1 = close
    subtask        (T,) int8            index into DatasetMeta.subtask_names, -1 = none/done
    success        (S,) bool            per subtask, S = len(subtask_names)
    seed           int                  seed the initial position was sampled from
    initial_qpos   (nq,) float64        simulator qpos at t = 0 (re-render any episode)
    initial_qvel   (nv,) float64        simulator qvel at t = 0
    success_all    bool | None          overall success; None -> all(success)
    subtask_name   str                  KnotTying per-subtask recordings: which subtask; "" otherwise
    executed_action (T, 14) float32     what was sent to the controller: the label plus injected
                                        noise (perturb what runs, keep the corrective
                                        label); None -> a copy of ``action`` (no noise / not recorded)
    """

    images: np.ndarray
    state: np.ndarray
    gaze: np.ndarray
    action: np.ndarray
    gripper_close: np.ndarray
    subtask: np.ndarray
    success: np.ndarray
    seed: int
    initial_qpos: np.ndarray
    initial_qvel: np.ndarray
    success_all: bool | None = None
    subtask_name: str = ""
    executed_action: np.ndarray | None = None

    def __post_init__(self):
        # Coerce what is safe (float64/jax arrays -> float32, bool -> uint8); refuse what is a bug.
        images = np.asarray(self.images)
        if images.dtype != np.uint8:
            raise DatasetError(f"'images' has dtype {images.dtype}, expected uint8")
        self.images = np.ascontiguousarray(images)
        self.state = _as_float("state", self.state)
        self.gaze = _as_float("gaze", self.gaze)
        self.action = _as_float("action", self.action)
        self.executed_action = (
            self.action.copy()
            if self.executed_action is None
            else _as_float("executed_action", self.executed_action)
        )
        close = np.asarray(self.gripper_close)
        if close.size and not np.isin(close, (0, 1)).all():
            raise DatasetError("'gripper_close' must contain only 0/1")
        self.gripper_close = np.ascontiguousarray(close, dtype=np.uint8)
        sub = np.asarray(self.subtask)
        if not np.issubdtype(sub.dtype, np.integer):
            raise DatasetError(f"'subtask' has dtype {sub.dtype}, expected an integer type")
        if sub.size and (sub.min() < NO_SUBTASK or sub.max() > 127):
            raise DatasetError(
                f"'subtask' labels must lie in [-1, 127], got [{sub.min()}, {sub.max()}]"
            )
        self.subtask = np.ascontiguousarray(sub, dtype=np.int8)
        succ = np.asarray(self.success)
        if succ.dtype != np.bool_ and not (succ.size == 0 or np.isin(succ, (0, 1)).all()):
            raise DatasetError("'success' must be booleans")
        self.success = np.ascontiguousarray(succ, dtype=np.bool_).reshape(-1)
        self.seed = int(self.seed)
        self.initial_qpos = _as_float("initial_qpos", self.initial_qpos, np.float64)
        self.initial_qvel = _as_float("initial_qvel", self.initial_qvel, np.float64)
        self.success_all = (
            bool(self.success.all()) if self.success_all is None else bool(self.success_all)
        )
        self.subtask_name = str(self.subtask_name)
        self.validate()

    @property
    def length(self) -> int:
        return int(self.state.shape[0])

    def validate(self, meta: "DatasetMeta | None" = None) -> None:
        """Raise DatasetError (one line) if the arrays break the schema; with `meta`, also check against it."""
        T = self.images.shape[0] if self.images.ndim else -1
        if T < 1:
            raise DatasetError(f"'images' has shape {self.images.shape}, expected (T>=1, H, W, 3)")
        _check_shape("images", self.images, (T, None, None, 3))
        _check_shape("state", self.state, (T, STATE_DIM))
        _check_shape("gaze", self.gaze, (T, GAZE_DIM))
        _check_shape("action", self.action, (T, ACTION_DIM))
        _check_shape("executed_action", self.executed_action, (T, ACTION_DIM))
        _check_shape("gripper_close", self.gripper_close, (T, CLOSE_DIM))
        _check_shape("subtask", self.subtask, (T,))
        _check_shape("initial_qpos", self.initial_qpos, (None,))
        _check_shape("initial_qvel", self.initial_qvel, (None,))
        for name in ("state", "gaze", "action", "executed_action", "initial_qpos", "initial_qvel"):
            _check_finite(name, getattr(self, name))
        if meta is not None:
            h, w = meta.image_size
            if self.images.shape[1:3] != (h, w):
                raise DatasetError(
                    f"'images' are {self.images.shape[1]}x{self.images.shape[2]}, "
                    f"dataset image_size is {h}x{w}"
                )
            S = len(meta.subtask_names)
            if self.success.shape != (S,):
                raise DatasetError(
                    f"'success' has {self.success.shape[0]} flags, expected one per subtask ({S})"
                )
            if self.subtask.size and self.subtask.max() >= S:
                raise DatasetError(
                    f"'subtask' label {int(self.subtask.max())} out of range for {S} subtask names"
                )
            if self.subtask_name and self.subtask_name not in meta.subtask_names:
                raise DatasetError(
                    f"subtask_name '{self.subtask_name}' is not one of {list(meta.subtask_names)}"
                )

    def lowdim(self) -> dict[str, np.ndarray]:
        return {
            "state": self.state,
            "gaze": self.gaze,
            "action": self.action,
            "gripper_close": self.gripper_close,
            "subtask": self.subtask,
        }


@dataclasses.dataclass(frozen=True)
class DatasetMeta:
    """File-level description. `config` is the generator's config (JSON-serialisable)."""

    task: str
    subtask_names: Sequence[str]
    image_size: tuple[int, int]  # (H, W)
    seed: int = 0
    config: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    control_hz: float = CONTROL_HZ
    camera: str = DEFAULT_CAMERA
    dail_jax_version: str = dail_jax.__version__
    created_utc: str = ""  # ISO-8601; "" = not recorded (byte-identical files)

    def __post_init__(self):
        object.__setattr__(self, "subtask_names", tuple(str(s) for s in self.subtask_names))
        size = tuple(int(s) for s in self.image_size)
        if len(size) != 2 or min(size) < 1:
            raise DatasetError(
                f"image_size must be (H, W) with positive ints, got {self.image_size}"
            )
        object.__setattr__(self, "image_size", size)
        if len(set(self.subtask_names)) != len(self.subtask_names):
            raise DatasetError(f"subtask_names has duplicates: {list(self.subtask_names)}")
        if not self.task:
            raise DatasetError("meta.task must be a non-empty task name")
        try:
            json.dumps(dict(self.config), sort_keys=True)
        except (TypeError, ValueError) as e:
            raise DatasetError(f"meta.config is not JSON-serialisable: {e}") from None
        object.__setattr__(self, "config", dict(self.config))

    def config_json(self) -> str:
        return json.dumps(self.config, sort_keys=True, separators=(",", ":"))

    def subtask_index(self, name: str) -> int:
        try:
            return self.subtask_names.index(name)
        except ValueError:
            raise DatasetError(
                f"unknown subtask '{name}', this dataset has {list(self.subtask_names)}"
            ) from None

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["subtask_names"] = list(self.subtask_names)
        d["image_size"] = list(self.image_size)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "DatasetMeta":
        fields = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in fields})
