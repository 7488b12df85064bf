"""Train the gaze predictor and a policy. All logic lives in dail_jax.training.loop.

    python -m experiments.train --config experiments/configs/pick.py --workdir runs/pick/transformer
    python -m experiments.train --config experiments/configs/pick.py:smoke \\
        --config.model.name=baseline --config.optim.lr=3e-4 --workdir /tmp/smoke

Any config field can be overridden with --config.<dotted.key>=<value>; a rerun
with the same --workdir resumes from its latest checkpoint. See docs/TRAINING.md.
Ctrl-C or SIGTERM: the current step finishes and is checkpointed, one line says where, exit 130
(a second Ctrl-C stops at once; the checkpoint before it stays).
A bad value, or a --workdir that is a file or a non-empty directory of something else, prints
one line and exits 2 before anything is compiled (--debug: the traceback).
"""

from __future__ import annotations

import sys

USAGE = (
    __doc__
    + """
flags:
  --config PATH[:ARG]        config file (experiments/configs/*.py); ARG e.g. smoke, baseline, pick_up
  --config.KEY=VALUE         override one config field (e.g. --config.train.num_epochs=10)
  --workdir DIR              run directory: checkpoints/, tb/ (TensorBoard), config.json,
                             learning_curve.json/.png with --config.train.eval_every=N
                             (new, empty, or a previous run's: nothing else is written into)
  --debug                    tracebacks instead of one-line errors

examples:
  # Pick at the CPU scale with a closed-loop learning curve every 500 steps on 32 fixed positions
  python -m experiments.train --config experiments/configs/pick.py:cpu \
      --config.dataset.path=data/pick_cpu.h5 --config.train.eval_every=500 --workdir runs/pick_cpu/t
"""
)


RUN_MARKERS = (
    "config.json",
    "checkpoints",
    "learning_curve.json",
)  # what dail_jax.training.loop writes first


def is_run_dir(path: str) -> bool:
    import os

    return os.path.isdir(path) and any(os.path.exists(os.path.join(path, m)) for m in RUN_MARKERS)


def check_run(cfg, workdir: str) -> None:
    """Before anything is read or compiled: config values, the workdir (new, empty or a previous
    run's; dail_jax.io's rule without --force: training adds files, it replaces no directory), and
    an absolute dataset.path, so config.json and the checkpoints name the file from any directory."""
    import os

    from dail_jax import io
    from dail_jax.training.config import check_config

    check_config(cfg)
    io.check_output(
        workdir,
        own=is_run_dir,
        flag="--workdir",
        tool="experiments.train",
        hint="choose another --workdir (a run directory holds config.json and checkpoints/)",
    )
    if cfg.dataset.path:
        cfg.dataset.path = os.path.abspath(os.path.expanduser(cfg.dataset.path))


def main(argv):
    if any(a in ("-h", "--help") for a in argv):
        print(USAGE)
        return 0
    from dail_jax.training.config import ConfigError, parse_command_line

    cfg, extra = parse_command_line(argv, extra=("workdir",))
    if "workdir" not in extra:
        raise ConfigError("missing --workdir DIR (where checkpoints and logs go)")
    check_run(cfg, extra["workdir"])
    from dail_jax.training.loop import TrainingDiverged, TrainingInterrupted, run

    try:
        from dail_jax.evaluation.curve import learning_curve_hook  # closed-loop learning curve

        hook = learning_curve_hook(cfg, extra["workdir"], progress=bool(cfg.train.progress))
        summary = run(cfg, extra["workdir"], closed_loop=hook)
    except TrainingDiverged as e:
        print(f"error: training stopped: {e}", file=sys.stderr)
        return 1
    except TrainingInterrupted as e:
        print(e, file=sys.stderr)
        return 130
    except (ValueError, OSError) as e:  # a run that cannot go on (data, resume): one line, exit 1
        from dail_jax.runtime import debugging, error_line

        if debugging():
            raise
        print(f"error: {error_line(e)}", file=sys.stderr)
        return 1
    val = summary["val"]
    print(
        f"done: step {summary['step']}"
        + (f", val loss {val['loss']:.5g}" if val else "")
        + (
            f", best checkpoint at step {summary['best_step']}"
            if summary["best_step"] is not None
            else ""
        )
    )
    return 0


if __name__ == "__main__":
    from dail_jax.training.config import main_guard

    sys.exit(main_guard(main))
