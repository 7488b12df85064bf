"""DAgger with the scripted expert: the policy drives, the expert labels (docs/TRAINING.md).

python -m experiments.dagger --task pick --checkpoint runs/pick/t --demos data/pick.h5 \
    --out runs/pick/dagger --iterations 2 --episodes 64 --train-set train.max_steps=1000
"""

import sys

if __name__ == "__main__":
    from dail_jax.evaluation.dagger import main

    sys.exit(main())
