"""What reaches the terminal: third-party solver output is kept off stdout.

Some solvers write to the process's standard output from C (HiGHS prints its banner on
every solve, even with ``output_flag = False``), below Python's ``sys.stdout``, so
``contextlib.redirect_stdout`` cannot stop it.  :func:`solver_output_off` redirects file
descriptor 1 itself, so that ``edopt ... --json`` prints exactly one JSON document.
"""
from __future__ import annotations

import contextlib
import ctypes
import os
import sys

__all__ = ["solver_output_off"]


def _flush_c_stdio() -> None:
    """fflush(NULL): text a C library buffered must land where fd 1 points *now*."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):  # pragma: no cover - no C runtime by that name
        pass


@contextlib.contextmanager
def solver_output_off():
    """Send everything written to file descriptor 1 inside the block to ``os.devnull``.

    Python's ``sys.stdout`` and the C stdio buffers are flushed on entry (so earlier
    output keeps its place) and on exit (so a solver's buffered banner is discarded, not
    printed after the restore).  Nestable; stderr is untouched (warnings, progress,
    errors still show).  Where fd 1 cannot be duplicated (no real stdout), a no-op.
    """
    try:
        sys.stdout.flush()
    except (AttributeError, OSError, ValueError):
        pass
    _flush_c_stdio()
    try:
        saved = os.dup(1)
    except OSError:  # pragma: no cover - fd 1 closed
        yield
        return
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        yield
    finally:
        try:
            sys.stdout.flush()
        except (AttributeError, OSError, ValueError):
            pass
        _flush_c_stdio()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)
