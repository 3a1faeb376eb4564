"""Progress of long runs, one line on stderr.

The library reports progress through a plain callable, so it never prints by itself::

    progress(done: int, total: int, what: str) -> None

``done`` of ``total`` units of ``what`` are finished (``what`` names the unit and the
stage, e.g. ``"simulate: segments"``).  A stage calls it once with ``done = 0`` when it
starts and after each unit; ``None`` (the default everywhere) means no reporting.
:class:`Progress` is the command line's reporter: it stays silent for runs shorter than
``delay`` seconds, rewrites one line on a terminal and writes at most one line per
``interval`` seconds elsewhere (a log file, each line ending in a newline and starting with
``edopt:``); ``line`` and ``rewrite`` give a study (the sweep) its own line, rewritten in
place on a terminal; ``hold`` writes a stage line that began during the delay once the
delay is over, so a stage that starts early and lasts long is still shown.

Inside one unit, a long computation may report its fraction done, ``fn(fraction)`` with
0 <= fraction <= 1; :class:`Fraction` throttles such a callable to one call per percent.
"""
from __future__ import annotations

import sys
import threading
import time
from typing import Callable, Protocol, TextIO

__all__ = ["ProgressCallback", "Progress", "Fraction", "report"]


class ProgressCallback(Protocol):
    def __call__(self, done: int, total: int, what: str) -> None: ...


def report(progress: ProgressCallback | None, done: int, total: int, what: str) -> None:
    """Call ``progress`` if there is one (the library's side of the protocol)."""
    if progress is not None:
        progress(done, total, what)


class Fraction:
    """``fn(fraction)`` called each time the fraction done has grown by ``step`` (1 %), and
    once more at the end (``force=True``); the fraction is clipped to [0, 1].  ``fn`` None:
    a silent reporter.
    """

    def __init__(self, fn: Callable[[float], None] | None, step: float = 0.01):
        self.fn, self.step, self.last = fn, step, -1.0

    def __call__(self, f: float, force: bool = False) -> None:
        if self.fn is not None and (force or f >= self.last + self.step):
            self.last = f
            self.fn(min(1.0, max(0.0, float(f))))


class Progress:
    """A progress line on ``stream`` (stderr), shown only once a run takes ``delay`` s.

    Parameters
    ----------
    stream : file, optional
        Where the line goes (default ``sys.stderr`` at call time).
    enabled : bool
        False: a silent reporter (``--quiet``, ``--json``).
    delay : float, optional
        Seconds after creation before the first line [s] (default :attr:`DELAY`, 2 s):
        short runs print nothing.
    interval : float, optional
        Least time between two lines on a non-terminal stream [s] (default
        :attr:`INTERVAL`, 1 s); the last unit of a stage is always shown.
    clock : callable
        Seconds now (injectable for tests).
    line : callable, optional
        ``line(done, total, what, elapsed) -> str``, the text of a line (``elapsed`` [s]
        since creation); default ``"edopt: {prefix}{what} {done}/{total} ({elapsed} s)"``.
    rewrite : bool, optional
        True: on a terminal every line rewrites the last one with ``"\r"``, at most one per
        ``interval``, and :meth:`close` ends it with a newline (it stays on the screen); off
        a terminal one line per ``interval``, each ending in a newline and starting with
        ``edopt:`` (added to a ``line`` that lacks it).  None (default): rewrite on a
        terminal only, and clear the line on :meth:`close`.
    hold : bool
        True: the last line held back by ``delay`` is written when the delay ends (from a
        daemon timer, cancelled by :meth:`close`), on any stream: the command line's
        ``verify``, whose stages (planning, the run, verifying) each report once when they
        start.  False (default): a line within the delay is dropped.
    """

    #: Defaults of ``delay`` and ``interval`` [s].
    DELAY = 2.0
    INTERVAL = 1.0

    def __init__(self, stream: TextIO | None = None, *, enabled: bool = True,
                 delay: float | None = None, interval: float | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 line: Callable[[int, int, str, float], str] | None = None,
                 rewrite: bool | None = None, hold: bool = False):
        self._stream = stream
        self.enabled = enabled
        self.delay = self.DELAY if delay is None else delay
        self.interval = self.INTERVAL if interval is None else interval
        self._clock = clock
        self._t0 = clock()
        self._last = None  # time of the last line written
        self._width = 0  # length of the line on a terminal (to clear it)
        self.prefix = ""  # e.g. the file being processed: "case2.toml: "
        self._line = line
        self.rewrite = rewrite
        self.hold = hold
        self._held = None  # (done, total, what) held back by the delay
        self._timer = None
        self._lock = threading.Lock()

    @property
    def stream(self) -> TextIO:
        return self._stream if self._stream is not None else sys.stderr

    def _tty(self) -> bool:
        try:
            return self.stream.isatty()
        except (AttributeError, ValueError):
            return False

    def __call__(self, done: int, total: int, what: str) -> None:
        if not self.enabled:
            return
        with self._lock:
            now = self._clock()
            if now - self._t0 < self.delay:
                if self.hold:
                    self._held = (done, total, what)
                    self._arm(self.delay - (now - self._t0))
                return
            self._held = None
            self._write(done, total, what, now)

    def _arm(self, wait: float) -> None:
        """Start the timer that writes the held line when the delay ends (once)."""
        if self._timer is None:
            self._timer = threading.Timer(max(wait, 0.0), self._release)
            self._timer.daemon = True
            self._timer.start()

    def _release(self) -> None:
        with self._lock:
            held, self._held = self._held, None
            if held is not None and self.enabled:
                self._write(*held, self._clock())

    def _write(self, done: int, total: int, what: str, now: float) -> None:
        tty = self._tty()
        final = total > 0 and done >= total
        throttled = self.rewrite or not tty
        if throttled and self._last is not None and now - self._last < self.interval and not final:
            return
        line = self._text(done, total, what, now - self._t0)
        try:
            if self.rewrite and tty:
                self.stream.write("\r" + line)
            elif tty:
                self.stream.write("\r" + line.ljust(self._width))
                self._width = len(line)
            else:
                self.stream.write(line if line.startswith("edopt:") else "edopt: " + line)
                self.stream.write("\n")
            self.stream.flush()
        except (OSError, ValueError):  # a closed stderr must not stop the run
            self.enabled = False
        self._last = now

    def _text(self, done: int, total: int, what: str, elapsed: float) -> str:
        if self._line is not None:
            return self._line(done, total, what, elapsed)
        count = f" {done}/{total}" if total > 0 else ""
        return f"edopt: {self.prefix}{what}{count} ({elapsed:.0f} s)"

    def close(self) -> None:
        """Clear the terminal line (the results print on a clean screen); with ``rewrite``,
        end the line with a newline instead (a terminal's; elsewhere every line has one).
        A held line not yet written is dropped (the run ended within the delay)."""
        with self._lock:
            self._held = None
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None
        if self.rewrite:
            if self.enabled and self._last is not None and self._tty():
                try:
                    self.stream.write("\n")
                    self.stream.flush()
                except (OSError, ValueError):
                    pass
            return
        if self.enabled and self._width and self._tty():
            try:
                self.stream.write("\r" + " " * self._width + "\r")
                self.stream.flush()
            except (OSError, ValueError):
                pass
        self._width = 0
