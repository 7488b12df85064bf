"""Thin command-line entry points (``python -m experiments.<name>``); logic lives in ``dail_jax``."""

from dail_jax.cli import quiet_mjx_warp, use_compile_cache

quiet_mjx_warp()  # MJX's "Failed to import warp" stdout lines would precede our one-line errors
use_compile_cache()  # a second run of the same config loads its compiled programs
