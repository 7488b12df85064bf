"""BoxPush (paper Table I: 460 demos): both arms push a box together (goal-coordinated).

Run:
    python -m experiments.train --config experiments/configs/box_push.py --workdir runs/box_push/transformer
    python -m experiments.train --config experiments/configs/box_push.py:smoke --workdir /tmp/box_push_smoke

Arg (comma list): ``smoke`` and/or a model name (transformer | baseline | baseline_gap).
Real data: --config.dataset.path=data/box_push. Paper hyper-parameters, MLP hidden 200.
Expect the same loss behaviour as pick.py (policy loss falls, gaze NLL goes negative).
"""

from dail_jax.training.config import task_config


def get_config(arg=None):
    return task_config("box_push", arg, mlp_hidden=200)
