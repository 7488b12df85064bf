"""The paper's experiments end to end, resumable stage by stage (logic: dail_jax/reproduce/pipeline.py).

python -m experiments.reproduce --scale smoke --tasks pick --video 1   # `make run`: CPU, minutes
python -m experiments.reproduce --scale smoke --tasks knot_tying       # CPU, long: 16 models
timeout 590 python -m experiments.reproduce --scale full --out runs/reproduce --max-seconds 420
    # GPU -> docs/RESULTS.md; repeat until it prints 'results:' (docs/REPRODUCE.md)
"""

import sys

from dail_jax.reproduce.pipeline import main

if __name__ == "__main__":
    from dail_jax.runtime import guard

    sys.exit(
        guard(main)
    )  # an unexpected bad path or value: one line, exit 2 (--debug: the traceback)
