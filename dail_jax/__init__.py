"""dail_jax: Transformer-based deep imitation learning for dual-arm manipulation in JAX/MJX."""

import os

__version__ = "0.1.0"


def add_xla_flags(flags: str, unless: str) -> None:
  """Appends ``flags`` to ``XLA_FLAGS`` unless ``unless`` already appears there (the user's
  setting wins). XLA reads XLA_FLAGS once, when JAX creates a backend, so call this before the
  first JAX computation; afterwards it changes nothing."""
  current = os.environ.get("XLA_FLAGS", "")
  if unless not in current:
    os.environ["XLA_FLAGS"] = f"{current} {flags}".strip()


# Why: with jaxlib 0.10.2 on the 2-core CPU, XLA:CPU's concurrency-optimized scheduler (on by
# default) gave MJX step programs a schedule whose thunks never completed: jit(vmap(env.step))
# of the Pick scene at >= 32 worlds waited forever with every thread idle (16 worlds ran).
# With the scheduler off the same call ran at 32 and a 128-world, 3-control-step scan ran in
# 1.2 s (docs/BENCHMARKS.md, "CPU hang").
CPU_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
add_xla_flags(f"{CPU_SCHEDULER_FLAG}=false", unless=CPU_SCHEDULER_FLAG)
