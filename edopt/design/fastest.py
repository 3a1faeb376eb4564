"""Fastest-convergence weights: maximise the rate itself (issue 17), with a certificate.

The error dynamics (lame) of the flexible agents are ẋ = K·S(Ω)x with

    S(Ω) = (𝒜∘Ω)/c − I − B,     c = ρ(𝒜) the constant of eq. (sle),

and the certificate's ``rate`` is K·(−abscissa(S)).  With bounds lo <= ω <= hi the
feasible Ω form a *product* of per-row polytopes

    P_i = {ω_i : Σ_j ω_ij v_j = c v_i,  lo <= ω_ij <= hi},

and T(Ω) = S(Ω) + 2I = (𝒜∘Ω)/c + I − B is a nonnegative matrix whose off-diagonal rows
vary independently (its diagonal 1 − b_i is fixed).  S is Metzler, so abscissa(S) =
ρ(T) − 2: **maximising the rate is minimising ρ(T) over a product family**, the problem of
Protasov's spectral simplex method (Math. Program. 156, 2016) and of the (selective) greedy
method of Cvetković & Protasov (arXiv:1807.05099; Math. Program. 2021).

Algorithm (selective greedy for the minimum).  From a feasible Ω⁰ (the bounded min-norm
design), repeat: compute the Perron vector x > 0 of T(Ωᵏ) (:func:`~edopt.design.spectra.perron_root`,
warm-started); in each row minimise ω_i·x over P_i — a fractional knapsack by the ratio
x_j / v_j, O(deg log deg), :func:`~edopt.design.rows.knapsack` — and replace row i only when this
lowers ω_i·x by more than a relative 1e-12 (the *selective* rule: a row that is already a
minimiser is kept, so ties never make the iteration oscillate).

Two phases (issue 30).  Far from the minimum the Perron vectors need few digits: any
x > 0 gives a feasible step and a valid bound.  Phase 1 runs the same greedy with each
vector solved to a relative TOL_GAP × the gap left (TOL_FIRST at first), keeps the design
with the best certified lower end of the rate, and stops when that tolerance would fall
below TOL_EXACT, when no row improves, when the gap is certified, or when a design is
certainly worse than the best (an inexact vector chose badly).  Phase 2 is the greedy
below, every vector to ``tol``, from phase 1's best design and vector; its answer and
certificate are those of the exact greedy.  Row minimisers are a knapsack with no sort
when hi = inf (the cheapest edge per row), and T's CSR pattern is built once.

Why it is monotone and cannot cycle.  With lo > 0 every Ω in the family has the full
support of 𝒜 (strongly connected), so every T(Ω) is irreducible with a unique positive
Perron vector.  If Ωᵏ⁺¹ differs from Ωᵏ only in rows where ω_i·x decreased, then
T(Ωᵏ⁺¹)x <= T(Ωᵏ)x = ρ_k x with strict inequality in a row, and for an irreducible
nonnegative matrix this gives ρ_{k+1} < ρ_k (Collatz–Wielandt, strict form: Horn &
Johnson, *Matrix Analysis*, Thm. 8.1.26 and 8.4.5).  The rate strictly increases; every
row is either its starting value or a vertex of P_i, so there are finitely many designs
the iteration can visit, none twice, and it stops; the tolerance only guards rounding.  With
lo = 0 rows can drop edges, T can become
reducible with a Perron vector that has zeros, and the minimising greedy can cycle or stop
far from the minimum (Cvetković & Protasov, Sect. 3): hence ``fastest`` requires lo > 0
(default :data:`LO_FRACTION` of the largest feasible uniform lower bound).

Certificate (the minimum has one, by Collatz–Wielandt).  For *any* positive x and any
feasible Ω', ρ(T(Ω')) >= min_i (T(Ω')x)_i / x_i >= min_i min_{ω∈P_i} (T(ω)x)_i / x_i, so

    rate(Ω') <= rate_bound = K · max_i [ 1 + b_i − min_{ω∈P_i} (ω·x) / (c x_i) ]

for every feasible design with these bounds (not only vertices).  The bound uses only
x > 0, not x's accuracy.  At the greedy's fixed point every row is a minimiser for the
design's own Perron vector, and the bound equals the rate: ``optimality_gap`` =
``rate_bound`` − ``rate`` is then rounding only.  A design is called ``optimal`` when the
certified gap ``rate_bound`` − ``rate_lower`` (the rate's Collatz–Wielandt lower end) is at
most GAP_RTOL·rate_bound + GAP_ATOL·K.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import OptionError
from .rows import RowProblem, knapsack, waterfill
from .krylov import perron_krylov
from .spectra import DENSE_RHO_MAX, perron_root

__all__ = ["FastestResult", "fastest", "default_lo", "LO_FRACTION", "GAP_RTOL", "GAP_ATOL"]

#: Default lo = LO_FRACTION × the largest lower bound every row can meet,
#: min_i c v_i / Σ_{j∈N_i} v_j (the ``max-min`` optimum): well inside every row's range.
LO_FRACTION = 0.1
#: ``optimal`` when optimality_gap <= GAP_RTOL·rate_bound + GAP_ATOL·K.
GAP_RTOL = 1e-8
GAP_ATOL = 1e-12
#: Relative decrease of ω_i·x below which a row is kept (the selective rule).
SELECT_RTOL = 1e-12
#: Phase 1 (inexact): the first Perron vector to a relative TOL_FIRST, each later one to
#: TOL_GAP × the gap left (relative to ρ(T)), until that falls below TOL_EXACT; then
#: phase 2 solves every vector to ``tol``.  0.3 rather than 0.1: a few more greedy
#: iterations (+4 to +16) for about 30 % fewer products in all (the benchmark graphs at
#: 3·10^4 to 10^6: 666 -> 482, 964 -> 660, 1368 -> 1028, 1397 -> 1002), the same certificate.
TOL_FIRST = 0.3
TOL_GAP = 0.3
TOL_EXACT = 1e-8


class _Greedy:
    """The greedy's per-iteration work on the edge list, with its buffers made once.

    :meth:`at` gathers x at the edges' senders once and gives the rate's bracket at x
    (:meth:`bracket`) and the rows' minimisers (:meth:`step`) from it: the same numbers as
    ``bincount`` over ``w * x[cols]`` and :func:`~edopt.design.rows.knapsack`, written
    into buffers (at 3·10^6 edges a new vector costs page faults, a gather ~10 ms).
    """

    def __init__(self, rp: RowProblem, b: np.ndarray):
        self.rp, self.b = rp, b
        rows, m = rp.rows, rp.m
        n = len(rows)
        self.xc, self.buf, self.buf2 = np.empty(n), np.empty(n), np.empty(n)
        self.inf = not np.isfinite(rp.hi) and n > 0
        if self.inf:  # knapsack's sort-free route: each row's cheapest edge takes the rest
            starts = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
            deg = np.diff(np.r_[starts, n])
            # rows grouped by in-degree d: a (rows, d) table of their edges in CSR order,
            # so a row's first cheapest edge is the argmin of its table row
            self.groups = [(sel, starts[sel], starts[sel][:, None] + np.arange(d))
                           for d in np.unique(deg) for sel in [np.flatnonzero(deg == d)]]
            self.nseg = len(starts)
            self.seg_row = rows[starts]
            self.every_row = self.nseg == m  # seg_row is then arange(m)
            need = rp.c - np.bincount(rows, weights=rp.lo * rp.v_cols, minlength=m)
            self.need = need[self.seg_row]
        self.x = self.cur = None

    def at(self, x: np.ndarray, w: np.ndarray) -> None:
        """Gather x at the senders and Σ_j ω_ij x_j per row (ρ·(N x)_i)."""
        rp = self.rp
        self.x = x
        np.take(x, rp.cols, out=self.xc)
        np.multiply(w, self.xc, out=self.buf)
        self.cur = np.bincount(rp.rows, weights=self.buf, minlength=rp.m)

    def bracket(self) -> tuple[float, float]:
        """Collatz–Wielandt bracket of the rate at x: K·[min g, max g],
        g_i = 1 + b_i − (N x)_i / x_i, N = (𝒜∘Ω)/c (written without the shift, so the
        rate's absolute accuracy is that of (N x)_i / x_i ~ 1e-16, not of ρ(T) ~ 2)."""
        g = 1.0 + self.b - (self.cur / self.rp.rho) / self.x
        return self.rp.K * float(g.min()), self.rp.K * float(g.max())

    def _cheapest(self) -> np.ndarray:
        """:func:`~edopt.design.rows.knapsack` for hi = inf with cost x_j (the same numbers)."""
        rp, rows = self.rp, self.rp.rows
        lo = float(rp.lo)
        ratio = np.divide(self.xc, rp.v_cols, out=self.buf)
        k = np.empty(self.nseg, np.int64)  # each row's first cheapest edge (CSR order on ties)
        for sel, first, E in self.groups:
            k[sel] = first + ratio[E].argmin(axis=1)  # argmin: the first minimum
        vk = rp.v_cols[k]
        wk = lo + self.need / vk
        w = np.full(len(rows), lo)
        w[k] = wk
        res = rp.c - np.bincount(rows, weights=np.multiply(w, rp.v_cols, out=self.buf2), minlength=rp.m)
        part = wk > lo  # each row's partial edge: its equation made exact there
        if self.every_row and part.all():  # the same numbers without the masks' gathers
            w[k] = np.clip(wk + res / vk, lo, rp.hi)
        else:
            w[k[part]] = np.clip(wk[part] + res[self.seg_row[part]] / vk[part], lo, rp.hi)
        return w

    def step(self, w: np.ndarray):
        """The rows' minimisers for x (a knapsack with cost x_j per edge), which rows they
        improve (the selective rule) and the rate bound they give (module docstring)."""
        rp = self.rp
        w_star = self._cheapest() if self.inf else \
            knapsack(rp.rows, rp.m, self.xc, rp.v_cols, rp.c, rp.lo, rp.hi)
        new = np.bincount(rp.rows, weights=np.multiply(w_star, self.xc, out=self.buf), minlength=rp.m)
        bound = rp.K * float(np.max(1.0 + self.b - new / (rp.rho * self.x)))
        cur = self.cur
        return w_star, (cur - new) > SELECT_RTOL * np.abs(cur), bound


@dataclass(frozen=True, eq=False)
class FastestResult:
    """The ``fastest`` design on one graph and its optimality certificate.

    ``rate`` is K·(−abscissa) of S(Ω) from the certified Perron root of T(Ω) (the bracket
    is [``rate_lower``, ``rate_upper``]); ``rate_bound`` bounds the rate of every feasible
    design with these bounds; ``history`` holds the best certified lower end of the rate
    after each phase-1 iteration that raised it, then the rate after each exact
    iteration: non-decreasing up to the brackets' widths (~1e-13·K: the last steps may
    raise the rate by less, while they still tighten the bound); ``iterations`` counts
    Perron-vector computations of both phases (``matvecs`` the products with T they
    took, each warm-started at the previous vector).
    """

    weights: np.ndarray  # one per edge, CSR order
    rate: float
    rate_lower: float
    rate_upper: float
    rate_bound: float
    optimality_gap: float
    optimal: bool
    iterations: int
    history: tuple[float, ...]
    perron: np.ndarray
    lo: float
    hi: float
    matvecs: int = 0  # products with T over every Perron computation

    def certificate_fields(self) -> dict:
        """The fields this design adds to (or sets in) its :class:`~edopt.design.certificate.Certificate`."""
        return {"rate": self.rate, "rate_bound": self.rate_bound,
                "optimality_gap": self.optimality_gap, "iterations": self.iterations,
                "optimal": self.optimal}


def default_lo(rp: RowProblem) -> float:
    """LO_FRACTION × min_i c v_i / Σ_{j∈N_i} v_j (capped by hi): lo > 0 that every row meets."""
    den = np.bincount(rp.rows, weights=rp.v_cols, minlength=rp.m)
    s_star = float(np.min(rp.c / den))
    lo = LO_FRACTION * s_star
    return min(lo, 0.5 * rp.hi) if np.isfinite(rp.hi) else lo


def fastest(rp: RowProblem, *, max_iter: int = 200, tol: float = 1e-13) -> FastestResult:
    """Maximise K·(−abscissa(S(Ω))) over lo <= ω <= hi, (sle) by the selective greedy.

    Parameters
    ----------
    rp : RowProblem
        The graph's rows; ``rp.lo`` must be > 0 (see the module docstring for why).
    max_iter : int
        Perron-vector computations at most.
    tol : float
        Relative width of each Perron root's Collatz–Wielandt bracket.

    Returns
    -------
    FastestResult
    """
    if not rp.lo > 0:
        raise OptionError(f"--lo: objective 'fastest' needs lo > 0 (found {rp.lo!r}): a row "
                          "vertex with ω = 0 can break strong connectivity, and then the "
                          "greedy has no certificate")
    m, rows, cols = rp.m, rp.rows, rp.cols
    v_cols, c = rp.v_cols, rp.c
    b = np.zeros(m) if rp.pinned is None else np.asarray(rp.pinned, float)
    # feasible start: the bounded min-norm design
    w = waterfill(rows, m, np.zeros(len(rows)), v_cols, v_cols, c, rp.lo, rp.hi)
    # T's CSR pattern (𝒜's edges and the nonzero diagonal 1 − b_i) once: each iteration
    # only writes the new weights into it
    d = np.flatnonzero(1.0 - b)
    P = sp.csr_array((np.r_[np.arange(1, len(rows) + 1), -1 - d], (np.r_[rows, d], np.r_[cols, d])),
                     shape=(m, m))
    at_edge = P.data > 0
    edge_of = P.data[at_edge] - 1
    t_data = np.empty(P.nnz)
    t_data[~at_edge] = (1.0 - b)[-1 - P.data[~at_edge]]
    at_edge = np.flatnonzero(at_edge)  # positions, not a mask: a cheaper scatter
    w_T = np.empty(len(edge_of))
    # 32-bit indices when they fit (products ~7 % faster at 10^6); the same T, rewritten
    idx = np.int32 if max(P.nnz, m) < np.iinfo(np.int32).max else P.indices.dtype
    T = sp.csr_array((t_data, P.indices.astype(idx), P.indptr.astype(idx)), shape=(m, m))
    T.has_canonical_format = True  # P's pattern: sorted, no duplicates
    greedy = _Greedy(rp, b)
    # T is primitive when some diagonal entry 1 − b_i is positive: iterate T itself, whose
    # second eigenvalue is relatively farther from ρ(T) than in T + I (35 % fewer steps)
    shift = 0.0 if np.any(b < 1.0) else 1.0
    history: list[float] = []
    best = None
    it = 0
    matvecs = 0

    def solve(w, tol_k, x):
        np.take(w, edge_of, out=w_T)
        T.data[at_edge] = np.divide(w_T, rp.rho, out=w_T)
        # warm-started at the last x; the exact vectors by Krylov–Schur (at the optimum
        # |λ₂|/ρ ≈ 0.98: about half the power iteration's mat-vecs) above the sizes
        # where perron_root takes LAPACK's dense eigenvector first, the inexact ones by
        # perron_root (its power route runs in place)
        if tol_k <= tol and m > DENSE_RHO_MAX:
            pr = perron_krylov(T, tol=tol_k, x0=x, shift=shift)
        else:
            pr = perron_root(T, tol=tol_k, x0=x, shift=shift)
        greedy.at(pr.x, w)  # x at the senders, once: the bracket and the row step use it
        return pr, *greedy.bracket()

    # phase 1, inexact: the same greedy on Perron vectors solved only to TOL_GAP × the
    # gap left (any x > 0 gives a feasible step and a valid bound); it ends near the
    # optimum, at the design with the best certified lower end, and hands it over
    x, probe, tol_k = None, None, TOL_FIRST
    # (the last of max_iter iterations is phase 2's: the answer is always an exact one)
    while it < max_iter - 1 and tol_k > max(tol, TOL_EXACT):
        pr, r_lo, r_hi = solve(w, tol_k, x)
        it += 1
        matvecs += pr.matvecs
        if probe is not None and r_hi < probe[0]:
            break  # certainly worse than the best so far: an inexact vector chose badly
        x = pr.x
        if probe is None or r_lo > probe[0]:
            probe = (r_lo, w, x)
            history.append(r_lo)  # certified progress: the rate is at least this
        w_star, improve, bound = greedy.step(w)
        if bound - r_lo <= GAP_RTOL * abs(bound) + GAP_ATOL * rp.K or not improve.any():
            break
        w = np.where(improve[rows], w_star, w)
        tol_k = min(TOL_FIRST, TOL_GAP * (bound - r_lo) / (rp.K * pr.upper))
    if probe is not None:
        w, x = probe[1], probe[2]
    # phase 2, exact: the selective greedy of the module docstring, every vector to tol
    while it < max_iter:
        pr, r_lo, r_hi = solve(w, tol, x)
        it += 1
        matvecs += pr.matvecs
        rate = 0.5 * (r_lo + r_hi)
        noise = 2.0 * (r_hi - r_lo) + 1e-15 * rp.K
        if best is not None and rate < best[1] - noise - 2.0 * (best[3] - best[2]):
            # in exact arithmetic the step raised the rate (module docstring); a fall
            # beyond the brackets' widths would be a failure: keep the last design
            break
        x = pr.x
        w_star, improve, bound = greedy.step(w)
        best = (w, rate, r_lo, r_hi, bound, x)
        history.append(rate)
        if bound - r_lo <= GAP_RTOL * abs(bound) + GAP_ATOL * rp.K:  # certified gap
            break
        if not improve.any():
            break
        w = np.where(improve[rows], w_star, w)
    w, rate, r_lo, r_hi, bound, x = best
    return FastestResult(
        weights=w, rate=float(rate), rate_lower=float(r_lo), rate_upper=float(r_hi),
        rate_bound=float(bound), optimality_gap=float(bound - rate),
        optimal=bool(bound - r_lo <= GAP_RTOL * abs(bound) + GAP_ATOL * rp.K), iterations=it,
        history=tuple(history), perron=x, lo=float(rp.lo), hi=float(rp.hi), matvecs=matvecs)
