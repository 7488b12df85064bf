"""Closed-loop success vs. the idle arm's distraction (a scripted partner drives the idle arm at K
times the demonstrations' idle motion; the policy drives the working arm).

    python -m experiments.distraction --task pick --checkpoint runs/pick/transformer \\
        --checkpoint runs/pick/baseline --scales 0,1,2,4 --num-episodes 1024 --seed 1000 --out results/distraction

All logic lives in dail_jax.evaluation.distraction; docs/EVALUATION.md, "Distraction".
"""

import sys

if __name__ == "__main__":
    from dail_jax.evaluation.distraction import main

    sys.exit(main())
