"""Per-row kernels of eq. (sle): every objective's closed form is one of these.

Row i of (sle) is Σ_{j∈N_i} ω_ij v_j = c_i (c_i = ρ v_i) with lo <= ω <= hi.  The
kernels work on the edge list (``rows``: receiver per edge, sorted row-major as 𝒜's CSR
pattern; ``v_cols`` = v at each edge's sender), vectorised over all rows at once, in
O(|E|) (O(|E| log |E|) for the knapsack's sort).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

__all__ = ["RowProblem", "edges_of", "waterfill", "clip_root", "knapsack", "min_norm_edges", "row_vertices"]


def edges_of(A) -> tuple[np.ndarray, np.ndarray]:
    """The edge list (``rows``, ``cols``) of adjacency A in its CSR (row-major) order.

    Edges with an explicit zero entry are dropped; both arrays are int64.
    """
    A = sp.csr_array(A)
    rows = np.repeat(np.arange(A.shape[0]), np.diff(A.indptr))
    keep = A.data != 0
    return rows[keep].astype(np.int64), A.indices[keep].astype(np.int64)


@dataclass(frozen=True, eq=False)
class RowProblem:
    """(sle) by rows on an edge list, with everything an objective's forms may use.

    Attributes
    ----------
    rows, cols : (|E|,) int
        Receiver and sender of each edge, in 𝒜's CSR (row-major) order.
    m : int
        Number of agents.
    v : (m,) float
        Target Perron vector.
    rho : float
        The constant of (sle): (𝒜∘Ω) v = ρ v.
    lo, hi : float
        Bounds on every weight (lo >= 0; hi may be inf).
    f : (|E|,) or None
        Cost per edge (``lp``), CSR order.
    w0 : (|E|,) or None
        Prior weights (``prior``), CSR order.
    pinned : (m,) bool
        The pinned set (B's diagonal), for objectives about the dynamics.
    K : float
        The gain (𝒦₁ or 𝒦₂) that scales the rate.
    sample, delay : float or None, int
        The sampling step h [s] and link delay d [steps] the network-aware objectives
        design for (:mod:`edopt.design.robust`); None and 0 for the others.
    v_cols, c : (|E|,), (m,)
        v at each edge's sender and the right-hand sides ρ v (derived).
    """

    rows: np.ndarray
    cols: np.ndarray
    m: int
    v: np.ndarray
    rho: float
    lo: float
    hi: float
    f: np.ndarray | None = None
    w0: np.ndarray | None = None
    pinned: np.ndarray | None = None
    K: float = 1.0
    sample: float | None = None
    delay: int = 0

    def __post_init__(self):
        # gathered once: every kernel reads them, and at 3·10^6 edges a gather costs ~10 ms
        object.__setattr__(self, "v_cols", self.v[self.cols])
        object.__setattr__(self, "c", self.rho * self.v)

    @property
    def bounded(self) -> bool:
        return bool(self.lo > 0 or np.isfinite(self.hi))


def waterfill(rows, m, a, b, v_cols, c, lo, hi, iters: int = 200, state=None) -> np.ndarray:
    """Per row, ω_j = clip(a_j + τ_i b_j, lo, hi) with Σ_j v_j ω_j = c_i (b > 0).

    The weights of :func:`clip_root`; ``state`` (−1 at lo, 0 free, +1 at hi per edge) is
    an optional starting active set (the cvxpy route's polish starts from its solver's).
    """
    return clip_root(rows, m, a, b, v_cols, c, lo, hi, max_iter=iters, state=state)[0]


def clip_root(rows, m, a, b, v_cols, c, lo, hi, *, max_iter: int = 200, state=None):
    """(ω, converged, iterations, state): τ_i with g_i(τ) = Σ_j v_j clip(a_j + τ b_j, lo, hi) = c_i.

    g_i is continuous, nondecreasing and piecewise linear in τ, with breakpoints
    (lo − a_j)/b_j and (hi − a_j)/b_j.  Below the smallest lower breakpoint every edge is
    at lo (g = lo·Σv <= c, the row is feasible); above the largest upper one (or, without
    hi, at the all-free τ) g >= c: a bracket.  A safeguarded Newton iteration (Newton on
    the current piece, a bisection whenever Newton leaves the bracket or finds no free
    edge, and every fourth step) reaches the root's piece, where Newton is exact; a row is
    done when the Newton point keeps the active set of the point it came from, or g = c
    to rounding.  The free edges' weights then get one residual correction
    ω_F += b·r_i/Σ_F v b, so a single free edge solves its row to rounding even where
    a_j + τ b_j cancels (a weight far below the prior a).  Vectorised over rows: O(|E|)
    per round.  A bracket of a few ulps is accepted as the root (a bound tie).
    """
    a = np.broadcast_to(np.asarray(a, float), v_cols.shape)
    b = np.broadcast_to(np.asarray(b, float), v_cols.shape)
    fin = bool(np.isfinite(hi))
    has_edge = np.bincount(rows, minlength=m) > 0
    vb = v_cols * b

    def clipped(tau):
        x = a + tau[rows] * b
        return x, np.clip(x, lo, hi)

    def classes(x):
        st = np.zeros(len(x), np.int8)
        st[x <= lo] = -1
        if fin:
            st[x >= hi] = 1
        return st

    def newton_from(st):
        free = st == 0
        hv = hi if fin else 0.0
        rest = c - np.bincount(rows, np.where(free, 0.0, v_cols * np.where(st < 0, lo, hv)),
                               minlength=m)
        fa = np.bincount(rows, np.where(free, v_cols * a, 0.0), minlength=m)
        fb = np.bincount(rows, np.where(free, vb, 0.0), minlength=m)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(fb > 0, (rest - fa) / fb, np.nan)

    tL = np.full(m, np.inf)
    np.minimum.at(tL, rows, (lo - a) / b)
    if fin:
        tU = np.full(m, -np.inf)
        np.maximum.at(tU, rows, (hi - a) / b)
    else:
        tU = newton_from(np.zeros(len(rows), np.int8))
    tL = np.where(has_edge, tL, 0.0)
    tU = np.where(has_edge, np.maximum(tU, tL), 0.0)
    # the first point: Newton on the given active set (default: every edge free)
    tau = newton_from(np.zeros(len(rows), np.int8) if state is None else np.asarray(state, np.int8))
    tau = np.where(np.isfinite(tau) & (tau >= tL) & (tau <= tU), tau, 0.5 * (tL + tU))
    done = ~has_edge
    it = 0
    for it in range(1, max_iter + 1):
        x, w = clipped(tau)
        g = np.bincount(rows, v_cols * w, minlength=m)
        scale = np.bincount(rows, np.abs(v_cols * w), minlength=m) + np.abs(c)
        hit = np.abs(g - c) <= 4 * np.finfo(float).eps * scale
        over = g > c
        tU = np.where(~done & over, np.minimum(tU, tau), tU)
        tL = np.where(~done & ~over, np.maximum(tL, tau), tL)
        st = classes(x)
        slope = np.bincount(rows, np.where(st == 0, vb, 0.0), minlength=m)
        with np.errstate(divide="ignore", invalid="ignore"):
            tn = np.where(slope > 0, tau + (c - g) / slope, np.nan)
        inside = np.isfinite(tn) & (tn >= tL) & (tn <= tU)
        same = np.ones(m, bool)
        if np.any(inside):
            xn = a + np.where(inside, tn, tau)[rows] * b
            diff = classes(xn) != st
            same = ~np.bincount(rows, diff.astype(float), minlength=m).astype(bool)
        tiny = (tU - tL) <= 4 * np.finfo(float).eps * np.maximum(np.abs(tL), np.abs(tU))
        finish = ~done & (hit | (inside & same) | tiny)
        tau = np.where(finish & inside & same, tn, tau)
        done = done | finish
        if done.all():
            break
        bisect = ~inside | (it % 4 == 0)
        tau = np.where(done, tau, np.where(bisect, 0.5 * (tL + tU), tn))
    x, w = clipped(tau)
    st = classes(x)
    free = st == 0
    r = c - np.bincount(rows, v_cols * w, minlength=m)
    fb = np.bincount(rows, np.where(free, vb, 0.0), minlength=m)
    corr = np.where(fb > 0, r / np.where(fb > 0, fb, 1.0), 0.0)
    w = np.where(free, np.clip(w + b * corr[rows], lo, hi), w)
    return w, bool(done.all()), it, st


def knapsack(rows, m, f, v_cols, c, lo, hi) -> np.ndarray:
    """Per row min Σ f_j ω_j s.t. Σ v_j ω_j = c_i, lo <= ω <= hi: fill by ratio f_j/v_j.

    Every edge starts at lo; the remaining c_i − lo·Σ v_j is poured into the row's edges
    cheapest ratio first, each up to hi (a continuous knapsack; optimal by exchange).
    """
    w = np.full(len(rows), float(lo))
    need = c - np.bincount(rows, weights=lo * v_cols, minlength=m)
    if not len(rows):
        return w
    if not np.isfinite(hi):
        # no upper bound: the row's cheapest edge (the first in CSR order among ties, as
        # the sort below would pick) takes it all; O(|E|), no sort (``fastest`` calls this
        # once per iteration on every row)
        ratio = f / v_cols
        starts = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
        low = np.minimum.reduceat(ratio, starts)
        cand = np.flatnonzero(ratio == np.repeat(low, np.diff(np.r_[starts, len(rows)])))
        k = cand[np.r_[True, rows[cand[1:]] != rows[cand[:-1]]]]
        w[k] = lo + need[rows[k]] / v_cols[k]
    else:
        order = np.lexsort((f / v_cols, rows))  # by row, then cheapest ratio first
        r, vv = rows[order], v_cols[order]
        counts = np.bincount(r, minlength=m)
        first = np.concatenate([[0], np.cumsum(counts)[:-1]])  # sorted position of each row's first edge
        cap = (hi - lo) * vv
        cs = np.cumsum(cap)
        before = cs - cap - (cs - cap)[first[r]]  # capacity of cheaper edges in the same row
        take = np.clip(need[r] - before, 0.0, cap)
        # an edge filled to capacity is at hi exactly (lo + (hi − lo)·v/v can round past it)
        w[order] = np.where(take >= (hi - lo) * vv, hi, lo + take / vv)
    # make each row's equation exact on its partial edge (the cumulative sums above carry
    # rounding of the order of all rows' capacities); a vertex has at most one such edge
    res = c - np.bincount(rows, weights=w * v_cols, minlength=m)
    partial = np.flatnonzero((w > lo) & (w < hi))
    idx = np.full(m, -1, np.int64)
    idx[rows[partial]] = partial
    has = idx >= 0
    w[idx[has]] = np.clip(w[idx[has]] + res[has] / v_cols[idx[has]], lo, hi)
    return w


def min_norm_edges(rows, m, v_cols, c) -> np.ndarray:
    """ω_ij = c_i v_j / Σ_{k∈N_i} v_k²: the minimum-norm solution of row i of (sle)."""
    den_ = np.bincount(rows, weights=v_cols**2, minlength=m)
    return c[rows] * v_cols / den_[rows]


def row_vertices(v_row: np.ndarray, c_i: float, lo: float, hi: float) -> np.ndarray:
    """Every vertex of one row's polytope {ω : Σ_j ω_j v_j = c_i, lo <= ω <= hi}.

    A vertex has at most one weight strictly between the bounds: choose the free edge k
    and put each other edge at lo or hi; ω_k is then fixed by the row equation.  For
    tests and small enumerations (2^(d−1)·d candidates for d in-edges).
    """
    from itertools import product

    d = len(v_row)
    levels = (lo,) if not np.isfinite(hi) else (lo, hi)
    out = set()
    for k in range(d):
        others = [j for j in range(d) if j != k]
        for choice in product(levels, repeat=len(others)):
            w = np.empty(d)
            w[others] = choice
            w[k] = (c_i - float(np.dot(w[others], v_row[others]))) / v_row[k]
            tol = 1e-12 * max(1.0, abs(w[k]))
            if lo - tol <= w[k] <= hi + tol:
                out.add(tuple(np.round(np.clip(w, lo, hi), 14)))
    return np.array(sorted(out)).reshape(-1, d)
