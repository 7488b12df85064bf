"""The learning ladder's diagnostics (docs/TRAINING.md, "Why a policy fails").

# (1) do the recorded labels redo the demonstrations through the evaluator's action path?
python -m experiments.diagnose replay --dataset data/pick.h5 --episodes 64
python -m experiments.diagnose replay --dataset data/pick.h5 --which action --checkpoint runs/pick/t
# (4) open-loop errors on the validation frames (gaze px, action per dim, gripper accuracy)
python -m experiments.diagnose open-loop --checkpoint runs/pick/t
# (3) closed loop with the true gaze instead of the MDN's: python -m experiments.evaluate ... --gaze-source true
"""

import sys

if __name__ == "__main__":
    from dail_jax.evaluation.diagnose import main

    sys.exit(main())
