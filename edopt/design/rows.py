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

__all__ = ["RowProblem", "edges_of", "waterfill", "knapsack", "min_norm_edges", "row_vertices"]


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


def waterfill(rows, m, a, b, v_cols, c, lo, hi, iters: int = 80) -> np.ndarray:
    """Per row, ω_j = clip(a_j + τ_i b_j, lo, hi) with Σ_j v_j ω_j = c_i (b > 0).

    Bisection on τ_i (the row sum is nondecreasing in τ), then τ_i exact from the free set.
    """
    def rowsum(tau):
        return np.bincount(rows, weights=v_cols * np.clip(a + tau[rows] * b, lo, hi), minlength=m)

    # bracket: at τ where every a + τ b <= lo the sum is at its minimum, >= hi at maximum
    span = np.max(np.abs(a), initial=0) + max(lo, 0) + (hi if np.isfinite(hi) else 0) + \
        float(np.max(c, initial=0)) / max(float(np.min(v_cols, initial=1)), 1e-300)
    bmin = float(np.min(b, initial=1.0))
    tlo = np.full(m, -span / bmin - 1.0)
    thi = np.full(m, span / bmin + 1.0)
    for _ in range(iters):
        mid = 0.5 * (tlo + thi)
        big = rowsum(mid) > c
        thi = np.where(big, mid, thi)
        tlo = np.where(big, tlo, mid)
    tau = 0.5 * (tlo + thi)
    x = a + tau[rows] * b
    free = (x > lo) & (x < hi)
    clamped = np.clip(x, lo, hi)
    fixed_sum = np.bincount(rows, weights=np.where(free, 0.0, v_cols * clamped), minlength=m)
    free_a = np.bincount(rows, weights=np.where(free, v_cols * a, 0.0), minlength=m)
    free_b = np.bincount(rows, weights=np.where(free, v_cols * b, 0.0), minlength=m)
    has = free_b > 0
    tau = np.where(has, (c - fixed_sum - free_a) / np.where(has, free_b, 1.0), tau)
    return np.where(free, a + tau[rows] * b, clamped)


def knapsack(rows, m, f, v_cols, c, lo, hi) -> np.ndarray:
    """Per row min Σ f_j ω_j s.t. Σ v_j ω_j = c_i, lo <= ω <= hi: fill by ratio f_j/v_j.

    Every edge starts at lo; the remaining c_i − lo·Σ v_j is poured into the row's edges
    cheapest ratio first, each up to hi (a continuous knapsack; optimal by exchange).
    """
    w = np.full(len(rows), float(lo))
    need = c - np.bincount(rows, weights=lo * v_cols, minlength=m)
    order = np.lexsort((f / v_cols, rows))  # by row, then cheapest ratio first
    r, vv = rows[order], v_cols[order]
    counts = np.bincount(r, minlength=m)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])  # sorted position of each row's first edge
    take = np.zeros(len(r))
    if not np.isfinite(hi):
        has = counts > 0
        take[first[has]] = need[has]  # the cheapest edge takes it all
    else:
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
