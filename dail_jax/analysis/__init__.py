"""Attention analysis (docs/EVALUATION.md, "Attention").

rollout     attention rollout (Abnar & Zuidema 2020) and the paper's per-input-domain sums
collect     per-step attention of a trained Transformer (closed loop or offline), aggregated by
            subtask against two nulls, and its figures
"""
