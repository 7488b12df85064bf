"""KnotTying (paper Table I), trained per subtask dataset: pick_up (1,858 demos),
grasp (2,251), pull_out (607), release_and_pick (1,950). MLP hidden 400 (paper).

Run (the subtask is required):
    python -m experiments.train --config experiments/configs/knot_tying.py:pick_up --workdir runs/knot/pick_up
    python -m experiments.train --config experiments/configs/knot_tying.py:grasp,baseline --workdir runs/knot/grasp_bl
    python -m experiments.train --config experiments/configs/knot_tying.py:pull_out,smoke --workdir /tmp/knot_smoke

Arg (comma list): one subtask, optionally ``smoke`` and/or a model name.
The dataset name recorded in the checkpoint is ``knot_tying/<subtask>``.
Real data: --config.dataset.path=data/knot_tying/<subtask>.
"""

from dail_jax.config import KNOT_TYING_SUBTASKS, task_config


def get_config(arg=None):
    return task_config("knot_tying", arg, mlp_hidden=400, subtasks=KNOT_TYING_SUBTASKS)
