"""Training: the gaze MDN and the policy, one jitted data-parallel step, orbax checkpoints.

Pieces (each small, each usable alone):

  make_optimizer(cfg)                 RAdam (paper), optional warm-up and clipping
  init_state(cfg, data, tx)           the train state: a plain dict (big_vision style)
  make_loss_fn(cfg)                   per-sample losses; train and eval share it
  make_train_step(cfg, tx)            state, batch -> state, metrics   (jit, donated state)
  make_eval_step(cfg)                 params, norm, batch, mask -> metric sums
  Checkpoints(workdir)                orbax: "latest" (resume) and "best" (by val loss)
  run(cfg, workdir)                   the loop: resume, train, validate, checkpoint, log

Train state = {"params": {"gaze", "policy"}, "opt_state", "step", "rng", "norm"}.
The two networks are trained together in one step on disjoint parameters: the
gaze MDN on the whole image + gripper angles against the recorded gaze, the
policy on the crop around the *recorded* gaze (paper); at test time
``models.pipeline.make_infer`` crops around the predicted gaze.

Data parallelism: a 1-D ``Mesh`` over all devices, the batch sharded along it
(``NamedSharding(mesh, P("data"))``) and the state replicated; XLA inserts the
gradient all-reduce. Multi-host: set ``train.distributed=True`` (calls
``jax.distributed.initialize()``); each process reads only its slice of every
global batch and ``jax.make_array_from_process_local_data`` assembles it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time
import weakref
from typing import Iterator

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import orbax.checkpoint as ocp
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from tensorboardX.event_file_writer import EventsWriter
from tensorboardX.proto.event_pb2 import Event, SessionLog
from tensorboardX.summary import scalar as scalar_summary

from dail_jax import io
from dail_jax.training import losses
from dail_jax.training.config import PARTS, upgrade_config
from dail_jax.data.loader import prefetch
from dail_jax.runtime import quiet_loggers
from dail_jax.models import get_model
from dail_jax.models.foveation import foveate
from dail_jax.models.pipeline import gaze_inputs, normalize_action, normalize_state, to_float_image
from dail_jax.training.data import TRAIN_KEYS, TrainData, epoch_order, open_train_data
from flax import traverse_util
from tqdm import tqdm


def trained_parts(cfg) -> tuple:
    """The networks (``params`` keys) ``train.parts`` trains."""
    parts = str(cfg.train.get("parts", "all"))
    if parts not in PARTS:
        raise TrainConfigError(f"train.parts must be one of {', '.join(PARTS)}, got {parts!r}")
    return PARTS[parts]


class TrainConfigError(ValueError):
    """A config value, dataset or workdir that training cannot run or resume with; one line that
    says what to change (the CLI prints it as is)."""


class TrainingDiverged(RuntimeError):
    """A non-finite loss or gradient; the message says where the last good checkpoint is."""


class CheckpointError(ValueError):
    """A checkpoint step that cannot be read (incomplete or corrupt); the message names the step
    and its directory and says what to do."""


def damaged_checkpoint(
    step: int, directory: str, error: BaseException, fix: str
) -> CheckpointError:
    cause = (str(error).strip().splitlines() or [""])[0][:120]
    return CheckpointError(
        f"checkpoint step {step} in {directory} is incomplete or corrupt: {fix} "
        f"({type(error).__name__}: {cause})"
    )


class TrainingInterrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped ``run`` after the current step and a checkpoint of it; the
    message is the one line for the user (the CLI prints it and exits 130)."""

    def __init__(self, step: int, checkpoint: int | None, signum: int):
        self.step, self.checkpoint, self.signum = step, checkpoint, signum
        super().__init__(
            f"interrupted at step {step}; latest checkpoint "
            f"{'none' if checkpoint is None else checkpoint}; rerun the same command to resume"
        )


def log(msg: str) -> None:
    if jax.process_index() == 0:
        print(f"[dail_jax.training.loop] {msg}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- optimiser


def lr_schedule(ocfg, total_steps: int):
    """Linear warm-up (optional) then constant (paper) or cosine decay to 0 at ``total_steps``."""
    warm = int(ocfg.warmup_steps)
    if ocfg.schedule == "constant":
        main = optax.constant_schedule(ocfg.lr)
    elif ocfg.schedule == "cosine":
        main = optax.cosine_decay_schedule(ocfg.lr, max(int(total_steps) - warm, 1))
    else:
        raise TrainConfigError(
            f"optim.schedule {ocfg.schedule!r} is not supported; use constant or cosine"
        )
    if warm > 0:
        return optax.join_schedules([optax.linear_schedule(0.0, ocfg.lr, warm), main], [warm])
    return main


def make_optimizer(cfg, total_steps: int) -> optax.GradientTransformation:
    o = cfg.optim
    if o.name != "radam":
        raise TrainConfigError(f"optim.name {o.name!r} is not supported; use 'radam' (the paper's)")
    tx = optax.radam(lr_schedule(o, total_steps), b1=o.b1, b2=o.b2, eps=o.eps)
    if o.grad_clip > 0:
        tx = optax.chain(optax.clip_by_global_norm(o.grad_clip), tx)
    trained = trained_parts(cfg)
    if trained == PARTS["all"]:
        return tx

    def labels(params):  # the frozen network's updates are zero and it keeps no moments
        return {
            k: jax.tree.map(lambda _: "train" if k in trained else "frozen", v)
            for k, v in params.items()
        }

    return optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, labels)


# ----------------------------------------------------------------------------- state


def init_state(cfg, data: TrainData, tx) -> dict:
    """Fresh train state (host numpy arrays); a pure function of cfg.seed and the data's stats."""
    key = jax.random.PRNGKey(int(cfg.seed))
    k_gaze, k_policy, k_train = jax.random.split(key, 3)
    params = {
        "gaze": get_model("gaze_mdn", cfg).init(k_gaze),
        "policy": get_model(cfg.model.name, cfg).init(k_policy),
    }
    opt_state = jax.tree.map(np.asarray, tx.init(params))
    return {
        "params": params,
        "opt_state": opt_state,
        "step": np.zeros((), np.int32),
        "rng": np.asarray(k_train),
        "norm": {k: np.asarray(v, np.float32) for k, v in data.norm.items()},
    }


def _load_source(key: str, path: str, which: str):
    """(state, meta) of the run directory or pretrained checkpoint a ``train.<key>`` names."""
    try:
        return (
            load_pretrained(path) if is_pretrained(path) else restore_checkpoint(path, which=which)
        )
    except FileNotFoundError as e:
        raise TrainConfigError(
            f"train.{key}={path}: {e}; give a training --workdir or a pretrained directory"
        ) from None


def _check_shapes(key: str, path: str, want: dict, got: dict) -> None:
    want, got = traverse_util.flatten_dict(want), traverse_util.flatten_dict(got)
    for k in sorted(set(want) | set(got)):
        a, b = want.get(k), got.get(k)
        if a is None or b is None or np.shape(a) != np.shape(b):
            raise TrainConfigError(
                f"train.{key}={path}: its params differ from this config's at "
                f"{'/'.join(k)} ({None if b is None else np.shape(b)} there, "
                f"{None if a is None else np.shape(a)} here); use the model config "
                f"it was trained with"
            )


def warm_start(state: dict, data: TrainData, path: str, which: str = "latest"):
    """``state`` with the params and normalisation statistics of the run directory or pretrained
    checkpoint at ``path`` (``train.init_from``), and ``data`` with those statistics (a fine-tuned
    network keeps the input scaling it learned with); the optimiser state stays fresh. The
    params must have the shapes of this config's models (TrainConfigError, one line)."""

    src, _ = _load_source("init_from", path, which)
    _check_shapes("init_from", path, state["params"], src["params"])
    norm = {k: np.asarray(v, np.float32) for k, v in src["norm"].items()}
    params = jax.tree.map(lambda x: np.asarray(x, np.float32), src["params"])
    log(f"initialised from {path} (step {int(np.asarray(src['step']))}): params and norm")
    return dict(state, params=params, norm=norm), dataclasses.replace(data, norm=norm)


def frozen_gaze(state: dict, data: TrainData, path: str, which: str = "latest") -> dict:
    """``state`` with the gaze network of the run or pretrained checkpoint at ``path``
    (``train.gaze_from``, for ``train.parts=policy``). It must have trained its gaze network
    (parts all or gaze) on the same demonstrations (dataset hash), since the network reads the
    gripper angles scaled by those demonstrations' statistics; TrainConfigError otherwise."""

    src, meta = _load_source("gaze_from", path, which)
    src_parts = str(meta.get("config", {}).get("train", {}).get("parts", "all"))
    if "gaze" not in PARTS.get(src_parts, ()):
        raise TrainConfigError(
            f"train.gaze_from={path}: that run did not train its gaze network "
            f"(train.parts={src_parts}); give a run with train.parts=gaze or all"
        )
    src_hash = (meta.get("dataset") or {}).get("hash")
    if src_hash != data.hash:
        raise TrainConfigError(
            f"train.gaze_from={path}: its gaze network was trained on other demonstrations "
            f"(dataset hash {str(src_hash)[:12]}, this run's {data.hash[:12]}); train it with "
            f"this run's --config.dataset.path"
        )
    _check_shapes("gaze_from", path, state["params"]["gaze"], src["params"]["gaze"])
    gaze = jax.tree.map(lambda x: np.asarray(x, np.float32), src["params"]["gaze"])
    log(f"gaze network from {path} (step {int(np.asarray(src['step']))}), frozen")
    return dict(state, params=dict(state["params"], gaze=gaze))


# ----------------------------------------------------------------------------- steps


def make_loss_fn(cfg):
    """losses(params, batch, norm, train, rng) -> dict of per-sample (B,) arrays."""
    gaze_model = get_model("gaze_mdn", cfg)
    policy = get_model(cfg.model.name, cfg)
    crop_size = int(cfg.model.crop_size)
    lc = cfg.loss
    weights = {
        "l2": float(lc.l2),
        "l1": float(lc.l1),
        "angular": float(lc.angular),
        "gripper": float(lc.gripper),
    }
    w_gaze, w_policy = float(lc.gaze), float(lc.policy)
    aug = float(cfg.train.get("gaze_aug_px", 0.0)) / float(cfg.dataset.image_size)

    trained = trained_parts(cfg)

    def loss_fn(params, batch, norm, train: bool, rng=None):
        state_n = normalize_state(batch["state"], norm)
        out, total = {}, 0.0
        if "gaze" in trained:
            img = to_float_image(batch["image"])
            mdn = gaze_model.apply(params["gaze"], img, gaze_inputs(state_n))
            nll = losses.mdn_nll(mdn["mu"], mdn["sigma"], mdn["rho"], mdn["log_p"], batch["gaze"])
            out["gaze_nll"], total = nll, w_gaze * nll
        if "policy" in trained:
            # Policy input: the crop around the *recorded* gaze (paper), sampled from the uint8
            # image; with train.gaze_aug_px the policy sees it displaced (crop and state alike),
            # as by an imprecise gaze predictor, and learns to find the object in the crop.
            gaze = batch["gaze"]
            if train and aug > 0:
                rng, k_aug = jax.random.split(rng)
                gaze = jnp.clip(gaze + aug * jax.random.normal(k_aug, gaze.shape), 0.0, 1.0)
                state_n = normalize_state(batch["state"].at[:, :2].set(gaze), norm)
            crop = foveate(batch["image"], gaze, crop_size) / 255.0
            res = policy.apply(params["policy"], crop, state_n, train=train, rng=rng)
            pl = losses.policy_loss(
                res["action"],
                normalize_action(batch["action"], norm),
                res["gripper_logit"],
                batch["gripper_close"],
                weights,
            )
            out.update({k: pl[k] for k in ("l2", "l1", "angular", "bce")}, policy=pl["total"])
            total = total + w_policy * pl["total"]
        return {"loss": total, **out}

    return loss_fn


def gather_rows(arrays: dict, rows):
    """A batch from device-resident training data (inside the jitted step)."""
    return {k: jnp.take(arrays[k], rows, axis=0) for k in TRAIN_KEYS}


def make_train_step(cfg, tx, total_steps: int, on_device: bool = False):
    """``train_step(state, batch)``, or with ``on_device`` ``train_step(state, arrays, rows)``
    gathering the batch from device-resident data. With ``train.grad_accum_steps = K`` the
    batch holds K micro-batches (row r in micro-batch r % K, so each micro-batch stays spread
    over the data-parallel devices); their gradients are averaged in a ``lax.scan`` and the
    optimiser steps once."""
    loss_fn = make_loss_fn(cfg)
    sched = lr_schedule(cfg.optim, total_steps)
    accum = int(cfg.train.get("grad_accum_steps", 1))

    def grads_of(params, norm, batch, rng):
        def objective(p):
            per = loss_fn(p, batch, norm, True, rng)
            return per["loss"].mean(), per

        (_, per), grads = jax.value_and_grad(objective, has_aux=True)(params)
        return grads, {k: v.mean() for k, v in per.items()}

    def train_step(state, batch):
        rng, sub = jax.random.split(state["rng"])
        if accum == 1:
            grads, metrics = grads_of(state["params"], state["norm"], batch, sub)
        else:
            micro = jax.tree.map(
                lambda x: jnp.swapaxes(x.reshape((-1, accum) + x.shape[1:]), 0, 1), batch
            )

            def body(total, xs):
                g, m = grads_of(state["params"], state["norm"], *xs)
                return jax.tree.map(jnp.add, total, g), m

            zero = jax.tree.map(jnp.zeros_like, state["params"])
            total, ms = jax.lax.scan(body, zero, (micro, jax.random.split(sub, accum)))
            grads = jax.tree.map(lambda g: g / accum, total)
            metrics = jax.tree.map(jnp.mean, ms)
        updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        metrics["grad_norm"] = optax.tree.norm(grads)
        metrics["lr"] = sched(state["step"])
        new = dict(state, params=params, opt_state=opt_state, step=state["step"] + 1, rng=rng)
        return new, metrics

    if on_device:
        return lambda state, arrays, rows: train_step(state, gather_rows(arrays, rows))
    return train_step


def make_eval_step(cfg, on_device: bool = False):
    """``eval_step(params, norm, batch, mask)``; with ``on_device`` ``(params, norm, arrays, rows, mask)``."""
    loss_fn = make_loss_fn(cfg)

    def eval_step(params, norm, batch, mask):
        per = loss_fn(params, batch, norm, False)
        sums = {k: jnp.sum(v * mask) for k, v in per.items()}
        sums["count"] = jnp.sum(mask)
        return sums

    if on_device:
        return lambda params, norm, arrays, rows, mask: eval_step(
            params, norm, gather_rows(arrays, rows), mask
        )
    return eval_step


# ----------------------------------------------------------------------------- devices


@dataclasses.dataclass(frozen=True)
class Parallel:
    """The mesh and shardings of a data-parallel run."""

    mesh: Mesh
    replicated: NamedSharding
    batch: NamedSharding

    @classmethod
    def over(cls, devices=None) -> "Parallel":
        devices = list(devices) if devices is not None else jax.devices()
        mesh = Mesh(np.asarray(devices), ("data",))
        return cls(mesh, NamedSharding(mesh, P()), NamedSharding(mesh, P("data")))

    @property
    def num_devices(self) -> int:
        return self.mesh.devices.size

    @property
    def num_local_devices(self) -> int:
        return sum(d.process_index == jax.process_index() for d in self.mesh.devices.flat)

    def put_replicated(self, tree):
        """Host arrays (identical on every process) -> global replicated arrays."""
        return jax.tree.map(
            lambda x: jax.make_array_from_callback(
                np.shape(x), self.replicated, lambda idx, x=np.asarray(x): x[idx]
            ),
            tree,
        )

    def put_batch(self, local_batch):
        """This process's rows of a global batch -> one global array sharded along the batch."""
        return jax.tree.map(
            lambda x: jax.make_array_from_process_local_data(self.batch, x), local_batch
        )


_STEP_CACHE: dict = {}
# train.xla_fast_compile: skip XLA's backend optimisation passes (CPU smoke runs and tests).
FAST_COMPILE_OPTIONS = {
    "xla_backend_optimization_level": 0,
    "xla_llvm_disable_expensive_passes": True,
}


def compile_steps(cfg, tx, par: Parallel, total_steps: int, on_device: bool = False):
    """The jitted train and eval steps. Memoised per (model/gaze/loss/optim config, the networks
    trained, gaze augmentation, image size, total steps, gradient accumulation, data placement,
    devices) so repeated runs in one process (sweeps, resume, tests) don't retrace."""
    c = _config_json(cfg)
    fast = bool(cfg.train.xla_fast_compile)
    key = (
        json.dumps({k: c[k] for k in ("model", "gaze", "loss", "optim")}, sort_keys=True),
        int(total_steps),
        tuple(d.id for d in par.mesh.devices.flat),
        fast,
        int(cfg.train.get("grad_accum_steps", 1)),
        bool(on_device),
        trained_parts(cfg),
        float(cfg.train.get("gaze_aug_px", 0.0)),
        int(cfg.dataset.image_size),
    )
    if key in _STEP_CACHE:
        return _STEP_CACHE[key]
    opts = FAST_COMPILE_OPTIONS if fast else None
    data_in = (
        (par.replicated, par.batch) if on_device else (par.batch,)
    )  # (arrays, rows) or (batch,)
    train_step = jax.jit(
        make_train_step(cfg, tx, total_steps, on_device),
        in_shardings=(par.replicated,) + data_in,
        out_shardings=(par.replicated, par.replicated),
        donate_argnums=(0,),
        compiler_options=opts,
    )
    eval_step = jax.jit(
        make_eval_step(cfg, on_device),
        in_shardings=(par.replicated, par.replicated) + data_in + (par.batch,),
        out_shardings=par.replicated,
        compiler_options=opts,
    )
    _STEP_CACHE[key] = (train_step, eval_step)
    return train_step, eval_step


# ----------------------------------------------------------------------------- checkpoints


def _config_json(cfg) -> dict:
    return json.loads(cfg.to_json_best_effort())


class Checkpoints:
    """Two orbax managers under ``workdir/checkpoints``.

    ``latest``: every ``train.checkpoint_every`` steps and at each validation
    (``train.val_every``; keeps ``train.keep_latest``) -> automatic resume. ``best``: at each
    validation with its loss (or at each learning-curve point with ``best_by=success``), keeps
    the single best. Each checkpoint holds
    ``state`` (params, opt_state, step, rng, norm) and ``meta`` (JSON: config,
    dataset name and hash, norm stats, epoch, val metrics). Saving is
    synchronous and orbax commits by atomic rename, so a killed run leaves
    only complete checkpoints.
    """

    def __init__(self, workdir: str, keep_latest: int = 2, best_by: str = "val_loss"):
        root = os.path.join(os.path.abspath(workdir), "checkpoints")
        common = dict(enable_async_checkpointing=False, create=True)
        self.best_by = best_by
        self.latest = ocp.CheckpointManager(
            os.path.join(root, "latest"),
            item_names=("state", "meta"),
            options=ocp.CheckpointManagerOptions(max_to_keep=keep_latest, **common),
        )
        self.best = ocp.CheckpointManager(
            os.path.join(root, "best"),
            item_names=("state", "meta"),
            options=ocp.CheckpointManagerOptions(
                max_to_keep=1,
                best_fn=lambda m: m[best_by],
                best_mode="max" if best_by == "success" else "min",
                **common,
            ),
        )

    @staticmethod
    def _args(state, meta):
        return ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta))

    def save_latest(self, step: int, state, meta) -> None:
        if step not in self.latest.all_steps():
            self.latest.save(step, args=self._args(state, meta))

    def save_best(self, step: int, state, meta, score: float) -> None:
        """``score``: the validation loss, or the mean closed-loop success (``best_by``)."""
        self.best.save(step, args=self._args(state, meta), metrics={self.best_by: float(score)})

    @staticmethod
    def restore(manager, step, like):
        """Restore ``step`` into arrays shaped and sharded like the pytree ``like``."""
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        got = manager.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
            ),
        )
        return got["state"], got["meta"]

    def close(self) -> None:
        self.latest.close()
        self.best.close()


def restore_checkpoint(path: str, cfg=None, which: str = "best"):
    """Load (state, meta) from a run directory for evaluation/export; the config comes from meta.

    Returns host numpy arrays. ``which`` = "best" or "latest". No checkpoint: FileNotFoundError;
    one that cannot be read: ``CheckpointError`` (one line: the step, its directory, what to do).
    """
    root = os.path.join(os.path.abspath(path), "checkpoints", which)
    with quiet_loggers("absl"):  # orbax's read-only notice on every restore
        mgr = ocp.CheckpointManager(
            root, item_names=("state", "meta"), options=ocp.CheckpointManagerOptions(read_only=True)
        )
    step = mgr.best_step() if which == "best" else mgr.latest_step()
    if step is None:
        raise FileNotFoundError(f"no {which} checkpoint under {path}/checkpoints/{which}")
    try:
        got = mgr.restore(
            step,
            args=ocp.args.Composite(state=ocp.args.StandardRestore(), meta=ocp.args.JsonRestore()),
        )
    except Exception as e:  # the storage library's errors for missing, truncated or garbled files
        raise damaged_checkpoint(
            step, root, e, f"delete it or pass --which {'latest' if which == 'best' else 'best'}"
        ) from e
    finally:
        mgr.close()
    return jax.tree.map(np.asarray, got["state"]), got["meta"]


PRETRAINED_PARAMS = "params.npz"
PRETRAINED_META = "pretrained.json"


def is_pretrained(path: str) -> bool:
    """A directory written by ``save_pretrained`` (params + meta, no optimiser state)."""
    return os.path.isfile(os.path.join(path, PRETRAINED_PARAMS)) and os.path.isfile(
        os.path.join(path, PRETRAINED_META)
    )


def save_pretrained(
    run_dir: str, out_dir: str, which: str = "best", extra: dict | None = None
) -> dict:
    """A small, self-contained copy of a run's checkpoint for shipping: the params and the
    normalisation statistics in one ``params.npz`` (params float16, read back as float32;
    ``/``-joined key paths) and the
    checkpoint's meta (config, dataset name and hash, step) plus ``extra`` in ``pretrained.json``.
    No optimiser state, so it is a third of the checkpoint; it cannot be resumed, only evaluated,
    exported or fine-tuned from. Written to a temporary directory and renamed."""

    if os.path.isdir(out_dir) and not is_pretrained(out_dir):
        raise FileExistsError(
            f"{out_dir} exists and is not a pretrained checkpoint; choose another --out"
        )
    state, meta = restore_checkpoint(run_dir, which=which)
    # params in float16 (half the bytes; git keeps files under 2 MB), the statistics in float32
    flat = {
        "params/" + "/".join(k): np.asarray(v, np.float16)
        for k, v in traverse_util.flatten_dict(state["params"]).items()
    }
    flat.update({f"norm/{k}": np.asarray(v, np.float32) for k, v in state["norm"].items()})
    doc = dict(
        meta,
        step=int(np.asarray(state["step"])),
        source_run=os.path.abspath(run_dir),
        which=which,
        **(extra or {}),
    )
    os.makedirs(os.path.dirname(os.path.abspath(out_dir)), exist_ok=True)
    with io.AtomicDir(out_dir) as tmp:  # the old copy is replaced only once the new one is complete
        np.savez(tmp.path(PRETRAINED_PARAMS), **flat)
        with open(tmp.path(PRETRAINED_META), "w") as f:
            json.dump(doc, f, indent=1, sort_keys=True)
    return doc


def load_pretrained(path: str):
    """(state, meta) of a ``save_pretrained`` directory, as ``restore_checkpoint`` returns them
    (``state`` holds params, norm and step only)."""

    with np.load(os.path.join(path, PRETRAINED_PARAMS)) as z:
        flat = {k: np.asarray(z[k]) for k in z.files}
    with open(os.path.join(path, PRETRAINED_META)) as f:
        meta = json.load(f)
    params = traverse_util.unflatten_dict(
        {
            tuple(k.split("/")[1:]): v.astype(np.float32)
            for k, v in flat.items()
            if k.startswith("params/")
        }
    )
    norm = {k.split("/", 1)[1]: v for k, v in flat.items() if k.startswith("norm/")}
    return {"params": params, "norm": norm, "step": np.asarray(meta["step"], np.int32)}, meta


def config_from_meta(meta) -> ml_collections.ConfigDict:
    """The run's config as saved in a checkpoint (lists turned back into tuples; an older layout
    upgraded by ``config.upgrade_config``)."""

    def fix(d):
        return {
            k: fix(v) if isinstance(v, dict) else tuple(v) if isinstance(v, list) else v
            for k, v in d.items()
        }

    return ml_collections.ConfigDict(fix(upgrade_config(meta["config"])))


# ----------------------------------------------------------------------------- loop helpers


def _train_rows(
    data: TrainData, seed: int, start_step: int, spe: int, global_bs: int, local_bs: int, proc: int
) -> Iterator[np.ndarray]:
    """This process's training rows of every step from ``start_step`` on: epoch e's order is
    epoch_order(seed, e)."""
    step = start_step
    while True:
        epoch, b = divmod(step, spe)
        order = epoch_order(seed, epoch, data.train.num_steps)
        for i in range(b, spe):
            yield order[i * global_bs : (i + 1) * global_bs][
                proc * local_bs : (proc + 1) * local_bs
            ].astype(np.int32)
        step = (epoch + 1) * spe


def _train_batches(data: TrainData, *args) -> Iterator[dict]:
    """Host batches of ``_train_rows`` (the per-step loader)."""
    for rows in _train_rows(data, *args):
        yield data.train.gather(rows)


DATA_ON_DEVICE = ("auto", "yes", "no")


def data_on_device(cfg, data: TrainData, par: "Parallel") -> bool:
    """Whether ``train.data_on_device`` puts the training data in device memory: ``yes``,
    ``no``, or ``auto`` = on one process with an accelerator whose memory holds the train and
    validation splits in at most half of it."""
    mode = str(cfg.train.get("data_on_device", "auto")).lower()
    if mode not in DATA_ON_DEVICE:
        raise TrainConfigError(
            f"train.data_on_device must be one of {', '.join(DATA_ON_DEVICE)}, got {mode!r}"
        )
    if mode == "no":
        return False
    if jax.process_count() > 1:  # each process reads only its rows; the arrays would be global
        if mode == "yes":
            raise TrainConfigError(
                "train.data_on_device=yes is single-process only; use auto or no with train.distributed"
            )
        return False
    if mode == "yes":
        return True
    dev = par.mesh.devices.flat[0]
    if dev.platform == "cpu":
        return False
    limit = (dev.memory_stats() or {}).get("bytes_limit")
    need = data.train.nbytes(data.image_size) + data.val.nbytes(data.image_size)
    return limit is not None and need <= 0.5 * float(limit)


# The training data last put in device memory, kept for the next run on the same TrainData
# object in this process: the reproduce pipeline trains a gaze network and then each model's
# policy on one dataset, which then is read from disk and copied to the device once, not per run
# (at the paper's scale 9.6 GiB, ~25 s a copy on an H100). One entry; it goes with its TrainData.
_ON_DEVICE: dict = {}


def device_data(data: TrainData, par: "Parallel") -> tuple:
    """(train arrays, val arrays or None) of ``data`` in device memory, reused while ``data`` is
    the object last placed on these devices."""
    devices = tuple(d.id for d in par.mesh.devices.flat)
    ref = _ON_DEVICE.get("ref")
    if ref is not None and ref() is data and _ON_DEVICE["devices"] == devices:
        return _ON_DEVICE["arrays"]
    _ON_DEVICE.clear()  # the previous copy is freed before the next is made
    t0 = time.perf_counter()
    train_arrays = par.put_replicated(data.train.arrays())
    val_arrays = par.put_replicated(data.val.arrays()) if data.val.num_steps > 0 else None
    jax.block_until_ready(train_arrays)
    gib = (data.train.nbytes(data.image_size) + data.val.nbytes(data.image_size)) / 2**30
    log(f"training data in device memory: {gib:.2f} GiB in {time.perf_counter() - t0:.1f} s")
    _ON_DEVICE.update(
        ref=weakref.ref(data, _forget_device_data),
        devices=devices,
        arrays=(train_arrays, val_arrays),
    )
    return train_arrays, val_arrays


def _forget_device_data(ref) -> None:
    """``data``'s weakref callback: its end frees its device copy (unless another replaced it)."""
    if _ON_DEVICE.get("ref") is ref:
        _ON_DEVICE.clear()


def evaluate(
    eval_step, params, norm, data: TrainData, par: Parallel, per_device: int, arrays=None
) -> dict:
    """Mean of every metric over the whole validation split (last batch padded and masked);
    ``arrays``: the split in device memory (``eval_step`` then gathers the rows itself)."""
    gbs = per_device * par.num_devices
    lbs = per_device * par.num_local_devices
    proc = jax.process_index()
    n = data.val.num_steps
    sums = None
    for start in range(0, n, gbs):
        rows = np.arange(start, start + gbs)
        mask = (rows < n).astype(np.float32)
        rows = np.minimum(rows, n - 1)
        sl = slice(proc * lbs, (proc + 1) * lbs)
        if arrays is not None:
            out = eval_step(
                params,
                norm,
                arrays,
                par.put_batch(rows[sl].astype(np.int32)),
                par.put_batch(mask[sl]),
            )
        else:
            out = eval_step(
                params, norm, par.put_batch(data.val.gather(rows[sl])), par.put_batch(mask[sl])
            )
        sums = out if sums is None else jax.tree.map(jnp.add, sums, out)
    sums = jax.device_get(sums)
    count = float(sums.pop("count"))
    return {k: float(v) / count for k, v in sums.items()}


class _Metrics:
    """Device metrics of recent steps; pulled to the host (one sync) only when needed."""

    def __init__(self):
        self.pending: list[tuple[int, dict]] = []

    def add(self, step: int, m: dict) -> None:
        self.pending.append((step, m))

    def flush(self, last_good: int | None, ckpt_dir: str) -> list[tuple[int, dict]]:
        got = [(s, jax.device_get(m)) for s, m in self.pending]
        self.pending = []
        for s, m in got:
            bad = [k for k in ("loss", "grad_norm") if not math.isfinite(float(m[k]))]
            if bad:
                where = (
                    f"last good checkpoint: step {last_good} in {ckpt_dir}"
                    if last_good is not None
                    else "no checkpoint was saved yet"
                )
                raise TrainingDiverged(
                    f"{bad[0]} became {float(m[bad[0]])} at step {s}; {where}; try a lower "
                    f"--config.optim.lr or --config.optim.grad_clip, and check the data for NaN/inf"
                )
        return got


# Fields a resumed run may change: how long and how it is run, logged and checked, not what it
# learns (the model, data, optimiser, schedule, losses and seed must stay as they were).
RESUME_MAY_CHANGE = (
    "train.max_steps",
    "train.num_epochs",
    "train.max_seconds",
    "train.progress",
    "train.log_every",
    "train.checkpoint_every",
    "train.val_every",
    "train.keep_latest",
    "train.eval_every",
    "train.eval_episodes",
    "train.eval_steps",
    "train.eval_seed",
    "train.eval_gaze",
    "train.eval_batch_size_per_device",
    "train.data_on_device",
    "train.xla_fast_compile",
    "train.distributed",
    "train.allow_config_change",
    "train.init_from",
    "train.init_which",
    "train.gaze_from",
    "train.gaze_which",
    "dataset.path",
)


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


# Fields younger than some checkpoints, with the value those checkpoints ran with: a saved
# config without the field is read as having it (so their resumes compare like for like).
FIELDS_ADDED = {
    "model.baseline_dropout": 0.0,
    "model.baseline_gap_dropout": 0.0,
    "dataset.label": "command",
    "task.ls_iterations": 0,
}


def config_changes(saved: dict, now: dict) -> list[str]:
    """``key (saved -> now)`` for every config value a resume would change, RESUME_MAY_CHANGE aside
    (``saved`` in an older layout is upgraded first: ``config.upgrade_config``)."""
    b = _flat(now)
    a = {**{k: v for k, v in FIELDS_ADDED.items() if k in b}, **_flat(upgrade_config(saved))}
    keys = sorted(k for k in set(a) | set(b) if k not in RESUME_MAY_CHANGE and a.get(k) != b.get(k))
    return [f"{k} ({a.get(k)!r} -> {b.get(k)!r})" for k in keys]


def _check_resume(meta: dict, data: TrainData, cfg) -> list[str]:
    """Refuse a resume on other data or with another config (one line naming the fields);
    ``train.allow_config_change`` accepts the changes, which are returned to be recorded."""
    if meta["dataset"]["hash"] != data.hash:
        raise TrainConfigError(
            f"the workdir's run was trained on {meta['dataset']['name']} "
            f"(hash {meta['dataset']['hash']}), not {data.name} (hash {data.hash}); "
            f"use a fresh --workdir"
        )
    changes = config_changes(meta["config"], _config_json(cfg))
    if changes and not bool(cfg.train.get("allow_config_change", False)):
        raise TrainConfigError(
            f"the workdir's run used other config values: {'; '.join(changes)}; use a fresh "
            f"--workdir, the same values, or --config.train.allow_config_change=true "
            f"(recorded in config_changes.jsonl)"
        )
    return changes


# ----------------------------------------------------------------------------- signals, TensorBoard

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopSignals:
    """Between ``install()`` and ``restore()`` (or as a context manager): the first SIGINT or
    SIGTERM is only remembered (``received``), so the loop can finish its step and checkpoint;
    a second one raises ``KeyboardInterrupt`` at once.

    Installed only from the main thread (Python delivers signals there); ``restore()`` puts the
    previous handlers back, so ``run`` can be called from a notebook or a sweep. Multi-host: the
    signal must reach every process (cluster schedulers send SIGTERM to all), since saving a
    checkpoint is collective.
    """

    def __init__(self):
        self.received: int | None = None
        self._previous: dict = {}

    def _handle(self, signum, frame):
        if self.received is not None:
            raise KeyboardInterrupt
        self.received = signum

    def install(self) -> "StopSignals":
        if threading.current_thread() is threading.main_thread():
            for s in STOP_SIGNALS:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def restore(self) -> None:
        for s, h in self._previous.items():
            signal.signal(
                s, signal.SIG_DFL if h is None else h
            )  # None: a handler set outside Python
        self._previous = {}

    def __enter__(self):
        return self.install()

    def __exit__(self, *exc):
        self.restore()
        return False


class ScalarLog:
    """TensorBoard scalars in ``logdir``, written by the calling thread: after ``flush()`` every
    scalar added so far is in the events file. (tensorboardX's SummaryWriter hands events to a
    worker thread, and its ``flush()`` does not wait for that queue, so a kill -9 after a flush
    could still lose scalars.) One file per process, named ``events.out.tfevents.<time>.<host>.<pid>``.

    ``resumed_at``: the checkpoint step a resumed run starts from. Its file begins with
    TensorBoard's restart marker (``SessionLog.START`` at ``resumed_at + 1``; tensorboardX calls
    it ``purge_step``), so the scalars a killed run logged after that checkpoint are hidden, not
    drawn twice, and those up to the checkpoint stay.
    """

    def __init__(self, logdir: str, resumed_at: int | None = None):
        os.makedirs(logdir, exist_ok=True)
        self._writer = EventsWriter(os.path.join(logdir, "events"), f".{os.getpid()}")
        if resumed_at:
            self._writer.write_event(
                Event(
                    wall_time=time.time(),
                    step=int(resumed_at) + 1,
                    session_log=SessionLog(status=SessionLog.START),
                )
            )

    def add_scalar(self, tag: str, value, step: int) -> None:
        self._writer.write_event(
            Event(wall_time=time.time(), step=int(step), summary=scalar_summary(tag, float(value)))
        )

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


# ----------------------------------------------------------------------------- run


def run(
    cfg, workdir: str, *, data: TrainData | None = None, devices=None, closed_loop=None
) -> dict:
    """Train to the end of the configured schedule, resuming from ``workdir`` if it has a run.

    ``closed_loop``: called as ``closed_loop(params, norm, step) -> {"success": {subtask: rate},
    "mean": float, ...}`` every ``train.eval_every`` steps and at the end (the evaluation layer
    builds it: ``dail_jax.evaluation.curve.LearningCurve``; the trainer does not know the sim).
    Its results go to TensorBoard (``closed_loop/*``) and ``workdir/learning_curve.json``; with
    ``train.best_by = "success"`` they choose the best checkpoint.

    SIGINT / SIGTERM (``StopSignals``): the current step finishes, a "latest" checkpoint of it
    is saved, TensorBoard is flushed and ``TrainingInterrupted`` is raised (a second signal stops
    at once); rerunning with the same ``workdir`` resumes. TensorBoard is flushed before every
    checkpoint, so a kill -9 loses no scalar up to the latest checkpoint.

    Returns a summary: final step, last train/val metrics, best val loss.
    """
    t_start = time.perf_counter()
    if cfg.train.distributed:
        jax.distributed.initialize()  # env (coordinator, process id/count) from the cluster
    par = Parallel.over(devices)
    data = data if data is not None else open_train_data(cfg)
    t = cfg.train
    accum = int(t.get("grad_accum_steps", 1))
    if accum < 1:
        raise TrainConfigError(f"train.grad_accum_steps must be >= 1, got {accum}")
    gbs = int(t.batch_size_per_device) * par.num_devices * accum
    lbs = int(t.batch_size_per_device) * par.num_local_devices * accum
    spe = data.train.num_steps // gbs
    if spe < 1:
        raise TrainConfigError(
            f"the training split has {data.train.num_steps} steps, fewer than one global "
            f"batch of {gbs}; lower --config.train.batch_size_per_device"
        )
    total = int(t.num_epochs) * spe
    if t.max_steps > 0:
        total = min(total, int(t.max_steps))

    best_by = str(t.get("best_by", "val_loss"))
    if best_by not in ("val_loss", "success"):
        raise TrainConfigError(f"train.best_by must be val_loss or success, got {best_by!r}")
    eval_every = int(t.get("eval_every", 0))
    val_every = int(t.get("val_every", 0))
    if val_every < 0:
        raise TrainConfigError(
            f"train.val_every must be >= 0 (0 = every epoch end), got {val_every}"
        )
    max_seconds = float(t.get("max_seconds", 0.0))
    if best_by == "success" and (eval_every <= 0 or closed_loop is None):
        raise TrainConfigError(
            "train.best_by=success needs closed-loop evaluation: set --config.train.eval_every=N (> 0)"
        )
    tx = make_optimizer(cfg, total)
    os.makedirs(workdir, exist_ok=True)
    ckpt = Checkpoints(workdir, int(t.keep_latest), best_by)
    ckpt_dir = os.path.join(os.path.abspath(workdir), "checkpoints", "latest")
    last_saved = ckpt.latest.latest_step()
    state = init_state(cfg, data, tx)
    if last_saved is None and t.get("init_from", ""):
        state, data = warm_start(state, data, str(t.init_from), str(t.get("init_which", "latest")))
    if last_saved is None and t.get("gaze_from", ""):
        state = frozen_gaze(state, data, str(t.gaze_from), str(t.get("gaze_which", "latest")))
    on_device = data_on_device(cfg, data, par)
    train_step, eval_step = compile_steps(cfg, tx, par, total, on_device)
    state = par.put_replicated(state)
    cfg_json = _config_json(cfg)
    if cfg_json["dataset"].get("path"):  # absolute: the run can be evaluated from any directory
        cfg_json["dataset"]["path"] = os.path.abspath(
            os.path.expanduser(cfg_json["dataset"]["path"])
        )
    if last_saved is not None:
        earlier = [s for s in ckpt.latest.all_steps() if s < last_saved]
        fix = (
            f"delete it to resume from step {max(earlier)}"
            if earlier
            else "delete it to start again"
        )
        # the readable check first (from the checkpoint's JSON meta alone), then the restore
        try:
            saved_meta = ckpt.latest.restore(
                last_saved, args=ocp.args.Composite(meta=ocp.args.JsonRestore())
            )["meta"]
        except Exception as e:
            raise damaged_checkpoint(last_saved, ckpt_dir, e, fix) from e
        changes = _check_resume(saved_meta, data, cfg)
        try:
            state, meta = Checkpoints.restore(ckpt.latest, last_saved, state)
        except Exception as e:  # the config matched (checked above): the files are damaged
            raise damaged_checkpoint(last_saved, ckpt_dir, e, fix) from e
        if changes and jax.process_index() == 0:
            with open(os.path.join(workdir, "config_changes.jsonl"), "a") as f:
                f.write(json.dumps({"step": last_saved, "changes": changes}) + "\n")
        log(f"resumed from checkpoint at step {last_saved} ({ckpt_dir})")
    step = int(jax.device_get(state["step"]))

    if jax.process_index() == 0 and (
        last_saved is None or not os.path.exists(os.path.join(workdir, "config.json"))
    ):
        # written once, by the run that started; a resume never rewrites it
        io.write_text(os.path.join(workdir, "config.json"), json.dumps(cfg_json, indent=2))

    def meta(epoch, val=None):
        return {
            "config": cfg_json,
            "dataset": {"name": data.name, "hash": data.hash},
            "norm": {k: [float(x) for x in v] for k, v in data.norm.items()},
            "step": step,
            "epoch": epoch,
            "val": val,
            "num_devices": par.num_devices,
            "global_batch": gbs,
            "grad_accum_steps": accum,
        }

    writer = (
        ScalarLog(os.path.join(workdir, "tb"), resumed_at=step)
        if jax.process_index() == 0
        else None
    )

    bar = tqdm(
        total=total,
        initial=step,
        desc=f"train {cfg.model.name}",
        unit="step",
        dynamic_ncols=True,
        disable=not (t.progress and jax.process_index() == 0),
    )
    log(
        f"{data.name}: {data.train.num_steps} train / {data.val.num_steps} val steps; "
        f"{par.num_devices} device(s), global batch {gbs}"
        + (f" ({accum} accumulated batches of {gbs // accum})" if accum > 1 else "")
        + f", {spe} steps/epoch, {total} steps"
    )

    metrics = _Metrics()
    last = {"train": None, "val": None}
    history: list[dict] = []  # one entry per host sync: mean train metrics since the previous one
    order = (int(cfg.seed), step, spe, gbs, lbs, jax.process_index())
    dev_train = dev_val = None
    if on_device:
        dev_train, dev_val = device_data(data, par)
        batches = (par.put_batch(rows) for rows in _train_rows(data, *order))
    else:
        batches = (
            par.put_batch(b)
            for b in prefetch(_train_batches(data, *order), name="dail_jax-train-prefetch")
        )
    t_log, step_log = time.perf_counter(), step

    def flush_logs():
        nonlocal t_log, step_log
        got = metrics.flush(last_saved, ckpt_dir)
        if not got:
            return
        now = time.perf_counter()
        sps = (step - step_log) * gbs / max(now - t_log, 1e-9)
        t_log, step_log = now, step
        mean = {k: float(np.mean([float(m[k]) for _, m in got])) for k in got[0][1]}
        last["train"] = mean
        history.append({"step": step, **mean})
        if writer is not None:
            for k, v in mean.items():
                writer.add_scalar(f"train/{k}", v, step)
            writer.add_scalar("train/samples_per_sec", sps, step)
        bar.set_postfix(loss=f"{mean['loss']:.4g}")

    curve = closed_loop is not None and eval_every > 0

    def closed_loop_eval():
        """Closed-loop success at this step (learning curve); with best_by=success, the best checkpoint."""
        flush_logs()  # never keep a state whose steps were not checked finite
        res = closed_loop(state["params"], state["norm"], step)
        if writer is not None:
            for k, v in res["success"].items():
                writer.add_scalar(f"closed_loop/success_{k}", v, step)
            writer.add_scalar("closed_loop/success_mean", res["mean"], step)
            writer.flush()  # before the best checkpoint below
        if t.progress:
            bar.write(
                f"step {step}: closed-loop success "
                + ", ".join(f"{k} {100 * v:.0f}%" for k, v in res["success"].items())
            )
        if best_by == "success":
            ckpt.save_best(
                step, state, meta(step // spe, last["val"]) | {"closed_loop": res}, res["mean"]
            )

    def save_latest(epoch, val=None):
        """The "latest" checkpoint of this step, TensorBoard flushed first: the scalars up to every
        checkpoint on disk survive a kill."""
        nonlocal last_saved
        if writer is not None:
            writer.flush()
        ckpt.save_latest(step, state, meta(epoch, val))
        last_saved = step

    stop = StopSignals()
    try:
        stop.install()
        if curve and step == 0:
            closed_loop_eval()  # the untrained policy: the curve's first point
        while step < total and stop.received is None:
            if on_device:
                state, m = train_step(state, dev_train, next(batches))
            else:
                state, m = train_step(state, next(batches))
            step += 1
            metrics.add(step, m)
            bar.update(1)
            out_of_time = max_seconds > 0 and time.perf_counter() - t_start > max_seconds
            final = step == total or out_of_time
            end_of_epoch = step % spe == 0
            validate_now = (step % val_every == 0 or final) if val_every > 0 else end_of_epoch
            if step % t.log_every == 0 or validate_now or final:
                flush_logs()
            if validate_now:
                epoch = (step - 1) // spe  # this step's epoch (at an epoch end: the one ending)
                val = None
                if data.val.num_steps > 0:
                    val = evaluate(
                        eval_step,
                        state["params"],
                        state["norm"],
                        data,
                        par,
                        int(t.eval_batch_size_per_device),
                        dev_val,
                    )
                    last["val"] = val
                    if not math.isfinite(val["loss"]):
                        raise TrainingDiverged(
                            f"validation loss became {val['loss']} after epoch {epoch}; "
                            f"last good checkpoint: step {last_saved} in {ckpt_dir}"
                        )
                    if writer is not None:
                        for k, v in val.items():
                            writer.add_scalar(f"val/{k}", v, step)
                save_latest(epoch, val)
                if val is not None and best_by == "val_loss":
                    ckpt.save_best(step, state, meta(epoch, val), val["loss"])
                if t.progress and val is not None:
                    bar.write(
                        f"epoch {epoch}: step {step} train loss {last['train']['loss']:.5g} "
                        f"val loss {val['loss']:.5g} ("
                        + ", ".join(f"{k} {val[k]:.5g}" for k in ("policy", "gaze_nll") if k in val)
                        + ")"
                    )
            elif step % t.checkpoint_every == 0 or final:
                flush_logs()  # never checkpoint a state whose steps were not checked finite
                save_latest(step // spe)
            if curve and (step % eval_every == 0 or final):
                closed_loop_eval()
            if out_of_time:
                log(
                    f"train.max_seconds={max_seconds:g} reached at step {step} of {total}; latest checkpoint "
                    f"{step} in {ckpt_dir} (raise max_seconds and rerun to continue)"
                )
                break
        if stop.received is not None and step < total:
            if last_saved != step:
                flush_logs()
                save_latest(step // spe)
            if writer is not None:
                writer.flush()
            raise TrainingInterrupted(step, last_saved, stop.received)
    finally:
        stop.restore()
        bar.close()
        if writer is not None:
            writer.close()
        ckpt.close()
    best = ckpt.best.best_step() if ckpt.best.all_steps() else None
    return {
        "step": step,
        "total_steps": total,
        "dataset_hash": data.hash,
        "train": last["train"],
        "val": last["val"],
        "best_step": best,
        "history": history,
        "state": state,
    }
