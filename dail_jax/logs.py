"""Silencing third-party loggers around calls whose notices are expected and not actionable."""

from __future__ import annotations

import contextlib
import logging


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
