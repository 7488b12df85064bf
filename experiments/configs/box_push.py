"""BoxPush (paper §IV-A, Table I): both arms push a box to a goal pose (goal-coordinated).

Run:
    python -m experiments.generate_demos --task box_push --num 460 --out data/box_push.h5
    python -m experiments.train --config experiments/configs/box_push.py \
        --config.dataset.path=data/box_push.h5 --workdir runs/box_push/transformer
    python -m experiments.train --config experiments/configs/box_push.py:baseline \
        --config.dataset.path=data/box_push.h5 --workdir runs/box_push/baseline
    python -m experiments.train --config experiments/configs/box_push.py:smoke --workdir /tmp/bp_smoke

Arg (comma list): a scale (``smoke`` | ``cpu``, as in pick.py) and/or a model name (transformer |
baseline | baseline_gap). Without a scale: the paper's (``base_config`` holds every field with its
paper value; this file sets only what BoxPush changes).

What to expect: the same loss behaviour as pick.py. The paper's measure is the box's final pose,
not a success rate (Table II, median of 24 trials: orientation error 1.99 deg for the Transformer
vs 9.57 for the baseline; corner errors 21.3 / 12.2 mm vs 35.7 / 36.4 mm); ``experiments.evaluate``
reports the same three errors. The task (sampler, goal, detectors, expert) is
``dail_jax/tasks/box_push.py:default_config``, in ``c.task`` (``--config.task.KEY=VALUE``).
"""

from dail_jax.training import config as config_lib


def get_config(arg=None):
    a = config_lib.parse_config_arg(arg, "box_push")
    c = config_lib.base_config("box_push", dataset_name="box_push")
    # §IV-A: "The size of the MLP hidden layer is 200 for Pick, BoxPush and ChangeHands".
    c.model.mlp_hidden = 200
    # Table I: 460 demonstrations (53.8 min) in the training set, generate_demos --num's
    # default. The 90 / 10 train / validation split (§IV-A) is base_config's.
    return config_lib.apply_config_arg(c, a)
