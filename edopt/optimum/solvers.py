"""The cvxpy solvers edopt uses: the one default, per-solver options, and capabilities.

:data:`DEFAULT_SOLVER` is the one place the default solver's name lives: the ground truth
(:func:`~edopt.optimum.solve.solve_centralized`), the plan and the weight design's cvxpy
route all take it from here.  :data:`SOLVER_OPTIONS` and :data:`ROUTE_OPTIONS` are tables
keyed by solver name (data, not defaults).  :func:`solvers_for` says which installed
solvers can solve a QP or an LP, :func:`solver_name` checks a user's choice against that.
cvxpy is imported only when a function needs it, so importing the constants is cheap.
"""
from __future__ import annotations

from functools import cache

from ..errors import OptionError

__all__ = ["DEFAULT_SOLVER", "FALLBACK_SOLVERS", "HIGHS_TIME_LIMIT", "ROUTE_OPTIONS", "SOLVER_OPTIONS",
           "available_solvers", "solver_name", "solvers_for"]

#: The cvxpy solver used when none is named (the ground truth, the plan, the weight design).
DEFAULT_SOLVER = "CLARABEL"

#: Seconds HiGHS may run in a ground-truth route (ROUTE_OPTIONS) before it is stopped.
HIGHS_TIME_LIMIT = 10.0

#: Tight tolerances per solver (the weight route used them until issue 26; it now takes
#: ROUTE_OPTIONS and polishes, :mod:`edopt.design.cvxroute`).  Neither route uses them: at these
#: settings Clarabel returns ``user_limit``, crashes, or calls feasible problems infeasible (issue 11).
SOLVER_OPTIONS: dict[str, dict] = {
    "CLARABEL": {"tol_gap_abs": 1e-14, "tol_gap_rel": 1e-14, "tol_feas": 1e-13,
                 "tol_ktratio": 1e-12, "max_iter": 400},
    "OSQP": {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 400_000, "polishing": True},
    "HIGHS": {"output_flag": False},
}
#: Settings of the ground truth's solver routes: each solver's robust defaults (OSQP a
#: little tighter, so that the active set its point implies is nearly right).  The polish
#: makes the point exact, so no solver is pushed to its limits.  Overridable per call.
#: HiGHS gets a time limit: its QP solver (cvxpy 1.9, highspy 1.x) does not return on IEEE
#: case14 (minutes at 100 % CPU); stopped at the limit it hands over its iterate, which
#: the polish makes exact (or the route fails and the fallback solvers run).
ROUTE_OPTIONS: dict[str, dict] = {
    "CLARABEL": {},
    "OSQP": {"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iter": 100_000, "polishing": True},
    "HIGHS": {"output_flag": False, "time_limit": HIGHS_TIME_LIMIT},
}
#: Solvers tried after the requested one, in order, before the solver-free route: the
#: default (Clarabel), then OSQP.
FALLBACK_SOLVERS = (DEFAULT_SOLVER, "OSQP")

_KIND_NAMES = {"QP": "quadratic programs", "LP": "linear programs"}


@cache
def _installed() -> tuple[str, ...]:
    """``cvxpy.installed_solvers()``, asked once per process: each call imports every
    solver's module to see whether it is there (~15 ms, three times per solve before)."""
    import cvxpy as cp

    return tuple(cp.installed_solvers())


def available_solvers() -> list[str]:
    """The cvxpy solvers installed here (upper case names)."""
    return list(_installed())


def solvers_for(kind: str) -> list[str]:
    """The installed cvxpy solvers that can solve a problem of ``kind``, in cvxpy's order.

    ``kind`` is ``"QP"`` (a convex quadratic objective, linear constraints: the centralized
    ED problem, the min-norm and prior weight designs) or ``"LP"``.  A QP is solved by
    cvxpy's QP interfaces (OSQP, HiGHS, ...) or by a conic solver that takes second-order
    cones or a quadratic objective (Clarabel, SCS); a solver with only linear cones
    (SCIPY) takes LPs only.
    """
    import cvxpy as cp
    from cvxpy.reductions.solvers import defines

    kind = kind.upper()
    if kind not in _KIND_NAMES:
        raise OptionError(f"problem kind must be one of {', '.join(_KIND_NAMES)}, found {kind!r}")
    out = []
    for name in _installed():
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
    if name not in _installed():
        hint = f"; {kind} solvers installed here: {', '.join(solvers_for(kind))}" if kind else \
            f"; installed: {', '.join(_installed())}"
        raise OptionError(f"--solver: unknown or not installed solver {solver!r}{hint}")
    if kind is not None and name not in solvers_for(kind):
        raise OptionError(f"--solver: solver {name!r} cannot solve {_KIND_NAMES[kind.upper()]}; "
                          f"{kind.upper()} solvers installed here: {', '.join(solvers_for(kind))}")
    return name
