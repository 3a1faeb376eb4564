"""The continuous-time execution model: the closed-loop scheme run on a :class:`Plan`.

``simulate(problem, plan)`` propagates the loop of :mod:`edopt.run.loop` segment by
segment (the route chosen by :mod:`edopt.run.propagate`) with the weights the plan put in
force, applies the events' load steps by edopt's local injection, and returns a frozen
:class:`Trajectory`.  It designs nothing and solves nothing: the weights, targets and
certificates come from the plan.

**Load changes** (the paper is silent: eq. (pm1) has no load term).  edopt's choice: each
agent meters the load at its own bus, and the estimator integrates the *measured local
mismatch* ΔP_i = d_i − P_i instead of only −P_i.  A load step Δd_i is therefore an impulse
in ḋ: a follower adds Δd_i to its χ_i, the flexible agent adds its Δd_f to the subgrid's
P_M,j.  Both are local, one-shot actions a real VPP's agents can run, and they keep the
estimator's invariant 𝒬ᵀ(χ − ΔP) + P_M (Theorem TH21) unchanged, so every subgrid returns
to balance.  The invariant is conserved between events only if 1ᵀL_j = 0 (balanced
intra-cluster digraphs); the plan warns when that fails.

:func:`run_inputs` checks the inputs every execution model starts from (the sampled model
and the agents use it too).
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..errors import OptionError
from ..model.problem import Problem
from ..util.progress import report as report_progress
from .loop import (closed_loop, in_power_coordinates, invariant, power_coordinates, split_state,
                   step_membership)
from .propagate import propagate, resolve_method
from .trajectory import LIMIT_TOL, SegmentRun, Trajectory

__all__ = ["simulate", "run_inputs", "inject_loads", "MAX_OUTPUT_BYTES", "output_bytes"]

#: The largest output an execution model may build [bytes] (4 GiB): states × output
#: columns × 8 bytes, estimated by :func:`output_bytes` before any work; a run above it is
#: refused with an OptionError naming the estimate and the step that would fit (``--dt``).
MAX_OUTPUT_BYTES = 4 * 2**30


def _grid(t0: float, t1: float, dt: float, extra) -> np.ndarray:
    k = max(int(np.ceil((t1 - t0) / dt - 1e-9)), 1)
    base = t0 + (t1 - t0) * np.arange(k + 1) / k
    ex = [t for t in extra if t0 < t < t1]
    return np.unique(np.concatenate([base, ex]))


def output_bytes(problem: Problem, times, dt: float) -> tuple[int, int]:
    """The output's estimated size: (output columns, bytes = states × columns × 8).

    The columns are each segment's grid of step ``dt`` (both ends), plus the requested
    ``times`` and, for the sampled model, each event instant once more; an upper bound of
    every model's columns for that step.
    """
    p = problem
    N = 2 * p.n + p.m + p.mu
    cols = len(times) + 2 * len(p.segments)
    for seg in p.segments:
        cols += math.ceil(max(seg.t_end - seg.t_start, 0.0) / dt)
    return cols, N * cols * 8


def _check_output(problem: Problem, times, dt: float) -> None:
    """OptionError when :func:`output_bytes` exceeds :data:`MAX_OUTPUT_BYTES`."""
    p = problem
    cols, nbytes = output_bytes(p, times, dt)
    if nbytes <= MAX_OUTPUT_BYTES:
        return
    N = 2 * p.n + p.m + p.mu
    fit = MAX_OUTPUT_BYTES // (8 * N) - len(times) - 2 * len(p.segments)
    hint = (f"use a larger output step (--dt, at least {p.horizon / fit:.3g} s)" if fit > 0
            else "request fewer output times (--at)")
    raise OptionError(f"output too large: {N} states × {cols:,} output columns × 8 bytes = "
                      f"{nbytes / 2**30:.3g} GiB, over the limit of "
                      f"{MAX_OUTPUT_BYTES / 2**30:g} GiB (edopt.run.continuous.MAX_OUTPUT_BYTES); "
                      + hint)


def inject_loads(p: Problem, x: np.ndarray, seg, handover=None) -> np.ndarray:
    """The state after the load step at ``seg``'s start (edopt's local injection, module
    docstring: followers add Δd_i to χ_i, flexible agents their Δd_f to P_M,j) and, at a
    join, the plan's hand-over (:func:`edopt.run.loop.step_membership`); ``x`` itself at
    t = 0."""
    if seg.index == 0:
        return x
    return step_membership(p, p.segments[seg.index - 1], seg, handover, x)


def run_inputs(problem: Problem, plan, *, times, dt, step: float = 0.0):
    """The checked inputs every execution model starts from: the plan, the sorted output
    times and the output step [s].

    An execution model never builds the plan it runs (``edopt.plan(problem)`` does, or
    :func:`edopt.pipeline.run` for the whole chain).

    ``step`` is the model's own period [s] (the sampled model's h): its output columns are
    at least that far apart.

    Raises OptionError for a plan that is not a :class:`~edopt.design.plan.Plan`, a plan of
    another problem, a time outside [0, horizon], a step that is not a finite number > 0, or
    an output over :data:`MAX_OUTPUT_BYTES` (estimated before any work).
    """
    from ..design.plan import Plan

    p = problem
    if not isinstance(plan, Plan):
        raise OptionError(f"plan: expected the Plan to run (edopt.plan(problem)), found "
                          f"{type(plan).__name__}; an execution model never builds one "
                          "(edopt.pipeline.run chains plan and run)")
    if plan.problem is not p:
        raise OptionError("the plan was built for another problem")
    times = sorted(float(t) for t in times)
    for t in times:
        if not 0 <= t <= p.horizon:
            raise OptionError(f"output time t = {t!r} outside [0, horizon = {p.horizon!r}]")
    N = 2 * p.n + p.m + p.mu
    dt = (p.horizon / (2400 if N <= 100_000 else 240)) if dt is None else float(dt)
    if not (math.isfinite(dt) and dt > 0):
        raise OptionError(f"dt must be a finite number > 0, found {dt!r}")
    _check_output(p, times, max(dt, step))
    return plan, times, dt


def simulate(problem: Problem, plan, *, times=(), dt: float | None = None,
             method: str = "auto", progress=None) -> Trajectory:
    """Run the closed-loop scheme of ``plan`` over the horizon (continuous time, exact).

    Parameters
    ----------
    problem : Problem
    plan : Plan
        The designed scheme (:func:`edopt.plan`; ``ground_truth=False`` is enough to run).
    times : iterable of float
        Extra output times [s] (each appears exactly in the trajectory).
    dt : float, optional
        Output grid step [s] (default horizon/2400, 0.5 s on the paper's 1200 s; for more
        than 10^5 states horizon/240, to bound memory).
    method : str
        A key of :data:`edopt.run.propagate.METHODS`: ``auto`` (dense ``expm`` up to
        :data:`~edopt.run.propagate.DENSE_MAX` states, else ``krylov``), ``dense``,
        ``krylov``, ``sparse``, or a ``solve_ivp`` method (numerical cross-check).
    progress : callable, optional
        ``progress(done, total, "simulate: segments")`` after each segment
        (:mod:`edopt.util.progress`).

    Raises
    ------
    OptionError
        Bad plan, time, step or method.
    """
    t_wall = time.perf_counter()
    p = problem
    plan, times, dt = run_inputs(p, plan, times=times, dt=dt)
    N = 2 * p.n + p.m + p.mu
    method = resolve_method(method, N)
    scale, shift = power_coordinates(p)
    init = p.initial
    x = np.concatenate([init.lam, init.chi, init.P_M, init.P_UG])
    cols_t, cols_x, runs = [], [], []
    switches = 0
    nseg = len(plan.segments)
    report_progress(progress, 0, nseg, "simulate: segments")
    for sp_ in plan.segments:
        seg = sp_.segment
        x = inject_loads(p, x, seg, sp_.handover)  # load step; join: hand-over
        M, g = closed_loop(p, seg, sp_.omega, sp_.R)
        grid = _grid(seg.t_start, seg.t_end, dt, times)
        Mp, gp = in_power_coordinates(M, g, scale, shift)
        # within a segment the saturated route reports its fraction of the segment
        within = None if progress is None else (
            lambda f, k=seg.index: progress(round(100 * (k + f)), 100 * nseg, "simulate: % of the horizon"))
        Xp, nsw = propagate(p, Mp, gp, scale * (x - shift), grid - seg.t_start, method,
                            progress=within)
        switches += nsw
        # back from power coordinates in place: only the MC rows have scale != 1, shift != 0
        # (the same operations as Xp / scale + shift, so the same numbers)
        X = Xp
        X[:p.n] /= scale[:p.n, None]
        X[:p.n] += shift[:p.n, None]
        lam, chi, PM, _ = split_state(p, X)
        inv = invariant(p, lam, chi, PM, seg.loads[:, None])
        if seg.partial:  # the subgrids in the scheme only
            inv = inv[np.asarray(seg.active, bool)]
        drift = float(np.max(np.abs(inv - inv[:, :1]), initial=0.0))
        cols_t.append(grid)
        cols_x.append(X)
        x = X[:, -1].copy()
        runs.append(SegmentRun(sp_, drift, x.copy()))
        report_progress(progress, seg.index + 1, nseg, "simulate: segments")
    T = np.concatenate(cols_t)
    X = np.concatenate(cols_x, axis=1) if len(cols_x) > 1 else cols_x[0]
    lam, chi, PM, PUG = split_state(p, X)
    if p.has_dg_limits:
        Ph = (lam - p.beta[:, None]) / (2 * p.alpha[:, None])
        sat = np.any((Ph > p.p_max[:, None] + LIMIT_TOL) | (Ph < p.p_min[:, None] - LIMIT_TOL),
                     axis=1)
    else:  # no limit to reach: every comparison above is False
        sat = np.zeros(p.n, bool)
    return Trajectory(p, T, lam, chi, PM, PUG, tuple(runs), tuple(plan.warnings),
                      method, time.perf_counter() - t_wall, int(sat.sum()), switches, plan)
