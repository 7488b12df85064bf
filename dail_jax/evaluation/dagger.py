"""DAgger (Ross et al. 2011) for the scripted experts: the policy drives, the expert labels.

Behaviour cloning learns the demonstrations' states; closed loop the policy visits others (the
closed-loop trace, docs/TRAINING.md) and nothing tells it what to do there. Here the
scripted expert labels every state the policy visits, as the trace asks it already, and the
operator-gaze model gives the gaze label, so the closed loop's own frames become training data:

    for k in 1..iterations:
        roll the current policy out in MJX from fresh positions (sampler seed collect_seed + k),
            recording per step the head_left image, the arm states, the operator gaze, and the
            expert's action and close signal at that state (``record``)
        data_k = data_{k-1} + those episodes (an HDF5 file of the same format, docs/DATASET.md)
        fine-tune the previous run on data_k (``train.init_from``), a fresh optimiser

``beta`` is the share of control steps at which the expert's action is executed instead of the
policy's (Ross et al.'s mixture, drawn per world and step): 0 is pure DAgger, 1 gives clean expert
rollouts. The policy's own closed loop is what it must learn to recover from, so the default is 0.

Not in the paper: its demonstrations were teleoperated and it trains on them alone. Each
iteration's outputs are kept (``OUT/iter_K/data.h5``, ``OUT/iter_K/run``), so a rerun with the
same ``--out`` skips what is complete and resumes a training that was interrupted.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

from dail_jax import io, tasks
from dail_jax.data import DatasetMeta, DatasetWriter, Episode, open_dataset
from dail_jax.data.hdf5 import is_dataset_file
from dail_jax.evaluation import inputs, recorded
from dail_jax.evaluation.core import EvalError
from dail_jax.runtime import guard
from dail_jax.tasks import rollout as rollout_lib
from dail_jax.training import loop as train_loop
from dail_jax.training.config import check_config, set_override, take_overrides
from dail_jax.evaluation.run import eval_task

GENERATOR = "dail_jax.evaluation.dagger"


# What a demonstration holds, from RecordingEvaluator's records: the operator gaze is the gaze
# label, the expert's action and close signal the labels, and the episode's flags after each step.
_DAGGER_NAMES = {
    "images": "images",
    "arm": "arm",
    "operator_gaze": "gaze",
    "expert_action": "action",
    "expert_close": "close",
    "executed": "executed",
    "subtask": "subtask",
    "qpos": "qpos",
    "qvel": "qvel",
    "latched_after": "latched",
    "counted_after": "success",
    "failed_after": "failed",
}


def record(task, ckpt: dict, starts, *, steps: int | None = None, beta: float = 0.0) -> dict:
    """The closed loop of ``ckpt`` from ``starts`` that executes the policy's action (or, with
    probability ``beta`` per world and step, the expert's) and records what a demonstration holds
    at every step, with the expert's labels (``recorded.RecordingEvaluator``, one program for
    every ``beta``); -> {name: (worlds, steps, ...)}: ``images``, ``arm``, ``gaze`` (the operator
    gaze), ``action`` and ``close`` (the expert's), ``executed``, ``subtask``, ``qpos``, ``qvel``,
    and after each step ``latched``, ``success`` and ``failed``."""
    if not 0.0 <= beta <= 1.0:
        raise EvalError(f"beta must be in [0, 1], got {beta}")
    rec = recorded.record(task, ckpt, starts, steps=steps, beta_percent=int(round(100 * beta)))
    return {new: rec[old] for old, new in _DAGGER_NAMES.items()}


def to_episodes(task, rec: dict, seeds) -> list[Episode]:
    """One Episode per world of a ``record`` result, cut as the demonstrations are
    (``rollout.episode_length``: the last subtask's first hold + the task's tail, or all steps);
    a world whose physics failed is left out."""
    held = rec["latched"].astype(bool)  # (W, T, S) after each step
    first = np.where(held.any(1), held.argmax(1) + 1, -1)  # the step count at the first hold
    out = []
    for i in range(rec["action"].shape[0]):
        if rec["failed"][i].any():
            continue
        n = rollout_lib.episode_length(task, {"action": rec["action"], "first_step": first}, i)
        out.append(
            Episode(
                images=rec["images"][i, :n],
                state=np.concatenate([rec["gaze"][i, :n], rec["arm"][i, :n]], -1),
                gaze=rec["gaze"][i, :n],
                action=rec["action"][i, :n],
                gripper_close=(rec["close"][i, :n] > 0.5).astype(np.uint8),
                subtask=rec["subtask"][i, :n],
                success=rec["success"][i, -1].astype(bool),
                seed=int(seeds[i]),
                initial_qpos=rec["qpos"][i, 0],
                initial_qvel=rec["qvel"][i, 0],
                executed_action=rec["executed"][i, :n],
            )
        )
    return out


def collect(task, ckpt: dict, starts, seeds, *, steps: int | None = None, beta: float = 0.0):
    """Closed loop of ``ckpt`` from ``starts`` with the expert's labels -> (episodes, the share of
    worlds that achieved each subtask, as scored)."""
    rec = record(task, ckpt, starts, steps=steps, beta=beta)
    rate = {n: float(rec["success"][:, -1, j].mean()) for j, n in enumerate(task.subtask_names)}
    return to_episodes(task, rec, seeds), rate


def aggregate(out: str, base: str, episodes: list[Episode], note: dict) -> int:
    """Write ``out``: every episode of the dataset ``base``, then ``episodes``; the meta is
    ``base``'s with ``note`` appended to its config's ``dagger`` list. Atomic (DatasetWriter)."""
    with open_dataset(base) as ds:
        m = ds.meta
        config = dict(m.config)
        config["dagger"] = list(config.get("dagger", [])) + [note]
        config["generator"] = GENERATOR
        meta = DatasetMeta(
            task=m.task,
            subtask_names=m.subtask_names,
            image_size=m.image_size,
            seed=m.seed,
            config=config,
            control_hz=m.control_hz,
            camera=m.camera,
        )
        h, w = m.image_size
        for e in episodes:
            if e.images.shape[1:3] != (h, w):
                raise EvalError(
                    f"the policy sees {e.images.shape[1]} px images, {base} holds {h} px ones"
                )
        with DatasetWriter(out, meta, timestamp=False) as writer:
            for i in range(ds.num_episodes):
                writer.add(ds.episode(i))
            for e in episodes:
                writer.add(e)
            return writer.num_episodes


@dataclasses.dataclass
class Iteration:
    k: int
    data: str
    run: str
    episodes: int
    collect_success: dict
    seconds: dict


def fine_tune_config(run: str, data: str, overrides: dict):
    """The config of ``run``'s checkpoint, on ``data``, initialised from ``run``, with
    ``overrides`` ({dotted key: value}) applied; checked (ConfigError, one line)."""
    _, meta = (
        train_loop.load_pretrained(run)
        if train_loop.is_pretrained(run)
        else train_loop.restore_checkpoint(run, which="latest")
    )
    cfg = train_loop.config_from_meta(meta)
    cfg.dataset.path = os.path.abspath(data)
    cfg.train.init_from = os.path.abspath(run)
    cfg.train.init_which = "latest"
    cfg.train.eval_every = 0
    cfg.train.best_by = "val_loss"
    for key, value in overrides.items():
        set_override(cfg, key, str(value))
    check_config(cfg)
    return cfg


def dagger(
    task_name: str,
    checkpoint: str,
    demos: str,
    out: str,
    *,
    iterations: int = 2,
    episodes: int = 64,
    collect_seed: int = 3000,
    steps: int | None = None,
    beta: float = 0.0,
    train_overrides: dict | None = None,
    task_overrides=(),
    log=print,
) -> list[Iteration]:
    """``iterations`` DAgger rounds from the run (or pretrained checkpoint) ``checkpoint`` trained
    on ``demos``; returns one ``Iteration`` per round. The last round's run is ``OUT/iter_K/run``.
    The closed loop (policy and expert labels) runs the checkpoint's task config with
    ``task_overrides`` ([("task.KEY", text)], ``--config.task.KEY=VALUE``) applied."""
    start = inputs.load_checkpoint(checkpoint, task_name, which="latest")
    task = eval_task(task_name, [start], task_overrides)
    overrides = dict(train_overrides or {})
    prev_run, prev_data = checkpoint, demos
    done = []
    for k in range(1, iterations + 1):
        d = os.path.join(out, f"iter_{k}")
        data, run = os.path.join(d, "data.h5"), os.path.join(d, "run")
        os.makedirs(d, exist_ok=True)
        times, rate, n_new = {}, {}, 0
        if is_dataset_file(data):
            log(f"[dagger] iteration {k}: {data} exists, collection skipped")
            record = os.path.join(d, "iteration.json")
            if os.path.isfile(record):  # keep what the round that collected measured
                with open(record) as f:
                    old = json.load(f)
                n_new, rate = old.get("episodes", 0), old.get("collect_success", {})
                times = {k_: v for k_, v in old.get("seconds", {}).items() if k_ == "collect"}
        else:
            t0 = time.perf_counter()
            ckpt = (  # the first round's is the start, loaded above
                start
                if prev_run == checkpoint
                else inputs.load_checkpoint(prev_run, task_name, which="latest")
            )
            starts, seeds = inputs.random_starts(task, collect_seed + k, episodes)
            eps, rate = collect(task, ckpt, starts, seeds, steps=steps, beta=beta)
            times["collect"] = time.perf_counter() - t0
            n_new = len(eps)
            note = {
                "iteration": k,
                "checkpoint": os.path.abspath(prev_run),
                "episodes": n_new,
                "sampler_seed": collect_seed + k,
                "beta": beta,
                "success": rate,
            }
            total = aggregate(data, prev_data, eps, note)
            log(
                f"[dagger] iteration {k}: {n_new} closed-loop episodes of {prev_run} (success "
                + ", ".join(f"{n} {100 * v:.1f}%" for n, v in rate.items())
                + f"), {total} episodes in {data} ({times['collect']:.0f} s)"
            )
        t0 = time.perf_counter()
        cfg = fine_tune_config(prev_run, data, overrides)
        train_loop.run(cfg, run)
        times["train"] = time.perf_counter() - t0
        log(f"[dagger] iteration {k}: fine-tuned {run} ({times['train']:.0f} s)")
        it = Iteration(k, data, run, n_new, rate, times)
        io.write_text(
            os.path.join(d, "iteration.json"), json.dumps(dataclasses.asdict(it), indent=1)
        )
        done.append(it)
        prev_run, prev_data = run, data
    return done


USAGE = """DAgger with the scripted expert: the policy drives, the expert labels (docs/TRAINING.md).

    # two rounds from a CPU-scale run: 64 closed-loop episodes each, 1,000 fine-tuning steps
    python -m experiments.dagger --task pick --checkpoint runs/pick/t --demos data/pick.h5 \\
        --out runs/pick/dagger --iterations 2 --episodes 64 \\
        --train-set train.max_steps=1000 --train-set optim.lr=3e-4
    # the closed loop with a longer episode (--config.task.KEY=VALUE, repeatable, as in evaluate)
    python -m experiments.dagger --task pick --checkpoint runs/pick/t --demos data/pick.h5 \\
        --out runs/pick/dagger_long --config.task.episode_steps=150
    # then evaluate the last round as any run
    python -m experiments.evaluate --checkpoint runs/pick/dagger/iter_2/run --task pick \\
        --which latest --initial-positions random --seed 1000 --num-episodes 256
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.dagger",
        description=USAGE.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=USAGE,
    )
    p.add_argument("--task", default="pick", choices=tasks.task_names())
    p.add_argument("--checkpoint", required=True, help="the run (or pretrained dir) to start from")
    p.add_argument("--demos", required=True, help="the HDF5 demonstrations it was trained on")
    p.add_argument("--out", required=True, help="directory for iter_K/{data.h5,run}")
    p.add_argument("--iterations", type=int, default=2)
    p.add_argument("--episodes", type=int, default=64, help="closed-loop episodes per iteration")
    p.add_argument("--collect-seed", type=int, default=3000, help="iteration K samples seed + K")
    p.add_argument("--steps", type=int, default=None, help="control steps (default: the task's)")
    p.add_argument("--beta", type=float, default=0.0, help="share of steps the expert drives")
    p.add_argument(
        "--train-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="fine-tuning config override, e.g. train.max_steps=1000 (repeatable)",
    )
    return p


def check_args(a) -> dict:
    for name in ("iterations", "episodes"):
        if getattr(a, name) < 1:
            raise EvalError(f"--{name} must be >= 1, got {getattr(a, name)}")
    if not 0.0 <= a.beta <= 1.0:
        raise EvalError(f"--beta must be in [0, 1], got {a.beta}")
    if not os.path.isdir(a.checkpoint):
        raise EvalError(f"--checkpoint {a.checkpoint}: not a directory (a training --workdir)")
    if not is_dataset_file(a.demos):
        raise EvalError(f"--demos {a.demos}: not a demonstration file (docs/DATASET.md)")
    if os.path.exists(a.out) and not os.path.isdir(a.out):
        raise EvalError(f"--out {a.out} is a file; give a directory")
    if os.path.isdir(a.out) and any(
        not (f.startswith("iter_") or f == "dagger.json") for f in os.listdir(a.out)
    ):
        raise EvalError(f"--out {a.out} holds other files; give a new or a previous DAgger --out")
    overrides = {}
    for kv in a.train_set:
        if "=" not in kv:
            raise EvalError(f"--train-set {kv!r}: expected KEY=VALUE, e.g. train.max_steps=1000")
        k, v = kv.split("=", 1)
        overrides[k] = v
    return overrides


def main(argv=None) -> int:
    return guard(_main, argv)  # a bad value, path or checkpoint: one line, exit 2


def _main(argv) -> int:
    argv, task_overrides = take_overrides(sys.argv[1:] if argv is None else argv, "task")
    a = build_parser().parse_args(argv)
    overrides = check_args(a)
    its = dagger(
        a.task,
        a.checkpoint,
        a.demos,
        a.out,
        iterations=a.iterations,
        episodes=a.episodes,
        collect_seed=a.collect_seed,
        steps=a.steps,
        beta=a.beta,
        train_overrides=overrides,
        task_overrides=task_overrides,
    )
    io.write_text(
        os.path.join(a.out, "dagger.json"),
        json.dumps([dataclasses.asdict(i) for i in its], indent=1),
    )
    print(f"last run: {its[-1].run}")
    return 0
