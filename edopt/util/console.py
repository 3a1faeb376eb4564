"""What reaches the terminal: third-party solver output is kept off stdout (the one copy).

Some solvers write to the process's standard output from C (HiGHS prints its banner on
every solve, even with ``output_flag = False``), below Python's ``sys.stdout``, so
``contextlib.redirect_stdout`` cannot stop it.  Both context managers here point file
descriptor 1 itself elsewhere (:func:`_fd1_to`): :func:`solver_output_off` discards
everything (so that ``edopt ... --json`` prints exactly one JSON document),
:func:`captured_output` keeps the text (or sends it to stderr) for the caller to report.
"""
from __future__ import annotations

import contextlib
import ctypes
import io
import os
import sys
import tempfile

__all__ = ["Captured", "captured_output", "solver_output_off"]


def _flush_c_stdio() -> None:
    """fflush(NULL): text a C library buffered must land where fd 1 points *now*."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):  # pragma: no cover - no C runtime by that name
        pass


def _flush_stdout() -> None:
    """Flush Python's ``sys.stdout`` (if it can be) and the C stdio buffers."""
    try:
        sys.stdout.flush()
    except (AttributeError, OSError, ValueError):
        pass
    _flush_c_stdio()


@contextlib.contextmanager
def _fd1_to(fd: int):
    """Point file descriptor 1 at ``fd`` inside the block.

    Python's ``sys.stdout`` and the C stdio buffers are flushed on entry (so earlier
    output keeps its place) and on exit, before fd 1 is restored (so what the block
    buffered goes to ``fd``, not after the restore).  Nestable.  Where fd 1 cannot be
    duplicated (no real stdout), a no-op.
    """
    _flush_stdout()
    try:
        saved = os.dup(1)
    except OSError:  # pragma: no cover - fd 1 closed: nothing can reach it
        yield
        return
    try:
        os.dup2(fd, 1)
        yield
    finally:
        _flush_stdout()
        os.dup2(saved, 1)
        os.close(saved)


@contextlib.contextmanager
def solver_output_off():
    """Send everything written to file descriptor 1 inside the block to ``os.devnull``.

    Python's ``sys.stdout`` and the C stdio buffers are flushed on entry (so earlier
    output keeps its place) and on exit (so a solver's buffered banner is discarded, not
    printed after the restore).  Nestable; stderr is untouched (warnings, progress,
    errors still show).  Where fd 1 cannot be duplicated (no real stdout), a no-op.
    """
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        with _fd1_to(null):
            yield
    finally:
        os.close(null)


class Captured:
    """What a :func:`captured_output` block wrote to stdout, in ``text`` once it ends."""

    def __init__(self) -> None:
        self.text = ""


@contextlib.contextmanager
def captured_output(*, to_stderr: bool = False):
    """Keep everything written to stdout inside the block off stdout.

    Solvers write banners and logs from C (HiGHS prints its banner even with
    ``output_flag`` off), so Python's ``sys.stdout`` is redirected and so is file
    descriptor 1.  The text is kept in the yielded object's ``text``, or sent to stderr
    with ``to_stderr`` (a ``verbose`` solve).  Process-wide while active: another thread's
    output in that time is captured too.
    """
    box = Captured()
    buf = io.StringIO()
    with tempfile.TemporaryFile() as tmp:
        with _fd1_to(2 if to_stderr else tmp.fileno()), \
                contextlib.redirect_stdout(sys.stderr if to_stderr else buf):
            yield box
        tmp.seek(0)
        box.text = tmp.read().decode(errors="replace")
    box.text += buf.getvalue()
