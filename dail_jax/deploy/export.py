"""Export the whole inference step to a self-contained artifact (StableHLO or ONNX).

The exported function is ``dail_jax.models.pipeline.make_infer(config)`` with the
checkpoint's params and normalisation statistics closed over, i.e.

    (image uint8 (b, H, W, 3), left_state (b, 10), right_state (b, 10))
        -> gaze (b, 2), action (b, 14), gripper_logit (b, 2)[, attention_rollout (b, 23, 23)]

with a symbolic batch ``b``. There is no second model implementation: the same
``infer`` that evaluation uses is traced once and either serialised by
``jax.export`` (lowered for CPU and CUDA) or converted by jax2onnx. Both payloads
are checked against the in-framework ``infer`` on random inputs before the artifact
is committed (written to a temp directory, then renamed: ``dail_jax.io``), and ``metadata.json``
records the max errors seen. ``out`` may be new, empty or a previous artifact (its
``metadata.json`` names the format); anything else is replaced only with ``force``.

Params are baked into the graph as constants (see docs/EXPORT.md for why): one
payload file, one sha256 over weights AND graph, and a runtime that needs no
knowledge of the parameter pytree. ``metadata.json`` carries its own sha256 too
(``deploy.seal_metadata``), so the statistics, ``control_dt_s``, task and layout are checked.

The format itself (names, version, hash check) is defined in ``dail_jax.deploy.runtime``.
"""

from __future__ import annotations

import datetime
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

import dail_jax
from dail_jax import io
from dail_jax.deploy import runtime as deploy
from dail_jax.runtime import quiet_loggers
from dail_jax.models import get_model
from dail_jax.models.foveation import foveate
from dail_jax.models.pipeline import denormalize_action, make_infer, normalize_state, to_float_image
from dail_jax.sim import constants as C
from dail_jax.training.config import task_name
from dail_jax.training.loop import CheckpointError, config_from_meta, restore_checkpoint
from dail_jax.models.transformer import ACTION_DIM, GRIPPER_DIM
import importlib.metadata as md

NUM_TOKENS = 23
BATCH_DIM = "b"
ONNX_OPSET = 23
CHECK_BATCH_SIZES = (1, 7)


class ExportError(ValueError):
    """Bad checkpoint / arguments / failed numerical check; ``str(err)`` is one line."""


# --------------------------------------------------------------------------- the step


def rollout_jnp(attention):
    """In-graph attention rollout; same maths as ``dail_jax.analysis.rollout.rollout`` (numpy, float64).

    attention (L, B, heads, T, T) -> (B, T, T): heads averaged, identity added for the
    residual, rows renormalised, layers multiplied first to last.
    """
    a = jnp.mean(attention.astype(jnp.float32), axis=2)
    a = a + jnp.eye(a.shape[-1], dtype=jnp.float32)
    a = a / jnp.sum(a, axis=-1, keepdims=True)
    r = a[0]
    for layer in range(1, a.shape[0]):
        r = jnp.matmul(a[layer], r)
    return r


def output_names(attention: bool) -> tuple[str, ...]:
    return deploy.OUTPUT_NAMES + ((deploy.ATTENTION_OUTPUT,) if attention else ())


def make_step(config, params, norm, attention: bool = False):
    """The exported function: ``step(image, left_state, right_state) -> tuple`` (output_names order).

    ``params`` / ``norm`` are closed over, so tracing bakes them in as constants.
    """
    if attention and config.model.name != "transformer":
        raise ExportError(
            f"--attention needs the transformer policy; this checkpoint is {config.model.name!r}"
        )
    infer = make_infer(config)
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.asarray(x).dtype), params)
    norm = {k: jnp.asarray(np.asarray(v, np.float32)) for k, v in norm.items()}

    def step(image, left_state, right_state):
        out = infer(params, image, left_state, right_state, norm, return_attention=attention)
        res = (
            out["gaze"].astype(jnp.float32),
            out["action"].astype(jnp.float32),
            out["gripper_logit"].astype(jnp.float32),
        )
        if attention:
            res = res + (rollout_jnp(out["attention"]),)
        return res

    return step


def io_spec(config, attention: bool) -> tuple[list, list]:
    """Input/output records for metadata.json: name, shape (b = symbolic batch), dtype, units."""
    s = int(config.dataset.image_size)
    b = BATCH_DIM
    arm_units = (
        "world frame: [x y z (m), cos a, sin a, cos b, sin b, cos g, sin g "
        "(extrinsic XYZ Euler), gripper angle g (deg, 0 = closed, 60 = open)]"
    )
    inputs = [
        {
            "name": "image",
            "shape": [b, s, s, 3],
            "dtype": "uint8",
            "units": "head_left RGB, 0-255, row 0 = top",
        },
        {"name": "left_state", "shape": [b, 10], "dtype": "float32", "units": arm_units},
        {"name": "right_state", "shape": [b, 10], "dtype": "float32", "units": arm_units},
    ]
    outputs = [
        {
            "name": "gaze",
            "shape": [b, 2],
            "dtype": "float32",
            "units": "normalised image coords [x = column / W, y = row / H] of the image, clipped to [0, 1]",
        },
        {
            "name": "action",
            "shape": [b, ACTION_DIM],
            "dtype": "float32",
            "units": "per arm [dx dy dz (m), dalpha dbeta dgamma (rad, extrinsic XYZ), dg (deg)], "
            "left then right; denormalised; next state minus current state",
        },
        {
            "name": "gripper_logit",
            "shape": [b, GRIPPER_DIM],
            "dtype": "float32",
            "units": "logit of the binary close signal [left, right]; > 0 = close",
        },
    ]
    if attention:
        outputs.append(
            {
                "name": deploy.ATTENTION_OUTPUT,
                "shape": [b, NUM_TOKENS, NUM_TOKENS],
                "dtype": "float32",
                "units": "attention rollout (query rows sum to 1); tokens 0 image, 1-2 gaze, "
                "3-12 left arm, 13-22 right arm",
            }
        )
    return inputs, outputs


# --------------------------------------------------------------------------- serialisers


def _arg_specs(config, batch):
    s = int(config.dataset.image_size)
    return (
        jax.ShapeDtypeStruct((batch, s, s, 3), jnp.uint8),
        jax.ShapeDtypeStruct((batch, 10), jnp.float32),
        jax.ShapeDtypeStruct((batch, 10), jnp.float32),
    )


def serialize_stablehlo(step, config, platforms=("cpu", "cuda")) -> tuple[bytes, dict]:
    (b,) = jax.export.symbolic_shape(BATCH_DIM)
    exp = jax.export.export(jax.jit(step), platforms=tuple(platforms))(*_arg_specs(config, b))
    info = {
        "platforms": list(exp.platforms),
        "jax_version": jax.__version__,
        "calling_convention_version": int(exp.calling_convention_version),
    }
    return bytes(exp.serialize()), info


def serialize_onnx(step, config, attention: bool, opset: int = ONNX_OPSET) -> tuple[bytes, dict]:
    try:
        import jax2onnx  # optional (the export extra): deferred so stablehlo needs no ONNX stack
    except ImportError:
        raise ExportError(
            "--format onnx needs jax2onnx and onnxruntime: pip install -e '.[export]'"
        ) from None
    with quiet_loggers("onnx_ir", "onnx_ir.serde", "jax2onnx"):
        model = jax2onnx.to_onnx(
            step,
            inputs=list(_arg_specs(config, BATCH_DIM)),
            model_name="dail_jax_policy",
            opset=opset,
            input_names=list(deploy.INPUT_NAMES),
            output_names=list(output_names(attention)),
        )

    info = {
        "opset": opset,
        "jax2onnx_version": md.version("jax2onnx"),
        "jax_version": jax.__version__,
    }
    return model.SerializeToString(), info


def run_payload(fmt: str, blob: bytes):
    """A callable (image, left, right) -> tuple of numpy outputs for a serialised payload."""
    if fmt == "stablehlo":
        exp = jax.export.deserialize(bytearray(blob))
        call = jax.jit(exp.call)
        return lambda *a: tuple(np.asarray(x) for x in call(*a))
    import onnxruntime as ort

    sess = ort.InferenceSession(blob, providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    return lambda i, l, r: tuple(sess.run(names, {"image": i, "left_state": l, "right_state": r}))


def random_inputs(config, norm, batch: int, seed: int = 0):
    """Random uint8 images and arm states around the normalisation mean (inputs of the check)."""
    rng = np.random.default_rng(seed)
    s = int(config.dataset.image_size)
    img = rng.integers(0, 256, (batch, s, s, 3), dtype=np.uint8)
    mean = np.asarray(norm["state_mean"], np.float32)
    std = np.maximum(np.asarray(norm["state_std"], np.float32), 1e-3)
    st = (mean + std * rng.standard_normal((batch, mean.shape[0]))).astype(np.float32)
    return img, np.ascontiguousarray(st[:, 2:12]), np.ascontiguousarray(st[:, 12:22])


def make_policy_at_gaze(config, params, norm, attention: bool = False):
    """In-framework second half of ``infer`` at a GIVEN gaze.

    (image, gaze, left, right) -> {"action", "gripper_logit"[, "attention" (L, B, heads, 23, 23)]}.

    Why: the crop is a bilinear sample at ``gaze * image_size``, so d(crop)/d(gaze) is
    image_size x the image gradient (~64 per unit on a noise image). A gaze that differs
    by a few float32 ULPs between runtimes (~5e-7) therefore moves action/logit by up to
    ~1e-4 on random-noise images although every op agrees to ~1e-6. Comparing the
    artifact's action with the reference evaluated at the ARTIFACT's gaze separates the
    runtimes' arithmetic from that conditioning. Built from the pipeline's own pieces
    (foveate, normalize_state, the policy's apply, denormalize_action).
    """
    policy = get_model(config.model.name, config)
    crop_size = int(config.model.crop_size)
    norm = {k: jnp.asarray(np.asarray(v, np.float32)) for k, v in norm.items()}

    @jax.jit
    def at_gaze(image, gaze, left, right):
        img = to_float_image(image)
        state = jnp.concatenate([gaze, left, right], axis=-1).astype(jnp.float32)
        out = policy.apply(
            params["policy"],
            foveate(img, gaze, crop_size),
            normalize_state(state, norm),
            return_attention=attention,
        )
        res = {
            "action": denormalize_action(out["action"], norm),
            "gripper_logit": out["gripper_logit"],
        }
        if attention:
            res["attention"] = out["attention"]
        return res

    return at_gaze


def compare(
    fn_a, fn_b, config, norm, names, batch_sizes=CHECK_BATCH_SIZES, seed: int = 0, at_gaze=None
) -> tuple[dict, dict]:
    """Max |a - b| per output over random inputs at each batch size.

    Returns (end_to_end, conditioned): ``conditioned`` has gaze end to end and action /
    gripper_logit against ``at_gaze`` evaluated at fn_a's gaze (see make_policy_at_gaze).
    """
    err = {n: 0.0 for n in names}
    cond = {"gaze": 0.0, "action": 0.0, "gripper_logit": 0.0}
    for i, bsz in enumerate(batch_sizes):
        args = random_inputs(config, norm, bsz, seed + i)
        outs_a = [np.asarray(x) for x in fn_a(*args)]
        for n, a, b in zip(names, outs_a, fn_b(*args)):
            b = np.asarray(b)
            if a.shape != b.shape:
                raise ExportError(
                    f"output {n}: shape {a.shape} != reference {b.shape} at batch {bsz}"
                )
            err[n] = max(err[n], float(np.max(np.abs(a.astype(np.float64) - b))))
        if at_gaze is not None:
            got = dict(zip(names, outs_a))
            ref_g = at_gaze(args[0], got["gaze"], args[1], args[2])
            for n in ("action", "gripper_logit"):
                cond[n] = max(cond[n], float(np.max(np.abs(got[n] - np.asarray(ref_g[n])))))
    cond["gaze"] = err["gaze"]
    return err, cond


# --------------------------------------------------------------------------- artifact


def _jsonable_config(config) -> dict:
    return (
        json.loads(config.to_json_best_effort())
        if hasattr(config, "to_json_best_effort")
        else dict(config)
    )


def _sim_constants() -> dict:
    return {
        "gripper_open_deg": float(C.GRIPPER_OPEN_DEG),
        "gripper_close_cmd_deg": float(C.GRIPPER_CLOSE_CMD_DEG),
        "control_dt_s": float(C.CONTROL_DT),
        "policy_camera": C.POLICY_CAMERA,
    }


def is_artifact(path: str) -> bool:
    """A directory written by ``export_policy`` (its metadata.json names the artifact format)."""
    try:
        with open(os.path.join(path, deploy.METADATA_FILE)) as f:
            return json.load(f).get("format") == deploy.FORMAT_NAME
    except (OSError, ValueError, AttributeError):
        return False


def check_out(out: str, force: bool = False) -> str:
    """Refuse (io.OutputError, one line) an ``out`` that is not a previous artifact, unless ``force``."""
    return io.check_output(out, own=is_artifact, force=force, tool="experiments.export")


def export_policy(
    config,
    params,
    norm,
    out: str,
    fmt: str = "stablehlo",
    *,
    attention: bool = False,
    source: dict | None = None,
    tolerance: float = 1e-4,
    force: bool = False,
    platforms=("cpu", "cuda"),
    progress=None,
) -> dict:
    """Serialise, check against ``infer``, and write ``out/{model.*, metadata.json}``. Returns metadata.

    ``progress(stage)`` (optional) is called before each of: serialize, check, write.
    """
    progress = progress or (lambda stage: None)
    if fmt not in deploy.FORMATS:
        raise ExportError(f"unknown format {fmt!r}; valid: {', '.join(deploy.FORMATS)}")
    check_out(out, force)
    norm = {k: np.asarray(v, np.float32) for k, v in norm.items()}
    missing = {"state_mean", "state_std", "action_mean", "action_std"} - set(norm)
    if missing:
        raise ExportError(f"normalisation statistics lack {', '.join(sorted(missing))}")
    step = make_step(config, params, norm, attention)
    names = output_names(attention)
    progress("serialize")
    if fmt == "stablehlo":
        blob, info = serialize_stablehlo(step, config, platforms)
    else:
        blob, info = serialize_onnx(step, config, attention)
    progress("check")
    ref = jax.jit(step)
    err, cond = compare(
        run_payload(fmt, blob),
        lambda *a: tuple(np.asarray(x) for x in ref(*a)),
        config,
        norm,
        names,
        at_gaze=make_policy_at_gaze(config, params, norm),
    )
    checked = {**cond, **{k: v for k, v in err.items() if k not in cond}}
    worst = max(checked.values())
    if not np.isfinite(worst) or worst > tolerance:
        raise ExportError(
            f"{fmt} payload differs from the in-framework infer by {worst:.3g} "
            f"(> tolerance {tolerance:g}) in {max(checked, key=checked.get)}; nothing written"
        )

    progress("write")
    inputs, outputs = io_spec(config, attention)
    fname = deploy.PAYLOAD_FILES[fmt]
    check_out(out, force)  # again: the path may have changed during the compile
    with io.AtomicDir(out) as art:
        tmp = art.tmp
        with open(os.path.join(tmp, fname), "wb") as f:
            f.write(blob)
        meta = {
            "format": deploy.FORMAT_NAME,
            "format_version": deploy.format_version_string(),
            "dail_jax_version": dail_jax.__version__,
            "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(
                timespec="seconds"
            ),
            "task": task_name(config),
            "model": str(config.model.name),
            "payload": {
                "format": fmt,
                "file": fname,
                "sha256": deploy.sha256_file(os.path.join(tmp, fname)),
                "bytes": len(blob),
                "params": "baked into the graph as constants",
                "symbolic_batch": BATCH_DIM,
                **info,
            },
            "inputs": inputs,
            "outputs": outputs,
            "constants": _sim_constants(),
            "norm": {k: [float(x) for x in v] for k, v in norm.items()},
            "config": _jsonable_config(config),
            "source": source or {},
            "check": {
                "reference": "dail_jax.models.pipeline.make_infer (jit, float32)",
                "batch_sizes": list(CHECK_BATCH_SIZES),
                "inputs": "uniform uint8 noise images, states ~ N(state_mean, state_std)",
                "max_abs_err": err,
                "max_abs_err_at_artifact_gaze": cond,
                "tolerance": tolerance,
                "tolerance_applies_to": "max_abs_err_at_artifact_gaze (+ attention_rollout end to end)",
                "runtime": "onnxruntime CPU"
                if fmt == "onnx"
                else f"jax.export.deserialize ({jax.default_backend()})",
            },
        }
        with open(os.path.join(tmp, deploy.METADATA_FILE), "wb") as f:
            f.write(
                deploy.seal_metadata(meta)
            )  # its own sha256 inside: every byte is checked on load
    return meta


def load_checkpoint(checkpoint: str, which: str = "best"):
    """(config, params, norm, source) from a training run directory (dail_jax.training.loop's orbax layout)."""
    if not os.path.isdir(checkpoint):
        raise ExportError(
            f"checkpoint run directory {checkpoint!r} not found; pass the --workdir of a "
            f"training run (it holds checkpoints/best and checkpoints/latest)"
        )
    try:
        state, meta = restore_checkpoint(checkpoint, which=which)
    except FileNotFoundError as e:
        raise ExportError(str(e).splitlines()[0] + " (try --which latest)") from None
    except CheckpointError:  # one line naming the step and what to do
        raise
    except (
        Exception
    ) as e:  # a corrupt or incomplete orbax directory: the storage library's own error
        raise ExportError(
            f"cannot restore the {which} checkpoint of {checkpoint}: {type(e).__name__}: "
            f"{(str(e).splitlines() or [''])[0][:200]} (delete that step or try --which "
            f"{'latest' if which == 'best' else 'best'})"
        ) from None
    cfg = config_from_meta(meta)
    norm = state.get("norm") or {k: np.asarray(v, np.float32) for k, v in meta["norm"].items()}
    source = {
        "checkpoint": os.path.abspath(checkpoint),
        "which": which,
        "step": meta.get("step"),
        "epoch": meta.get("epoch"),
        "dataset": meta.get("dataset"),
        "val": meta.get("val"),
    }
    return cfg, state["params"], norm, source


def export_checkpoint(
    checkpoint: str, out: str, fmt: str = "stablehlo", *, which: str = "best", **kw
) -> dict:
    check_out(out, kw.get("force", False))  # before the restore
    cfg, params, norm, source = load_checkpoint(checkpoint, which)
    return export_policy(cfg, params, norm, out, fmt, source=source, **kw)


__all__ = [
    "ExportError",
    "export_policy",
    "is_artifact",
    "check_out",
    "export_checkpoint",
    "load_checkpoint",
    "make_step",
    "rollout_jnp",
    "io_spec",
    "compare",
    "make_policy_at_gaze",
    "random_inputs",
    "run_payload",
    "output_names",
]
