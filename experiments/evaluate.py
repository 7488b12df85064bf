"""Closed-loop evaluation of trained policies (or the scripted expert) on many initial positions.

    python -m experiments.evaluate --checkpoint runs/pick/transformer --task pick \\
        --num-episodes 1024 --out results/pick_transformer/
    python -m experiments.evaluate --checkpoint runs/pick/transformer --checkpoint runs/pick/baseline \\
        --task pick --out results/pick_compare/ --video 4
    python -m experiments.evaluate --task pick --policy expert --initial-positions random --seed 0 \\
        --num-episodes 256 --out results/pick_expert/
    python -m experiments.evaluate --checkpoint runs/knot/grasp --task knot_tying \\
        --config.task.init_subtask=grasp --config.task.last_subtask=grasp --out results/knot_grasp/

--config.task.KEY=VALUE (repeatable) edits the task config the episodes run with: the first
checkpoint's (the task's default one without a checkpoint), e.g. --config.task.episode_steps=60.

All logic lives in dail_jax.evaluation; see docs/EVALUATION.md for the protocol and outputs.
"""

import sys

if __name__ == "__main__":
    from dail_jax.evaluation.run import main

    sys.exit(main())
