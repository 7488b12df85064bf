"""Diagnostics of a failing policy (docs/TRAINING.md, "Why a policy fails").

# do the recorded labels redo the demonstrations through the evaluator's action path?
python -m experiments.diagnose replay --dataset data/pick.h5 --episodes 64
python -m experiments.diagnose replay --dataset data/pick.h5 --which action --checkpoint runs/pick/t
# open-loop errors on the validation frames (gaze px, action per dim, gripper accuracy)
python -m experiments.diagnose open-loop --checkpoint runs/pick/t
# closed loop with the true gaze instead of the MDN's: python -m experiments.evaluate ... --gaze-source true
# where, closed loop, the policy leaves the demonstrations: per-step records of 8 fresh worlds
python -m experiments.diagnose trace --checkpoint runs/pick/t --episodes 8 --seed 1000 --npz trace.npz
"""

import sys

if __name__ == "__main__":
    from dail_jax.evaluation.diagnose import main

    sys.exit(main())
