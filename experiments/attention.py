"""Attention analysis of a trained Transformer policy (paper Sec. V-D, Figs. 6-8).

    python -m experiments.attention --checkpoint runs/pick/transformer --task pick --num-episodes 256 --out results/pick_attention
    python -m experiments.attention --checkpoint runs/pick/transformer --task pick --offline --out results/pick_attention_offline

Closed loop (default): the policy drives the simulation from --initial-positions; --offline:
the policy sees the recorded inputs of the dataset's validation episodes. Writes
attention.json, attention_by_subtask.png and attention_time_series.png (atomically).
attention.json's ``contrasts``: one counted contrast per task (Pick: working arm - idle arm;
BoxPush: set arms - image, push image - arms) with its per-subtask parts and two nulls, a
random-initialised Transformer (--null-seed) on the same inputs and the trained attention with
shuffled subtask boundaries; the summary line gives the verdict (reproduced only above both).
"""

from __future__ import annotations

import sys

from dail_jax.analysis.collect import main

if __name__ == "__main__":
    sys.exit(main())
