"""Regenerate the shipped CPU-scale Pick checkpoint (assets/pretrained/, evaluated by `make run`).

    python -m experiments.reproduce --scale cpu --out out/reproduce_cpu          # ~42 min on 2 CPU cores
    python -m experiments.make_pretrained --run out/reproduce_cpu/runs/pick/transformer_s0 \\
        --out assets/pretrained/pick_cpu_transformer

Writes params.npz (params in float16 + normalisation statistics, no optimiser state) and
pretrained.json (the run's config, dataset name and hash, step, the closed-loop results of the
run's evaluation stage when --results is given, and this command). See docs/TRAINING.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def main(argv=None) -> int:
    from dail_jax.runtime import guard

    argv = sys.argv[1:] if argv is None else list(argv)
    return guard(lambda a: _main(a, argv), argv)  # one line, exit 2, for a bad path or checkpoint


def _main(argv, command) -> int:
    p = argparse.ArgumentParser(
        prog="python -m experiments.make_pretrained",
        description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--run", required=True, help="training run directory (its checkpoints/)")
    p.add_argument(
        "--out",
        required=True,
        help="output directory (replaced only if it is a pretrained checkpoint; never otherwise)",
    )
    p.add_argument("--which", default="best", choices=("best", "latest"))
    p.add_argument(
        "--results",
        default=None,
        help="results.json of a closed-loop evaluation of this run, copied into the metadata",
    )
    p.add_argument(
        "--max-mb",
        type=float,
        default=2.0,
        help="refuse an artifact larger than this (default 2 MB)",
    )
    args = p.parse_args(argv)
    from dail_jax import io
    from dail_jax.training import loop as train

    if not os.path.isdir(os.path.join(args.run, "checkpoints")):
        print(f"error: {args.run} has no checkpoints/; pass a training --workdir", file=sys.stderr)
        return 2
    # train.save_pretrained replaces only a previous pretrained checkpoint; say so before the restore
    io.check_output(
        args.out,
        own=train.is_pretrained,
        tool="experiments.make_pretrained",
        hint="choose another --out",
    )
    extra = {
        "command": "python -m experiments.make_pretrained "
        + " ".join(c for c in command if c != "--debug")
    }
    curve = os.path.join(args.run, "learning_curve.json")
    if os.path.isfile(curve):
        with open(curve) as f:
            extra["learning_curve"] = json.load(f)
    if args.results:
        with open(args.results) as f:
            res = json.load(f)
        extra["closed_loop"] = {
            k: res.get(k) for k in ("num_episodes", "seed", "steps", "initial_positions", "device")
        }
        extra["closed_loop"]["models"] = [
            {k: m.get(k) for k in ("label", "subtasks", "all", "failure_counts")}
            for m in res.get("models", [])
        ]
    try:
        doc = train.save_pretrained(args.run, args.out, which=args.which, extra=extra)
    except (OSError, ValueError):
        raise  # one line from the guard
    except (
        Exception
    ) as e:  # a corrupt or incomplete orbax checkpoint: the storage library's own error
        print(
            f"error: cannot restore the {args.which} checkpoint of {args.run}: {type(e).__name__}: "
            f"{(str(e).splitlines() or [''])[0][:200]}",
            file=sys.stderr,
        )
        return 2
    size = sum(os.path.getsize(os.path.join(args.out, f)) for f in os.listdir(args.out)) / 1e6
    if size > args.max_mb:
        print(
            f"error: {args.out} is {size:.1f} MB, more than --max-mb {args.max_mb:g}",
            file=sys.stderr,
        )
        return 2
    print(
        f"wrote {args.out} ({size:.2f} MB): step {doc['step']} of {args.run}, dataset {doc['dataset']['name']} "
        f"(hash {doc['dataset']['hash']})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
