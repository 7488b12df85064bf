"""Deployment runtime: load an exported artifact and turn robot observations into commands.

This module is what runs next to the robot. It deliberately imports only the
standard library and numpy at module level, plus ONE inference backend on
``Policy.load``: ``jax`` (for a StableHLO artifact, deserialised with
``jax.export``) or ``onnxruntime`` (for an ONNX artifact). It never imports
flax, optax, orbax, mujoco or any other dail_jax module, so a robot PC needs
only ``numpy`` + ``jax`` or ``numpy`` + ``onnxruntime`` (checked by
tests/deploy/test_deploy.py in a fresh interpreter).

It is also the authority on the artifact format (docs/EXPORT.md): the format
version, file names, input/output names and the integrity check live here and
``dail_jax.deploy.export`` writes what this module reads. Every byte is checked: ``metadata.json``
carries the sha256 of its own bytes (``metadata_sha256``, computed with that value read as 64
zeros; ``seal_metadata``) and the payload's sha256, so an edited ``control_dt_s``, task,
statistic or payload is refused with one line before anything runs.

    policy = Policy.load("exports/pick_transformer")
    policy.reset()                                   # at every episode start
    cmd = policy.act(image, left_state, right_state)  # -> Command (targets, gripper deg, gaze, timing)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import time
from typing import Sequence

import numpy as np

# --------------------------------------------------------------------------- the format

# Compatibility rule (docs/EXPORT.md): a runtime loads an artifact iff the artifact's
# format major version equals FORMAT_VERSION[0] and its minor is <= FORMAT_VERSION[1]
# (minor bumps only add optional metadata keys; a newer minor may mean outputs this
# runtime would silently ignore, so it is refused too). Major 2: metadata.json is hashed.
FORMAT_VERSION = (2, 0)
FORMAT_NAME = "dail_jax.policy"
METADATA_FILE = "metadata.json"
METADATA_HASH_KEY = "metadata_sha256"
_UNSEALED = "0" * 64
_HASH_FIELD = re.compile(rb'"' + METADATA_HASH_KEY.encode() + rb'"\s*:\s*"([0-9a-f]{64})"')
PAYLOAD_FILES = {"stablehlo": "model.stablehlo", "onnx": "model.onnx"}
FORMATS = tuple(PAYLOAD_FILES)

INPUT_NAMES = ("image", "left_state", "right_state")
OUTPUT_NAMES = ("gaze", "action", "gripper_logit")
ATTENTION_OUTPUT = "attention_rollout"

ARM_STATE_DIM = 10
ACTION_DIM = 14


class ArtifactError(ValueError):
    """A missing, tampered or incompatible artifact; ``str(err)`` is one actionable line."""


class InputError(ValueError):
    """An observation of the wrong shape or dtype; ``str(err)`` is one actionable line."""


def format_version_string(v: Sequence[int] = FORMAT_VERSION) -> str:
    return f"{int(v[0])}.{int(v[1])}"


def sha256_file(path: str, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def seal_metadata(meta: dict) -> bytes:
    """The bytes of ``metadata.json`` for ``meta``, holding the sha256 of those same bytes (with
    the ``metadata_sha256`` value read as 64 zeros) under ``metadata_sha256``."""
    body = {k: v for k, v in meta.items() if k != METADATA_HASH_KEY}
    text = json.dumps({**body, METADATA_HASH_KEY: _UNSEALED}, indent=2).encode()
    field = f'"{METADATA_HASH_KEY}": "{_UNSEALED}"'.encode()
    if text.count(field) != 1:
        raise ArtifactError(f"cannot seal the metadata: {METADATA_HASH_KEY} must occur once")
    return text.replace(
        field, f'"{METADATA_HASH_KEY}": "{hashlib.sha256(text).hexdigest()}"'.encode()
    )


def verify_metadata(mpath: str, raw: bytes) -> None:
    """Refuse (one line) a ``metadata.json`` whose bytes are not the ones ``seal_metadata`` wrote."""
    found = _HASH_FIELD.findall(raw)
    if len(found) != 1:
        raise ArtifactError(
            f"{mpath} has {'no' if not found else 'more than one'} {METADATA_HASH_KEY} "
            f"entry, so its task, control_dt_s and statistics cannot be checked; re-export the artifact"
        )
    start, end = _HASH_FIELD.search(raw).span(1)
    got = hashlib.sha256(raw[:start] + _UNSEALED.encode() + raw[end:]).hexdigest()
    if got != found[0].decode():
        raise ArtifactError(
            f"{mpath} was edited or is corrupt: sha256 {got[:16]}... != {found[0].decode()[:16]}... "
            f"recorded in it (task, control_dt_s, statistics and the payload hash are all covered); "
            f"re-export the artifact"
        )


def check_task(meta: dict, task: str | None, force: bool = False, where: str = "artifact") -> None:
    """Refuse (one line) to run an artifact on another task than it was exported for, unless ``force``."""
    if task is None or force or task == meta.get("task"):
        return
    raise ArtifactError(
        f"{where} was exported for task {meta.get('task')!r}, not {task!r}; pass --task "
        f"{meta.get('task')} (or --force to run it on {task!r} anyway)"
    )


def read_metadata(path: str) -> dict:
    """Parse ``path/metadata.json``, check the format name and version, then the metadata's own
    sha256 (no payload read)."""
    mpath = os.path.join(path, METADATA_FILE)
    if not os.path.isdir(path):
        raise ArtifactError(
            f"artifact directory {path!r} not found; export one with "
            f"python -m experiments.export --checkpoint RUN --out {path}"
        )
    if not os.path.isfile(mpath):
        raise ArtifactError(
            f"{mpath} missing: {path!r} is not an exported policy "
            f"(python -m experiments.export writes one)"
        )
    with open(mpath, "rb") as f:
        raw = f.read()
    try:
        meta = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ArtifactError(
            f"{mpath} is not valid JSON ({e.msg if hasattr(e, 'msg') else e}); "
            f"re-export the artifact"
        ) from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        raise ArtifactError(
            f"{mpath} is not a {FORMAT_NAME} artifact (format={meta.get('format') if isinstance(meta, dict) else None!r})"
        )
    check_version(meta.get("format_version"), mpath)
    verify_metadata(mpath, raw)
    return meta


def check_version(v, where: str = "artifact") -> None:
    try:
        major, minor = (int(x) for x in str(v).split("."))
    except (TypeError, ValueError):
        raise ArtifactError(f"{where}: bad format_version {v!r}; expected 'MAJOR.MINOR'") from None
    ours = format_version_string()
    if major != FORMAT_VERSION[0] or minor > FORMAT_VERSION[1]:
        raise ArtifactError(
            f"incompatible artifact format_version {major}.{minor} in {where}: this "
            f"runtime reads {FORMAT_VERSION[0]}.0-{ours}; re-export the checkpoint with "
            f"this dail_jax version or use the dail_jax that wrote it "
            f"({'newer' if (major, minor) > FORMAT_VERSION else 'older'})"
        )


def verify_payload(path: str, meta: dict) -> str:
    """sha256 of the payload against metadata; returns the payload path."""
    fmt = meta.get("payload", {}).get("format")
    if fmt not in PAYLOAD_FILES:
        raise ArtifactError(f"{path}: unknown payload format {fmt!r}; valid: {', '.join(FORMATS)}")
    rec = meta["payload"]
    ppath = os.path.join(path, rec["file"])
    if os.path.basename(rec["file"]) != rec["file"]:
        raise ArtifactError(f"{path}: payload file name {rec['file']!r} must be a plain file name")
    if not os.path.isfile(ppath):
        raise ArtifactError(f"payload {ppath} missing; re-export the artifact")
    got = sha256_file(ppath)
    if got != rec.get("sha256"):
        raise ArtifactError(
            f"payload {ppath} is tampered or corrupt: sha256 {got[:16]}... != "
            f"{str(rec.get('sha256'))[:16]}... recorded in {METADATA_FILE}; re-export it"
        )
    return ppath


# --------------------------------------------------------------------------- backends


class _StableHLOBackend:
    """``jax.export`` artifact: deserialised once, jitted once per batch size."""

    name = "stablehlo"

    def __init__(self, payload: str):
        import jax  # the only heavy import of this backend

        with open(payload, "rb") as f:
            blob = bytearray(f.read())
        try:
            self._exp = jax.export.deserialize(blob)
        except Exception as e:  # flatbuffer / version errors from jax
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise ArtifactError(
                f"cannot deserialize {payload} with jax {jax.__version__}: {msg}"
            ) from None
        platform = jax.default_backend()  # "cpu" | "gpu" | "tpu"; export names GPUs "cuda" / "rocm"
        names = {"gpu": ("cuda", "rocm")}.get(platform, (platform,))
        if not any(n in self._exp.platforms for n in names):
            raise ArtifactError(
                f"{payload} was lowered for {', '.join(self._exp.platforms)}, "
                f"not for this machine's {platform!r}; re-export with that platform"
            )
        self._call = jax.jit(self._exp.call)
        self._device_get = jax.device_get

    def __call__(self, image, left, right):
        return tuple(np.asarray(x) for x in self._device_get(self._call(image, left, right)))


class _OnnxBackend:
    """ONNX artifact run by onnxruntime (CPU, or CUDA if that provider is installed)."""

    name = "onnx"

    def __init__(self, payload: str, threads: int | None = None, providers=None):
        import onnxruntime as ort

        so = ort.SessionOptions()
        if threads:
            so.intra_op_num_threads = int(threads)
            so.inter_op_num_threads = 1
        avail = ort.get_available_providers()
        if providers is None:
            providers = [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in avail]
        try:
            self._sess = ort.InferenceSession(payload, sess_options=so, providers=list(providers))
        except Exception as e:
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise ArtifactError(f"onnxruntime cannot load {payload}: {msg}") from None
        self._out = [o.name for o in self._sess.get_outputs()]

    def __call__(self, image, left, right):
        return tuple(
            self._sess.run(self._out, {"image": image, "left_state": left, "right_state": right})
        )


# --------------------------------------------------------------------------- command + rules


@dataclasses.dataclass(frozen=True)
class Command:
    """One 10 Hz command for both arms (world frame, docs/ARCHITECTURE.md conventions).

    ``tcp_pos`` (2, 3) m and ``tcp_euler`` (2, 3) rad (extrinsic XYZ, wrapped to (-pi, pi])
    are absolute TCP targets = measured pose + predicted delta; ``gripper_deg`` (2,) the
    gripper command (GRIPPER_CLOSE_CMD_DEG while ``close``); row 0 = left, row 1 = right.
    """

    tcp_pos: np.ndarray
    tcp_euler: np.ndarray
    gripper_deg: np.ndarray
    close: np.ndarray  # (2,) bool, after the release rule
    gaze: np.ndarray  # (2,) normalised image coordinates [x, y] in [0, 1]
    action: np.ndarray  # (14,) raw predicted delta, physical units
    gripper_prob: np.ndarray  # (2,) sigmoid of the close logit
    released: bool  # the KnotTying release rule forced the right hand open this step
    timing_ms: dict  # {"preprocess", "infer", "postprocess", "total"}

    @property
    def left_pos(self):
        return self.tcp_pos[0]

    @property
    def right_pos(self):
        return self.tcp_pos[1]


@dataclasses.dataclass
class ReleaseRule:
    """KnotTying's programmed release (paper Sec. V-C): open the right hand ONCE per episode
    when both hands are closed and the right TCP is to the right of the left one by a margin.

    "Right of" as seen by the head camera looking along +x: the right arm side is -y, so the
    condition is ``y_left - y_right > margin_m``. "Closed" = measured gripper angle below
    ``closed_deg`` (a hand clamped on the rope stops a few degrees above 0, an open one is at
    60). The hand is then held open for ``hold_steps`` control steps (so a lingering close
    signal from the policy cannot re-close it at once) before the policy is in charge again.
    """

    margin_m: float = 0.05
    closed_deg: float = 15.0
    hold_steps: int = 10
    _fired: bool = dataclasses.field(default=False, init=False)
    _hold_left: int = dataclasses.field(default=0, init=False)

    def reset(self) -> None:
        self._fired, self._hold_left = False, 0

    @property
    def fired(self) -> bool:
        return self._fired

    def __call__(self, left_state: np.ndarray, right_state: np.ndarray) -> bool:
        """True while the right hand must be forced open this step."""
        if not self._fired:
            both_closed = left_state[9] < self.closed_deg and right_state[9] < self.closed_deg
            if both_closed and (left_state[1] - right_state[1]) > self.margin_m:
                self._fired, self._hold_left = True, int(self.hold_steps)
        if self._hold_left > 0:
            self._hold_left -= 1
            return True
        return False


def _wrap(a):
    return a - 2.0 * np.pi * np.floor((a + np.pi) / (2.0 * np.pi))


class _Timer:
    """Running per-call timings (ms); percentiles over all calls since reset_timing()."""

    def __init__(self):
        self.samples: dict[str, list[float]] = {}

    def add(self, d: dict) -> None:
        for k, v in d.items():
            self.samples.setdefault(k, []).append(v)

    def stats(self) -> dict:
        out = {}
        for k, v in self.samples.items():
            a = np.asarray(v)
            out[k] = {
                "n": int(a.size),
                "mean": float(a.mean()),
                "p50": float(np.percentile(a, 50)),
                "p99": float(np.percentile(a, 99)),
                "max": float(a.max()),
            }
        return out


# --------------------------------------------------------------------------- the policy


class Policy:
    """An exported policy: ``act`` maps one observation to one ``Command``.

    The artifact computes normalisation, gaze prediction, foveated crop, the policy and the
    denormalised action in one graph; ``act`` adds the parts that need the robot's state:
    TCP targets from the measured pose + delta, the gripper rule (close signal -> command
    ``gripper_close_cmd_deg``), and the KnotTying release rule.
    """

    def __init__(self, path: str, meta: dict, backend, release: ReleaseRule | None):
        self.path, self.metadata, self._backend = path, meta, backend
        self.format = backend.name
        spec = {i["name"]: i for i in meta["inputs"]}
        self.image_shape = tuple(int(x) for x in spec["image"]["shape"][1:])
        self.output_names = tuple(o["name"] for o in meta["outputs"])
        c = meta["constants"]
        self.gripper_open_deg = float(c["gripper_open_deg"])
        self.gripper_close_cmd_deg = float(c["gripper_close_cmd_deg"])
        self.control_dt = float(c["control_dt_s"])
        self.task = meta.get("task")
        self.release = release
        self._timer = _Timer()

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(
        cls,
        path: str,
        *,
        release_rule: bool | ReleaseRule | None = None,
        onnx_threads: int | None = None,
        onnx_providers=None,
        warmup: bool = True,
        task: str | None = None,
        force_task: bool = False,
    ) -> "Policy":
        """Verify (format version, metadata and payload sha256) and load an artifact directory.

        ``release_rule``: None = on iff the artifact's task is knot_tying; True/False force it;
        or pass a configured ``ReleaseRule``. ``warmup`` runs one batch-1 call so that the
        first ``act`` does not pay for compilation (StableHLO is jitted on first use).
        ``task``: the task it will run; another than the artifact's is refused unless ``force_task``.
        """
        path = os.fspath(path)
        meta = read_metadata(path)
        check_task(meta, task, force_task, where=f"artifact {path}")
        payload = verify_payload(path, meta)
        fmt = meta["payload"]["format"]
        backend = (
            _StableHLOBackend(payload)
            if fmt == "stablehlo"
            else _OnnxBackend(payload, onnx_threads, onnx_providers)
        )
        if release_rule is None:
            release_rule = meta.get("task") == "knot_tying"
        if release_rule is True:
            release_rule = ReleaseRule()
        policy = cls(path, meta, backend, release_rule or None)
        if warmup:
            h, w, _ = policy.image_shape
            z = np.zeros((1, ARM_STATE_DIM), np.float32)
            backend(np.zeros((1, h, w, 3), np.uint8), z, z)
        return policy

    # ------------------------------------------------------------------ episode
    def reset(self) -> None:
        """Episode start: re-arms the release rule (timing statistics are kept; see reset_timing)."""
        if self.release is not None:
            self.release.reset()

    def reset_timing(self) -> None:
        self._timer = _Timer()

    def timing_stats(self) -> dict:
        """{"preprocess"|"infer"|"postprocess"|"total": {n, mean, p50, p99, max}} in ms."""
        return self._timer.stats()

    # ------------------------------------------------------------------ inference
    def _check(self, image, left, right, batched: bool):
        image = np.asarray(image)
        left = np.asarray(left)
        right = np.asarray(right)
        want = self.image_shape
        lead = "(B, " if batched else "("
        if image.dtype != np.uint8:
            raise InputError(
                f"image must be uint8 RGB {lead}{', '.join(map(str, want))}), got dtype "
                f"{image.dtype}; convert with (img * 255).round().astype(np.uint8)"
            )
        ishape = image.shape[1:] if batched else image.shape
        if ishape != want or (batched and image.ndim != 4):
            raise InputError(
                f"image must have shape {lead}{', '.join(map(str, want))}) (head_left RGB, "
                f"as exported), got {image.shape}; resize the camera image to {want[1]}x{want[0]}"
            )
        for name, s in (("left_state", left), ("right_state", right)):
            sshape = s.shape[1:] if batched else s.shape
            if sshape != (ARM_STATE_DIM,) or (
                batched and (s.ndim != 2 or s.shape[0] != image.shape[0])
            ):
                raise InputError(
                    f"{name} must have shape {lead}{ARM_STATE_DIM}) = [x y z cos a sin a cos b "
                    f"sin b cos g sin g g] (world frame, deg), got {s.shape}"
                )
            if not np.all(np.isfinite(s)):
                raise InputError(f"{name} contains NaN/inf: {s.tolist()}")
        f32 = lambda x: np.ascontiguousarray(x, np.float32)
        return np.ascontiguousarray(image), f32(left), f32(right)

    def run(self, image, left_state, right_state) -> dict:
        """Batched raw outputs: image (B, H, W, 3) uint8, states (B, 10) -> {name: array}."""
        image, left, right = self._check(image, left_state, right_state, batched=True)
        return dict(zip(self.output_names, self._backend(image, left, right)))

    def act(self, image, left_state, right_state) -> Command:
        """One observation (image (H, W, 3) uint8, states (10,)) -> Command; records timing."""
        t0 = time.perf_counter()
        image, left, right = self._check(image, left_state, right_state, batched=False)
        t1 = time.perf_counter()
        outs = dict(zip(self.output_names, self._backend(image[None], left[None], right[None])))
        t2 = time.perf_counter()
        action = np.asarray(outs["action"][0], np.float64)
        logit = np.asarray(outs["gripper_logit"][0], np.float64)
        close = logit > 0.0
        states = np.stack([left, right]).astype(np.float64)
        delta = action.reshape(2, 7)
        pos = states[:, :3] + delta[:, :3]
        euler = np.arctan2(states[:, 4:9:2], states[:, 3:9:2])
        euler = _wrap(euler + delta[:, 3:6])
        grip = np.clip(states[:, 9] + delta[:, 6], 0.0, self.gripper_open_deg)
        released = False
        if self.release is not None and self.release(left, right):
            close = close.copy()
            close[1] = False
            grip[1] = self.gripper_open_deg
            released = True
        grip = np.where(close, self.gripper_close_cmd_deg, grip)
        t3 = time.perf_counter()
        timing = {
            "preprocess": (t1 - t0) * 1e3,
            "infer": (t2 - t1) * 1e3,
            "postprocess": (t3 - t2) * 1e3,
            "total": (t3 - t0) * 1e3,
        }
        self._timer.add(timing)
        return Command(
            tcp_pos=pos,
            tcp_euler=euler,
            gripper_deg=grip,
            close=close,
            gaze=np.asarray(outs["gaze"][0], np.float64),
            action=action,
            gripper_prob=1.0 / (1.0 + np.exp(-logit)),
            released=released,
            timing_ms=timing,
        )


def describe(meta: dict) -> str:
    """One-paragraph human summary of an artifact (for CLIs)."""
    p = meta["payload"]
    ins = ", ".join(f"{i['name']} {i['dtype']}{tuple(i['shape'])}" for i in meta["inputs"])
    outs = ", ".join(f"{o['name']}{tuple(o['shape'])}" for o in meta["outputs"])
    size = p.get("bytes", 0) / 1e6
    return (
        f"{meta.get('task')}/{meta.get('model')} {p['format']} ({size:.2f} MB, sha256 {p['sha256'][:12]}), "
        f"format {meta['format_version']}, dail_jax {meta.get('dail_jax_version')}; in: {ins}; out: {outs}"
    )


__all__ = [
    "ArtifactError",
    "InputError",
    "Command",
    "Policy",
    "ReleaseRule",
    "read_metadata",
    "verify_payload",
    "verify_metadata",
    "seal_metadata",
    "check_task",
    "sha256_file",
    "FORMAT_VERSION",
    "FORMATS",
    "INPUT_NAMES",
    "OUTPUT_NAMES",
    "ATTENTION_OUTPUT",
    "describe",
]
