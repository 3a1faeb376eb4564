"""The centralized cluster ED problem: the ground truth edopt certifies, and the analytic optimum.

Problem (eqs. (costfi), (balancej)), for the data in force at a time t::

    minimise   Σ_i (α_i P_i² + β_i P_i) + Σ_j (W_j ρ) P_M,j
    subject to D_j − Σ_{i∈j} P_i − P_M,j = 0        (multiplier γ_j)
               p_min,i <= P_i <= p_max,i           (multipliers μ_lo,i, μ_hi,i >= 0)

plus optional limits on P_M,j and on the UG outputs (the coupled limits).  The balance is
written ``D − 𝒬ᵀP − P_M == 0`` so that cvxpy's dual value is +γ_j (with
``𝒬ᵀP + P_M == D`` it would be −γ_j): stationarity in P_M,j gives γ_j = W_j ρ
(eq. (MCc)), and in P_i gives λ_i = 2α_iP_i + β_i = γ_j + μ_lo,i − μ_hi,i.

:func:`solve_centralized` never trusts a solver's word.  It solves with cvxpy at the
solver's robust settings, takes the active set the returned point implies, solves the KKT
system on that set exactly (:func:`edopt.kkt.polish`), and accepts the result only if
edopt's own absolute residuals (:class:`~edopt.kkt.KKT`) are at rounding level; otherwise
it tries the next route.  ``infeasible`` is returned only with a reason edopt has checked
itself (:func:`infeasibility`).  Building the model (:func:`build_model`) is kept apart
from solving it, so tests can inspect it (``is_dcp()``, ``is_qp()``).
"""
from __future__ import annotations

import contextlib
import ctypes
import io
import os
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np

from ..errors import OptionError, SolverError
from .kkt import KKT, KKT_RTOL, kkt_residuals, polish, start_from_point
from ..model.problem import Problem, Segment

__all__ = [
    "KKT",
    "KKT_RTOL",
    "ROUTE_OPTIONS",
    "SOLVER_OPTIONS",
    "CentralizedModel",
    "DispatchResult",
    "analytic_optimum",
    "available_solvers",
    "build_model",
    "captured_output",
    "infeasibility",
    "kkt_residuals",
    "solve_centralized",
    "solver_name",
    "solvers_for",
]

#: Tight tolerances per solver, used by the weight design's cvxpy route
#: (:mod:`edopt.weights`).  The ground truth does not use them: at these settings Clarabel
#: returns ``user_limit``, crashes, or calls feasible problems infeasible (issue 11).
SOLVER_OPTIONS: dict[str, dict] = {
    "CLARABEL": {"tol_gap_abs": 1e-14, "tol_gap_rel": 1e-14, "tol_feas": 1e-13,
                 "tol_ktratio": 1e-12, "max_iter": 400},
    "OSQP": {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 400_000, "polishing": True},
    "HIGHS": {"output_flag": False},
}
#: Settings of the ground truth's solver routes: each solver's robust defaults (OSQP a
#: little tighter, so that the active set its point implies is nearly right).  The polish
#: makes the point exact, so no solver is pushed to its limits.  Overridable per call.
ROUTE_OPTIONS: dict[str, dict] = {
    "CLARABEL": {},
    "OSQP": {"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iter": 100_000, "polishing": True},
    "HIGHS": {"output_flag": False},
}
#: Solvers tried after the requested one, in order, before the solver-free route.
FALLBACK_SOLVERS = ("CLARABEL", "OSQP")


def available_solvers() -> list[str]:
    """The cvxpy solvers installed here (upper case names)."""
    return list(cp.installed_solvers())


@dataclass(frozen=True, eq=False)
class DispatchResult:
    """The centralized optimum of one segment's data.

    Attributes are per DG (``P``, ``lam``, ``mu_lo``, ``mu_hi``: (n,)), per subgrid
    (``P_M``, ``gamma``, ``D``: (m,)) and per UG (``P_UG``: (μ,)), in file order.

    ``status`` is edopt's own, in cvxpy's words: ``optimal`` when edopt's residuals
    (``kkt``) are within :data:`~edopt.kkt.KKT_RTOL` of the data's scale whatever the
    solver said, ``optimal_inaccurate`` when no route got there (``warnings`` says why),
    ``infeasible`` only with a reason edopt checked (``message``).  ``solver`` names what
    produced the accepted point (a cvxpy solver, ``analytic`` or ``active-set``),
    ``route`` how (e.g. ``CLARABEL+polish``), ``solver_status`` that solver's own status,
    and ``attempts`` every route tried with its outcome.
    """

    problem: Problem = field(repr=False)
    t: float
    status: str
    solver: str
    objective: float
    P: np.ndarray
    P_M: np.ndarray
    gamma: np.ndarray
    mu_lo: np.ndarray
    mu_hi: np.ndarray
    kkt: KKT
    build_time: float = 0.0
    solve_time: float = 0.0
    message: str = ""
    nu: dict = field(default_factory=dict)  # coupled-limit multipliers: pm_min, pm_max (m,), ug_min, ug_max (μ,)
    route: str = ""
    solver_status: str = ""
    warnings: tuple[str, ...] = ()
    attempts: tuple[dict, ...] = ()
    polish_time: float = 0.0

    @property
    def lam(self) -> np.ndarray:
        """Marginal costs λ_i = 2α_i P_i + β_i [$/kWh]."""
        return 2 * self.problem.alpha * self.P + self.problem.beta

    @property
    def segment(self) -> Segment:
        return self.problem.segment_at(self.t)

    @property
    def D(self) -> np.ndarray:
        """Total load per subgrid D_j [kW]."""
        return self.problem.subgrid_sum(self.segment.loads)

    @property
    def P_UG_split(self) -> np.ndarray:
        """(m, μ) exchange between subgrid j and UG k: P_UG,k,j = w_jk P_M,j (Problem p2)."""
        return self.segment.W * self.P_M[:, None]

    @property
    def P_UG(self) -> np.ndarray:
        """UG outputs P_UG,k = Σ_j w_jk P_M,j [kW]."""
        return self.segment.W.T @ self.P_M

    @property
    def ok(self) -> bool:
        return self.status in ("optimal", "optimal_inaccurate")

    def to_dict(self) -> dict:
        p = self.problem
        lam = self.lam
        return {
            "status": self.status, "message": self.message, "solver": self.solver,
            "route": self.route, "solver_status": self.solver_status,
            "warnings": list(self.warnings), "t": self.t, "objective": self.objective,
            "build_time": self.build_time, "solve_time": self.solve_time,
            "polish_time": self.polish_time,
            "subgrids": [{"name": nm, "gamma": self.gamma[j], "P_M": self.P_M[j],
                          "D": self.D[j]} for j, nm in enumerate(p.subgrid_names)],
            "dgs": [{"name": nm, "subgrid": p.subgrid_names[p.dg_subgrid[i]], "P": self.P[i],
                     "marginal_cost": lam[i]} for i, nm in enumerate(p.dg_names)],
            "utility_grids": [{"name": nm, "P": self.P_UG[k]} for k, nm in enumerate(p.ug_names)],
            "kkt": self.kkt.to_dict(),
            "attempts": [dict(a) for a in self.attempts],
        }


@dataclass(frozen=True, eq=False)
class CentralizedModel:
    """A built (not yet solved) cvxpy model of one segment."""

    problem: Problem
    t: float
    cvx: cp.Problem
    P: cp.Variable
    P_M: cp.Variable
    balance: cp.Constraint
    lower: cp.Constraint | None
    upper: cp.Constraint | None
    lower_idx: np.ndarray
    upper_idx: np.ndarray
    coupled: dict = field(default_factory=dict)  # name -> (constraint, index array)


def build_model(problem: Problem, *, t: float = 0.0) -> CentralizedModel:
    """Build the cvxpy model of the data in force at time t (eqs. (costfi), (balancej))."""
    seg = problem.segment_at(t)
    n, m = problem.n, problem.m
    P = cp.Variable(n, name="P")
    P_M = cp.Variable(m, name="P_M")
    c = seg.W @ seg.prices
    D = problem.subgrid_sum(seg.loads)
    cost = (cp.sum_squares(cp.multiply(np.sqrt(problem.alpha), P)) + problem.beta @ P
            + c @ P_M)
    balance = D - problem.Q.T @ P - P_M == 0
    cons = [balance]
    lo_idx = np.flatnonzero(np.isfinite(problem.p_min))
    hi_idx = np.flatnonzero(np.isfinite(problem.p_max))
    lower = upper = None
    if len(lo_idx):
        lower = P[lo_idx] >= problem.p_min[lo_idx]
        cons.append(lower)
    if len(hi_idx):
        upper = P[hi_idx] <= problem.p_max[hi_idx]
        cons.append(upper)
    coupled = {}
    PUG = seg.W.T @ P_M
    for key, lim, expr, sense in (("pm_min", problem.pm_min, P_M, ">="),
                                  ("pm_max", problem.pm_max, P_M, "<="),
                                  ("ug_min", problem.ug_min, PUG, ">="),
                                  ("ug_max", problem.ug_max, PUG, "<=")):
        idx = np.flatnonzero(np.isfinite(lim))
        if len(idx):
            con = expr[idx] >= lim[idx] if sense == ">=" else expr[idx] <= lim[idx]
            coupled[key] = (con, idx)
            cons.append(con)
    return CentralizedModel(problem, t, cp.Problem(cp.Minimize(cost), cons), P, P_M,
                            balance, lower, upper, lo_idx, hi_idx, coupled)


# ---------------------------------------------------------------- solver capabilities
_KIND_NAMES = {"QP": "quadratic programs", "LP": "linear programs"}


def solvers_for(kind: str) -> list[str]:
    """The installed cvxpy solvers that can solve a problem of ``kind``, in cvxpy's order.

    ``kind`` is ``"QP"`` (a convex quadratic objective, linear constraints: the centralized
    ED problem, the min-norm and prior weight designs) or ``"LP"``.  A QP is solved by
    cvxpy's QP interfaces (OSQP, HiGHS, ...) or by a conic solver that takes second-order
    cones or a quadratic objective (Clarabel, SCS); a solver with only linear cones
    (SCIPY) takes LPs only.
    """
    from cvxpy.reductions.solvers import defines

    kind = kind.upper()
    if kind not in _KIND_NAMES:
        raise OptionError(f"problem kind must be one of {', '.join(_KIND_NAMES)}, found {kind!r}")
    out = []
    for name in cp.installed_solvers():
        if name in defines.QP_SOLVERS:
            out.append(name)
            continue
        conic = defines.SOLVER_MAP_CONIC.get(name)
        if conic is None:
            continue
        if kind == "LP":
            out.append(name)
            continue
        quad = getattr(conic, "supports_quad_obj", lambda: False)()
        if quad or cp.SOC in conic.SUPPORTED_CONSTRAINTS:
            out.append(name)
    return out


def solver_name(solver: str, kind: str | None = None) -> str:
    """The cvxpy name of ``solver`` (case-insensitive); OptionError naming why it cannot be
    used: not installed, or (with ``kind``) unable to solve that kind of problem."""
    name = str(solver).upper()
    if name not in cp.installed_solvers():
        hint = f"; {kind} solvers installed here: {', '.join(solvers_for(kind))}" if kind else \
            f"; installed: {', '.join(cp.installed_solvers())}"
        raise OptionError(f"--solver: unknown or not installed solver {solver!r}{hint}")
    if kind is not None and name not in solvers_for(kind):
        raise OptionError(f"--solver: solver {name!r} cannot solve {_KIND_NAMES[kind.upper()]}; "
                          f"{kind.upper()} solvers installed here: {', '.join(solvers_for(kind))}")
    return name


# --------------------------------------------------------------------------- output
_solver_name = solver_name  # the former private name, still used by edopt.weights

def _flush_c_stdio() -> None:
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):  # no C runtime to flush (e.g. Windows)
        pass


class _Captured:
    text = ""


@contextlib.contextmanager
def captured_output(*, to_stderr: bool = False):
    """Keep everything written to stdout inside the block off stdout.

    Solvers write banners and logs from C (HiGHS prints its banner even with
    ``output_flag`` off), so Python's ``sys.stdout`` is redirected and so is file
    descriptor 1.  The text is kept in the yielded object's ``text``, or sent to stderr
    with ``to_stderr`` (a ``verbose`` solve).  Process-wide while active: another thread's
    output in that time is captured too.
    """
    box = _Captured()
    sys.stdout.flush()
    _flush_c_stdio()
    try:
        saved = os.dup(1)
    except OSError:  # no fd 1 at all: nothing can reach it
        saved = None
    tmp = tempfile.TemporaryFile() if saved is not None else None
    buf = io.StringIO()
    try:
        if saved is not None:
            os.dup2(2 if to_stderr else tmp.fileno(), 1)
        with contextlib.redirect_stdout(sys.stderr if to_stderr else buf):
            yield box
    finally:
        sys.stdout.flush()
        _flush_c_stdio()
        if saved is not None:
            os.dup2(saved, 1)
            os.close(saved)
            tmp.seek(0)
            box.text = tmp.read().decode(errors="replace")
            tmp.close()
        box.text += buf.getvalue()


# --------------------------------------------------------------------------- routes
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


def solve_centralized(problem: Problem, *, t: float = 0.0, solver: str = "CLARABEL",
                      options: dict | None = None, verbose: bool = False,
                      polish_point: bool = True, fallback: bool = True,
                      rtol: float = KKT_RTOL) -> DispatchResult:
    """The centralized optimum of the data in force at t, certified by edopt's residuals.

    Routes, in order, until one gives a point whose residuals are all within ``rtol`` of
    the data's scale (:meth:`KKT.within <edopt.kkt.KKT.within>`):

    1. ``SOLVER+polish`` for the requested solver, then for each of
       :data:`FALLBACK_SOLVERS` not yet tried: cvxpy at :data:`ROUTE_OPTIONS`; the active
       set its point implies (the DGs' classification from its γ, the coupled limits from
       its multipliers and slacks); the KKT system solved exactly on that set, the set
       updated until it is stable (:func:`edopt.kkt.polish`).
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
    solver : str
        Any installed cvxpy solver; ``CLARABEL`` (default), ``OSQP``, ``HIGHS``, ...
    options : dict, optional
        Solver options, replacing :data:`ROUTE_OPTIONS` for the requested solver.
    verbose : bool
        Let the solver log; its output goes to stderr, never to stdout.
    polish_point : bool
        False: take the requested solver's raw point (no polish, no other route); the
        status is still edopt's, from the residuals.
    fallback : bool
        False: the requested solver's route only (for cross-checks between routes).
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
    name = solver_name(solver, "QP")  # the model is a QP: only a QP-capable solver
    p = problem
    seg = p.segment_at(t)
    t0 = time.perf_counter()
    why = infeasibility(p, t=t)
    if why:
        return _unsolved(p, t, "infeasible", name, time.perf_counter() - t0, 0.0,
                         "; ".join(why), route="infeasibility certificate")
    names = [name]
    if fallback and polish_point:
        names += [s for s in FALLBACK_SOLVERS if s not in names and s in cp.installed_solvers()]
    attempts: list[dict] = []
    best = None  # (worst_scaled, result)
    for k, nm in enumerate(names):
        opts = dict(ROUTE_OPTIONS.get(nm, {}) if (options is None or k > 0) else options)
        route = f"{nm}+polish" if polish_point else nm
        rec = {"route": route}
        try:
            raw = _cvxpy_point(p, t, nm, opts, verbose)
        except cp.error.SolverError as exc:
            rec.update(outcome="failed", reason=f"solver crashed: {exc}")
            attempts.append(rec)
            continue
        rec.update(solver_status=raw.status, solve_time=raw.solve_time)
        if raw.said:
            rec["solver_said"] = list(raw.said)
        if raw.P is None:
            why = (f"solver says {raw.status}, but edopt finds the problem feasible "
                   "(interval tests and LP certificate)" if raw.status.startswith("infeasible")
                   else f"solver stopped with status {raw.status} and no point")
            rec.update(outcome="failed", reason=why)
            attempts.append(rec)
            continue
        t1 = time.perf_counter()
        if polish_point:
            act_pm, act_ug = start_from_point(p, seg, raw.P_M, raw.nu)
            # a solver stopped early may leave NaN duals: start those subgrids from W_jρ
            g0 = np.where(np.isfinite(raw.gamma), raw.gamma, seg.W @ seg.prices)
            pol = polish(p, seg, g0, act_pm, act_ug, rtol=rtol)
            pt = (pol.P, pol.P_M, pol.gamma, pol.mu_lo, pol.mu_hi, pol.nu)
            rec.update(polish_iterations=pol.iterations, active_set_changes=pol.changed,
                       moved_kW=float(np.max(np.abs(pol.P - raw.P), initial=0)))
        else:
            pt = (raw.P, raw.P_M, raw.gamma, raw.mu_lo, raw.mu_hi, raw.nu)
        kkt = kkt_residuals(p, t, *pt)
        t_pol = time.perf_counter() - t1
        res = DispatchResult(p, t, "optimal", nm, _objective(p, seg, pt[0], pt[1]), pt[0],
                             pt[1], pt[2], pt[3], pt[4], kkt, raw.build_time, raw.solve_time,
                             "", pt[5], route, raw.status, (), (), t_pol)
        rec["worst_scaled"] = kkt.worst_scaled
        if kkt.within(rtol):
            rec["outcome"] = "accepted"
            attempts.append(rec)
            return _finish(res, attempts)
        rec.update(outcome="rejected", reason=f"residual {kkt.worst_name} "
                   f"{getattr(kkt, kkt.worst_name):.3g} {kkt._UNITS[kkt.worst_name]} "
                   f"exceeds {rtol:g} x its scale {kkt.scale(kkt.worst_name):.3g}")
        attempts.append(rec)
        if best is None or kkt.worst_scaled < best[0]:
            best = (kkt.worst_scaled, res)
    if fallback and polish_point:
        res, iterations = _solver_free(p, t, seg, rtol)
        rec = {"route": res.route, "polish_iterations": iterations,
               "worst_scaled": res.kkt.worst_scaled}
        if res.kkt.within(rtol):
            rec["outcome"] = "accepted"
            attempts.append(rec)
            return _finish(res, attempts)
        rec.update(outcome="rejected", reason=f"residual {res.kkt.worst_name} too large")
        attempts.append(rec)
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
    return _finish(_replace(res, status="optimal_inaccurate", message=note), attempts)


def _replace(res: DispatchResult, **kw) -> DispatchResult:
    from dataclasses import replace
    return replace(res, **kw)


def _finish(res: DispatchResult, attempts: list[dict]) -> DispatchResult:
    """Attach the attempts, and state in ``warnings`` every route that failed before."""
    warn = [f"{a['route']} {a['outcome']}: {a['reason']}" for a in attempts
            if a["outcome"] in ("failed", "rejected")]
    if warn and res.status == "optimal":
        warn.append(f"the optimum is from {res.route}")
    if res.status != "optimal":
        warn += [s for a in attempts for s in a.get("solver_said", ())]
    return _replace(res, attempts=tuple(attempts), warnings=tuple(warn))


def _solver_free(p: Problem, t: float, seg: Segment, rtol: float) -> tuple[DispatchResult, int]:
    """The analytic optimum (no coupled limits) or the active-set method from γ = Wρ."""
    t0 = time.perf_counter()
    pol = polish(p, seg, seg.W @ seg.prices, rtol=rtol, one_at_a_time=True,
                 max_iter=50 + 4 * (p.m + p.mu))
    kkt = kkt_residuals(p, t, pol.P, pol.P_M, pol.gamma, pol.mu_lo, pol.mu_hi, pol.nu)
    route = "active-set" if p.has_coupled_limits else "analytic"
    res = DispatchResult(p, t, "optimal", route, _objective(p, seg, pol.P, pol.P_M), pol.P,
                         pol.P_M, pol.gamma, pol.mu_lo, pol.mu_hi, kkt, 0.0,
                         time.perf_counter() - t0, "", pol.nu, route)
    return res, pol.iterations


def _unsolved(problem, t, status, solver, build_time, solve_time, message,
              route="") -> DispatchResult:
    """A result without a solution (NaN arrays), carrying the status and why."""
    nan_n, nan_m = np.full(problem.n, np.nan), np.full(problem.m, np.nan)
    return DispatchResult(problem, t, status, solver, np.nan, nan_n, nan_m, nan_m, nan_n,
                          nan_n, KKT(*([np.nan] * 5), 1.0, 1.0, np.nan), build_time,
                          solve_time, message, route=route)


# --------------------------------------------------------------------------- feasibility
def infeasibility(problem: Problem, *, t: float = 0.0) -> list[str]:
    """Reasons the data at t is infeasible, naming the subgrid or UG (empty: feasible).

    Without coupled limits the problem is always feasible (P_M is free).  With them,
    subgrid j can balance only if [D_j − Σp_max, D_j − Σp_min] meets [pm_min, pm_max];
    UG k's output ranges over Σ_j w_jk·(that intersection) and must meet
    [ug_min, ug_max].  Where several UGs' limits are infeasible only jointly, a phase-1
    LP (scipy's HiGHS) finds multipliers y, and edopt checks the Farkas certificate
    itself: over every P_M the subgrids allow, Σ_k y_k P_UG,k stays above what the UG
    limits allow.  These tests are exact (the reachable P_M set is that box), so an
    empty list means feasible.
    """
    if not problem.has_coupled_limits:
        return []
    seg = problem.segment_at(t)
    D = problem.subgrid_sum(seg.loads)
    lo = np.maximum(D - problem.subgrid_sum(problem.p_max), problem.pm_min)
    hi = np.minimum(D - problem.subgrid_sum(problem.p_min), problem.pm_max)
    out = []
    for j in np.flatnonzero(lo > hi + 1e-9):
        out.append(f"subgrid {problem.subgrid_names[j]!r}: the exchange P_M must lie in "
                   f"[{problem.pm_min[j]:g}, {problem.pm_max[j]:g}] kW but the DG limits allow only "
                   f"[{D[j] - problem.subgrid_sum(problem.p_max)[j]:g}, "
                   f"{D[j] - problem.subgrid_sum(problem.p_min)[j]:g}] kW (D = {D[j]:g} kW)")
    if out:
        return out
    with np.errstate(invalid="ignore"):
        ulo = np.nansum(np.where(seg.W > 0, seg.W * lo[:, None], 0.0), axis=0)
        uhi = np.nansum(np.where(seg.W > 0, seg.W * hi[:, None], 0.0), axis=0)
    for k in np.flatnonzero((ulo > problem.ug_max + 1e-9) | (uhi < problem.ug_min - 1e-9)):
        out.append(f"utility grid {problem.ug_names[k]!r}: its output must lie in "
                   f"[{problem.ug_min[k]:g}, {problem.ug_max[k]:g}] kW but the subgrids' feasible "
                   f"exchanges give [{ulo[k]:g}, {uhi[k]:g}] kW")
    if out or problem.mu < 2:
        return out
    cert = _farkas(problem, seg.W, lo, hi)
    return [cert] if cert else []


def _box_min(g, lo, hi) -> float:
    """min over lo <= x <= hi of gᵀx (0·inf taken as 0; −inf if unbounded below)."""
    with np.errstate(invalid="ignore"):
        terms = np.where(g > 0, g * lo, np.where(g < 0, g * hi, 0.0))
    return float(np.sum(terms))


def _farkas(problem: Problem, W, lo, hi) -> str:
    """A checked certificate that the UG limits are jointly infeasible, or '' if feasible."""
    from scipy.optimize import linprog

    rh = np.flatnonzero(np.isfinite(problem.ug_max))
    rl = np.flatnonzero(np.isfinite(problem.ug_min))
    if not (len(rh) or len(rl)):
        return ""
    m, r = problem.m, len(rh) + len(rl)
    # phase 1: min Σ s  s.t.  Wᵀx − s <= ug_max (rows rh),  −Wᵀx − s <= −ug_min (rows rl)
    A = np.zeros((r, m + r))
    A[:len(rh), :m] = W[:, rh].T
    A[len(rh):, :m] = -W[:, rl].T
    A[:, m:] = -np.eye(r)
    b = np.concatenate([problem.ug_max[rh], -problem.ug_min[rl]])
    bounds = [(None if not np.isfinite(a) else a, None if not np.isfinite(z) else z)
              for a, z in zip(lo, hi)] + [(0, None)] * r
    res = linprog(np.r_[np.zeros(m), np.ones(r)], A_ub=A, b_ub=b, bounds=bounds, method="highs")
    scale = max(1.0, float(np.max(np.abs(np.r_[lo[np.isfinite(lo)], hi[np.isfinite(hi)]]),
                                  initial=0)))
    if res.status != 0 or res.fun <= 1e-9 * scale:
        return ""
    y = np.maximum(-np.asarray(res.ineqlin.marginals, float), 0.0)
    y /= max(float(np.max(y, initial=0)), 1e-300)
    y_hi, y_lo = y[:len(rh)], y[len(rh):]
    yk = np.zeros(problem.mu)
    np.add.at(yk, rh, y_hi)
    np.subtract.at(yk, rl, y_lo)
    # independent check: Σ_k yk_k P_UG,k = (W yk)ᵀ P_M >= its box minimum for every P_M the
    # subgrids allow, while the UG limits give Σ_k yk_k P_UG,k <= y_hi·ug_max − y_lo·ug_min
    g = W @ yk
    # an exact certificate has g_j = 0 where P_M,j is unbounded; the LP's y gives that
    # to rounding (~1e-17), which is snapped to 0 (relative threshold 1e-12)
    g[np.abs(g) <= 1e-12 * float(np.max(np.abs(W), initial=0)) * float(np.sum(np.abs(yk)))] = 0.0
    least = _box_min(g, lo, hi)
    most = float(y_hi @ problem.ug_max[rh] - y_lo @ problem.ug_min[rl])
    if not least > most + 1e-9 * scale * (1 + float(np.sum(y))):
        return ""
    ugs = ", ".join(f"{yk[k]:+.4g}·{problem.ug_names[k]!r}" for k in np.flatnonzero(yk))
    return (f"utility grids {', '.join(repr(problem.ug_names[k]) for k in np.flatnonzero(yk))}: "
            f"their output limits cannot be met together: for every exchange P_M the DG and "
            f"P_M limits allow, the combination {ugs} of UG outputs is at least {least:.6g} kW, "
            f"but their limits require at most {most:.6g} kW")


# --------------------------------------------------------------------------- closed form
def analytic_optimum(problem: Problem, *, t: float = 0.0,
                     ignore_coupled: bool = False) -> DispatchResult:
    """The closed-form optimum from the KKT conditions (eq. (MCc)).

    Since P_M,j is free, stationarity in P_M,j fixes γ_j = W_j ρ; then each DG is at
    P_i = clip((γ_j − β_i)/(2α_i), p_min,i, p_max,i) and P_M,j = D_j − Σ_{i∈j} P_i.
    Bound multipliers: μ_lo = max(λ − γ, 0) at p_min, μ_hi = max(γ − λ, 0) at p_max.

    With limits on P_M or on the UG outputs there is no such closed form (γ_j ≠ W_jρ where
    one binds): an :class:`OptionError` unless ``ignore_coupled``, which gives the optimum
    *without* those limits — the point the distributed scheme is built to reach.
    """
    if problem.has_coupled_limits and not ignore_coupled:
        raise OptionError("no closed-form optimum with limits on P_M or on UG outputs; "
                          "use solve_centralized (cvxpy)")
    t0 = time.perf_counter()
    seg = problem.segment_at(t)
    gamma = seg.W @ seg.prices
    g = gamma[problem.dg_subgrid]
    P = np.clip((g - problem.beta) / (2 * problem.alpha), problem.p_min, problem.p_max)
    P_M = problem.subgrid_sum(seg.loads - P)
    lam = 2 * problem.alpha * P + problem.beta
    mu_lo = np.where(P <= problem.p_min, np.maximum(lam - g, 0.0), 0.0)
    mu_hi = np.where(P >= problem.p_max, np.maximum(g - lam, 0.0), 0.0)
    obj = float(np.sum(problem.alpha * P**2 + problem.beta * P) + gamma @ P_M)
    kkt = kkt_residuals(problem, t, P, P_M, gamma, mu_lo, mu_hi)
    return DispatchResult(problem, t, "optimal", "analytic", obj, P, P_M, gamma, mu_lo,
                          mu_hi, kkt, 0.0, time.perf_counter() - t0, route="analytic")
