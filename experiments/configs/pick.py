"""Pick (paper Table I: 1,030 demos): left arm picks the apple, right arm the orange.

Run:
    python -m experiments.train --config experiments/configs/pick.py --workdir runs/pick/transformer
    python -m experiments.train --config experiments/configs/pick.py:baseline --workdir runs/pick/baseline
    python -m experiments.train --config experiments/configs/pick.py:smoke --workdir /tmp/pick_smoke

    python -m experiments.train --config experiments/configs/pick.py:cpu \
        --config.dataset.path=data/pick_cpu.h5 --workdir runs/pick_cpu/transformer

Arg (comma list): ``smoke`` (64x64 images, 16x16 crop, tiny widths, synthetic data,
2 epochs: a few seconds of training on CPU after ~20 s of compiling), ``cpu`` (the CPU
learning scale, dail_jax.training.config.apply_cpu: 64 px images of real demos from
``generate_demos --image-size 64``, 16 px crop with three conv blocks, the paper's widths
otherwise, lr 1e-3 cosine, 12,000 steps, 1 px gaze augmentation, a closed-loop learning curve
every 2,400 steps on 32 positions; ``experiments.reproduce --scale cpu`` trains it as one
6,000-step gaze network and 12,000-step policies (--config.train.parts); expect apple and orange to
reach ~95 % / ~86-89 % on 256 fresh positions at the end (two runs; the learning curves and
the numbers in docs/TRAINING.md) and/or a model name (transformer |
baseline | baseline_gap; same as --config.model.name=...).
Real data: --config.dataset.path=data/pick (HDF5 episodes from dail_jax.data);
without it the synthetic provider is used. Expect the policy loss to fall steadily
and the gaze NLL to go negative as the MDN sharpens; paper hyper-parameters
(RAdam, lr 1e-5, batch 64 per device, MLP hidden 200).
"""

from dail_jax.training.config import task_config


def get_config(arg=None):
    return task_config("pick", arg, mlp_hidden=200)
