"""Configs as code (ml_collections.ConfigDict) and the command-line override parser.

A run is fully described by one ConfigDict: ``base_config`` below holds
every field with the paper's defaults, and ``experiments/configs/<task>.py``
only changes what the task needs. The command line can change any field
with a dotted override and adds nothing else (except ``--workdir``):

    python -m experiments.train --config experiments/configs/pick.py:smoke \
        --config.model.name=baseline --config.optim.lr=3e-4 --workdir runs/x

An unknown key or a value of the wrong type is a ``ConfigError`` whose
message is one line naming the valid keys at that level.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib.util
import json
import os
from typing import Sequence

import ml_collections
from ml_collections import config_dict
from dail_jax.models import POLICY_NAMES
from dail_jax import tasks
from dail_jax.runtime import guard
from dail_jax.tasks import task_names

TASKS = task_names()
# train.parts: the networks (params keys) a run trains; the others keep the params they start with
PARTS = {"all": ("gaze", "policy"), "gaze": ("gaze",), "policy": ("policy",)}
FULL_EPISODES = (
    "full"  # KnotTying config arg: one policy on full-episode demonstrations (every step)
)
# experiments/configs/<task>.py: each task's run config (a checkout's; not part of the package)
CONFIGS_DIR = os.path.join(
    os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
    "experiments",
    "configs",
)


class ConfigError(ValueError):
    """A bad config spec or override; ``str(err)`` is a one-line, actionable message."""


def base_config(task: str, dataset_name: str) -> ml_collections.ConfigDict:
    """Every field a run reads, with the paper's values where the paper gives one."""
    c = ml_collections.ConfigDict()
    c.seed = 0
    # The task's own config (tasks.default_config) plus its name: --config.task.KEY=VALUE edits it.
    c.task = task_section(task)

    c.dataset = ml_collections.ConfigDict()
    c.dataset.name = dataset_name
    # HDF5 dataset directory written by dail_jax.data; None -> the synthetic provider.
    c.dataset.path = config_dict.placeholder(str)
    c.dataset.val_fraction = 0.1  # paper: 90 / 10 split
    c.dataset.split_seed = 0  # the episode split (fixed per dataset, independent of c.seed)
    # Only steps of this subtask (KnotTying: one subtask dataset per run); None = all.
    c.dataset.subtask = config_dict.placeholder(str)
    c.dataset.image_size = 256  # global image side (paper: 256)
    # what the policy imitates (data.LABELS): "command", the expert's speed-limited target delta
    # (the stored action); "realised", the paper's a_t = s_{t+1} - s_t from the recorded states
    c.dataset.label = "command"
    c.dataset.synthetic = ml_collections.ConfigDict()
    c.dataset.synthetic.num_episodes = 40
    c.dataset.synthetic.episode_len = 40
    c.dataset.synthetic.seed = 0

    c.model = ml_collections.ConfigDict()
    c.model.name = "transformer"  # transformer | baseline | baseline_gap
    c.model.crop_size = 64  # foveated crop side (paper: 64)
    c.model.conv_channels = (8, 16, 16, 32, 64)  # paper
    c.model.norm = "layer"  # layer | none (see models/conv.py for why not BatchNorm)
    c.model.d_model = 64  # paper
    c.model.num_layers = 3  # paper
    c.model.num_heads = 8  # not in the paper; Vaswani et al.'s value
    c.model.d_ff = 256  # not in the paper; Vaswani's 4 x d_model
    # Dropout in training (off at evaluation). Not in the paper: the Transformer's 0.1 on each
    # encoder sub-layer output is Vaswani et al.'s; the paper names no dropout for its baselines.
    c.model.dropout = 0.1  # the Transformer's
    c.model.baseline_dropout = 0.0  # after each hidden layer of the baseline
    c.model.baseline_gap_dropout = 0.0  # after each hidden layer of baseline-GAP
    c.model.mlp_hidden = 200  # paper: 200 (400 for knot tying: experiments/configs/knot_tying.py)
    c.model.baseline_hidden = 0  # 0 = solve for the Transformer's parameter count
    c.model.baseline_gap_hidden = 0  # 0 = solve for the Transformer's parameter count
    c.model.dtype = "float32"  # compute dtype (params stay float32): float32 | bfloat16

    c.gaze = ml_collections.ConfigDict()
    c.gaze.conv_channels = (8, 16, 16, 32, 64)
    c.gaze.hidden = 200
    c.gaze.num_mixtures = 8  # paper: N = 8
    c.gaze.sigma_min = 1e-3  # floor on sigma, in normalised image units

    c.loss = ml_collections.ConfigDict()
    # Zhang et al. 2018's weights for the behaviour-cloning terms.
    c.loss.l2 = 0.01
    c.loss.l1 = 1.0
    c.loss.angular = 0.005
    c.loss.gripper = 1.0
    # Weights of the two networks' losses in the joint objective (disjoint params,
    # so they only scale each network's gradient).
    c.loss.gaze = 1.0
    c.loss.policy = 1.0

    c.optim = ml_collections.ConfigDict()
    c.optim.name = "radam"  # paper: RAdam
    c.optim.lr = 1e-5  # paper
    c.optim.b1 = 0.9
    c.optim.b2 = 0.999
    c.optim.eps = 1e-8
    c.optim.schedule = "constant"  # constant (paper) | cosine (decay to 0 at the last step)
    c.optim.warmup_steps = 0  # linear warm-up from 0 (0 = none, as in the paper)
    c.optim.grad_clip = 0.0  # global-norm clip (0 = off)

    c.train = ml_collections.ConfigDict()
    c.train.batch_size_per_device = 64  # paper: 64 per GPU
    c.train.num_epochs = 100  # our assumption: the paper gives no epoch count
    c.train.max_steps = 0  # stop after this many steps (0 = num_epochs decides)
    c.train.log_every = 50  # steps between host syncs (metrics, NaN check, TensorBoard)
    c.train.checkpoint_every = 1000  # steps between "latest" checkpoints (also at each validation)
    # Steps between validation passes, each with a "latest" checkpoint and (best_by=val_loss)
    # a "best" one, and one at the last step; 0 = at every epoch end. On small datasets an
    # epoch is a few hundred steps, and the pass and two checkpoint writes a second or two.
    c.train.val_every = 0
    c.train.keep_latest = 2
    c.train.eval_batch_size_per_device = 64
    # Gradient accumulation: each optimiser step averages the gradients of this many batches of
    # batch_size_per_device (the paper's global batch of 512 = 64 x 8 V100s is 64 x 8 here on one
    # device); steps, epochs and the schedule count optimiser steps.
    c.train.grad_accum_steps = 1
    # Training data in device memory, batches gathered inside the jitted step (no host loader):
    # auto = on an accelerator when the split takes at most half of the device's memory; yes; no.
    c.train.data_on_device = "auto"
    # Stop (checkpoint, last learning-curve point) once the run has taken this many seconds of
    # wall time (0 = off): a training that must fit a fixed time slot, e.g. one GPU call.
    c.train.max_seconds = 0.0
    # A resumed run refuses a config that differs from the checkpoint's in anything but how long
    # and how it runs (train.RESUME_MAY_CHANGE); true accepts it and records it in
    # config_changes.jsonl (config.json keeps what the run started with).
    c.train.allow_config_change = False
    # Fine-tuning: a fresh run (no checkpoint in its workdir) starts from the params and the
    # normalisation statistics of this run directory or pretrained checkpoint ("" = from scratch);
    # the optimiser starts anew. init_which: its best | latest checkpoint.
    c.train.init_from = ""
    c.train.init_which = "latest"
    # Which networks the run trains (PARTS): all = the gaze MDN and the policy in
    # one step (each on its own loss, as the paper's two networks); gaze = the MDN alone; policy =
    # the policy alone, with the MDN taken frozen from gaze_from (a run or pretrained directory
    # trained on the same demonstrations; its gaze_which checkpoint). The policy never sees the
    # MDN's output in training (it is cropped at the recorded gaze), so one gaze run can serve
    # every policy of an experiment, and a policy-only step skips the MDN's convolutions over
    # the whole image (most of a step).
    c.train.parts = "all"
    c.train.gaze_from = ""
    c.train.gaze_which = "latest"
    c.train.distributed = False  # call jax.distributed.initialize() (multi-host)
    c.train.progress = True  # tqdm bar
    # Compile with XLA's backend optimisation off (xla_backend_optimization_level=0): on CPU
    # ~4x faster compiles and ~2x slower steps. For smoke runs and tests, not for real training.
    c.train.xla_fast_compile = False
    # Closed-loop learning curve (docs/TRAINING.md): every eval_every steps (0 = off) the run's
    # policy is evaluated in MJX on eval_episodes fixed initial positions (the task sampler with
    # eval_seed, which the demos do not use), compiled once; success per subtask goes to
    # TensorBoard (closed_loop/*), learning_curve.json and learning_curve.png. eval_gaze: model
    # (the MDN, as deployed) | true (the operator gaze). best_by: val_loss | success (the "best"
    # checkpoint is the one with the highest mean closed-loop success; needs eval_every > 0).
    # Gaze augmentation (not in the paper): the policy's crop and state gaze are displaced by
    # N(0, gaze_aug_px) pixels of the global image during training (0 = off).
    c.train.gaze_aug_px = 0.0
    c.train.eval_every = 0
    c.train.eval_episodes = 32
    # 2000: positions disjoint from the demos' and from the final evaluation's (reproduce and the
    # docs use sampler seed 1000), so best_by=success never selects a checkpoint on test positions
    c.train.eval_seed = 2000
    c.train.eval_gaze = "model"
    c.train.eval_steps = 0  # control steps per episode (0 = the task's episode_steps)
    c.train.best_by = "val_loss"
    return c


def task_section(name: str) -> ml_collections.ConfigDict:
    """A run config's ``task`` section: the task's ``default_config()`` plus ``name``."""
    c = tasks.default_config(name)
    c.name = name
    return c


def upgrade_config(saved: dict) -> dict:
    """A saved run config (JSON: checkpoint meta, config.json, pretrained.json) in today's layout.

    Configs written before the task config nested in the run config hold ``"task": "<name>"``;
    that string becomes the section ``base_config`` gives a new run, ``task_section(name)``, so an
    old run loads, evaluates and resumes as it did (it ran with the task's default config)."""
    if not isinstance(saved.get("task"), str):
        return saved
    section = json.loads(task_section(saved["task"]).to_json_best_effort())
    return {**saved, "task": section}


def task_name(cfg) -> str:
    """The task name of a run config (a ConfigDict or its saved JSON, in either layout)."""
    t = cfg["task"]
    return t if isinstance(t, str) else t["name"]


def run_task_config(cfg, subtask: bool = True) -> ml_collections.ConfigDict:
    """The task config of a run config: its ``task`` section without ``name`` (a copy); with
    ``subtask``, a KnotTying run's ``dataset.subtask`` as the task's range (init_subtask =
    last_subtask = it): the episodes the run's demonstrations and learning curve cover."""
    tcfg = cfg.task.copy_and_resolve_references()
    tcfg.unlock()  # as tasks.default_config gives it
    del tcfg["name"]
    sub = cfg.dataset.get("subtask") if subtask else None
    if sub:
        tcfg.init_subtask = sub
        tcfg.last_subtask = sub
    return tcfg


def run_task(cfg, subtask: bool = True):
    """The task object of a run config (``run_task_config``; the one place it is built)."""
    return tasks.get_task(cfg.task.name, run_task_config(cfg, subtask))


def apply_smoke(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Shrink a config so a whole run (compile + train + eval + checkpoint) takes seconds on CPU."""
    c.dataset.image_size = 64
    c.dataset.synthetic.num_episodes = 4
    c.dataset.synthetic.episode_len = 12
    c.model.crop_size = 16
    c.model.conv_channels = (4, 4, 8, 8, 16)
    c.model.d_model = 16
    c.model.num_heads = 2
    c.model.d_ff = 32
    c.model.dropout = 0.0
    c.model.mlp_hidden = 32
    c.gaze.conv_channels = (4, 4, 8, 8, 16)
    c.gaze.hidden = 32
    c.optim.lr = 1e-3
    c.train.batch_size_per_device = 8
    c.train.eval_batch_size_per_device = 8
    c.train.num_epochs = 2
    c.train.log_every = 2
    c.train.checkpoint_every = 4
    c.train.xla_fast_compile = True
    return c


def apply_cpu(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """The CPU learning scale (``<task>.py:cpu``; ``experiments.reproduce --scale cpu``): a policy
    that learns the task on two CPU cores in minutes. What changes from the paper and why:

    * 64 px global images and a 16 px crop (paper 256 / 64: the same field of view, a quarter of
      the resolution): the gaze MDN's convolutions over the whole image are most of a step, and
      they cost 16x less.
    * RAdam at lr 1e-3 with a 100-step warm-up and a cosine decay to 0 (paper: lr 1e-5, constant,
      100 epochs): the paper's rate needs ~100x the steps; the decay lets the last steps settle.
    * Three conv blocks on the crop, ``model.conv_channels = (8, 16, 32)`` (paper: five, [8, 16,
      16, 32, 64]): the 16 px crop then ends as a 2x2 map, as the paper's 64 px crop does after
      five; five stride-2 blocks leave it 1x1 and the grasp short of alignment (docs/TRAINING.md,
      "Three conv blocks on the crop"). The gaze MDN keeps the paper's five blocks (8x8 at 64 px).
    * 12,000 steps at batch 64 (~66 epochs of 256 demonstrations; paper: epochs): the policy's
      orange, the second subtask, is the last thing learnt (docs/TRAINING.md, "Steps" and "Two
      budgets": on the same 6,000-step gaze network, orange 57 % after 6,000 policy steps, 86 %
      after 12,000). ``experiments.reproduce --scale cpu`` trains its one gaze network for 6,000 of
      them (its closed-loop success falls with 3,000; "Two budgets"), which halves that run's most
      expensive part.
    * Gaze augmentation of 1 px (``train.gaze_aug_px``; not in the paper): at 64 px the gaze
      MDN's error is 1-2 px (2-4 cm on the table), and a policy trained only on crops centred on
      the object misses its grasps (docs/TRAINING.md, "Why a policy fails").
    * A closed-loop learning curve every ``eval_every`` steps on ``eval_episodes`` fixed positions.
    * Validation (and its checkpoints) every 1,200 steps, not at each of the 182-step epochs'
      ends: ten passes instead of 66 in a policy's run.
    * The demonstrations in memory (``train.data_on_device=yes``: 0.15 GiB for 256 at 64 px),
      batches gathered inside the jitted step: no loader thread competing with XLA for the two
      cores.
    """
    c.dataset.image_size = 64
    c.model.crop_size = 16
    c.model.conv_channels = (8, 16, 32)
    c.optim.lr = 1e-3
    c.optim.schedule = "cosine"
    c.optim.warmup_steps = 100
    c.train.max_steps = 12000
    c.train.checkpoint_every = 1200
    c.train.val_every = 1200
    c.train.data_on_device = "yes"
    c.train.eval_every = 2400
    c.train.eval_episodes = 32
    c.train.gaze_aug_px = 1.0
    return c


def parse_arg(arg: str | None, allowed: Sequence[str]) -> list[str]:
    """'a,b' -> ['a', 'b'], each checked against ``allowed``."""
    parts = [p for p in (arg or "").split(",") if p]
    for p in parts:
        if p not in allowed:
            raise ConfigError(f"unknown config argument {p!r}; valid: {', '.join(allowed)}")
    return parts


# ----------------------------------------------------------------------------- loading


def load_config(spec: str) -> ml_collections.ConfigDict:
    """Load ``path/to/file.py[:arg]`` by calling its ``get_config(arg)``."""
    path, _, arg = spec.partition(":")
    if not path.endswith(".py") or not os.path.isfile(path):
        raise ConfigError(
            f"config file {path!r} not found; pass e.g. "
            f"--config experiments/configs/pick.py[:smoke]"
        )
    name = "_dail_config_" + os.path.splitext(os.path.basename(path))[0]
    spec_ = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec_)
    spec_.loader.exec_module(mod)
    if not hasattr(mod, "get_config"):
        raise ConfigError(f"{path} has no get_config(arg) function")
    cfg = mod.get_config(arg or None)
    cfg.lock()  # from here on a typo raises instead of adding a field
    return cfg


def _valid_keys(node) -> str:
    return ", ".join(sorted(node.keys()))


def _parse_value(text: str, current):
    if isinstance(current, bool):
        low = text.lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"expected true/false, got {text!r}")
    if isinstance(current, str):
        return text
    if text in ("None", "none", "null"):
        return None
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(current, tuple) and isinstance(value, (list, int)):
        return tuple(value) if isinstance(value, list) else (value,)
    return value


def set_override(cfg: ml_collections.ConfigDict, dotted: str, text: str) -> None:
    """Set ``cfg.<dotted>`` from a command-line string, checking key and type."""
    keys = dotted.split(".")
    node, walked = cfg, []
    for k in keys[:-1]:
        if k not in node or not isinstance(node[k], ml_collections.ConfigDict):
            where = ".".join(walked) or "the config"
            raise ConfigError(
                f"unknown config key {dotted!r}: {k!r} is not a section of {where}; "
                f"valid keys: {_valid_keys(node)}"
            )
        node = node[k]
        walked.append(k)
    leaf = keys[-1]
    if leaf not in node:
        where = ".".join(walked) or "the config"
        raise ConfigError(
            f"unknown config key {dotted!r}; valid keys in {where}: {_valid_keys(node)}"
        )
    if isinstance(node[leaf], ml_collections.ConfigDict):
        raise ConfigError(
            f"{dotted!r} is a section, not a field; set one of: {_valid_keys(node[leaf])}"
        )
    current = node[leaf]
    value = _parse_value(text, current)
    if dotted == "task.name" and value != current:
        # the task section holds that task's fields; another name would run one task's config
        # under another's name
        raise ConfigError(
            f"task.name is the config's task ({current!r}); for another task use its config "
            "file (--config experiments/configs/<task>.py) or --task"
        )
    try:
        with node.unlocked():
            setattr(node, leaf, value)
    except (TypeError, ValueError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ConfigError(
            f"bad value {text!r} for {dotted} (currently {current!r}): {msg}"
        ) from None


def _flag_value(args: list, i: int) -> tuple[str, str, int]:
    """(name, value, index of the value's argument) of ``args[i]``: ``--name=value`` or
    ``--name value``."""
    name, eq, value = args[i][2:].partition("=")
    if eq:
        return name, value, i
    if i + 1 >= len(args):
        raise ConfigError(f"{args[i]} needs a value")
    return name, args[i + 1], i + 1


def parse_command_line(argv: Sequence[str], extra: Sequence[str] = ("workdir",)):
    """Parse ``--config SPEC``, ``--config.a.b=V`` (or ``--config.a.b V``) and ``--<extra> V``.

    Returns (config, {extra: value}). Raises ConfigError with a one-line message.
    """
    spec, overrides, extras = None, [], {}
    args = list(argv)
    i = 0
    while i < len(args):
        a = args[i]
        if not a.startswith("--"):
            raise ConfigError(
                f"unexpected argument {a!r}; use --config SPEC, --config.KEY=VALUE"
                + "".join(f", --{e} VALUE" for e in extra)
            )
        name, value, i = _flag_value(args, i)
        if name == "config":
            spec = value
        elif name.startswith("config."):
            overrides.append((name[len("config.") :], value))
        elif name in extra:
            extras[name] = value
        else:
            raise ConfigError(
                f"unknown flag --{name}; valid: --config, --config.KEY"
                + "".join(f", --{e}" for e in extra)
            )
        i += 1
    if spec is None:
        raise ConfigError("missing --config; e.g. --config experiments/configs/pick.py:smoke")
    cfg = load_config(spec)
    for k, v in overrides:
        set_override(cfg, k, v)
    return cfg, extras


def take_overrides(argv: Sequence[str], section: str = "task") -> tuple[list[str], list]:
    """Split ``--config.<section>.KEY=VALUE`` (or ``--config.<section>.KEY VALUE``) out of an argv
    for a tool whose other flags are argparse's (evaluate, generate_demos): (the other arguments,
    [(dotted key, text)]) for ``set_override`` on a run config. Any other ``--config...`` flag is a
    ConfigError (one line)."""
    rest, found = [], []
    args = list(argv)
    i = 0
    while i < len(args):
        if not args[i].startswith("--config"):
            rest.append(args[i])
        else:
            name, value, i = _flag_value(args, i)
            if not name.startswith(f"config.{section}.") or name == f"config.{section}.":
                raise ConfigError(
                    f"unknown flag --{name}; this tool takes only --config.{section}.KEY=VALUE overrides"
                )
            found.append((name[len("config.") :], value))
        i += 1
    return rest, found


def apply_overrides(cfg: ml_collections.ConfigDict, overrides) -> ml_collections.ConfigDict:
    """A locked copy of ``cfg`` with ``overrides`` ([(dotted key, text)]) applied by
    ``set_override`` (ConfigError, one line, on a typo or a bad value)."""
    out = cfg.copy_and_resolve_references()
    out.lock()
    for k, v in overrides:
        set_override(out, k, v)
    return out


def check_config(cfg: ml_collections.ConfigDict) -> None:
    """Values a run cannot start with, before any data is read or program compiled (ConfigError,
    one line naming the --config.KEY to change)."""

    def need(ok, key, value, what):
        if not ok:
            raise ConfigError(f"--config.{key} must be {what}, got {value!r}")

    t, m, d = cfg.train, cfg.model, cfg.dataset
    for key in ("batch_size_per_device", "eval_batch_size_per_device", "grad_accum_steps"):
        if key in t:
            need(int(t[key]) >= 1, f"train.{key}", t[key], ">= 1")
    need(
        int(t.num_epochs) >= 1 or int(t.max_steps) >= 1,
        "train.num_epochs",
        t.num_epochs,
        ">= 1 (or set train.max_steps >= 1)",
    )
    need(int(t.max_steps) >= 0, "train.max_steps", t.max_steps, ">= 0 (0: num_epochs decides)")
    need(int(d.image_size) >= 8, "dataset.image_size", d.image_size, ">= 8 pixels")
    need(
        1 <= int(m.crop_size) <= int(d.image_size),
        "model.crop_size",
        m.crop_size,
        f"between 1 and dataset.image_size ({d.image_size}): the crop is a window of the image",
    )
    need(0.0 <= float(d.val_fraction) < 1.0, "dataset.val_fraction", d.val_fraction, "in [0, 1)")
    need(
        t.get("init_which", "latest") in ("best", "latest"),
        "train.init_which",
        t.get("init_which"),
        "'best' or 'latest'",
    )
    need(
        not t.get("init_from", "") or os.path.isdir(os.path.expanduser(str(t.init_from))),
        "train.init_from",
        t.get("init_from"),
        "a training --workdir or a pretrained checkpoint directory",
    )
    parts = t.get("parts", "all")
    need(parts in PARTS, "train.parts", parts, "'all', 'gaze' or 'policy'")
    need(
        t.get("gaze_which", "latest") in ("best", "latest"),
        "train.gaze_which",
        t.get("gaze_which"),
        "'best' or 'latest'",
    )
    gaze_from = str(t.get("gaze_from", ""))
    if parts == "policy":
        need(
            bool(gaze_from) and os.path.isdir(os.path.expanduser(gaze_from)),
            "train.gaze_from",
            t.get("gaze_from"),
            "the run or pretrained directory of a trained gaze network with train.parts=policy",
        )
    else:
        need(not gaze_from, "train.gaze_from", gaze_from, "'' unless train.parts=policy")
    if parts == "gaze":
        need(
            int(t.get("eval_every", 0)) == 0,
            "train.eval_every",
            t.get("eval_every"),
            "0 with train.parts=gaze (a gaze-only run has no trained policy to roll out)",
        )
    need(
        d.get("label", "command") in ("command", "realised"),
        "dataset.label",
        d.get("label"),
        "'command' or 'realised' (data.LABELS)",
    )
    if m.name == "transformer":
        need(
            int(m.num_heads) >= 1 and int(m.d_model) % int(m.num_heads) == 0,
            "model.num_heads",
            m.num_heads,
            f">= 1 and divide model.d_model ({m.d_model})",
        )


def main_guard(fn, argv=None):
    """Run ``fn(argv)`` through the CLIs' one error guard (``dail_jax.runtime.guard``): a ConfigError,
    another expected failure (bad value, path) becomes one line on stderr and exit status 2."""

    return guard(fn, argv)


# ----------------------------------------------------------------------------- task configs

MODEL_ARGS = POLICY_NAMES
SCALES = ("smoke", "cpu")  # apply_smoke, apply_cpu


@dataclasses.dataclass(frozen=True)
class ConfigArg:
    """What the ``:arg`` of ``experiments/configs/<task>.py:arg`` chose (``parse_config_arg``)."""

    scale: str | None  # smoke | cpu | None: the paper's scale
    model: str | None  # a policy name | None: the config's (the Transformer)
    dataset: str | None  # one of the task's datasets (KnotTying: a subtask or "full") | None


def parse_config_arg(arg: str | None, task: str, datasets: Sequence[str] = ()) -> ConfigArg:
    """A config file's ``arg``, a comma list of: a scale (``smoke`` | ``cpu``), a model name
    (transformer | baseline | baseline_gap) and, for a task with ``datasets``, exactly one of them."""
    parts = parse_arg(arg, SCALES + MODEL_ARGS + tuple(datasets))
    scales = [p for p in parts if p in SCALES]
    models = [p for p in parts if p in MODEL_ARGS]
    chosen = [p for p in parts if p in datasets]
    if len(scales) > 1:
        raise ConfigError(f"pick one scale: {' or '.join(SCALES)}")
    if len(models) > 1:
        raise ConfigError(f"pick one model, got {', '.join(models)}")
    if datasets and len(chosen) != 1:
        raise ConfigError(
            f"{task} needs exactly one dataset, e.g. {task}.py:{datasets[0]}; "
            f"valid: {', '.join(datasets)}"
        )
    return ConfigArg(
        scales[0] if scales else None, models[0] if models else None, chosen[0] if chosen else None
    )


def apply_config_arg(c: ml_collections.ConfigDict, a: ConfigArg) -> ml_collections.ConfigDict:
    """The model and the scale a config file's ``arg`` chose, applied last (over the task's fields)."""
    if a.model:
        c.model.name = a.model
    if a.scale == "smoke":
        apply_smoke(c)
    elif a.scale == "cpu":
        apply_cpu(c)
    return c


def task_config(task: str, arg: str | None = None) -> ml_collections.ConfigDict:
    """``experiments/configs/<task>.py:<arg>``'s config (for code outside the CLIs: benchmarks,
    tests); the config files are the one source of each task's run config."""
    return load_config(os.path.join(CONFIGS_DIR, f"{task}.py") + (f":{arg}" if arg else ""))
