"""Generate scripted-expert demonstrations into one HDF5 file (format: docs/DATASET.md).

    python -m experiments.generate_demos --task pick --num 1030 --out data/pick.h5
    python -m experiments.generate_demos --task box_push --out data/box_push.h5 --video 4
    python -m experiments.generate_demos --task pick --num 2 --image-size 32 --batch-size 2 --out /tmp/p.h5
    python -m experiments.generate_demos --task knot_tying --config.task.init_subtask=pull_out \
        --config.task.last_subtask=pull_out --out data/knot_tying/pull_out.h5

--config.task.KEY=VALUE (repeatable) overrides a field of the task's config, as in
experiments.train (e.g. --config.task.episode_steps=100, --config.task.idle.scale=0); an
unknown key is a one-line error naming the valid ones (--set KEY=VALUE: a deprecated alias).
Defaults are the paper's counts (Pick 1,030; BoxPush 460; ChangeHands 256; KnotTying per
subtask with --config.task.init_subtask=X --config.task.last_subtask=X: PickUp 1,858, Grasp 2,251,
PullOut 607, ReleaseAndPick 1,950; full episodes of all four, the training data of one
KnotTying policy: 2,251, so each subtask has at least the paper's count). Worlds run --batch-size
at a time in MJX (images rendered in the same jit); only episodes where every
subtask succeeded are kept unless --keep-failures. Same arguments -> same file.
On CPU use a small --image-size (e.g. 32-64) and --batch-size <= 64 (128 hung on the 2-core CPU).
"""

from __future__ import annotations

import argparse
import sys

import ml_collections

from dail_jax import tasks
from dail_jax.data.hdf5 import COMPRESSIONS
from dail_jax.training.config import ConfigError, apply_overrides, take_overrides


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        prog="python -m experiments.generate_demos",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    p.add_argument("--task", required=True, help=f"one of {', '.join(tasks.task_names())}")
    p.add_argument(
        "--num",
        type=int,
        default=None,
        help="episodes to keep (default: the paper's count for the task)",
    )
    p.add_argument(
        "--out",
        required=True,
        help="output .h5 path (written atomically; replaces only a previous "
        "demonstration file unless --force)",
    )
    p.add_argument(
        "--force", action="store_true", help="replace --out even if it is not a demonstration file"
    )
    p.add_argument(
        "--batch-size", type=int, default=64, help="worlds simulated at once (default 64)"
    )
    p.add_argument(
        "--image-size", type=int, default=256, help="head_left image side in pixels (default 256)"
    )
    p.add_argument("--seed", type=int, default=0, help="run seed (default 0)")
    p.add_argument(
        "--keep-failures", action="store_true", help="also keep episodes where a subtask failed"
    )
    p.add_argument(
        "--noise-prob",
        type=float,
        default=None,
        help="per-step probability of an injected perturbation segment (default: the demo noise, 0.05)",
    )
    p.add_argument(
        "--video",
        type=int,
        default=0,
        metavar="K",
        help="write MP4s of the first K episodes with the gaze drawn",
    )
    p.add_argument(
        "--max-attempts",
        type=int,
        default=None,
        help="give up after this many rollouts (default 3 x num)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="deprecated: --config.task.KEY=VALUE",
    )
    p.add_argument(
        "--compression",
        default="gzip",
        choices=COMPRESSIONS,
        help="image chunk compression: gzip (smallest, default), lzf (faster to read), none "
        "(fastest when the file fits in RAM; 1,030 Pick demos at 256 px: up to 1,030 x 80 frames x 192 KiB = 16 GB)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p.parse_args(argv)


def main(argv=None) -> int:
    from dail_jax.runtime import guard

    return guard(_main, argv)  # a bad value or path: one line, exit 2 (--debug: the traceback)


def task_config(task: str, overrides, deprecated_set=()):
    """The task's default config with ``--config.task.KEY=VALUE`` overrides ([("task.KEY", text)],
    parsed by ``training.config.set_override``: a typo is the same one-line ConfigError as in
    experiments.train) and the deprecated ``--set KEY=VALUE`` ones, which mean the same."""
    if deprecated_set:
        print("warning: --set is deprecated; use --config.task.KEY=VALUE", file=sys.stderr)
    for kv in deprecated_set:
        k, sep, v = kv.partition("=")
        if not sep or not k:
            raise ConfigError(f"--set expects KEY=VALUE, got {kv!r}; use --config.task.KEY=VALUE")
        overrides = [*overrides, (f"task.{k}", v)]
    root = ml_collections.ConfigDict({"task": tasks.default_config(task)})
    cfg = apply_overrides(root, overrides).task
    cfg.unlock()  # as tasks.default_config gives it
    return cfg


def _main(argv) -> int:
    argv, overrides = take_overrides(argv, "task")
    args = parse_args(argv)
    from dail_jax.data import generate as demos  # heavy imports after --help

    # an unknown --task: generate's own one-line error
    cfg = task_config(args.task, overrides, args.set) if args.task in tasks.task_names() else None
    num = args.num if args.num is not None else tasks.paper_demo_count(args.task, cfg)
    s = demos.generate(
        args.task,
        num,
        args.out,
        batch_size=args.batch_size,
        image_size=args.image_size,
        seed=args.seed,
        keep_failures=args.keep_failures,
        noise_prob=args.noise_prob,
        video=args.video,
        max_attempts=args.max_attempts,
        progress=not args.no_progress,
        task_config=cfg,
        compression=args.compression,
        force=args.force,
    )
    print(s.line())
    for v in s.videos:
        print(f"video: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
