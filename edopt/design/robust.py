"""Weights designed for the network they run on: ``robust-step``, ``robust-delay``, ``fastest-sampled``.

The sampled scheme (:mod:`edopt.run.sampled`) runs each consensus loop as
x[k+1] = x[k] + hK(−D∘x[k] + N x[k−d]) — for Ω the ``mc`` block of
:mod:`edopt.verify.margins`, D = 1 + b (B's diagonal), N = (𝒜∘Ω)/c, K = 𝒦₁ (eqs. (MC),
(ci1)); for R the ``ug`` block, D = 1 + h_k, N = (G∘R)/ρ(G), K = 𝒦₂ (eqs. (agg), (ci2)).
Over the weights the Lemma allows — the product of row polytopes
P_i = {ω_i : Σ_j ω_ij v_j = c v_i, lo <= ω_ij <= hi} (eq. (sle); lo > 0 keeps the support
𝒜's, strongly connected, so v stays *the* Perron vector) — each objective optimises one
number of that block (:mod:`edopt.design.sampling` computes it, as the margins do):

=================  ===========================================  ==========================
objective          maximises                                    certified bound
=================  ===========================================  ==========================
``robust-step``    h*(ω), the largest stable undelayed step     h* <= 2n / (K Σ_i D_i)
``robust-delay``   at step h: the delay margin (largest d with  none in general
                   every delay 0..d stable), then 1 − ρ there
``fastest-sampled`` at (h, d): 1 − ρ of the delayed iteration   ρ >= max(ρ_tr, 1 − h r̄)
=================  ===========================================  ==========================

**Bounds (valid for every feasible ω, not only the ones searched).**  𝒜 has no self-loops,
so N has a zero diagonal and tr K(N − D) = −K Σ D_i whatever ω.

- *Step.*  If h is stable, every mode μ has |1 + hμ| < 1, so |μ|² < 2|Re μ|/h and
  |Re μ| < 2/h; summing over the n modes, K Σ D_i = Σ|Re μ| < 2n/h.  Hence
  h*(ω) <= 2n/(K Σ D_i) for every design.
- *Rate, d = 0.*  The eigenvalues ν of I + hK(N − D) have mean 1 − hK·mean(D), so
  ρ >= |1 − hK·mean(D)| (ρ_tr).  And the Metzler block's real abscissa −r(ω) gives the real
  eigenvalue 1 − h r(ω) of the iteration, with r(ω) <= r̄ = the Collatz–Wielandt bound of
  :mod:`edopt.design.fastest` (valid for any positive x and every feasible design), so
  ρ >= 1 − h r̄ when h r̄ <= 1.
- *Rate, d >= 1.*  The companion of size n(d+1) has trace Σ(1 − hK D_i), so
  ρ >= |Σ(1 − hK D_i)| / (n(d + 1)) (weak; stated as what it is).

**The problem is not convex** (spectral radius and step margin of a non-symmetric matrix
family), so edopt does not claim the optimum: the result is the best design a
deterministic *row pattern search* finds, with the value it achieves computed exactly
(dense eigenvalues, the functions :func:`edopt.verify.margins.margins` uses), the bound
above where one exists, and the gap.  The search (deterministic, seed
:data:`SEARCH_SEED`): score the bounded min-norm design, the uniform design, ``fastest``
and :data:`RANDOM_STARTS` random points of the product polytope; from the
:data:`DESCENTS` best, sweep the rows, moving row i toward each vertex of P_i
(:func:`~edopt.design.rows.row_vertices`) by a fraction t ∈ {1, 1/2, …, 1/64} and
accepting the first strict improvement, then try :data:`JOINT_MOVES` moves of every row at
once toward random points (a min over modes is not smooth: where two modes tie, only a
joint move improves); every iterate stays feasible (a convex combination of two points of
each P_i); stop when a sweep improves nothing, after :data:`MAX_SWEEPS` sweeps or
:data:`EVAL_BUDGET` evaluations in all (the descents share it).  Tests compare it with a brute-force grid over the
polytopes of small graphs.

**Scope.**  Each evaluation is a dense eigenvalue problem of size n (n(d+1) with a
delay), so this search is for n <= :data:`ROBUST_MAX` agents.  Above, ``robust-step``
and ``fastest-sampled`` (d = 0, h K max D <= 1) take the scalable route of
:mod:`edopt.design.robustscale` (candidate designs, a certified Gershgorin lower end, the
value from sparse modes), and ``robust-delay`` (and ``fastest-sampled`` otherwise) raise an
:class:`~edopt.errors.OptionError`.  A margin of
the *whole* loop is the minimum over its blocks; blocks the weights do not enter (the
follower blocks inside each subgrid) cap it whatever Ω and R are — ``edopt margins``
names the limiting block.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import OptionError
from .rows import RowProblem, knapsack, row_vertices, waterfill
from .sampling import STABLE_TOL, Block, delay_margin, spectral_radius_delayed, step_margin

__all__ = ["RobustResult", "robust_step", "robust_delay", "fastest_sampled", "ROBUST_MAX",
           "MAX_SWEEPS", "block_of"]

#: Largest number of agents the network-aware objectives take (dense eigenvalues per
#: evaluation).
ROBUST_MAX = 200
#: Row sweeps of the pattern search at most.
MAX_SWEEPS = 60
#: Largest in-degree whose row vertices are enumerated (2^(d−1)·d of them with hi finite).
VERTEX_DEG_MAX = 12
#: Fractions of the move toward a vertex the search tries, largest first.
FRACTIONS = tuple(2.0 ** -k for k in range(7))
#: Relative improvement below which a move is not accepted (rounding of the eigenvalues).
IMPROVE_RTOL = 1e-10
#: Random starting points (besides min-norm, uniform, fastest), descents from the best
#: starts, joint moves per sweep, evaluations in all at most, and the fixed seed
#: (the search is deterministic).
RANDOM_STARTS = 12
DESCENTS = 3
JOINT_MOVES = 8
EVAL_BUDGET = 4_000
SEARCH_SEED = 0
#: Largest delay the robust-delay scan tries.
DELAY_SCAN_MAX = 64


@dataclass(frozen=True, eq=False)
class RobustResult:
    """A network-aware design and its certificate (module docstring).

    ``value`` is what the objective maximises, computed exactly for ``weights``:
    the step margin [s] (``robust-step``), the delay margin [steps] (``robust-delay``;
    inf when every delay is stable), or 1 − ρ (``fastest-sampled``).  ``bound`` bounds it
    over every feasible design (None where none is computed) and ``gap`` = bound − value.
    ``spectral_radius`` is ρ of the iteration at (``sample``, ``delay``) (None for
    ``robust-step``); ``start`` names the starting design the search improved on.
    Above :data:`ROBUST_MAX` agents (:mod:`edopt.design.robustscale`) ``lower`` is a
    certified lower end of ``value`` and ``route`` says which parts are certified and
    which estimated; the dense route leaves both None (its value is dense-exact).
    """

    weights: np.ndarray
    objective: str
    value: float
    bound: float | None
    gap: float | None
    spectral_radius: float | None
    sample: float | None
    delay: int
    start: str
    start_value: float
    evaluations: int
    sweeps: int
    lo: float
    hi: float
    lower: float | None = None  # certified lower end of value (the scalable route)
    route: str | None = None  # what is certified and what estimated (the scalable route)

    def certificate_fields(self) -> dict:
        """The fields this design adds to its :class:`~edopt.design.certificate.Certificate`."""
        return {"design_value": self.value, "design_bound": self.bound,
                "design_gap": self.gap, "design_sample": self.sample,
                "design_delay": self.delay, "design_radius": self.spectral_radius,
                "design_lower": self.lower, "design_note": self.route,
                "iterations": self.evaluations}


def block_of(rp: RowProblem, w: np.ndarray) -> Block:
    """The consensus block x⁺ = x + hK(−D x + N x[k−d]) of the weights ``w`` (CSR order)."""
    b = np.zeros(rp.m) if rp.pinned is None else np.asarray(rp.pinned, float)
    N = sp.csr_array((w / rp.rho, (rp.rows, rp.cols)), shape=(rp.m, rp.m))
    return Block("design", rp.K, 1.0 + b, N)


class _Dense:
    """The search's fast path: the block K(N − diag D) as a dense array, filled in place
    (a sparse matrix per evaluation costs more than the eigenvalues at these sizes); the
    same numbers as :class:`~edopt.design.sampling.Block`, whose functions give the
    design's final, reported values."""

    def __init__(self, rp: RowProblem):
        b = np.zeros(rp.m) if rp.pinned is None else np.asarray(rp.pinned, float)
        self.rp, self.D = rp, 1.0 + b
        self.N = np.zeros((rp.m, rp.m))

    def fill(self, w) -> np.ndarray:
        self.N[self.rp.rows, self.rp.cols] = w / self.rp.rho
        return self.N

    def step(self, w) -> float:
        mu = np.linalg.eigvals(self.rp.K * (self.fill(w) - np.diag(self.D)))
        if np.any(mu.real >= 0):
            return 0.0
        return float(np.min(2 * np.abs(mu.real) / np.abs(mu) ** 2))

    def radius(self, w, h: float, d: int) -> float:
        m, K = self.rp.m, self.rp.K
        A0 = np.diag(1.0 - h * K * self.D)
        Ad = h * K * self.fill(w)
        if d == 0:
            C = A0 + Ad
        else:
            C = np.zeros((m * (d + 1), m * (d + 1)))
            C[:m, :m] = A0
            C[:m, m * d:] = Ad
            C[m:, :m * d] = np.eye(m * d)
        return float(np.max(np.abs(np.linalg.eigvals(C))))


def _check(rp: RowProblem, name: str, needs_sample: bool,
           capped: bool = True) -> tuple[float | None, int]:
    if capped and rp.m > ROBUST_MAX:
        raise OptionError(f"--objective {name}: at most {ROBUST_MAX} agents (each evaluation is a "
                          f"dense eigenvalue problem), found {rp.m}; use 'robust-step' or "
                          "'fastest' (scalable; at d = 0 and h·K·max(1 + b) <= 1 'fastest' is "
                          "the fastest sampled design, edopt.design.robustscale)")
    if not rp.lo > 0:
        raise OptionError(f"--lo: objective {name!r} needs lo > 0 (found {rp.lo!r}), so that "
                          "every design keeps 𝒜's strongly connected support")
    h = rp.sample
    if needs_sample and (h is None or not (math.isfinite(h) and h > 0)):
        raise OptionError(f"sample: objective {name!r} designs for a sampling step h > 0 [s] "
                          f"(weights.sample or --sample), found {h!r}")
    d = int(rp.delay or 0)
    return h, d


def _starts(rp: RowProblem) -> list[tuple[str, np.ndarray]]:
    from .fastest import fastest

    z = np.zeros(len(rp.rows))
    out = [("min-norm", waterfill(rp.rows, rp.m, z, rp.v_cols, rp.v_cols, rp.c, rp.lo, rp.hi)),
           ("uniform", waterfill(rp.rows, rp.m, z, np.ones(len(rp.rows)), rp.v_cols, rp.c,
                                 rp.lo, rp.hi)),
           ("fastest", fastest(rp).weights)]
    return out


def _vertices(rp: RowProblem, i: int, sl: slice) -> np.ndarray:
    """The vertices of row i's polytope (enumerated, or the ±unit-cost knapsack ones)."""
    v_row = rp.v_cols[sl]
    k = len(v_row)
    if k <= VERTEX_DEG_MAX:
        return row_vertices(v_row, float(rp.c[i]), rp.lo, rp.hi)
    rows = np.zeros(k, np.int64)
    out = []
    for j in range(k):
        for sgn in (1.0, -1.0):
            f = np.zeros(k)
            f[j] = sgn
            out.append(knapsack(rows, 1, f, v_row, rp.c[i:i + 1], rp.lo, rp.hi))
    return np.unique(np.round(np.array(out), 14), axis=0)


def _random_point(verts, indptr, n_edges, rng) -> np.ndarray:
    """A point of the product of row polytopes: per row a random convex combination of its
    vertices (Dirichlet weights)."""
    w = np.empty(n_edges)
    for i, V in enumerate(verts):
        lam = rng.dirichlet(np.ones(len(V)))
        w[indptr[i]:indptr[i + 1]] = lam @ V
    return w


def _descend(w, s, score, verts, indptr, rng, budget):
    """Pattern search from w (module docstring), plus joint moves of every row toward a
    random point of the product polytope (the row moves alone stall where two modes tie
    in the min); returns (w, s, evaluations, sweeps)."""
    evals, sweeps = 0, 0
    m = len(verts)
    while sweeps < MAX_SWEEPS and evals < budget:
        sweeps += 1
        improved = False
        for i in range(m):
            sl = slice(indptr[i], indptr[i + 1])
            if len(verts[i]) < 2:
                continue  # a row with one feasible point (one in-edge, or lo = hi)
            cur = w[sl].copy()
            for u in verts[i]:
                for t in FRACTIONS:
                    w[sl] = (1 - t) * cur + t * u
                    sc = score(w)
                    evals += 1
                    if sc > s + IMPROVE_RTOL * max(abs(s), 1.0):
                        s, cur = sc, w[sl].copy()
                        improved = True
                        break
                w[sl] = cur
        for _ in range(JOINT_MOVES):
            u = _random_point(verts, indptr, len(w), rng)
            for t in FRACTIONS[1:]:
                cand = (1 - t) * w + t * u
                sc = score(cand)
                evals += 1
                if sc > s + IMPROVE_RTOL * max(abs(s), 1.0):
                    w, s, improved = cand, sc, True
                    break
        if not improved:
            break
    return w, s, evals, sweeps


def _search(rp: RowProblem, score, name: str):
    """Multi-start pattern search (module docstring); ``score`` is maximised."""
    indptr = np.searchsorted(rp.rows, np.arange(rp.m + 1))
    rng = np.random.default_rng(SEARCH_SEED)
    verts = [_vertices(rp, i, slice(indptr[i], indptr[i + 1])) for i in range(rp.m)]
    starts = _starts(rp) + [(f"random {k}", _random_point(verts, indptr, len(rp.rows), rng))
                            for k in range(RANDOM_STARTS)]
    scored = sorted(((score(w), label, w) for label, w in starts), key=lambda x: -x[0])
    evals = len(starts)
    named = {label: sc for sc, label, _ in scored}
    best = None
    sweeps = 0
    for s0, label, w0 in scored[:DESCENTS]:
        w, s, ev, sw = _descend(w0.copy(), s0, score, verts, indptr, rng,
                                max(EVAL_BUDGET - evals, 0))
        evals, sweeps = evals + ev, sweeps + sw
        if best is None or s > best[1]:
            best = (w, s, label)
    w, s, start = best
    return w, s, start, named[start], evals, sweeps


def robust_step(rp: RowProblem) -> RobustResult:
    """Maximise the largest stable undelayed step of the block (module docstring; above
    ROBUST_MAX agents :func:`edopt.design.robustscale.scaled_step`)."""
    if rp.m > ROBUST_MAX:
        from .robustscale import scaled_step
        return RobustResult(**scaled_step(rp))
    _check(rp, "robust-step", needs_sample=False)

    fast = _Dense(rp)

    def score(w):
        return fast.step(w)

    w, s, start, s0, ev, sw = _search(rp, score, "robust-step")
    b = block_of(rp, w)
    s = step_margin(b)[0]  # the reported value: the margins' own arithmetic
    bound = 2.0 * rp.m / (rp.K * float(np.sum(b.D)))
    return RobustResult(w, "robust-step", float(s), bound, bound - float(s), None, None, 0,
                        start, float(s0), ev, sw, rp.lo, rp.hi)


def robust_delay(rp: RowProblem) -> RobustResult:
    """At step h, maximise the delay margin; ties: the smallest ρ at the margin."""
    h, _ = _check(rp, "robust-delay", needs_sample=True)

    fast = _Dense(rp)

    def score(w):
        # the scan of delay_margin on the dense path: d = 0, 1, … until ρ >= 1
        if fast.radius(w, h, 0) >= 1 - STABLE_TOL:
            return -1.0
        b = Block("design", rp.K, fast.D, fast.N)  # dense, filled with w by radius
        steps, r_at, _, _, _ = delay_margin(b, h, DELAY_SCAN_MAX)
        if steps is None:  # every d <= scan stable, the sweep undecided: count the scan
            steps = DELAY_SCAN_MAX
        if steps == math.inf:
            return 1e9  # stable for every delay: nothing beats it
        r = spectral_radius_delayed(b, h, max(int(steps), 0)) if r_at is None else r_at
        return float(steps) + (1.0 - min(r, 1.0)) * 0.5  # lexicographic: steps, then 1 − ρ

    w, s, start, s0, ev, sw = _search(rp, score, "robust-delay")
    b = block_of(rp, w)
    steps, r_at, _, _, _ = delay_margin(b, h, DELAY_SCAN_MAX)
    steps = float(DELAY_SCAN_MAX if steps is None else steps)
    start_steps = float(math.floor(s0)) if s0 < 1e9 else math.inf
    r = None if steps == math.inf else spectral_radius_delayed(b, h, max(int(steps), 0))
    return RobustResult(w, "robust-delay", steps, None, None, r, h, int(steps) if
                        math.isfinite(steps) else 0, start, start_steps, ev, sw, rp.lo, rp.hi)


def fastest_sampled(rp: RowProblem) -> RobustResult:
    """At (h, d), minimise ρ of the delayed iteration (maximise 1 − ρ); above ROBUST_MAX
    agents, at d = 0 and h K max D <= 1, :func:`edopt.design.robustscale.scaled_fastest_sampled`."""
    if rp.m > ROBUST_MAX:
        from .robustscale import scaled_fastest_sampled
        h, d = _check(rp, "fastest-sampled", needs_sample=True, capped=False)
        return RobustResult(**scaled_fastest_sampled(rp, h, d))
    h, d = _check(rp, "fastest-sampled", needs_sample=True)

    fast = _Dense(rp)

    def score(w):
        return 1.0 - fast.radius(w, h, d)

    w, s, start, s0, ev, sw = _search(rp, score, "fastest-sampled")
    b = block_of(rp, w)
    rho = spectral_radius_delayed(b, h, d)
    lower = abs(float(np.sum(1.0 - h * rp.K * b.D))) / (rp.m * (d + 1))
    if d == 0:
        from .fastest import fastest
        lower = max(lower, abs(1.0 - h * rp.K * float(np.mean(b.D))))
        r_bar = fastest(rp).rate_bound
        if h * r_bar <= 1:
            lower = max(lower, 1.0 - h * r_bar)
    bound = 1.0 - lower
    return RobustResult(w, "fastest-sampled", 1.0 - rho, bound, bound - (1.0 - rho), rho, h, d,
                        start, float(s0), ev, sw, rp.lo, rp.hi)
