"""Thin command-line entry points (``python -m experiments.<name>``); logic lives in ``dail_jax``."""

from dail_jax import runtime

# The one process set-up of every CLI (dail_jax/runtime.py), here because this package runs before
# any CLI module imports MJX or JAX: the MJX Warp hook, the persistent compile cache (a second run
# of the same config loads its compiled programs) and the XLA flags (XLA:CPU's scheduler off).
runtime.setup()
