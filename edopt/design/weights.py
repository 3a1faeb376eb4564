"""Communication-weight design (Lemma lemwt, eqs. (sle), (opti), (opti1)) and certificates.

Given a strongly connected digraph with binary adjacency 𝒜 (edges (i, j): i hears j) and
a positive target v, find weights ω >= 0 on 𝒜's edges with (𝒜∘Ω) v = ρ(𝒜) v.  Then v is
the Perron vector of 𝒜∘Ω with eigenvalue ρ(𝒜) (Theorem THPF), and the LFCC error dynamics
(lame) drive λ_F to v's scaling fixed by the pinned agents: λ_F → Wρ when v = Wρ.

**The scalable route.** Row i of (sle) involves only row i's edges:
Σ_{j∈N_i} ω_ij v_j = ρ v_i.  Every objective below is separable by rows (min-max and
max-min up to a tie-break, see :data:`REGISTRY`), so the design is a vectorised
per-row closed form over the edge list, O(|E|) time and memory; the m × m² Kronecker
matrix of the paper (kept in :mod:`edopt.lemma`) is never formed.

Per row, with c_i = ρ v_i and scalar bounds lo <= ω <= hi (lo >= 0 always: the paper's
LP (opti) states no sign constraint, but the Lemma needs ω >= 0):

- ``min-norm`` (opti1): ω_ij = clip(τ_i v_j, lo, hi); without bounds
  ω_ij = ρ v_i v_j / Σ_{k∈N_i} v_k², which equals the paper's M̂⁺ρv (eq. (Wm)).
- ``prior``: the nearest weights to ω⁰ (default all ones): ω_ij = clip(ω⁰_ij + τ_i v_j, lo, hi).
- ``min-max`` / ``max-min``: the uniform row ω_ij = clip(τ_i, lo, hi) (= c_i / Σ v_j
  without bounds), which attains both the global smallest largest weight
  max_i c_i/Σ_{N_i}v and the global largest smallest weight min_i c_i/Σ_{N_i}v.
- ``lp`` (opti) with cost f, ``min-total`` (f = 1): a continuous knapsack per row, solved
  greedily by the ratio f_ij / v_j: every edge at lo, the cheapest raised first.  An LP
  optimum may leave edges at 0 and so break strong connectivity: the certificate says so.

- ``fastest``: the rate K·(−abscissa) of (𝒜∘Ω)/ρ − I − B itself, maximised over the
  product of the rows' polytopes by a selective greedy of row knapsacks, with a
  Collatz–Wielandt bound on every feasible design's rate (:mod:`edopt.fastest`).

τ_i is found by bisection on the monotone row equation, then made exact by solving the
row equation on the free edges (kernels in :mod:`edopt.rows`).  Each convex objective is
also posed in cvxpy (:data:`DEFAULT_SOLVER` Clarabel; OSQP for the QPs, HiGHS for the LPs)
with ``method="cvxpy"``.  The objectives live in one registry, :data:`REGISTRY` (name →
kind, closed form, cvxpy form, description); :data:`OBJECTIVES` is its convex part as
name → "LP"/"QP".
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components

from ..errors import DesignError, OptionError
from ..model.problem import Problem
from ..optimum.solvers import DEFAULT_SOLVER  # the cvxpy solver used when none is named (re-exported)
from .rows import RowProblem, knapsack, min_norm_edges, waterfill
from .spectra import DENSE_RHO_MAX, spectral_radius  # noqa: F401  (re-exported)

__all__ = ["OBJECTIVES", "REGISTRY", "Objective", "DEFAULT_SOLVER", "Certificate",
           "WeightDesign", "GraphDesign", "spectral_radius", "design_graph", "certify",
           "design_weights", "min_norm", "EIG_CHECK_MAX"]

#: Largest m for dense eigenvalue checks (Perron vector, spectral abscissa).
EIG_CHECK_MAX = 2000
#: The eigenvalue route calls S Hurwitz only when its abscissa is below −HURWITZ_TOL
#: (S = (𝒜∘Ω)/ρ − I − B has O(1) entries; LAPACK's abscissa is accurate to ~1e-14 there,
#: and a band of 1e-9 keeps a rounding-level "rate" from passing as stability).
HURWITZ_TOL = 1e-9


def _abscissa(S: sp.csr_array) -> float | None:
    """Largest real part of the eigenvalues of S (dense up to EIG_CHECK_MAX, else None)."""
    if S.shape[0] > EIG_CHECK_MAX:
        return None
    return float(np.max(np.linalg.eigvals(S.toarray()).real))


# -------------------------------------------------------------- certificate
@dataclass(frozen=True)
class Certificate:
    """Facts about a weight matrix, computed by edopt from the weights themselves.

    ``residual`` is ‖(𝒜∘Ω)v − ρ v‖∞ / ‖ρ v‖∞.  ``irreducible``: the support of 𝒜∘Ω (the
    edges with ω > 0, exactly: irreducibility is a property of the pattern, so no
    threshold, however skewed the weights) is strongly connected, so Perron–Frobenius
    makes ρ a simple eigenvalue with v its unique positive eigenvector (``perron``, when
    also Ω >= 0 and the residual is small).  ``determined`` compares (sle)'s counts: m
    equations, |E| unknowns, rank = number of rows with an edge.

    ``abscissa`` is the numerical spectral abscissa of S = (𝒜∘Ω)/ρ − I − B (error
    dynamics (lame); dense, m <= EIG_CHECK_MAX).  ``reachable``: every agent hears,
    through the support, from a pinned one.  ``hurwitz`` is decided by
    ``hurwitz_route``:

    - ``"structural"`` when Ω >= 0 and (sle) holds (residual <= ``residual_tol``): then S
      is Hurwitz **iff** ``reachable`` (proof in :func:`_certify_edges`), whatever the
      weights' scale; ``hurwitz_eig`` is the eigenvalue verdict beside it, a cross-check.
      When not reachable the exact abscissa is 0 and ``rate`` is 0.
    - ``"eigenvalue"`` otherwise: Hurwitz iff abscissa < −:data:`HURWITZ_TOL`.
    - None (``hurwitz`` None) when neither applies (no eigen check at this size).

    ``rate`` = K·(−abscissa) when Hurwitz.  For objective ``fastest`` the rate is the
    design's own certified Collatz–Wielandt value (any m; the dense abscissa, when
    computed, agrees to ~1e-13), with ``rate_bound``, ``optimality_gap``, ``iterations``
    and ``optimal`` beside it.
    """

    m: int
    edges: int
    edges_used: int
    min_weight: float
    max_weight: float
    total_weight: float
    nonnegative: bool
    residual: float
    residual_abs: float
    irreducible: bool
    perron: bool
    equations: int
    unknowns: int
    rank: int
    determined: bool
    remark_predicts_determined: bool
    reachable: bool
    abscissa: float | None
    hurwitz: bool | None
    rate: float | None
    eig_rho: float | None = None  # numerical ρ(𝒜∘Ω) (m <= EIG_CHECK_MAX)
    eig_vector_error: float | None = None  # ‖x/‖x‖∞ − v/‖v‖∞‖∞ for its Perron vector x
    residual_tol: float = 1e-9
    hurwitz_route: str | None = None  # "structural", "eigenvalue" or None
    hurwitz_eig: bool | None = None  # abscissa < −HURWITZ_TOL (the cross-check)
    # objective ``fastest`` only (see :mod:`edopt.fastest`): an upper bound on the rate of
    # every feasible design with these bounds, rate_bound − rate, Perron computations,
    # and whether the gap is within edopt.fastest's GAP_RTOL/GAP_ATOL
    rate_bound: float | None = None
    optimality_gap: float | None = None
    iterations: int | None = None
    optimal: bool | None = None

    @property
    def ok(self) -> bool:
        """All that the Lemma and Theorem TH1 need: Ω >= 0, residual, irreducible, stable."""
        return bool(self.nonnegative and self.residual <= self.residual_tol and self.perron
                    and self.reachable and self.hurwitz is not False)

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["ok"] = self.ok
        return d


def certify(A, weights, v, rho: float, pinned, *, K: float = 1.0,
            residual_tol: float = 1e-9, eig_check: bool = True) -> Certificate:
    """Certify weights on graph 𝒜 for target v with normalisation ρ and pinned set B.

    Parameters
    ----------
    A : sparse or dense (m, m)
        Binary adjacency (edges i hears j).
    weights : sparse or dense (m, m)
        Ω; only its entries on 𝒜's edges matter (𝒜∘Ω).
    v : (m,)
        Target Perron vector (Wρ, or the desired UG outputs for R).
    rho : float
        The normalisation ρ(𝒜) used by the dynamics (eq. (MC)).
    pinned : (m,) bool
        The diagonal of B (or ℋ).
    K : float
        Gain 𝒦₁ (or 𝒦₂) for the convergence rate.
    """
    A = sp.csr_array(A, dtype=float)
    A.sum_duplicates()
    rows, cols = _edges_of(A)
    Om = sp.csr_array(weights, dtype=float)
    w = np.asarray(Om[rows, cols]).ravel() if len(rows) else np.zeros(0)
    return _certify_edges(A.shape[0], rows, cols, w, v, rho, pinned, K=K,
                          residual_tol=residual_tol, eig_check=eig_check)


def _certify_edges(m, rows, cols, w, v, rho, pinned, *, K, residual_tol, eig_check) -> Certificate:
    """:func:`certify` on an edge list with one weight per edge (the O(|E|) path).

    Notes
    -----
    Structural Hurwitz test.  Let N = (𝒜∘Ω)/ρ >= 0 with N v = v, v > 0 (eq. (sle)), and
    D = diag(v).  Then M = −D⁻¹ S D = I + B − D⁻¹ N D is a Z-matrix whose row sums are
    (M 1)_i = b_i >= 0: weakly diagonally dominant, strictly exactly in the pinned rows.
    By Gershgorin every eigenvalue of M has real part >= 0, so abscissa(S) <= 0, and a
    weakly diagonally dominant Z-matrix is nonsingular iff every row is joined, through
    its nonzero off-diagonal entries (i hears j), to a strictly dominant row — the weakly
    chained diagonally dominant matrices (Shivakumar & Chew, Proc. AMS 43 (1974);
    Azimzadeh & Forsyth, SIAM J. Matrix Anal. Appl. 37 (2016), Thm. 2.7 for L-matrices).
    A nonsingular WDD Z-matrix with nonnegative diagonal is a nonsingular M-matrix, whose
    eigenvalues all have positive real part.  Hence S is Hurwitz iff every agent is
    reached from a pinned agent through the support; otherwise 0 is an eigenvalue (the
    unreached set U hears only U, and S_UU v_U = 0) and the exact abscissa is 0.  Only
    N v = v, N >= 0 and v > 0 are used, not irreducibility: the test covers LP designs
    that drop edges.
    """
    v = np.asarray(v, float)
    pinned = np.asarray(pinned, bool)
    AO = sp.csr_array((w, (rows, cols)), shape=(m, m))
    res_vec = AO @ v - rho * v
    res_abs = float(np.max(np.abs(res_vec), initial=0.0))
    scale = float(np.max(np.abs(rho * v), initial=0.0)) or 1.0
    residual = res_abs / scale
    # the support is the pattern of positive weights: Perron–Frobenius needs nothing more
    used = w > 0
    support = sp.csr_array((np.ones(int(used.sum())), (rows[used], cols[used])), shape=(m, m))
    irreducible = m == 1 or connected_components(support, directed=True, connection="strong")[0] == 1
    # information flows sender -> receiver: BFS from pinned agents on the transpose graph
    reach = _reached_from(support.T.tocsr(), np.flatnonzero(pinned))
    reachable = bool(reach.all())
    rows_with_edge = int(np.count_nonzero(np.bincount(rows, minlength=m)))
    nonneg = bool(np.all(w >= 0))
    S = (AO / rho - sp.eye_array(m) - sp.diags_array(pinned.astype(float))).tocsr()
    absc = _abscissa(S) if eig_check else None
    hurwitz_eig = None if absc is None else bool(absc < -HURWITZ_TOL)
    if nonneg and bool(np.all(v > 0)) and residual <= residual_tol:
        route, hurwitz = "structural", reachable
    elif absc is not None:
        route, hurwitz = "eigenvalue", hurwitz_eig
    else:
        route, hurwitz = None, None
    if hurwitz is None:
        rate = None
    elif route == "structural" and not hurwitz:
        rate = 0.0  # the exact abscissa is 0 (see Notes), whatever rounding says
    else:
        rate = None if absc is None else float(K * -absc)
    eig_rho = eig_err = None
    if eig_check and m <= EIG_CHECK_MAX and len(w):
        ev, V = np.linalg.eig(AO.toarray())
        k = int(np.argmax(ev.real))
        x = V[:, k].real
        x = x / x[np.argmax(np.abs(x))]
        eig_rho = float(ev[k].real)
        eig_err = float(np.max(np.abs(x - v / v[np.argmax(np.abs(v))])))
    return Certificate(
        m=m, edges=len(rows), edges_used=int(used.sum()),
        min_weight=float(w.min()) if len(w) else 0.0,
        max_weight=float(w.max()) if len(w) else 0.0, total_weight=float(w.sum()),
        nonnegative=nonneg, residual=residual, residual_abs=res_abs,
        irreducible=bool(irreducible), perron=bool(irreducible and nonneg and residual <= residual_tol),
        equations=m, unknowns=len(rows), rank=rows_with_edge,
        determined=bool(rows_with_edge == m == len(rows)),
        remark_predicts_determined=bool(len(np.unique(v)) == m),
        reachable=reachable, abscissa=absc, hurwitz=hurwitz, rate=rate,
        eig_rho=eig_rho, eig_vector_error=eig_err, residual_tol=residual_tol,
        hurwitz_route=route, hurwitz_eig=hurwitz_eig)


def _edges_of(A: sp.csr_array) -> tuple[np.ndarray, np.ndarray]:
    A = sp.csr_array(A)
    rows = np.repeat(np.arange(A.shape[0]), np.diff(A.indptr))
    keep = A.data != 0
    return rows[keep].astype(np.int64), A.indices[keep].astype(np.int64)


def _reached_from(Gout: sp.csr_array, sources: np.ndarray) -> np.ndarray:
    m = Gout.shape[0]
    seen = np.zeros(m, bool)
    if len(sources) == 0:
        return seen
    # one BFS from a virtual super-source linked to every source
    aug = sp.vstack([sp.hstack([Gout, sp.csr_array((m, 1))]),
                     sp.csr_array((np.ones(len(sources)), (np.zeros(len(sources), int), sources)),
                                  shape=(1, m + 1))]).tocsr()
    order = breadth_first_order(aug, m, directed=True, return_predecessors=False)
    seen[order[order < m]] = True
    return seen


# ---------------------------------------------------------------- the design
@dataclass(frozen=True, eq=False)
class GraphDesign:
    """Weights designed on one graph: Ω (csr, 𝒜's pattern), its target, ρ, certificate."""

    objective: str
    method: str  # "closed-form" or the cvxpy solver's name
    weights: sp.csr_array
    v: np.ndarray
    rho: float
    certificate: Certificate
    solve_time: float
    status: str = "optimal"
    lo: float = 0.0  # the bounds in force (lo as defaulted, e.g. for ``fastest``)
    hi: float = np.inf
    notes: tuple[str, ...] = ()  # what edopt chose for the user (a defaulted lo)
    info: object = None  # the objective's own result (``fastest``: FastestResult)


class _IndexNames:
    """Agent names for messages when none are given: the index itself (no O(m) list)."""

    def __getitem__(self, i):
        return str(int(i))


def _check_graph(A: sp.csr_array, v: np.ndarray, names, what: str) -> None:
    m = A.shape[0]
    issues = []
    if m < 2:
        raise DesignError(f"{what}: the Lemma needs at least 2 agents (a single agent has "
                          "ρ(𝒜) = 0, so (𝒜∘Ω)v = ρ(𝒜)v cannot hold for v > 0)")
    if A.shape != (m, m) or v.shape != (m,):
        raise DesignError(f"{what}: adjacency {A.shape} and target {v.shape} do not match")
    d = A.diagonal()
    for i in np.flatnonzero(d):
        issues.append(f"{what}: self-loop at {names[i]!r}")
    for i in np.flatnonzero(~(v > 0)):
        issues.append(f"{what}: target of {names[i]!r} is {v[i]:.6g}; the Lemma needs a positive "
                      "Perron vector (every entry > 0)")
    if m > 1:
        ncomp, lab = connected_components(A, directed=True, connection="strong")
        if ncomp > 1:
            root = int(np.flatnonzero(lab == np.bincount(lab).argmax())[0])
            # information flows sender -> receiver, i.e. along Aᵀ
            unreached = np.flatnonzero(~_reached_from(A.T.tocsr(), np.array([root])))
            unheard = np.flatnonzero(~_reached_from(A.tocsr(), np.array([root])))

            def listed(ix):
                return ", ".join(repr(names[i]) for i in ix[:10]) + (" ..." if len(ix) > 10 else "")
            parts = []
            if len(unreached):
                parts.append(f"cannot be reached from {names[root]!r}: {listed(unreached)}")
            if len(unheard):
                parts.append(f"cannot reach {names[root]!r}: {listed(unheard)}")
            issues.append(f"{what}: graph is not strongly connected ({ncomp} strong components; "
                          f"the Lemma needs an irreducible 𝒜); agents that " + "; agents that ".join(parts))
    if issues:
        raise DesignError("; ".join(issues))


def _row_bounds(rows, m, lo, hi, v_cols, c, names, what):
    """Feasibility of each row Σ ω_j v_j = c_i under lo <= ω <= hi (lo >= 0)."""
    low = np.bincount(rows, weights=lo * v_cols, minlength=m)
    high = np.bincount(rows, weights=hi * v_cols, minlength=m) if np.isfinite(hi) else np.full(m, np.inf)
    bad_lo = np.flatnonzero(low > c * (1 + 1e-12))
    bad_hi = np.flatnonzero(high < c * (1 - 1e-12))
    issues = [f"{what}: row {names[i]!r} infeasible: lo·Σ_j v_j = {low[i]:.6g} > ρ·v_i = {c[i]:.6g}"
              for i in bad_lo[:10]]
    issues += [f"{what}: row {names[i]!r} infeasible: hi·Σ_j v_j = {high[i]:.6g} < ρ·v_i = {c[i]:.6g}"
               for i in bad_hi[:10]]
    if issues:
        raise DesignError("; ".join(issues))


def min_norm(A, v, rho: float) -> sp.csr_array:
    """The min-norm Ω of eq. (opti1) in closed form, O(|E|), without checks or certificate.

    Equals the paper's M̂⁺ρv (eq. (Wm)); :func:`design_graph` is the checked, certified
    entry point.  For timing against :func:`edopt.lemma.min_norm_pinv`.
    """
    A = sp.csr_array(A, dtype=float)
    rows, cols = _edges_of(A)
    v = np.asarray(v, float)
    w = min_norm_edges(rows, A.shape[0], v[cols], rho * v)
    return sp.csr_array((w, (rows, cols)), shape=A.shape)


# ------------------------------------------------------------ the objectives
@dataclass(frozen=True)
class Objective:
    """One weight-design objective: a registry entry of :data:`REGISTRY`.

    ``closed_form(rp)`` returns one weight per edge (CSR order) for a
    :class:`~edopt.rows.RowProblem`, or a result with ``weights`` and
    ``certificate_fields()`` (``fastest``).  ``cvxpy_form(w, rp)`` returns (cvxpy
    objective, extra constraints) for the variable w of per-edge weights, posed with (sle)
    and the bounds; None when the objective is not a convex program.  ``needs_f``: the
    ``lp`` cost vector is required; ``needs_lo``: lo > 0 is required (defaulted when not
    given, and the design states it).
    """

    name: str
    kind: str  # "QP", "LP" or "spectral"
    description: str
    closed_form: Callable
    cvxpy_form: Callable | None = None
    needs_f: bool = False
    needs_lo: bool = False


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


def _cf_fastest(rp):
    from .fastest import fastest
    return fastest(rp)


def _cp_min_norm(w, rp):
    import cvxpy as cp
    return cp.Minimize(cp.sum_squares(w)), []


def _cp_prior(w, rp):
    import cvxpy as cp
    return cp.Minimize(cp.sum_squares(w - rp.w0)), []


def _cp_lp(w, rp):
    import cvxpy as cp
    return cp.Minimize((np.ones(len(rp.rows)) if rp.f is None else rp.f) @ w), []


def _cp_min_max(w, rp):
    import cvxpy as cp
    t = cp.Variable()
    return cp.Minimize(t), [w <= t]


def _cp_max_min(w, rp):
    import cvxpy as cp
    s = cp.Variable()
    return cp.Maximize(s), [w >= s]


#: Every objective, name -> :class:`Objective`.  A new objective is one entry here (and
#: its tests); :data:`OBJECTIVES`, the CLI's choices and the cvxpy route follow from it.
REGISTRY: dict[str, Objective] = {o.name: o for o in (
    Objective("min-norm", "QP", "least squares ‖ω‖² (eq. (opti1)); = M̂⁺ρv (eq. (Wm))",
              _cf_min_norm, _cp_min_norm),
    Objective("lp", "LP", "min fᵀω, f from the file (eq. (opti))", _cf_lp, _cp_lp, needs_f=True),
    Objective("min-total", "LP", "min Σω (eq. (opti) with f = 1)", _cf_lp, _cp_lp),
    Objective("min-max", "LP", "min max ω (the uniform row attains it)", _cf_uniform,
              _cp_min_max),
    Objective("prior", "QP", "least change from ω⁰ (default all ones: the unweighted graph)",
              _cf_prior, _cp_prior),
    Objective("max-min", "LP", "max min ω (the uniform row attains it)", _cf_uniform,
              _cp_max_min),
    Objective("fastest", "spectral",
              "max rate K·(−abscissa) of (𝒜∘Ω)/ρ − I − B: selective greedy with a "
              "Collatz–Wielandt optimality bound (needs lo > 0)", _cf_fastest, None,
              needs_lo=True),
)}
#: The convex objectives (those with a cvxpy form), name -> "LP" or "QP", as before.
OBJECTIVES: dict[str, str] = {n: o.kind for n, o in REGISTRY.items() if o.cvxpy_form is not None}


def design_graph(A, v, *, rho: float | None = None, objective: str = "min-norm",
                 lo: float | None = None, hi: float | None = None, f=None, prior=None,
                 method: str = "closed-form", solver: str | None = None, names=None,
                 pinned=None, K: float = 1.0, what: str = "omega",
                 eig_check: bool = True) -> GraphDesign:
    """Design weights on one graph (𝒜 for Ω, or G for R) for target v.

    Parameters
    ----------
    A : (m, m) sparse or dense binary adjacency; edge (i, j) means i hears j.
    v : (m,) positive target.
    rho : ρ(𝒜); computed by :func:`spectral_radius` when None.
    objective : a name in :data:`REGISTRY`.
    lo, hi : per-edge bounds (lo defaults to 0: Ω >= 0 is always enforced; for
        ``fastest`` lo must be > 0 and defaults to :func:`edopt.fastest.default_lo`).
    f : cost per edge for ``lp`` (edge order: row-major, as ``A``'s CSR pattern).
    prior : (m, m) or per-edge weights for ``prior`` (default all ones).
    method : ``closed-form`` (default, O(|E|)) or ``cvxpy`` (convex objectives only).
    solver : cvxpy solver for ``method="cvxpy"`` (default :data:`DEFAULT_SOLVER`).
    pinned : (m,) bool pinned set for the certificate (default: agent 0).
    K : the gain for the rate (and the ``fastest`` objective).
    """
    entry = REGISTRY.get(objective)
    if entry is None:
        raise OptionError(f"--objective: unknown objective {objective!r}; "
                          f"choose one of {', '.join(REGISTRY)}")
    if method not in ("closed-form", "cvxpy"):
        raise OptionError(f"method must be 'closed-form' or 'cvxpy', found {method!r}")
    if method == "cvxpy" and entry.cvxpy_form is None:
        raise OptionError(f"--method cvxpy: objective {objective!r} is not a convex program "
                          f"({entry.kind}) and has no cvxpy form; use --method closed-form")
    A = sp.csr_array(A, dtype=float)
    A.sum_duplicates()
    A.sort_indices()
    m = A.shape[0]
    v = np.asarray(v, float)
    names = names if names is not None else _IndexNames()
    _check_graph(A, v, names, what)
    hi_ = np.inf if hi is None else float(hi)
    if lo is not None and float(lo) < 0:
        raise OptionError(f"--lo: must be >= 0 (the Lemma needs Ω >= 0), found {float(lo)!r}")
    if lo is not None and entry.needs_lo and not float(lo) > 0:
        raise OptionError(f"--lo: objective {objective!r} needs lo > 0, found {float(lo)!r} "
                          "(a row vertex with ω = 0 can break strong connectivity); omit "
                          "--lo for the default")
    if rho is None:
        rho = spectral_radius(A)[0]
    rows, cols = _edges_of(A)
    if pinned is None:
        pinned = np.zeros(m, bool)
        pinned[0] = True
    pinned = np.asarray(pinned, bool)
    notes: tuple[str, ...] = ()
    if lo is None and entry.needs_lo:
        from .fastest import LO_FRACTION, default_lo
        lo_ = default_lo(RowProblem(rows, cols, m, v, float(rho), 0.0, hi_))
        notes = (f"{what}: lo defaulted to {lo_:.6g} = {LO_FRACTION} × min_i ρ·v_i/Σ_(j∈N_i) v_j "
                 f"(objective {objective!r} needs lo > 0)",)
    else:
        lo_ = 0.0 if lo is None else float(lo)
    if hi_ < lo_:
        raise OptionError(f"--hi {hi_!r} < --lo {lo_!r}")
    v_cols = v[cols]
    c = rho * v
    _row_bounds(rows, m, lo_, hi_, v_cols, c, names, what)
    if f is not None:
        f = np.asarray(f, float)
        if f.shape != (len(rows),):
            raise OptionError(f"f: expected one cost per edge ({len(rows)}), found shape {f.shape}")
    elif entry.needs_f:
        raise OptionError(f"objective {objective!r} needs a cost vector f (one entry per edge)")
    w0 = None
    if objective == "prior":
        if prior is None:
            w0 = np.ones(len(rows))
        else:
            pr = np.asarray(prior.toarray() if sp.issparse(prior) else prior, float)
            w0 = pr[rows, cols] if pr.ndim == 2 else pr
            if w0.shape != (len(rows),):
                raise OptionError(f"prior: expected (m, m) or one weight per edge, found {pr.shape}")
    rp = RowProblem(rows, cols, m, v, float(rho), lo_, hi_, f=f, w0=w0, pinned=pinned,
                    K=float(K))
    t0 = time.perf_counter()
    status = "optimal"
    info = None
    if method == "closed-form":
        used = "closed-form"
        out = entry.closed_form(rp)
        if isinstance(out, np.ndarray):
            w = out
        else:
            info, w = out, out.weights
    else:
        w, status, used = _cvxpy_design(entry, rp, solver)
    dt = time.perf_counter() - t0
    Om = sp.csr_array((w, (rows, cols)), shape=(m, m))
    cert = _certify_edges(m, rows, cols, w, v, rho, pinned, K=K, residual_tol=1e-9,
                          eig_check=eig_check)
    if info is not None:
        extra = info.certificate_fields()
        if cert.hurwitz is False:
            extra.pop("rate")  # structurally not Hurwitz: the exact rate is 0
        elif cert.abscissa is None:
            extra["abscissa"] = -extra["rate"] / K
        cert = replace(cert, **extra)
    return GraphDesign(objective, used, Om, v, float(rho), cert, dt, status, lo=lo_, hi=hi_,
                       notes=notes, info=info)


def _cvxpy_solver(solver: str | None) -> str:
    import cvxpy as cp

    name = (solver or DEFAULT_SOLVER).upper()
    if name not in cp.installed_solvers():
        raise OptionError(f"--solver: unknown or not installed solver {solver!r}; "
                          f"installed: {', '.join(cp.installed_solvers())}")
    return name


def _cvxpy_design(entry: Objective, rp: RowProblem, solver):
    """The objective's cvxpy form with (sle) and the bounds (OSQP also takes the LPs)."""
    import cvxpy as cp

    import warnings

    from ..optimum.solvers import SOLVER_OPTIONS
    from ..util.console import captured_output
    from ..errors import SolverError

    name = _cvxpy_solver(solver)
    w = cp.Variable(len(rp.rows), name="omega")
    Mhat = sp.csr_array((rp.v_cols, (rp.rows, np.arange(len(rp.rows)))),
                        shape=(rp.m, len(rp.rows)))
    obj, extra = entry.cvxpy_form(w, rp)
    cons = [Mhat @ w == rp.c, w >= rp.lo] + ([w <= rp.hi] if np.isfinite(rp.hi) else [])
    prob = cp.Problem(obj, cons + extra)
    try:
        # the solver's banner stays off stdout; cvxpy's "may be inaccurate" warning is the
        # returned status (GraphDesign.status), which the certificate then judges
        with captured_output(), warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Solution may be inaccurate", category=UserWarning)
            prob.solve(solver=name, **SOLVER_OPTIONS.get(name, {}))
    except cp.error.SolverError as exc:
        raise SolverError(f"solver {name} failed on objective {entry.name!r}: {exc}") from exc
    if w.value is None:
        raise DesignError(f"objective {entry.name!r}: solver {name} returned status {prob.status}")
    return np.asarray(w.value, float), prob.status, name


@dataclass(frozen=True, eq=False)
class WeightDesign:
    """Ω on 𝒜 and R on G for the data in force at ``t`` (Lemma lemwt for both)."""

    t: float
    omega: GraphDesign
    R: GraphDesign
    problem: Problem = field(repr=False)

    @property
    def objective(self) -> str:
        return self.omega.objective

    def to_dict(self) -> dict:
        return {
            "t": self.t, "objective": self.omega.objective, "method": self.omega.method,
            "subgrids": list(self.problem.subgrid_names), "utility_grids": list(self.problem.ug_names),
            "omega": self.omega.weights.toarray() if self.problem.m <= 5000 else None,
            "R": self.R.weights.toarray(),
            "spectral_radius": self.omega.rho, "spectral_radius_G": self.R.rho,
            "target": self.omega.v, "target_R": self.R.v,
            "certificate": self.omega.certificate.to_dict(),
            "certificate_R": self.R.certificate.to_dict(),
            "solve_time": self.omega.solve_time, "solve_time_R": self.R.solve_time,
        }


def design_weights(problem: Problem, *, t: float = 0.0, objective: str | None = None,
                   lo: float | None = None, hi: float | None = None, f=None, prior=None,
                   method: str = "closed-form", solver: str | None = None,
                   ug_target=None, eig_check: bool = True) -> WeightDesign:
    """Design Ω (target Wρ on 𝒜, pinned B, gain K1) and R (target Wᵀ P_M* on G, pinned ℋ,
    gain K2) for the data in force at t.

    P_M* is the centralized optimum of that data (:func:`~edopt.centralized.analytic_optimum`)
    unless ``ug_target`` is given.  ``f`` (cost of ``lp``) has one entry per
    ``flexible_edges`` entry in the file's order, as ``[weights] f``; it is mapped to 𝒜's
    CSR edge order here (:func:`design_graph` takes CSR order).  Options left as None come
    from the problem's ``[weights]`` table.  Explicit ``omega``/``R`` in the problem (or the segment's event)
    are certified, not designed.
    """
    from ..optimum.analytic import analytic_optimum

    seg = problem.segment_at(t)
    spec = problem.weights
    objective = objective or spec.objective
    lo = spec.lo if lo is None else lo
    hi = spec.hi if hi is None else hi
    f = spec.f if f is None else f
    if f is not None:
        f = file_order_to_csr(problem, f)
    v = seg.target_prices
    if ug_target is None:
        # the scheme's own target: the optimum without P_M/UG limits, which it cannot see
        ug_target = analytic_optimum(problem, t=t, ignore_coupled=True).P_UG
    ug_target = np.asarray(ug_target, float)
    for k in np.flatnonzero(~(ug_target > 0)):
        raise DesignError(f"R: desired output of UG {problem.ug_names[k]!r} is {ug_target[k]:.6g} kW; "
                          "the Lemma needs a positive target (a UG that exports or idles at the "
                          "optimum cannot be a Perron vector entry)")
    explicit_om = seg.omega if seg.omega is not None else (spec.omega if seg.index == 0 else None)
    explicit_R = seg.R if seg.R is not None else (spec.R if seg.index == 0 else None)
    om = _given_or_designed(problem.A, v, explicit_om, objective, lo, hi, f, prior, method,
                            solver, problem.subgrid_names, problem.pinned, problem.K1, "omega",
                            eig_check)
    R = _given_or_designed(problem.G, ug_target, explicit_R, objective if objective != "lp" else "min-norm",
                           lo, hi, None, None, method, solver, problem.ug_names,
                           problem.ug_pinned, problem.K2, "R", True)
    return WeightDesign(t, om, R, problem)


def file_order_to_csr(problem: Problem, f) -> np.ndarray:
    """Cost vector f from ``flexible_edges`` order (the file's) to 𝒜's CSR edge order.

    :func:`design_graph` works on 𝒜's CSR pattern (row-major: by receiver, then sender);
    the file lists edges in any order.  Edges are unique (validated at load), so sorting
    the file's (receiver, sender) keys gives the CSR order.
    """
    e = np.asarray(problem.flex_edges, np.int64).reshape(-1, 2)
    f = np.asarray(f, float)
    if f.shape != (len(e),):
        raise OptionError(f"f: expected one cost per edge ({len(e)}), one per flexible_edges "
                          f"entry in the file's order; found shape {f.shape}")
    return f[np.argsort(e[:, 0] * problem.m + e[:, 1], kind="stable")]


def _given_or_designed(A, v, given, objective, lo, hi, f, prior, method, solver, names, pinned,
                       K, what, eig_check) -> GraphDesign:
    if given is None:
        return design_graph(A, v, objective=objective, lo=lo, hi=hi, f=f, prior=prior,
                            method=method, solver=solver, names=names, pinned=pinned, K=K,
                            what=what, eig_check=eig_check)
    rho = spectral_radius(A)[0]
    W = sp.csr_array(np.asarray(given, float))
    return GraphDesign("explicit", "given", W, np.asarray(v, float), rho,
                       certify(A, W, v, rho, pinned, K=K, eig_check=eig_check), 0.0)
