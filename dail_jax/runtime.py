"""Process set-up, in one place: XLA flags, JAX's persistent compile cache, third-party noise.

Nothing here runs at import: ``import dail_jax`` changes no environment variable. An entry point
calls :func:`setup` once, before its first JAX computation (the CLIs through
``experiments/__init__.py``, the benchmark scripts and ``tests/conftest.py`` through
:func:`setup_xla`); a script or notebook that drives dail_jax itself does the same. Order
matters: XLA reads ``XLA_FLAGS`` once, when JAX creates its backend (the first computation),
and JAX reads ``JAX_COMPILATION_CACHE_DIR`` when it is imported; afterwards neither changes
anything.

``setup_xla()``: turns XLA:CPU's concurrency-optimized scheduler off unless ``XLA_FLAGS``
already names it (the user's setting wins). Why: with jaxlib 0.10.2 on the 2-core CPU that
scheduler gave MJX step programs a schedule whose thunks never completed: jit(vmap(env.step))
of the Pick scene at >= 32 worlds waited forever with every thread idle (16 worlds ran). With the
scheduler off the same call ran at 32 and a 128-world, 3-control-step scan ran in 1.2 s
(docs/BENCHMARKS.md, "XLA:CPU's concurrency-optimized scheduler hangs MJX batches").

``use_compile_cache()``: JAX's persistent compilation cache, so a second run with the same
config and shapes loads its compiled programs instead of compiling them again (the closed-loop
evaluator's 1,024-world program took 48 s to trace and compile on an H200, docs/EVALUATION.md).
It only sets environment variables, so a CLI that never imports JAX pays nothing.

``quiet_mjx_warp()``: importing ``mujoco.mjx`` without NVIDIA Warp installed makes
``mujoco/mjx/warp/__init__.py`` ``print()`` two lines to *stdout* ("Failed to import warp: ...",
"Failed to import mujoco_warp: ..."). Our CLIs run MJX's JAX backend, never the Warp one, so the
lines are noise, and they land in front of a one-line error or a ``--json`` summary. The hook
drops exactly those two lines, only while that one module executes, and passes any other output
through; warnings and logging are untouched. It is lazy: nothing is imported until a CLI itself
imports MJX (the deploy runtime and dataset tools never do).

``quiet_loggers(*names)``: a context that silences named third-party loggers around calls whose
notices are expected and not actionable.

``guard(fn, argv)``: the one error shell of every CLI's ``main``. Expected failures (a bad value,
a refused or unwritable output path, an unreadable checkpoint or dataset: ``ValueError``, which
every dail_jax error class derives from, and ``OSError``) become one ``error: ...`` line on
stderr and exit status 2; a real bug keeps its traceback, and ``--debug`` (or
``DAIL_JAX_DEBUG=1``) shows the traceback of any failure.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.machinery
import io
import logging
import os
import sys

# ----------------------------------------------------------------------------------- XLA flags

CPU_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"


def add_xla_flags(flags: str, unless: str, environ=os.environ) -> None:
    """Appends ``flags`` to ``XLA_FLAGS`` unless ``unless`` already appears there (the user's
    setting wins). XLA reads XLA_FLAGS once, when JAX creates a backend, so call this before the
    first JAX computation; afterwards it changes nothing."""
    current = environ.get("XLA_FLAGS", "")
    if unless not in current:
        environ["XLA_FLAGS"] = f"{current} {flags}".strip()


def setup_xla(environ=os.environ) -> None:
    """The XLA flags every dail_jax process runs with (today: XLA:CPU's scheduler off, see above)."""
    add_xla_flags(f"{CPU_SCHEDULER_FLAG}=false", unless=CPU_SCHEDULER_FLAG, environ=environ)


# ---------------------------------------------------------------------------- the compile cache

CACHE_SWITCH = "DAIL_JAX_COMPILE_CACHE"  # 0 / false / off: no persistent cache


def use_compile_cache(environ=os.environ) -> str | None:
    """Point JAX's persistent compilation cache at ``$XDG_CACHE_HOME/dail_jax/jax`` (default
    ``~/.cache``) unless ``JAX_COMPILATION_CACHE_DIR`` is already set (it wins) or
    ``DAIL_JAX_COMPILE_CACHE=0``. Returns the directory in use, or None. Call it before JAX is
    imported; after that it changes nothing."""
    if environ.get(CACHE_SWITCH, "1").strip().lower() in ("0", "false", "off", "no"):
        return None
    if "JAX_COMPILATION_CACHE_DIR" in environ:
        return environ["JAX_COMPILATION_CACHE_DIR"] or None
    base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    path = os.path.join(base, "dail_jax", "jax")
    environ["JAX_COMPILATION_CACHE_DIR"] = path  # JAX keeps programs that took >= 1 s to compile
    return path


# ------------------------------------------------------------------------- third-party noise

WARP_MODULE = "mujoco.mjx.warp"
WARP_MESSAGES = ("Failed to import warp:", "Failed to import mujoco_warp:")


def _filtered_stdout(text: str) -> str:
    return "".join(
        line for line in text.splitlines(keepends=True) if not line.startswith(WARP_MESSAGES)
    )


class _QuietLoader(importlib.abc.Loader):
    """Wraps the real loader of ``mujoco.mjx.warp``: runs it with stdout captured and filtered."""

    def __init__(self, loader):
        self._loader = loader

    def __getattr__(self, name):  # get_resource_reader, is_package, ...: the real loader's
        return getattr(self._loader, name)

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module):
        buf = io.StringIO()
        try:
            with contextlib.redirect_stdout(buf):
                self._loader.exec_module(module)
        finally:
            sys.stdout.write(_filtered_stdout(buf.getvalue()))


class _QuietFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path, target=None):
        if fullname != WARP_MODULE:
            return None
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is not None and spec.loader is not None:
            spec.loader = _QuietLoader(spec.loader)
        return spec


def quiet_mjx_warp() -> None:
    """Install the hook (idempotent); a no-op once ``mujoco.mjx.warp`` has been imported."""
    if WARP_MODULE in sys.modules or any(isinstance(f, _QuietFinder) for f in sys.meta_path):
        return
    sys.meta_path.insert(0, _QuietFinder())


@contextlib.contextmanager
def quiet_loggers(*names: str, level: int = logging.ERROR):
    """Raise the named loggers to ``level`` for the block, then restore their levels.

    Why: orbax logs "Given directory is read only" (absl, WARNING) for every read-only restore,
    and jax2onnx/onnx_ir log per-op notices during export; both buried real messages in
    ``make run`` and the reproduce log.
    """
    old = [(n, logging.getLogger(n).level) for n in names]
    for n in names:
        logging.getLogger(n).setLevel(level)
    try:
        yield
    finally:
        for n, lvl in old:
            logging.getLogger(n).setLevel(lvl)


# ------------------------------------------------------------------------------- entry points


def setup(compile_cache: bool = True) -> None:
    """What a CLI process needs before it imports MJX or computes with JAX: the MJX Warp hook, the
    persistent compile cache (``compile_cache``) and the XLA flags. Idempotent."""
    quiet_mjx_warp()  # MJX's "Failed to import warp" stdout lines would precede our one-line errors
    if compile_cache:
        use_compile_cache()  # a second run of the same config loads its compiled programs
    setup_xla()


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
