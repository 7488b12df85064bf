"""Pick (paper §IV-A, Table I): the left arm picks up the apple, then the right arm the orange.

Run:
    python -m experiments.generate_demos --task pick --num 1030 --out data/pick.h5
    python -m experiments.train --config experiments/configs/pick.py \
        --config.dataset.path=data/pick.h5 --workdir runs/pick/transformer
    python -m experiments.train --config experiments/configs/pick.py:baseline \
        --config.dataset.path=data/pick.h5 --workdir runs/pick/baseline
    python -m experiments.train --config experiments/configs/pick.py:smoke --workdir /tmp/pick_smoke
    python -m experiments.train --config experiments/configs/pick.py:cpu \
        --config.dataset.path=data/pick_cpu.h5 --workdir runs/pick_cpu/transformer

Arg (comma list): a scale, ``smoke`` (64 px images, a 16 px crop, tiny widths, synthetic data
without --config.dataset.path, 2 epochs: seconds of training on CPU after ~20 s of compiling) or
``cpu`` (the CPU learning scale, ``dail_jax.training.config.apply_cpu``: 64 px images of
``generate_demos --image-size 64``, 12,000 steps at lr 1e-3 cosine), and/or a model name
(transformer | baseline | baseline_gap; the same as --config.model.name=...). Without a scale:
the paper's (256 px, RAdam at lr 1e-5, batch 64); ``dail_jax.training.config.base_config`` holds
every field with its paper value, and this file sets only what Pick changes.

What to expect: the policy loss falls steadily and the gaze NLL goes negative as the MDN sharpens.
At the ``cpu`` scale (``experiments.reproduce --scale cpu``: one 6,000-step gaze network and
12,000-step policies) the Transformer reached apple ~95 % and orange ~86-89 % on 256 fresh
positions, the baseline 87 % / 60 % (docs/TRAINING.md, docs/REPRODUCE.md).
The task itself (sampler ranges, detectors, the scripted expert, the idle arm's motion) is
``dail_jax/tasks/pick.py:default_config``, in ``c.task``: ``--config.task.KEY=VALUE`` edits it,
e.g. --config.task.episode_steps=150.
"""

from dail_jax.training import config as config_lib


def get_config(arg=None):
    a = config_lib.parse_config_arg(arg, "pick")
    c = config_lib.base_config("pick", dataset_name="pick")
    # §IV-A: "The size of the MLP hidden layer is 200 for Pick, BoxPush and ChangeHands".
    c.model.mlp_hidden = 200
    # Table I: 1,030 demonstrations (85.4 min) in the training set, generate_demos --num's
    # default. The 90 / 10 train / validation split (§IV-A) is base_config's.
    return config_lib.apply_config_arg(c, a)
