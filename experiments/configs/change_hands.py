"""ChangeHands (paper §IV-A, Table I): the left hand grasps the banana and stands it up, the right
hand regrasps it and flips it (bimanual).

Run:
    python -m experiments.generate_demos --task change_hands --num 256 --out data/change_hands.h5
    python -m experiments.train --config experiments/configs/change_hands.py \
        --config.dataset.path=data/change_hands.h5 --workdir runs/change_hands/transformer
    python -m experiments.train --config experiments/configs/change_hands.py:smoke --workdir /tmp/ch_smoke

Arg (comma list): a scale (``smoke`` | ``cpu``, as in pick.py) and/or a model name (transformer |
baseline | baseline_gap). Without a scale: the paper's (``base_config`` holds every field with its
paper value; this file sets only what ChangeHands changes).

What to expect: with only 256 demonstrations the validation loss flattens earlier than on Pick.
The paper reports success per subtask over 24 trials. The task (sampler, detectors,
expert, the idle arm) is ``dail_jax/tasks/change_hands.py:default_config``, in ``c.task``
(``--config.task.KEY=VALUE``).
"""

from dail_jax.training import config as config_lib


def get_config(arg=None):
    a = config_lib.parse_config_arg(arg, "change_hands")
    c = config_lib.base_config("change_hands", dataset_name="change_hands")
    # §IV-A: "The size of the MLP hidden layer is 200 for Pick, BoxPush and ChangeHands".
    c.model.mlp_hidden = 200
    # Table I: 256 demonstrations (25.1 min) in the training set, generate_demos --num's
    # default. The 90 / 10 train / validation split (§IV-A) is base_config's.
    return config_lib.apply_config_arg(c, a)
