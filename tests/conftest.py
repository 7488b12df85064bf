"""Test-suite wide settings: CPU only, persistent XLA cache so MJX compiles once per run."""

import os

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "disable")

from dail_jax import runtime  # noqa: E402

# The XLA flags of every dail_jax process (XLA:CPU's scheduler off: MJX batches of >= 32 worlds
# hang without it), before the first JAX computation; subprocesses inherit them.
runtime.setup_xla()

import jax  # noqa: E402

_CACHE = os.environ.get(
    "JAX_COMPILATION_CACHE_DIR",
    os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".jax_cache"),
)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_collection_modifyitems(config, items):
    """xdist work units (make test's ``--dist loadgroup``): one per test file, so a file's module
    fixtures are built once, on one worker; a file that sets ``XDIST_GROUP`` shares its unit with
    the others that set the same name, and they run in collection order on one worker, so a
    program compiled by the first is a persistent-cache hit for the next instead of a second
    compile at the same time on the other worker."""
    for item in items:
        module = getattr(item, "module", None)
        group = getattr(module, "XDIST_GROUP", None) or item.nodeid.split("::")[0]
        item.add_marker(pytest.mark.xdist_group(group))
