"""The continuous-time execution model: the closed-loop scheme run on a :class:`Plan`.

``simulate(problem, plan)`` propagates the loop of :mod:`edopt.dynamics` segment by
segment with the weights the plan put in force, applies the events' load steps by
edopt's local injection, and returns a frozen :class:`Trajectory`.  It designs nothing
and solves nothing: the weights, targets and certificates come from the plan.

**Load changes** (the paper is silent: eq. (pm1) has no load term).  edopt's choice: each
agent meters the load at its own bus, and the estimator integrates the *measured local
mismatch* ΔP_i = d_i − P_i instead of only −P_i.  A load step Δd_i is therefore an impulse
in ḋ: a follower adds Δd_i to its χ_i, the flexible agent adds its Δd_f to the subgrid's
P_M,j.  Both are local, one-shot actions a real VPP's agents can run, and they keep the
estimator's invariant 𝒬ᵀ(χ − ΔP) + P_M (Theorem TH21) unchanged, so every subgrid returns
to balance.  The invariant is conserved between events only if 1ᵀL_j = 0 (balanced
intra-cluster digraphs); the plan warns when that fails.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .dynamics import (DENSE_MAX, closed_loop, integrate_ivp, invariant, power_coordinates,
                       propagate, resolve_method, split_state)
from ..errors import OptionError
from ..model.problem import Problem
from ..util.progress import report as report_progress

__all__ = ["Trajectory", "SegmentRun", "simulate", "closed_loop", "integrate_ivp",
           "invariant", "DENSE_MAX", "LIMIT_TOL"]

#: Tolerance [kW] before an unclipped output counts as past a limit (saturated).
LIMIT_TOL = 1e-6


@dataclass(frozen=True, eq=False)
class SegmentRun:
    """One segment as run: its plan (data, weights, certificates), the invariant's drift
    over the segment and the state just before the segment ends (x(t_end⁻))."""

    plan: object = field(repr=False)  # SegmentPlan
    invariant_drift: float  # max_t ‖I(t) − I(t_start)‖∞ over the segment [kW]
    state_end: np.ndarray

    @property
    def segment(self):
        return self.plan.segment

    @property
    def omega(self):
        return self.plan.omega

    @property
    def R(self):
        return self.plan.R

    @property
    def cert_omega(self):
        return self.plan.cert_omega

    @property
    def cert_R(self):
        return self.plan.cert_R


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A run of the scheme: ``time`` (T,), per-agent series (k, T), in file order.

    At an event time the grid holds two columns with the same time: the state just before
    the event, then just after.  :meth:`at` returns the state just before an event.  Every
    execution model returns this layout.
    """

    problem: Problem = field(repr=False)
    time: np.ndarray
    lam: np.ndarray
    chi: np.ndarray
    P_M: np.ndarray
    P_UG: np.ndarray
    segments: tuple[SegmentRun, ...]
    warnings: tuple[str, ...]
    method: str
    wall_time: float
    saturated: int = 0  # number of DGs that reach a limit at some time
    switches: int = 0  # saturation switches located by the piecewise-linear propagation
    plan: object = field(default=None, repr=False)  # the Plan that was run
    execution: dict = field(default_factory=lambda: {"model": "continuous"})

    @property
    def P(self) -> np.ndarray:
        """DG outputs P_i = clip((λ_i − β_i)/(2α_i), p_min, p_max) [kW], (n, T)."""
        return self.problem.output(self.lam)

    @property
    def loads(self) -> np.ndarray:
        """(n, T) bus loads in force at each column (pre-event columns: old loads)."""
        out = np.empty_like(self.lam)
        for k, seg in enumerate(self.segment_of_column()):
            out[:, k] = self.problem.segments[seg].loads
        return out

    def segment_of_column(self) -> np.ndarray:
        """(T,) index of the segment each column belongs to (a pre-event column: the old)."""
        starts = np.array([s.segment.t_start for s in self.segments])
        idx = np.searchsorted(starts, self.time, side="right") - 1
        dup = np.zeros(len(self.time), bool)
        dup[:-1] = self.time[:-1] == self.time[1:]
        return np.where(dup, idx - 1, idx)

    @property
    def balance(self) -> np.ndarray:
        """(m, T) supply–demand balance Σ_{i∈j} P_i + P_M,j − D_j [kW]."""
        p = self.problem
        return np.stack([p.subgrid_sum(c) for c in (self.P - self.loads).T], axis=1) + self.P_M

    def _state(self, k: int) -> dict:
        return {"t": float(self.time[k]), "lambda": self.lam[:, k], "P": self.P[:, k],
                "chi": self.chi[:, k], "P_M": self.P_M[:, k], "P_UG": self.P_UG[:, k]}

    def at(self, t: float) -> dict:
        """The state at time t (just before an event at t), interpolation-free: t must be
        a time of the trajectory (pass it to :func:`simulate` as a requested time)."""
        hits = np.flatnonzero(np.isclose(self.time, t, rtol=0, atol=1e-9))
        if len(hits) == 0:
            raise OptionError(f"t = {t!r} is not a simulated time; request it with "
                              "simulate(..., times=[...])")
        return self._state(int(hits[0]))

    def final(self) -> dict:
        return self._state(len(self.time) - 1)

    @property
    def invariant_drift(self) -> float:
        return max(s.invariant_drift for s in self.segments)

    def to_dict(self, times=()) -> dict:
        """JSON-safe summary: the run, its segments, and the states at ``times`` (the
        final state when empty)."""
        states = [self.at(t) for t in times] or [self.final()]
        return {"problem": self.problem.name, "method": self.method,
                "wall_time": self.wall_time, "invariant_drift": self.invariant_drift,
                "warnings": list(self.warnings),
                "segments": [{"t_start": r.segment.t_start, "t_end": r.segment.t_end,
                              "weights": r.segment.weights,
                              "certificate_omega_ok": r.cert_omega.ok,
                              "certificate_R_ok": r.cert_R.ok,
                              "invariant_drift": r.invariant_drift} for r in self.segments],
                "states": states}


def _grid(t0: float, t1: float, dt: float, extra) -> np.ndarray:
    k = max(int(np.ceil((t1 - t0) / dt - 1e-9)), 1)
    base = t0 + (t1 - t0) * np.arange(k + 1) / k
    ex = [t for t in extra if t0 < t < t1]
    return np.unique(np.concatenate([base, ex]))


def run_inputs(problem: Problem, plan, *, times, dt):
    """The checked inputs every execution model starts from: the plan, the sorted output
    times and the output step [s].

    An execution model never builds the plan it runs (``edopt.plan(problem)`` does, or
    :func:`edopt.pipeline.run` for the whole chain).

    Raises OptionError for a plan that is not a :class:`~edopt.design.plan.Plan`, a plan of
    another problem, a time outside [0, horizon] or a step that is not a finite number > 0.
    """
    import math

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
        A key of :data:`edopt.dynamics.METHODS`: ``auto`` (dense ``expm`` up to
        :data:`DENSE_MAX` states, else ``krylov``), ``dense``, ``krylov``, ``sparse``, or a
        ``solve_ivp`` method (numerical cross-check).
    progress : callable, optional
        ``progress(done, total, "simulate: segments")`` after each segment
        (:mod:`edopt.progress`).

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
        if seg.index > 0:
            prev = p.segments[seg.index - 1]
            if seg.loads is not prev.loads:  # load step: local injection (module docstring)
                dd = seg.loads - prev.loads
                x = x.copy()
                x[p.n:2 * p.n] += np.where(p.is_flexible, 0.0, dd)
                x[2 * p.n:2 * p.n + p.m] += p.subgrid_sum(np.where(p.is_flexible, dd, 0.0))
        M, g = closed_loop(p, seg, sp_.omega, sp_.R)
        grid = _grid(seg.t_start, seg.t_end, dt, times)
        Mp = (sp.diags_array(scale) @ M @ sp.diags_array(1.0 / scale)).tocsr()
        gp = scale * (M @ shift + g)
        # within a segment the saturated route reports its fraction of the segment
        within = None if progress is None else (
            lambda f, k=seg.index: progress(round(100 * (k + f)), 100 * nseg, "simulate: % of the horizon"))
        Xp, nsw = propagate(p, Mp, gp, scale * (x - shift), grid - seg.t_start, method,
                            progress=within)
        switches += nsw
        X = Xp / scale[:, None] + shift[:, None]
        lam, chi, PM, _ = split_state(p, X)
        inv = invariant(p, lam, chi, PM, seg.loads[:, None])
        drift = float(np.max(np.abs(inv - inv[:, :1]), initial=0.0))
        cols_t.append(grid)
        cols_x.append(X)
        x = X[:, -1].copy()
        runs.append(SegmentRun(sp_, drift, x.copy()))
        report_progress(progress, seg.index + 1, nseg, "simulate: segments")
    T = np.concatenate(cols_t)
    X = np.concatenate(cols_x, axis=1)
    lam, chi, PM, PUG = split_state(p, X)
    Ph = (lam - p.beta[:, None]) / (2 * p.alpha[:, None])
    sat = np.any((Ph > p.p_max[:, None] + LIMIT_TOL) | (Ph < p.p_min[:, None] - LIMIT_TOL), axis=1)
    return Trajectory(p, T, lam, chi, PM, PUG, tuple(runs), tuple(plan.warnings),
                      method, time.perf_counter() - t_wall, int(sat.sum()), switches, plan)
