"""What an evaluation starts from: checkpoints (validated) and initial positions.

Initial positions are ``core.Starts``. Two sources:

* ``dataset_starts``: the validation episodes of the checkpoint's dataset (the paper's
  protocol), cycled when more worlds are asked for. The arm joints, gripper opening and free-body
  poses are read from each episode's stored ``initial_qpos`` (exact, whatever sampler config
  made the file), ``initial_qvel`` is used as is, and task parameters that the scene cannot hold
  (e.g. a goal pose) are re-drawn from the episode's stored ``seed`` exactly as the generator
  drew them (``tasks.rollout``: key = PRNGKey(seed), split 4 -> init, reset, noise, policy).
* ``random_starts``: fresh draws from the task's sampler with ``rollout.episode_seeds(seed, i)``,
  so ``--policy expert --initial-positions random --seed S`` starts from the very positions the
  demo generator used for seed S.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from dail_jax.evaluation.core import EvalError, Starts
from dail_jax.sim import kinematics as K
from dail_jax.tasks import base
from dail_jax.tasks import rollout as rollout_lib
from dail_jax.data import DatasetError, open_dataset, split_episodes
from dail_jax.models import STATE_DIM, get_model
from dail_jax.training import loop as train
from dail_jax.training.config import TASKS, task_name as config_task


# ---------------------------------------------------------------------------------- starts


def _sample_inits(task, seeds) -> base.Init:
    keys = rollout_lib.episode_keys(seeds)
    k_init = jax.vmap(lambda k: jax.random.split(k, 4)[0])(keys)
    return jax.tree.map(np.asarray, jax.jit(jax.vmap(task.sample_init))(k_init))


def random_starts(task, seed: int, n: int) -> tuple[Starts, np.ndarray]:
    """(starts, per-episode integer seeds) for n fresh initial positions."""
    seeds = rollout_lib.episode_seeds(int(seed), 0, int(n))
    init = _sample_inits(task, seeds)
    nv = task.env.mj_model.nv
    return Starts(
        init=init,
        qvel=np.zeros((n, nv), np.float32),
        key=np.asarray(rollout_lib.episode_keys(seeds)),
    ), seeds


def init_from_qpos(task, qpos: np.ndarray, params: np.ndarray) -> base.Init:
    """An Init reproducing a stored simulator qpos (arms, fingers, free bodies)."""
    env = task.env
    qpos = np.asarray(qpos, np.float64)
    if qpos.shape[-1] != env.mj_model.nq:
        raise EvalError(
            f"stored initial_qpos has {qpos.shape[-1]} entries but the {task.name} scene has "
            f"nq={env.mj_model.nq}; the dataset was made with another scene"
        )
    arm_q = qpos[..., env.arm_qadr]
    travel = qpos[..., env.finger_qadr].mean(-1)
    grip = K.gripper_angle_from_travel(travel, np)
    if len(env.object_qadr):
        obj = qpos[..., env.object_qadr[:, None] + np.arange(7)[None]]
    else:
        obj = np.zeros(qpos.shape[:-1] + (0, 7))
    return base.Init(
        arm_q=arm_q.astype(np.float32),
        object_qpos=obj.astype(np.float32),
        grip_deg=np.asarray(grip, np.float32),
        params=np.asarray(params, np.float32),
    )


def validation_episodes(path: str, task_name: str, split_seed: int, val_fraction: float):
    """(dataset, sorted validation episode ids) with the training run's split."""

    try:
        ds = open_dataset(path)
    except (DatasetError, OSError) as e:
        raise EvalError(
            f"cannot read the dataset for initial positions: {str(e).splitlines()[0]}"
        ) from None
    if ds.meta.task != task_name:
        raise EvalError(f"dataset {path} is for task {ds.meta.task!r}, not {task_name!r}")
    _, val = split_episodes(ds.num_episodes, int(split_seed), float(val_fraction))
    if len(val) == 0:
        raise EvalError(
            f"dataset {path} has no validation episodes ({ds.num_episodes} episodes); "
            f"use --initial-positions random"
        )
    return ds, val


def dataset_starts(task, path: str, n: int, split_seed: int = 0, val_fraction: float = 0.1):
    """(starts, seeds, episode ids) from the dataset's validation episodes, cycled to n."""
    ds, val = validation_episodes(path, task.name, split_seed, val_fraction)
    ids = np.asarray(val)[np.arange(int(n)) % len(val)]
    try:
        starts, seeds = episode_starts(task, ds, ids)
    finally:
        ds.close()
    return starts, seeds, ids


def episode_starts(task, ds, ids) -> tuple[Starts, np.ndarray]:
    """(starts, per-episode seeds) of episodes ``ids`` of an open dataset: each episode's stored
    initial state, and its task parameters re-drawn from its seed."""
    attrs = [ds.episode_attrs(int(i)) for i in ids]
    seeds = np.array([int(a["seed"]) for a in attrs], np.int64)
    qpos = np.stack([np.asarray(a["initial_qpos"]) for a in attrs])
    qvel = np.stack([np.asarray(a["initial_qvel"]) for a in attrs])
    if qvel.shape[-1] != task.env.mj_model.nv:
        raise EvalError(
            f"stored initial_qvel has {qvel.shape[-1]} entries, the {task.name} scene nv="
            f"{task.env.mj_model.nv}; the dataset was made with another scene"
        )
    params = _sample_inits(task, seeds).params
    init = init_from_qpos(task, qpos, params)
    return Starts(
        init=init, qvel=qvel.astype(np.float32), key=np.asarray(rollout_lib.episode_keys(seeds))
    ), seeds


# ------------------------------------------------------------------------------ checkpoints


def _param_shapes(cfg):
    """Expected param shapes of the config's gaze MDN and policy (eval_shape: no FLOPs)."""

    s, c = int(cfg.dataset.image_size), int(cfg.model.crop_size)
    f = jax.ShapeDtypeStruct
    g = get_model("gaze_mdn", cfg).module
    p = get_model(cfg.model.name, cfg).module
    gs = jax.eval_shape(
        lambda a, b: g.init(jax.random.PRNGKey(0), a, b),
        f((1, s, s, 3), jnp.float32),
        f((1, 2), jnp.float32),
    )["params"]
    ps = jax.eval_shape(
        lambda a, b: p.init(jax.random.PRNGKey(0), a, b),
        f((1, c, c, 3), jnp.float32),
        f((1, STATE_DIM), jnp.float32),
    )["params"]
    return {"gaze": gs, "policy": ps}


def _first_mismatch(expected, got) -> str | None:
    fe = {
        jax.tree_util.keystr(p): x.shape
        for p, x in jax.tree_util.tree_flatten_with_path(expected)[0]
    }
    fg = {
        jax.tree_util.keystr(p): np.shape(x)
        for p, x in jax.tree_util.tree_flatten_with_path(got)[0]
    }
    for k in sorted(set(fe) | set(fg)):
        if k not in fg:
            return f"parameter {k} missing"
        if k not in fe:
            return f"unexpected parameter {k}"
        if tuple(fe[k]) != tuple(fg[k]):
            return f"parameter {k} has shape {tuple(fg[k])}, the config needs {tuple(fe[k])}"
    return None


def load_checkpoint(
    path: str, task_name: str, model: str | None = None, which: str = "best"
) -> dict:
    """Restore params + norm + config from a training run directory and check it fits.

    Returns {"path", "label", "config", "params", "norm", "step", "dataset": {name, hash, path}}.
    Raises EvalError (one line) for a missing checkpoint, another task, another model, or params
    that do not match the checkpoint's own config.
    """

    if task_name not in TASKS:
        raise EvalError(f"unknown task {task_name!r}; valid: {', '.join(TASKS)}")
    if not os.path.isdir(path):
        raise EvalError(
            f"checkpoint {path!r} not found; pass a training --workdir (it holds checkpoints/)"
        )
    order = (which, "latest" if which == "best" else "best")
    state = meta = None
    if train.is_pretrained(path):  # a shipped params-only checkpoint (train.save_pretrained)
        try:
            state, meta = train.load_pretrained(path)
        except Exception as e:
            raise EvalError(
                f"cannot read pretrained checkpoint {path}: {type(e).__name__}: "
                f"{(str(e).splitlines() or [''])[0][:200]}"
            ) from None
        order = ()
    for w in order:
        if not os.path.isdir(os.path.join(path, "checkpoints", w)):
            continue
        try:
            state, meta = train.restore_checkpoint(path, which=w)
            break
        except FileNotFoundError:
            continue
        except train.CheckpointError:  # one line naming the step and what to do
            raise
        except Exception as e:  # unreadable orbax directory
            raise EvalError(
                f"cannot restore checkpoint {path}: {type(e).__name__}: "
                f"{(str(e).splitlines() or [''])[0][:200]}"
            ) from None
    if state is None:
        raise EvalError(
            f"no checkpoint under {path}/checkpoints/(best|latest); is {path!r} a training --workdir?"
        )
    try:
        cfg = train.config_from_meta(meta)
    except Exception as e:
        raise EvalError(f"checkpoint {path} has no readable config in its metadata ({e})") from None
    trained_for = config_task(cfg)
    if trained_for != task_name:
        raise EvalError(
            f"checkpoint {path} was trained for task {trained_for!r}, not {task_name!r}; "
            f"pass --task {trained_for} or another checkpoint"
        )
    if model is not None and cfg.model.name != model:
        raise EvalError(f"checkpoint {path} holds a {cfg.model.name!r} model, not {model!r}")
    params = state["params"]
    try:
        expected = _param_shapes(cfg)
    except Exception as e:
        raise EvalError(
            f"checkpoint {path}: its model config cannot be built ({type(e).__name__}: "
            f"{(str(e).splitlines() or [''])[0][:200]})"
        ) from None
    bad = _first_mismatch(expected, params)
    if bad:
        raise EvalError(
            f"checkpoint {path} does not match its model config ({cfg.model.name}): {bad}"
        )
    norm = {k: np.asarray(v, np.float32) for k, v in state["norm"].items()}
    ds = meta.get("dataset", {})
    return {
        "path": os.path.abspath(path),
        "label": os.path.basename(os.path.normpath(path)),
        "config": cfg,
        "params": params,
        "norm": norm,
        "step": int(np.asarray(state["step"])),
        "dataset": {
            "name": ds.get("name"),
            "hash": ds.get("hash"),
            "path": cfg.dataset.get("path"),
        },
    }
