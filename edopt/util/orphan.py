"""A worker process that ends when its parent dies (no orphans left running).

:func:`exit_with_parent` starts a daemon thread that polls ``os.getppid()`` and ends the
process (``os._exit``) as soon as it differs from the parent it was started for: a parent
killed by SIGKILL cannot tell its children, but a child's parent id changes at once (to
init or a subreaper) when its parent dies (POSIX; on Windows the id does not change and
the watch never fires).  Polling needs no ``prctl`` (Linux only), and a thread keeps
watching while the worker's own code computes or blocks.
Used by the ``tcp`` agent processes (:mod:`edopt.run.agents`) and by a sweep's pool
workers (:mod:`edopt.studies.sweep.executors`).
"""
from __future__ import annotations

import os
import sys
import threading
import time

__all__ = ["exit_with_parent", "ORPHAN_EXIT"]

#: The exit status of a worker that ended because its parent died.
ORPHAN_EXIT = 3


def exit_with_parent(parent: int | None = None, *, interval: float = 0.5,
                     what: str = "edopt worker") -> threading.Thread | None:
    """End this process (status :data:`ORPHAN_EXIT`) when its parent ``parent`` is gone.

    ``parent`` is the pid of the parent the process was started by (default: the current
    parent); pass it explicitly from the parent, so a parent that died before the call is
    noticed too.  The check runs every ``interval`` seconds in a daemon thread, which is
    returned (None when ``parent`` is not a pid).
    """
    parent = os.getppid() if parent is None else int(parent)
    if parent <= 1:  # started by init: there is no parent to outlive
        return None

    def watch():
        while True:
            if os.getppid() != parent:
                try:
                    sys.stderr.write(f"{what} {os.getpid()}: parent {parent} is gone; exiting\n")
                    sys.stderr.flush()
                finally:
                    os._exit(ORPHAN_EXIT)
            time.sleep(interval)

    t = threading.Thread(target=watch, name="edopt-exit-with-parent", daemon=True)
    t.start()
    return t
