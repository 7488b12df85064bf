"""Batched closed-loop evaluation (docs/EVALUATION.md).

core.Evaluator      one jitted lax.scan over control steps for a chunk of worlds
inputs              checkpoints (validated) and initial positions (dataset / random)
report, plots       scoring (Wilson CIs, paired comparisons) and output files
run                 orchestration + the CLI behind ``python -m experiments.evaluate``
"""

from dail_jax.evaluation.core import (  # noqa: F401
    SOURCES,
    ActionOverride,
    ComposedOverride,
    EvalError,
    Evaluator,
    ReleaseOverride,
    Starts,
)
