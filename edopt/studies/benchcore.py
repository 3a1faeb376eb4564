"""The shared parts of ``edopt bench``: a result :class:`Row`, the timer :func:`timed`
(median of runs after a warm-up), the benchmark graph :func:`bench_graph`, the machine's
description :func:`machine`, and where the repository's problems are (:data:`PROBLEMS_DIR`).
The benchmark groups live in :mod:`edopt.studies.bench` and :mod:`edopt.studies.bench_more`.
"""
from __future__ import annotations

import os
import platform
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

__all__ = ["Row", "timed", "timed_together", "bench_graph", "machine", "PROBLEMS_DIR", "SLOW_SINGLE_RUN"]

#: The repository's problems/ folder (two levels above this package), when the package
#: runs from a clone; absent in a plain install, where the rows that need it are skipped.
PROBLEMS_DIR = Path(__file__).resolve().parents[2] / "problems"
#: A route whose single (warm-up) run takes longer than this is timed once, and said so
#: (runs = 1 in the table): it keeps the full run near 8 minutes on 2 cores.
SLOW_SINGLE_RUN = 10.0


@dataclass
class Row:
    group: str
    size: int
    method: str
    seconds: float
    runs: int
    accuracy: str = ""
    ratio: float | None = None  # baseline time / this time (for the edopt route)
    note: str = ""
    extra: dict = field(default_factory=dict)


def timed(fn, repeat: int):
    """(median seconds, runs, last result); one warm-up call first (not timed)."""
    from ..util.console import solver_output_off

    with solver_output_off():  # HiGHS's banner must not reach the table (or --json)
        t0 = time.perf_counter()
        out = fn()
        first = time.perf_counter() - t0
        if first > SLOW_SINGLE_RUN:
            return first, 1, out
        ts = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            out = fn()
            ts.append(time.perf_counter() - t0)
    return statistics.median(ts), len(ts), out


def bench_graph(m, seed=1):
    from ..model.synth import random_strong_digraph
    e = random_strong_digraph(m, 3.0, seed=seed)
    return sp.csr_array((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m, m))


def machine() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    blas = "unknown"
    try:
        cfg = np.show_config(mode="dicts")
        b = cfg.get("Build Dependencies", {}).get("blas", {})
        blas = f"{b.get('name', '?')} {b.get('version', '')}".strip()
    except Exception:  # pragma: no cover - old numpy
        pass
    import cvxpy
    import scipy
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "scipy": scipy.__version__, "cvxpy": cvxpy.__version__,
            "blas": blas, "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE", "")}


def timed_together(fns, repeat: int):
    """[(median seconds, runs, last result)] of each of ``fns``, timed in turns: one
    warm-up each, then ``repeat`` rounds with the order rotated every round, so that every
    route's median sees the same stretches of a shared machine (whose speed drifts by up to
    2× over seconds; timed one after the other, a ratio of two routes took that drift in).
    A route whose warm-up exceeds SLOW_SINGLE_RUN is timed once, as :func:`timed` does."""
    from ..util.console import solver_output_off

    fns = list(fns)
    out, times, slow = [None] * len(fns), [[] for _ in fns], [False] * len(fns)
    with solver_output_off():
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            out[i] = fn()
            first = time.perf_counter() - t0
            if first > SLOW_SINGLE_RUN:
                slow[i], times[i] = True, [first]
        for r in range(repeat):
            for j in range(len(fns)):
                i = (j + r) % len(fns)
                if slow[i]:
                    continue
                t0 = time.perf_counter()
                out[i] = fns[i]()
                times[i].append(time.perf_counter() - t0)
    return [(statistics.median(ts), len(ts), o) for ts, o in zip(times, out)]
