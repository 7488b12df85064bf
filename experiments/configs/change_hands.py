"""ChangeHands (paper Table I: 256 demos): hand an object from one gripper to the other (bimanual).

Run:
    python -m experiments.train --config experiments/configs/change_hands.py --workdir runs/change_hands/transformer
    python -m experiments.train --config experiments/configs/change_hands.py:smoke --workdir /tmp/ch_smoke

Arg (comma list): ``smoke`` and/or a model name (transformer | baseline | baseline_gap).
Real data: --config.dataset.path=data/change_hands. Paper hyper-parameters, MLP hidden 200.
With only 256 demos expect validation loss to flatten earlier than on pick.
"""

from dail_jax.training.config import task_config


def get_config(arg=None):
    return task_config("change_hands", arg, mlp_hidden=200)
