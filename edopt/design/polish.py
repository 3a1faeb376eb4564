"""The cvxpy weight route's polish: from a solver's point to the exact optimum of its rows.

Every convex objective of :data:`edopt.design.objectives.REGISTRY` is separable by the rows
of eq. (sle), Σ_{j∈N_i} ω_ij v_j = c_i (c_i = ρ v_i), lo <= ω <= hi, and each row's
optimum has one of two shapes (the KKT conditions of the row):

- **clip form** (the QPs ``min-norm`` and ``prior``, and ``min-max``/``max-min`` posed per
  row, see :mod:`edopt.design.objectives`): ω_ij = clip(a_j + τ_i b_j, lo, hi) with one
  multiplier τ_i per row; (a, b) = (0, v) for min-norm, (ω⁰, v) for prior, (0, 1) for the
  uniform rows.
- **vertex form** (the LPs ``lp`` and ``min-total``): with the row's multiplier y_i every
  edge with f_j/v_j > y_i is at lo, every edge with f_j/v_j < y_i at hi, and the edges
  with f_j/v_j = y_i share the rest.

The polish does what :mod:`edopt.optimum.polish` does for the dispatch: it reads the active
set off the solver's point (an edge within :data:`ACTIVE_RTOL` of its scale s_ij of a bound
is at the bound; s is the solver's unit, :func:`edge_scale` unless the objective has its
own), re-solves the equality-constrained problem exactly on the free set
(τ_i in closed form; the row LP on the free edges by a knapsack), checks the KKT
conditions, and corrects the active set where they fail (a safeguarded Newton iteration
on τ for a clip row, an active-set iteration whose free set only grows for an LP row; at
most :data:`MAX_ITER` rounds).  An
edge the polish puts at a bound holds the bound *exactly*, so an edge at lo = 0 is an
exact zero: the support rule of :class:`edopt.design.certificate.Certificate` (ω > 0, no
threshold) then reads the same pattern from both routes.

s_ij = c_i / (d_i v_j) (d_i the row's in-degree) is the weight that, on every edge of the
row, solves it: the unit of the scaled variable x = ω/s in which the solver works.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .rows import RowProblem, clip_root, knapsack

__all__ = ["ACTIVE_RTOL", "MAX_ITER", "PolishedWeights", "edge_scale", "polish_clip",
           "polish_vertex"]

#: An edge within ACTIVE_RTOL·s_ij of a bound is read as at the bound (the solver's
#: tolerances are ~1e-8 in the scaled variable; a wrong guess is corrected by the KKT check).
ACTIVE_RTOL = 1e-6
#: Rounds of the active-set correction before the polish gives up (one or two in practice).
MAX_ITER = 200
#: Relative tolerance of the KKT checks on ratios (LP rows) and rounding of τ (clip rows).
KKT_RTOL = 1e-12


@dataclass(frozen=True, eq=False)
class PolishedWeights:
    """A polished cvxpy design: weights per edge (CSR order), exact on their active set.

    ``changed``: edges whose classification (at lo, at hi, free) differs from the one
    read off the solver's point; ``moved``: max |ω − ω_solver| / s_ij; ``converged``: the
    KKT conditions hold on every row (if False the weights are the last round's).
    """

    weights: np.ndarray
    iterations: int
    converged: bool
    changed: int
    moved: float


def edge_scale(rp: RowProblem) -> np.ndarray:
    """s_ij = c_i / (d_i v_j): the weight that, on every edge of row i, solves the row."""
    d = np.bincount(rp.rows, minlength=rp.m).astype(float)
    return rp.c[rp.rows] / (d[rp.rows] * rp.v_cols)


def _classify(w, lo, hi, tol):
    """-1 at lo, +1 at hi, 0 free (within tol of a bound counts as at it)."""
    state = np.zeros(len(w), np.int8)
    state[w <= lo + tol] = -1
    if np.isfinite(hi):
        state[(w >= hi - tol) & (state == 0)] = 1
    return state


def _result(s, w_solver, w, start, state, it, ok) -> PolishedWeights:
    moved = float(np.max(np.abs(w - w_solver) / s, initial=0.0))
    return PolishedWeights(w, it, bool(ok), int(np.count_nonzero(start != state)), moved)


def polish_clip(rp: RowProblem, w_solver: np.ndarray, a, b, s=None) -> PolishedWeights:
    """Polish to ω = clip(a + τ_i b, lo, hi) per row (b > 0), from the solver's active set.

    The first round is the exact re-solve on the solver's free set, τ_i =
    (c_i − Σ_fixed v ω − Σ_free v a)/Σ_free v b; the rounds after it correct the active
    set by the safeguarded Newton iteration of :func:`edopt.design.rows.clip_root` (which
    stops at the first τ whose Newton point keeps its active set: the row's KKT point).
    """
    w_solver = np.asarray(w_solver, float)
    s = edge_scale(rp) if s is None else s
    start = _classify(w_solver, rp.lo, rp.hi, ACTIVE_RTOL * s)
    w, ok, it, state = clip_root(rp.rows, rp.m, a, b, rp.v_cols, rp.c, rp.lo, rp.hi,
                                 max_iter=MAX_ITER, state=start)
    return _result(s, w_solver, w, start, state, it, ok)


def polish_vertex(rp: RowProblem, w_solver: np.ndarray, f, s=None) -> PolishedWeights:
    """Polish an LP row design (min fᵀω): fixed edges from the solver, the free ones exact.

    Each round: the edges read as free are re-solved exactly by the row's knapsack on
    them (:func:`edopt.design.rows.knapsack`, the rest of c_i to fill); then the KKT
    check of each row: max ratio f/v over edges above lo <= min ratio over edges below hi
    (reduced costs of the right sign for one multiplier y_i), and the row equation holds.
    Edges that violate it (and, for a residual, the cheapest edge that can move) join the
    free set; a free set that is the whole row is the row's exact LP.
    """
    rows, m, vc, c, lo, hi = rp.rows, rp.m, rp.v_cols, rp.c, rp.lo, rp.hi
    f = np.broadcast_to(np.asarray(f, float), vc.shape)
    ratio = f / vc
    w_solver = np.asarray(w_solver, float)
    s = edge_scale(rp) if s is None else s
    start = _classify(w_solver, lo, hi, ACTIVE_RTOL * s)
    free = start == 0
    hi_val = hi if np.isfinite(hi) else 0.0
    fixed = np.where(start < 0, lo, hi_val)
    nrow = np.bincount(rows, minlength=m)
    w, it = fixed.copy(), 0
    for it in range(1, MAX_ITER + 1):
        rest = c - np.bincount(rows, np.where(free, 0.0, vc * fixed), minlength=m)
        idx = np.flatnonzero(free)
        w = fixed.copy()
        if len(idx):
            # an infeasible rest (the fixed edges overshoot) leaves a residual, not w < lo
            w[idx] = np.clip(knapsack(rows[idx], m, f[idx], vc[idx], rest, lo, hi), lo, hi)
        res = c - np.bincount(rows, vc * w, minlength=m)
        above, below = w > lo, w < hi
        L = np.full(m, -np.inf)  # max ratio over edges above lo: those the row pays for
        U = np.full(m, np.inf)  # min ratio over edges below hi: the cheapest that could rise
        np.maximum.at(L, rows[above], ratio[above])
        np.minimum.at(U, rows[below], ratio[below])
        tol = KKT_RTOL * np.maximum(np.abs(L), np.abs(U))
        tol = np.where(np.isfinite(tol), tol, 0.0)
        bad_row = L > U + tol
        big = np.abs(res) > 1e-13 * np.abs(c)
        add = ~free & ((above & (ratio > U[rows] + tol[rows])) |
                       (below & (ratio < L[rows] - tol[rows])) | (big[rows] & (nrow[rows] > 0)))
        if not np.any(bad_row | big):
            state = np.where(free & (w > lo) & (w < hi), 0, np.where(w <= lo, -1, 1)).astype(np.int8)
            return _result(s, w_solver, w, start, state, it, True)
        if not np.any(add):
            break
        free = free | add
    state = np.where(w <= lo, -1, np.where(w >= hi, 1, 0)).astype(np.int8)
    return _result(s, w_solver, w, start, state, it, False)
