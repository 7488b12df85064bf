"""Train the gaze predictor and a policy. All logic lives in dail_jax.train.

    python -m experiments.train --config experiments/configs/pick.py --workdir runs/pick/transformer
    python -m experiments.train --config experiments/configs/pick.py:smoke \\
        --config.model.name=baseline --config.optim.lr=3e-4 --workdir /tmp/smoke

Any config field can be overridden with --config.<dotted.key>=<value>; a rerun
with the same --workdir resumes from its latest checkpoint. See docs/TRAINING.md.
"""

from __future__ import annotations

import sys

USAGE = __doc__ + """
flags:
  --config PATH[:ARG]        config file (experiments/configs/*.py); ARG e.g. smoke, baseline, pick_up
  --config.KEY=VALUE         override one config field (e.g. --config.train.num_epochs=10)
  --workdir DIR              run directory: checkpoints/, tb/ (TensorBoard), config.json,
                             learning_curve.json/.png with --config.train.eval_every=N

examples:
  # Pick at the CPU scale with a closed-loop learning curve every 500 steps on 32 fixed positions
  python -m experiments.train --config experiments/configs/pick.py:cpu \
      --config.dataset.path=data/pick_cpu.h5 --config.train.eval_every=500 --workdir runs/pick_cpu/t
"""


def main(argv):
    if any(a in ("-h", "--help") for a in argv):
        print(USAGE)
        return 0
    from dail_jax.config import ConfigError, parse_command_line

    cfg, extra = parse_command_line(argv, extra=("workdir",))
    if "workdir" not in extra:
        raise ConfigError("missing --workdir DIR (where checkpoints and logs go)")
    from dail_jax.train import TrainingDiverged, run

    try:
        from dail_jax.evaluation.curve import learning_curve_hook  # closed-loop learning curve
        hook = learning_curve_hook(cfg, extra["workdir"], progress=bool(cfg.train.progress))
        summary = run(cfg, extra["workdir"], closed_loop=hook)
    except TrainingDiverged as e:
        print(f"error: training stopped: {e}", file=sys.stderr)
        return 1
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        return 1
    val = summary["val"]
    print(f"done: step {summary['step']}"
          + (f", val loss {val['loss']:.5g}" if val else "")
          + (f", best checkpoint at step {summary['best_step']}" if summary["best_step"] is not None else ""))
    return 0


if __name__ == "__main__":
    from dail_jax.config import main_guard

    sys.exit(main_guard(main))
