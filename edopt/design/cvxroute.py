"""The ``--method cvxpy`` weight route: the objective's convex program, scaled and polished.

The route poses each convex objective of :data:`edopt.design.objectives.REGISTRY` with
eq. (sle) and the bounds in cvxpy, as the closed form's cross-check, in three steps:

1. **Scale** (:func:`build`).  The solver's variable is x = ω / s, with
   s_ij = ρ v_i / (d_i v_j) (:func:`edopt.design.polish.edge_scale`; d_i the in-degree):
   row i of (sle) becomes Σ_j x_ij = d_i, every coefficient 1, whatever the spread of the
   targets v (the closed form needs no such care; a solver does: unscaled, targets over
   seven decades make Clarabel fail and OSQP call a feasible design infeasible).  The
   bounds become lo/s <= x <= hi/s (an upper bound the row equation already implies is
   left out) and the objective is divided by its value at x = 1,
   so the solver sees O(1) numbers.
2. **Solve** (:func:`solve`) with the solver's own robust settings (:data:`WEIGHT_OPTIONS`:
   the ground truth's :data:`edopt.optimum.solvers.ROUTE_OPTIONS`, OSQP's infeasibility
   detection off): the polish, not the solver's tolerance, makes the answer exact.
3. **Polish** with the objective's ``polish`` (:mod:`edopt.design.polish`): the active
   set read off the solver's point, the free edges re-solved exactly, the KKT conditions
   checked (and the active set corrected where they fail).  An edge at lo = 0 is then an
   exact zero, so the certificate's support rule (ω > 0, no threshold) reads the same
   pattern from both routes.

A solver that returns no point, a status other than ``optimal``/``optimal_inaccurate``,
or a point whose polish does not reach a KKT point is a **solver failure**:
:class:`~edopt.errors.SolverError` with the solver's status (CLI exit 1), never bad input.
The design's feasibility was decided exactly before the solve (the row bounds of
:func:`edopt.design.weights.design_graph`), so an ``infeasible`` from the solver is the
solver's failure, not the data's.
"""
from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse as sp

from ..errors import OptionError, SolverError
from ..optimum.solvers import DEFAULT_SOLVER, ROUTE_OPTIONS
from .polish import edge_scale
from .rows import RowProblem

__all__ = ["ACCEPTED", "WEIGHT_OPTIONS", "build", "cvxpy_solver", "design"]

#: Solver statuses whose point the polish takes on (it then certifies the point itself).
ACCEPTED = ("optimal", "optimal_inaccurate")
#: The route's solver settings: :data:`~edopt.optimum.solvers.ROUTE_OPTIONS`, except that
#: OSQP's infeasibility detection is off (eps_prim_inf, eps_dual_inf ~ 0): the design's
#: feasibility is decided exactly before the solve, and on skewed rows OSQP's certificate
#: test misfires ("infeasible" for a design that exists).
WEIGHT_OPTIONS: dict[str, dict] = {
    **ROUTE_OPTIONS,
    "OSQP": {**ROUTE_OPTIONS.get("OSQP", {}), "eps_prim_inf": 1e-15, "eps_dual_inf": 1e-15},
}


def cvxpy_solver(solver: str | None) -> str:
    """The installed cvxpy solver's name (upper case), default :data:`DEFAULT_SOLVER`."""
    import cvxpy as cp

    name = (solver or DEFAULT_SOLVER).upper()
    if name not in cp.installed_solvers():
        raise OptionError(f"--solver: unknown or not installed solver {solver!r}; "
                          f"installed: {', '.join(cp.installed_solvers())}")
    return name


def build(entry, rp: RowProblem):
    """(cvxpy problem, x, s): the objective's form in the scaled variable x = ω / s."""
    import cvxpy as cp

    E = len(rp.rows)
    s = edge_scale(rp) if entry.scale is None else np.asarray(entry.scale(rp), float)
    x = cp.Variable(E, name="x")
    w = cp.multiply(s, x)
    obj, extra = entry.cvxpy_form(w, rp)
    # row i of (sle) divided by its largest coefficient: with s = edge_scale every
    # coefficient is 1 (Σ_j x_ij = d_i); in an objective's own unit, at most 1
    coef = rp.v_cols * s
    big = np.zeros(rp.m)
    np.maximum.at(big, rp.rows, coef)
    M = sp.csr_array((coef / big[rp.rows], (rp.rows, np.arange(E))), shape=(rp.m, E))
    cons = [M @ x == rp.c / np.where(big > 0, big, 1.0), x >= rp.lo / s]
    # an upper bound no feasible point can reach is left out (the row equation with every
    # other edge at lo already caps ω_ij at ub_ij): a bound of 1e9 units unsettles Clarabel
    ub = (rp.c[rp.rows] - rp.lo * (np.bincount(rp.rows, rp.v_cols, minlength=rp.m)[rp.rows]
                                   - rp.v_cols)) / rp.v_cols
    cap = np.flatnonzero(rp.hi < ub)
    if len(cap):
        cons.append(x[cap] <= rp.hi / s[cap])
    # the objective in units of its value at x = 1 (every edge at its scale)
    # (a form's own variables, such as min-max's row levels, are posed in O(1) units too)
    for v in obj.variables():
        v.value = np.ones(v.shape)
    ref = abs(float(obj.args[0].value)) if obj.args[0].value is not None else 0.0
    if np.isfinite(ref) and ref > 0:
        obj = type(obj)(obj.args[0] / ref)
    for v in (x, *obj.variables()):
        v.value = None
    return cp.Problem(obj, cons + extra), x, s


def solve(entry, rp: RowProblem, solver: str | None):
    """The solver's weights per edge (CSR order), its status, name and the unit s;
    SolverError when it gives no usable point."""
    import cvxpy as cp

    from ..util.console import captured_output

    name = cvxpy_solver(solver)
    prob, x, s = build(entry, rp)
    try:
        # the solver's banner stays off stdout; cvxpy's "may be inaccurate" warning is the
        # returned status, which the polish then settles
        with captured_output(), warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Solution may be inaccurate",
                                    category=UserWarning)
            prob.solve(solver=name, **WEIGHT_OPTIONS.get(name, {}))
    except cp.error.SolverError as exc:
        raise SolverError(f"objective {entry.name!r}: solver {name} failed (status "
                          f"solver_error): {exc}") from exc
    if prob.status not in ACCEPTED or x.value is None:
        raise SolverError(f"objective {entry.name!r}: solver {name} returned status "
                          f"{prob.status} and no usable point (the design exists: every row "
                          "of (sle) is feasible within the bounds)")
    return s * np.asarray(x.value, float), prob.status, name, s


def design(entry, rp: RowProblem, solver: str | None):
    """(weights per edge, status, solver name, notes): solved, then polished.

    The status is the polished point's: ``optimal`` when the polish reached the KKT point
    (the solver's own status, if not ``optimal``, is in the notes).
    """
    w, status, name, s = solve(entry, rp, solver)
    if entry.polish is None:
        return w, status, name, ()
    pw = entry.polish(rp, w, s)
    if not pw.converged:
        raise SolverError(f"objective {entry.name!r}: solver {name} (status {status}) gave a "
                          f"point whose active set the polish could not settle in "
                          f"{pw.iterations} rounds ({pw.changed} edge(s) reclassified)")
    notes = ()
    if status != "optimal" or pw.changed:
        notes = (f"cvxpy route: solver {name} status {status}; polished to the exact optimum "
                 f"on its active set ({pw.changed} edge(s) reclassified, moved "
                 f"{pw.moved:.1e} of their scale)",)
    return pw.weights, "optimal", name, notes
