"""The weight-design objectives: one registry, :data:`REGISTRY` (name → :class:`Objective`).

Each entry holds the objective's kind (``LP``, ``QP`` or ``spectral``), a description, its
closed form on the rows of eq. (sle) (the ``_cf_*`` functions, kernels of
:mod:`edopt.design.rows`) and, for a convex program, its cvxpy form (the ``_cp_*``
functions, posed with (sle) and the bounds by :func:`edopt.design.weights.design_graph`).
A new objective is one entry here (and its tests); :data:`OBJECTIVES`, the CLI's choices and
the cvxpy route follow from it.

**One source of truth for the names.**  The names are
:data:`edopt.model.rules.OBJECTIVE_NAMES`: the model (a lower stage, which cannot import
this one) validates ``[weights] objective`` against them.  This registry is checked
against that tuple when it is imported (:func:`check_registry`): a registry entry the
model does not name, or a name without an entry, fails at import with both lists.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from ..model.rules import OBJECTIVE_NAMES
from .polish import polish_clip, polish_vertex
from .rows import knapsack, min_norm_edges, waterfill

__all__ = ["Objective", "REGISTRY", "OBJECTIVES", "check_registry"]


def check_registry(registry: Mapping, names: Iterable[str], *, what: str, source: str) -> None:
    """Raise RuntimeError unless ``registry``'s keys are exactly ``names``.

    Parameters
    ----------
    registry : mapping
        A design registry (name → entry).
    names : iterable of str
        The names the model validates input against (a lower stage's tuple).
    what, source : str
        What the names are (``"objective"``) and where ``names`` lives, for the message.
    """
    names = tuple(names)
    extra = [k for k in registry if k not in names]
    missing = [n for n in names if n not in registry]
    if extra or missing:
        parts = []
        if extra:
            parts.append(f"registered but not in {source}: {', '.join(map(repr, extra))}")
        if missing:
            parts.append(f"in {source} but not registered: {', '.join(map(repr, missing))}")
        raise RuntimeError(f"the {what} registry and {source} differ ("
                          + "; ".join(parts) + f"); add the {what} to both")


@dataclass(frozen=True)
class Objective:
    """One weight-design objective: a registry entry of :data:`REGISTRY`.

    ``closed_form(rp)`` returns one weight per edge (CSR order) for a
    :class:`~edopt.design.rows.RowProblem`, or a result with ``weights`` and
    ``certificate_fields()`` (``fastest``).  ``cvxpy_form(w, rp)`` returns (cvxpy
    objective, extra constraints) for the variable w of per-edge weights, posed with (sle)
    and the bounds; None when the objective is not a convex program.  ``needs_f``: the
    ``lp`` cost vector is required (and only such an objective reads f: every other one,
    ``min-total`` included, which is f = 1, ignores a file's ``[weights] f``);
    ``needs_lo``: lo > 0 is required (defaulted when not given, and the design states it).
    ``polish(rp, w, s)`` takes the solver's weights of the cvxpy route to the exact
    optimum on their active set (:mod:`edopt.design.polish`; a
    :class:`~edopt.design.polish.PolishedWeights`); None: the solver's point is kept.
    ``scale(rp)``: the per-edge unit s of the solver's variable x = ω/s in that route
    (None: :func:`~edopt.design.polish.edge_scale`, unit coefficients in (sle)).
    """

    name: str
    kind: str  # "QP", "LP" or "spectral"
    description: str
    closed_form: Callable
    cvxpy_form: Callable | None = None
    needs_f: bool = False
    needs_lo: bool = False
    polish: Callable | None = None
    scale: Callable | None = None


def _zeros(rp):
    return np.zeros(len(rp.rows))


def _cf_min_norm(rp):
    if not rp.bounded:
        return min_norm_edges(rp.rows, rp.m, rp.v_cols, rp.c)
    return waterfill(rp.rows, rp.m, _zeros(rp), rp.v_cols, rp.v_cols, rp.c, rp.lo, rp.hi)


def _cf_prior(rp):
    return waterfill(rp.rows, rp.m, rp.w0, rp.v_cols, rp.v_cols, rp.c, rp.lo, rp.hi)


def _cf_uniform(rp):
    return waterfill(rp.rows, rp.m, _zeros(rp), np.ones(len(rp.rows)), rp.v_cols, rp.c,
                     rp.lo, rp.hi)


def _cf_lp(rp):
    f = np.ones(len(rp.rows)) if rp.f is None else rp.f
    return knapsack(rp.rows, rp.m, f, rp.v_cols, rp.c, rp.lo, rp.hi)


def _cf_min_total(rp):
    # eq. (opti) with f = 1 (README): never the file's [weights] f, which is lp's alone
    return knapsack(rp.rows, rp.m, np.ones(len(rp.rows)), rp.v_cols, rp.c, rp.lo, rp.hi)


def _cf_fastest(rp):
    from .fastest import fastest
    return fastest(rp)


def _cf_robust(name):
    def cf(rp):
        from . import robust
        return getattr(robust, name)(rp)
    cf.__name__ = f"_cf_{name}"
    return cf


def _cp_min_norm(w, rp):
    import cvxpy as cp
    return cp.Minimize(cp.sum_squares(w)), []


def _cp_prior(w, rp):
    import cvxpy as cp
    return cp.Minimize(cp.sum_squares(w - rp.w0)), []


def _cp_lp(w, rp):
    import cvxpy as cp
    return cp.Minimize((np.ones(len(rp.rows)) if rp.f is None else rp.f) @ w), []


def _cp_min_total(w, rp):
    import cvxpy as cp
    return cp.Minimize(cp.sum(w)), []  # f = 1, whatever the file's f


def _row_matrix(rp):
    """(|E|, m) 0/1 matrix: edge e belongs to row rows[e] (one level t_i per row)."""
    import scipy.sparse as sp
    return sp.csr_array((np.ones(len(rp.rows)), (np.arange(len(rp.rows)), rp.rows)),
                        shape=(len(rp.rows), rp.m))


def _level_unit(rp):
    """T_i = c_i / max_{j∈N_i} v_j: within a factor d_i of the uniform row's value."""
    vmax = np.zeros(rp.m)
    np.maximum.at(vmax, rp.rows, rp.v_cols)
    return rp.c / np.where(vmax > 0, vmax, 1.0)


def _sc_uniform(rp):
    return _level_unit(rp)[rp.rows]  # the solver's unit of every edge of row i: T_i


def _sc_global(rp):
    """One unit for every edge (a QP's Hessian 2I stays isotropic): the largest uniform-row
    value max_i c_i/Σ_{N_i} v, or the prior's largest weight if larger."""
    den = np.bincount(rp.rows, weights=rp.v_cols, minlength=rp.m)
    g = float(np.max(rp.c / np.where(den > 0, den, np.inf), initial=0.0))
    if rp.w0 is not None:
        g = max(g, float(np.max(np.abs(rp.w0), initial=0.0)))
    return np.full(len(rp.rows), g if g > 0 else 1.0)


def _row_level(rp):
    """One level per row, t_i = T_i·u_i (:func:`_level_unit`): the solver sees u = O(1)."""
    import cvxpy as cp
    u = cp.Variable(rp.m)
    return u, _row_matrix(rp) @ cp.multiply(_level_unit(rp), u)


def _cp_min_max(w, rp):
    # per row: min Σ u_i with ω_ij <= t_i.  Each row then takes its own smallest largest
    # weight, the uniform row (unique), whose largest is the global min max ω: the
    # tie-break that makes the optimum unique and equal to the closed form's
    import cvxpy as cp
    u, t = _row_level(rp)
    return cp.Minimize(cp.sum(u) / rp.m), [w <= t]


def _cp_max_min(w, rp):
    import cvxpy as cp
    u, s = _row_level(rp)  # per row, as min-max: the uniform row, the global max min ω
    return cp.Maximize(cp.sum(u) / rp.m), [w >= s]


def _pl_min_norm(rp, w, s):
    return polish_clip(rp, w, 0.0, rp.v_cols, s)


def _pl_prior(rp, w, s):
    return polish_clip(rp, w, rp.w0, rp.v_cols, s)


def _pl_uniform(rp, w, s):
    return polish_clip(rp, w, 0.0, 1.0, s)


def _pl_lp(rp, w, s):
    return polish_vertex(rp, w, 1.0 if rp.f is None else rp.f, s)


def _pl_min_total(rp, w, s):
    return polish_vertex(rp, w, 1.0, s)  # f = 1, whatever the file's f


#: Every objective, name -> :class:`Objective`.  A new objective is one entry here (and
#: its tests); :data:`OBJECTIVES`, the CLI's choices and the cvxpy route follow from it.
REGISTRY: dict[str, Objective] = {o.name: o for o in (
    Objective("min-norm", "QP", "least squares ‖ω‖² (eq. (opti1)); = M̂⁺ρv (eq. (Wm))",
              _cf_min_norm, _cp_min_norm, polish=_pl_min_norm, scale=_sc_global),
    Objective("lp", "LP", "min fᵀω, f from the file (eq. (opti))", _cf_lp, _cp_lp, needs_f=True,
              polish=_pl_lp),
    Objective("min-total", "LP", "min Σω (eq. (opti) with f = 1)", _cf_min_total,
              _cp_min_total, polish=_pl_min_total),
    Objective("min-max", "LP", "min max ω (the uniform row attains it)", _cf_uniform,
              _cp_min_max, polish=_pl_uniform, scale=_sc_uniform),
    Objective("prior", "QP", "least change from ω⁰ (default all ones: the unweighted graph)",
              _cf_prior, _cp_prior, polish=_pl_prior, scale=_sc_global),
    Objective("max-min", "LP", "max min ω (the uniform row attains it)", _cf_uniform,
              _cp_max_min, polish=_pl_uniform, scale=_sc_uniform),
    Objective("fastest", "spectral",
              "max rate K·(−abscissa) of (𝒜∘Ω)/ρ − I − B: selective greedy with a "
              "Collatz–Wielandt optimality bound (needs lo > 0)", _cf_fastest, None,
              needs_lo=True),
    Objective("robust-step", "spectral",
              "max the largest stable sampling step of the block (row pattern search; "
              "trace bound; needs lo > 0)", _cf_robust("robust_step"), None, needs_lo=True),
    Objective("robust-delay", "spectral",
              "at step h (weights.sample): max the delay margin [steps], then 1 − ρ (row "
              "pattern search; needs lo > 0)", _cf_robust("robust_delay"), None, needs_lo=True),
    Objective("fastest-sampled", "spectral",
              "at step h and delay d (weights.sample, weights.delay): min ρ of the delayed "
              "iteration (row pattern search; trace and Collatz–Wielandt bounds; needs lo > 0)",
              _cf_robust("fastest_sampled"), None, needs_lo=True),
)}
#: The convex objectives (those with a cvxpy form), name -> "LP" or "QP", as before.
OBJECTIVES: dict[str, str] = {n: o.kind for n, o in REGISTRY.items() if o.cvxpy_form is not None}
check_registry(REGISTRY, OBJECTIVE_NAMES, what="objective",
               source="edopt.model.rules.OBJECTIVE_NAMES")
