"""KnotTying (paper §IV-A, Table I): one policy per subtask dataset, PickUp (1,858 demos), Grasp
(2,251), PullOut (607) and ReleaseAndPick (1,950); the final stretch is programmed, not learnt.

Run (the arg names a subtask dataset, or ``full`` for one policy on full-episode demonstrations):
    python -m experiments.generate_demos --task knot_tying --num 2251 \
        --config.task.init_subtask=grasp --config.task.last_subtask=grasp --out data/knot_tying/grasp.h5
    python -m experiments.train --config experiments/configs/knot_tying.py:grasp \
        --config.dataset.path=data/knot_tying/grasp.h5 --workdir runs/knot/grasp
    python -m experiments.train --config experiments/configs/knot_tying.py:grasp,baseline \
        --config.dataset.path=data/knot_tying/grasp.h5 --workdir runs/knot/grasp_bl
    python -m experiments.train --config experiments/configs/knot_tying.py:pull_out,smoke --workdir /tmp/knot_smoke
    python -m experiments.train --config experiments/configs/knot_tying.py:full \
        --config.dataset.path=data/knot_tying_full.h5 --workdir runs/knot/full

Arg (comma list): exactly one dataset (pick_up | grasp | pull_out | release_and_pick | full),
optionally a scale (``smoke`` | ``cpu``, as in pick.py) and/or a model name. The dataset name
recorded in the checkpoint is ``knot_tying/<dataset>``. A subtask run trains only on that
subtask's steps (``dataset.subtask``); a ``full`` policy reads full-episode demonstrations
(``generate_demos --task knot_tying``: every step of all four subtasks) and is evaluated with
``evaluate --task knot_tying`` (full episodes from the initial layout). Evaluate a subtask policy
on its subtask with ``--config.task.init_subtask=S --config.task.last_subtask=S``.

What to expect: the paper reports success per subtask over 12 trials (§IV-C); its typical failure was
reaching for the wrong place on the rope. The task (rope, sampler, detectors, expert,
the programmed release) is ``dail_jax/tasks/knot_tying.py:default_config``, in ``c.task``.
"""

from dail_jax.tasks import KNOT_TYING_SUBTASKS
from dail_jax.training import config as config_lib


def get_config(arg=None):
    a = config_lib.parse_config_arg(
        arg, "knot_tying", datasets=KNOT_TYING_SUBTASKS + (config_lib.FULL_EPISODES,)
    )
    c = config_lib.base_config("knot_tying", dataset_name=f"knot_tying/{a.dataset}")
    # §IV-A: "... and 400 for KnotTying because KnotTying requires a more complicated policy".
    c.model.mlp_hidden = 400
    # Table I: "demonstrations were separately recorded for each subtask"; one policy per subtask
    # dataset, trained on that subtask's steps.
    if a.dataset != config_lib.FULL_EPISODES:
        c.dataset.subtask = a.dataset
    # The 90 / 10 train / validation split (§IV-A) is base_config's.
    return config_lib.apply_config_arg(c, a)
