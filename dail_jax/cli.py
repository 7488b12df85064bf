"""Small helpers for the command-line entry points (``python -m experiments.*``).

The process set-up every CLI runs first (XLA flags, compile cache, the MJX Warp hook) lives in
``dail_jax.runtime``; ``experiments/__init__.py`` calls ``runtime.setup()``.

``guard(fn, argv)``: the one error shell of every CLI's ``main``. Expected failures (a bad value,
a refused or unwritable output path, an unreadable checkpoint or dataset: ``ValueError``, which
every dail_jax error class derives from, and ``OSError``) become one ``error: ...`` line on
stderr and exit status 2; a real bug keeps its traceback, and ``--debug`` (or
``DAIL_JAX_DEBUG=1``) shows the traceback of any failure.
"""

from __future__ import annotations

import os
import sys

# moved to dail_jax.runtime; still importable from here (benchmarks/evaluate.py uses it)
from dail_jax.runtime import quiet_mjx_warp, use_compile_cache  # noqa: F401


# ----------------------------------------------------------------------------- the error guard

DEBUG_FLAG = "--debug"
DEBUG_ENV = "DAIL_JAX_DEBUG"  # 1: as --debug


def debugging() -> bool:
    """True under ``--debug`` (``guard`` sets DAIL_JAX_DEBUG=1) or DAIL_JAX_DEBUG=1: a CLI that
    catches an error itself re-raises it, so the traceback shows."""
    return os.environ.get(DEBUG_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def error_line(e: BaseException) -> str:
    """One line for an expected failure: our own errors verbatim, OSError as 'path: reason', other
    libraries' ValueErrors with their type (they may be bugs: --debug shows the traceback)."""
    if isinstance(e, OSError) and e.strerror:
        where = f"{e.filename}: " if e.filename else ""
        return f"{where}{e.strerror}" + (f" -> {e.filename2}" if e.filename2 else "")
    text = (str(e).strip().splitlines() or [""])[0]
    if type(e).__module__.split(".")[0] == "dail_jax" or (isinstance(e, OSError) and text):
        return text or type(e).__name__
    return f"{type(e).__name__}: {text} (rerun with {DEBUG_FLAG} for the traceback)"


def guard(fn, argv=None, *, code: int = 2) -> int:
    """Run a CLI body ``fn(argv)`` so that an expected failure is one line, not a traceback.

    Expected: ``ValueError`` (every dail_jax error class derives from it: bad values, refused
    outputs, unreadable checkpoints or datasets) and ``OSError`` (paths) -> ``error: ...`` on
    stderr and exit status ``code``; Ctrl-C -> ``interrupted`` and 130. Anything else is a bug and
    keeps its traceback. ``--debug`` anywhere in ``argv`` (it is removed before ``fn`` sees it)
    or ``DAIL_JAX_DEBUG=1`` lets every exception through with its traceback.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if DEBUG_FLAG in argv:  # seen by the CLI's own handlers (debugging()) and its subprocesses
        argv = [a for a in argv if a != DEBUG_FLAG]
        old = os.environ.get(DEBUG_ENV)
        os.environ[DEBUG_ENV] = "1"
        try:
            return fn(argv)
        finally:
            if old is None:
                os.environ.pop(DEBUG_ENV, None)
            else:
                os.environ[DEBUG_ENV] = old
    if debugging():
        return fn(argv)
    try:
        return fn(argv)
    except (ValueError, OSError) as e:
        sys.stdout.flush()
        print(f"error: {error_line(e)}", file=sys.stderr)
        return code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
