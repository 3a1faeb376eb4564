"""Solving the centralized ED problem: routes as a list of steps, each polished and accepted
only on edopt's own residuals.

:func:`solve_centralized` never trusts a solver's word.  It solves with cvxpy at the
solver's robust settings, takes the active set the returned point implies, solves the KKT
system on that set exactly (:func:`edopt.optimum.polish.polish`), and accepts the result only
if edopt's own absolute residuals (:class:`~edopt.optimum.kkt.KKT`) are at rounding level;
otherwise it tries the next route.  ``infeasible`` is returned only with a reason edopt has
checked itself (:func:`~edopt.optimum.feasibility.infeasibility`).  The routes are a list
(:func:`_routes`): solver attempts (requested solver, then :data:`FALLBACK_SOLVERS`), then
the solver-free route; each step gives its attempt record and a candidate, and one loop
accepts the first candidate within tolerance or returns the best as ``optimal_inaccurate``.
"""
from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import partial

import cvxpy as cp
import numpy as np

from ..errors import SolverError
from ..model.problem import Problem, Segment
from ..util.console import captured_output
from .analytic import analytic_optimum
from .build import build_model
from .feasibility import infeasibility
from .kkt import KKT, KKT_RTOL, kkt_residuals
from .polish import polish, start_from_point
from .result import DispatchResult
from .solvers import (DEFAULT_SOLVER, FALLBACK_SOLVERS, ROUTE_OPTIONS, available_solvers,
                      solver_name)

__all__ = ["solve_centralized"]


# --------------------------------------------------------------------------- one cvxpy solve
@dataclass
class _Raw:
    """One cvxpy solve: its status and raw primal-dual point (None when absent)."""

    status: str
    P: np.ndarray | None = None
    P_M: np.ndarray | None = None
    gamma: np.ndarray | None = None
    nu: dict | None = None
    mu_lo: np.ndarray | None = None
    mu_hi: np.ndarray | None = None
    build_time: float = 0.0
    solve_time: float = 0.0
    said: tuple[str, ...] = ()  # the solver's and cvxpy's warnings and output, condensed


def _cvxpy_point(problem: Problem, t: float, name: str, opts: dict, verbose: bool) -> _Raw:
    """Build and solve with one cvxpy solver; a crash raises cp.error.SolverError."""
    t0 = time.perf_counter()
    model = build_model(problem, t=t)
    with warnings.catch_warnings(record=True) as caught, \
            captured_output(to_stderr=verbose) as out:
        warnings.simplefilter("always")
        t1 = time.perf_counter()
        model.cvx.solve(solver=name, verbose=verbose, **opts)
        t2 = time.perf_counter()
    said = tuple(dict.fromkeys(f"{name}: {w.message}" for w in caught))
    if out.text.strip():
        said += (f"{name} printed {len(out.text.splitlines())} line(s) (kept off stdout)",)
    stats = model.cvx.solver_stats
    # cvxpy's compile (canonicalisation) counts as build time; the solver's own time as solve
    solve_time = float(stats.solve_time) if stats and stats.solve_time else t2 - t1
    raw = _Raw(model.cvx.status, build_time=max(0.0, t2 - t0 - solve_time),
               solve_time=solve_time, said=said)
    if model.P.value is None or model.balance.dual_value is None:
        return raw
    m = problem.m
    raw.P = np.asarray(model.P.value, float)
    raw.P_M = np.asarray(model.P_M.value, float)
    raw.gamma = np.asarray(model.balance.dual_value, float).reshape(m)
    raw.mu_lo, raw.mu_hi = np.zeros(problem.n), np.zeros(problem.n)
    for con, idx, arr in ((model.lower, model.lower_idx, raw.mu_lo),
                          (model.upper, model.upper_idx, raw.mu_hi)):
        if con is not None and con.dual_value is not None:
            arr[idx] = np.asarray(con.dual_value, float)
    raw.nu = {}
    for key, size in (("pm_min", m), ("pm_max", m), ("ug_min", problem.mu),
                      ("ug_max", problem.mu)):
        arr = np.zeros(size)
        if key in model.coupled:
            con, idx = model.coupled[key]
            if con.dual_value is not None:
                arr[idx] = np.asarray(con.dual_value, float)
        raw.nu[key] = arr
    return raw


def _objective(problem: Problem, seg: Segment, P, P_M) -> float:
    return float(np.sum(problem.alpha * P**2 + problem.beta * P) + (seg.W @ seg.prices) @ P_M)


# --------------------------------------------------------------------------- the route steps
#: A step: () -> (its attempt record, a candidate result or None when it gave no point).
Step = Callable[[], "tuple[dict, DispatchResult | None]"]


@dataclass(frozen=True)
class _Route:
    """One route of the list: the step that runs it, and how its rejection is worded."""

    run: Step
    detailed: bool = True  # reject with the residual, its unit and its scale


def _solver_step(p: Problem, t: float, seg: Segment, nm: str, opts: dict, verbose: bool,
                 polish_point: bool, rtol: float) -> tuple[dict, DispatchResult | None]:
    """``SOLVER+polish`` (or the raw ``SOLVER`` point): cvxpy, then the active-set polish."""
    route = f"{nm}+polish" if polish_point else nm
    rec = {"route": route}
    try:
        raw = _cvxpy_point(p, t, nm, opts, verbose)
    except cp.error.SolverError as exc:
        rec.update(outcome="failed", reason=f"solver crashed: {exc}")
        return rec, None
    rec.update(solver_status=raw.status, solve_time=raw.solve_time)
    if raw.said:
        rec["solver_said"] = list(raw.said)
    if raw.P is None:
        why = (f"solver says {raw.status}, but edopt finds the problem feasible "
               "(interval tests and LP certificate)" if raw.status.startswith("infeasible")
               else f"solver stopped with status {raw.status} and no point")
        rec.update(outcome="failed", reason=why)
        return rec, None
    t1 = time.perf_counter()
    if polish_point:
        pt = _polished(p, seg, raw, rtol, rec)
    else:
        pt = (raw.P, raw.P_M, raw.gamma, raw.mu_lo, raw.mu_hi, raw.nu)
    kkt = kkt_residuals(p, t, *pt)
    t_pol = time.perf_counter() - t1
    res = DispatchResult(p, t, "optimal", nm, _objective(p, seg, pt[0], pt[1]), pt[0],
                         pt[1], pt[2], pt[3], pt[4], kkt, raw.build_time, raw.solve_time,
                         "", pt[5], route, raw.status, (), (), t_pol)
    return rec, res


def _polished(p: Problem, seg: Segment, raw: _Raw, rtol: float, rec: dict) -> tuple:
    """The polish of a solver's point from the active set it implies (noted in ``rec``)."""
    act_pm, act_ug = start_from_point(p, seg, raw.P_M, raw.nu)
    # a solver stopped early may leave NaN duals: start those subgrids from W_jρ
    g0 = np.where(np.isfinite(raw.gamma), raw.gamma, seg.W @ seg.prices)
    pol = polish(p, seg, g0, act_pm, act_ug, rtol=rtol)
    rec.update(polish_iterations=pol.iterations, active_set_changes=pol.changed,
               moved_kW=float(np.max(np.abs(pol.P - raw.P), initial=0)))
    return pol.P, pol.P_M, pol.gamma, pol.mu_lo, pol.mu_hi, pol.nu


def _solver_free_step(p: Problem, t: float, seg: Segment, rtol: float
                      ) -> tuple[dict, DispatchResult]:
    """The analytic optimum (no coupled limits) or the active-set method from γ = Wρ."""
    t0 = time.perf_counter()
    pol = polish(p, seg, seg.W @ seg.prices, rtol=rtol, one_at_a_time=True,
                 max_iter=50 + 4 * (p.m + p.mu))
    kkt = kkt_residuals(p, t, pol.P, pol.P_M, pol.gamma, pol.mu_lo, pol.mu_hi, pol.nu)
    route = "active-set" if p.has_coupled_limits else "analytic"
    res = DispatchResult(p, t, "optimal", route, _objective(p, seg, pol.P, pol.P_M), pol.P,
                         pol.P_M, pol.gamma, pol.mu_lo, pol.mu_hi, kkt, 0.0,
                         time.perf_counter() - t0, "", pol.nu, route)
    return {"route": res.route, "polish_iterations": pol.iterations}, res


def _analytic_step(p: Problem, t: float) -> tuple[dict, DispatchResult]:
    """The closed form (eq. (MCc)) with its KKT residuals, no solver asked."""
    res = analytic_optimum(p, t=t)
    return {"route": "analytic"}, res


def _routes(p: Problem, t: float, name: str, options: dict | None, verbose: bool,
            polish_point: bool, fallback: bool, rtol: float, auto: bool) -> list[_Route]:
    """The routes in the order they are tried (see :func:`solve_centralized`)."""
    seg = p.segment_at(t)
    first = []
    if auto and fallback and polish_point and not p.has_coupled_limits:
        first = [_Route(partial(_analytic_step, p, t))]
    names = [name]
    if fallback and polish_point:
        names += [s for s in FALLBACK_SOLVERS if s not in names and s in available_solvers()]
    out = []
    for k, nm in enumerate(names):
        opts = dict(ROUTE_OPTIONS.get(nm, {}) if (options is None or k > 0) else options)
        out.append(_Route(partial(_solver_step, p, t, seg, nm, opts, verbose, polish_point, rtol)))
    if fallback and polish_point and not first:
        out.append(_Route(partial(_solver_free_step, p, t, seg, rtol), detailed=False))
    return first + out


# --------------------------------------------------------------------------- accept
def _rejection(kkt: KKT, rtol: float, detailed: bool) -> str:
    if not detailed:
        return f"residual {kkt.worst_name} too large"
    return (f"residual {kkt.worst_name} {getattr(kkt, kkt.worst_name):.3g} "
            f"{kkt._UNITS[kkt.worst_name]} exceeds {rtol:g} x its scale "
            f"{kkt.scale(kkt.worst_name):.3g}")


def _accept(routes: list[_Route], rtol: float) -> DispatchResult:
    """Run the routes in order; the first point within ``rtol`` is the optimum, else the
    best one is returned as ``optimal_inaccurate`` (SolverError when none gave a point)."""
    attempts: list[dict] = []
    best = None  # (worst_scaled, result)
    for route in routes:
        rec, res = route.run()
        attempts.append(rec)
        if res is None:
            continue
        rec["worst_scaled"] = res.kkt.worst_scaled
        if res.kkt.within(rtol):
            rec["outcome"] = "accepted"
            return _finish(res, attempts)
        rec.update(outcome="rejected", reason=_rejection(res.kkt, rtol, route.detailed))
        if best is None or res.kkt.worst_scaled < best[0]:
            best = (res.kkt.worst_scaled, res)
    if best is None:
        raise SolverError("no route found the optimum: " + "; ".join(
            f"{a['route']}: {a['reason']}" for a in attempts))
    res = best[1]
    k = res.kkt
    note = (f"no route met edopt's residual tolerance ({rtol:g} x scale); best is "
            f"{res.route} with {k.worst_name} {getattr(k, k.worst_name):.3g} "
            f"{k._UNITS[k.worst_name]}")
    return _finish(replace(res, status="optimal_inaccurate", message=note), attempts)


def _finish(res: DispatchResult, attempts: list[dict]) -> DispatchResult:
    """Attach the attempts, and state in ``warnings`` every route that failed before."""
    warn = [f"{a['route']} {a['outcome']}: {a['reason']}" for a in attempts
            if a["outcome"] in ("failed", "rejected")]
    if warn and res.status == "optimal":
        warn.append(f"the optimum is from {res.route}")
    if res.status != "optimal":
        warn += [s for a in attempts for s in a.get("solver_said", ())]
    return replace(res, attempts=tuple(attempts), warnings=tuple(warn))


def _unsolved(problem, t, status, solver, build_time, solve_time, message,
              route="") -> DispatchResult:
    """A result without a solution (NaN arrays), carrying the status and why."""
    nan_n, nan_m = np.full(problem.n, np.nan), np.full(problem.m, np.nan)
    return DispatchResult(problem, t, status, solver, np.nan, nan_n, nan_m, nan_m, nan_n,
                          nan_n, KKT(*([np.nan] * 5), 1.0, 1.0, np.nan), build_time,
                          solve_time, message, route=route)


# --------------------------------------------------------------------------- the entry point
def solve_centralized(problem: Problem, *, t: float = 0.0, solver: str | None = None,
                      options: dict | None = None, verbose: bool = False,
                      polish_point: bool = True, fallback: bool = True,
                      rtol: float = KKT_RTOL) -> DispatchResult:
    """The centralized optimum of the data in force at t, certified by edopt's residuals.

    Routes, in order, until one gives a point whose residuals are all within ``rtol`` of
    the data's scale (:meth:`KKT.within <edopt.optimum.kkt.KKT.within>`):

    0. The default route (``solver`` not named) of a problem without coupled limits:
       ``analytic``, the closed form (:func:`~edopt.optimum.analytic.analytic_optimum`),
       accepted on the same residuals as any solver's point, so no solver is asked
       (``route`` says so).  With coupled limits, or when a solver is named, this step
       is skipped.
    1. ``SOLVER+polish`` for the requested solver, then for each of
       :data:`FALLBACK_SOLVERS` not yet tried: cvxpy at :data:`ROUTE_OPTIONS`; the active
       set its point implies (the DGs' classification from its γ, the coupled limits from
       its multipliers and slacks); the KKT system solved exactly on that set, the set
       updated until it is stable (:func:`edopt.optimum.polish.polish`).
    2. The solver-free route: ``analytic`` (γ = Wρ, the closed form) without coupled
       limits; ``active-set`` (the polish from γ = Wρ with no limit binding) with them.

    A solver that crashes, stops without a point, or says ``infeasible`` about a problem
    edopt has shown feasible, fails its route only.  Solver output never reaches stdout
    and cvxpy's warnings ("Solution may be inaccurate") are not re-raised: they concern a
    point edopt re-derived; a route's failure is stated in ``warnings``.

    Parameters
    ----------
    problem : Problem
    t : float
        Time [s] whose data (prices, loads, W) is used; events at t are in force.
    solver : str, optional
        Any installed cvxpy solver: ``CLARABEL``, ``OSQP``, ``HIGHS``, ...  Named, its
        route comes first; not named, the default route (step 0, then
        :data:`~edopt.optimum.solvers.DEFAULT_SOLVER`).
    options : dict, optional
        Solver options, replacing :data:`ROUTE_OPTIONS` for the requested solver.
    verbose : bool
        Let the solver log; its output goes to stderr, never to stdout.
    polish_point : bool
        False: take the requested solver's raw point (no polish, no other route); the
        status is still edopt's, from the residuals.
    fallback : bool
        False: the requested solver's route only (the default solver's when none is
        named; for cross-checks between routes).
    rtol : float
        Acceptance tolerance of the residuals, relative to the data's scale.

    Returns
    -------
    DispatchResult
        ``optimal`` (residuals within ``rtol``), ``optimal_inaccurate`` (the best point
        any route gave, with ``warnings``), or ``infeasible`` (``message`` names the
        subgrid or UG, or gives the certificate).

    Raises
    ------
    OptionError
        Unknown or uninstalled solver, or one that cannot solve a QP
        (:func:`solvers_for`).
    SolverError
        Every route failed without a point (the message names each route's failure).
    """
    auto = solver is None
    name = solver_name(DEFAULT_SOLVER if auto else solver, "QP")  # a QP-capable solver
    t0 = time.perf_counter()
    why = infeasibility(problem, t=t)
    if why:
        return _unsolved(problem, t, "infeasible", name, time.perf_counter() - t0, 0.0,
                         "; ".join(why), route="infeasibility certificate")
    return _accept(_routes(problem, t, name, options, verbose, polish_point, fallback, rtol,
                           auto), rtol)
