"""The paper's experiments end to end, resumable stage by stage (logic: dail_jax/reproduce.py).

    python -m experiments.reproduce --scale smoke                 # CPU, minutes -> out/reproduce_smoke/RESULTS.md
    python -m experiments.reproduce --scale full --out runs/repro # GPU -> docs/RESULTS.md (rerun until done)
"""

import sys

from dail_jax.reproduce import main

if __name__ == "__main__":
  sys.exit(main())
