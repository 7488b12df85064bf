"""KnotTying (paper Table I), trained per subtask dataset: pick_up (1,858 demos),
grasp (2,251), pull_out (607), release_and_pick (1,950). MLP hidden 400 (paper).

Run (a subtask dataset, or ``full`` for one policy on full-episode demonstrations, is required):
    python -m experiments.train --config experiments/configs/knot_tying.py:pick_up --workdir runs/knot/pick_up
    python -m experiments.train --config experiments/configs/knot_tying.py:grasp,baseline --workdir runs/knot/grasp_bl
    python -m experiments.train --config experiments/configs/knot_tying.py:pull_out,smoke --workdir /tmp/knot_smoke
    python -m experiments.train --config experiments/configs/knot_tying.py:full \
        --config.dataset.path=data/knot_tying_full.h5 --workdir runs/knot/full

Arg (comma list): one subtask or ``full``, optionally ``smoke`` and/or a model name.
The dataset name recorded in the checkpoint is ``knot_tying/<subtask>`` (``knot_tying/full``).
Real data: --config.dataset.path=data/knot_tying/<subtask>.h5 (per subtask:
``generate_demos --task knot_tying --config.task.init_subtask=S --config.task.last_subtask=S``), or a
full-episode file (``generate_demos --task knot_tying``, the default range: every step of all
four subtasks, the union of the four subtask datasets); evaluate the ``full`` policy with
``evaluate --task knot_tying`` (full episodes from the initial layout, 235 steps).
"""

from dail_jax.tasks import KNOT_TYING_SUBTASKS
from dail_jax.training.config import task_config


def get_config(arg=None):
    return task_config("knot_tying", arg, mlp_hidden=400, subtasks=KNOT_TYING_SUBTASKS)
