"""The certificate of a weight matrix: facts edopt computes from the weights themselves.

Owns :class:`Certificate` and :func:`certify` (and its edge-list path
:func:`certify_edges`): the residual of eq. (sle), irreducibility of the support
(Perron–Frobenius, Theorem THPF), the counts of (sle) (Remark on determinacy), reachability
from the pinned set, and whether S = (𝒜∘Ω)/ρ − I − B of the error dynamics (lame) is
Hurwitz: structurally (a weakly chained diagonally dominant M-matrix, see
:func:`certify_edges`) or by its dense spectral abscissa.  Imports only ``edopt.model``
(reachability) and the row kernels' edge list.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..model.graphs import reached_from
from .rows import edges_of

__all__ = ["Certificate", "certify", "certify_edges", "EIG_CHECK_MAX", "HURWITZ_TOL"]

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


@dataclass(frozen=True)
class Certificate:
    """Facts about a weight matrix, computed by edopt from the weights themselves.

    ``residual`` is ‖(𝒜∘Ω)v − ρ v‖∞ / ‖ρ v‖∞.  ``irreducible``: the support of 𝒜∘Ω is
    strongly connected, so Perron–Frobenius makes ρ a simple eigenvalue with v its unique
    positive eigenvector (``perron``, when also Ω >= 0 and the residual is small).

    **The support rule** (one for every route): an edge is in the support iff ω > 0,
    exactly, with no threshold (irreducibility is a property of the pattern, however
    skewed the weights).  A designed weight is zero iff the design put it at the lower
    bound lo = 0: the closed form sets such weights to 0 exactly (the row kernels of
    :mod:`edopt.design.rows` clip to the bound), and the cvxpy route's polish
    (:mod:`edopt.design.polish`) puts every edge of its active set at the bound exactly,
    so a solver's 1e-15 left on an edge the optimum sets to 0 is 0 again, and a solver's
    −1e-8 is not a negative weight.  Both routes of one design therefore read the same
    pattern and give the same verdict.  ``determined`` compares (sle)'s counts: m
    equations, |E| unknowns, rank = number of rows with an edge.

    ``abscissa`` is the numerical spectral abscissa of S = (𝒜∘Ω)/ρ − I − B (error
    dynamics (lame); dense, m <= EIG_CHECK_MAX).  ``reachable``: every agent hears,
    through the support, from a pinned one.  ``hurwitz`` is decided by
    ``hurwitz_route``:

    - ``"structural"`` when Ω >= 0 and (sle) holds (residual <= ``residual_tol``): then S
      is Hurwitz **iff** ``reachable`` (proof in :func:`certify_edges`), whatever the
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
    # objective ``fastest`` only (see :mod:`edopt.design.fastest`): an upper bound on the rate of
    # every feasible design with these bounds, rate_bound − rate, Perron computations,
    # and whether the gap is within edopt.design.fastest's GAP_RTOL/GAP_ATOL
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
    rows, cols = edges_of(A)
    Om = sp.csr_array(weights, dtype=float)
    w = np.asarray(Om[rows, cols]).ravel() if len(rows) else np.zeros(0)
    return certify_edges(A.shape[0], rows, cols, w, v, rho, pinned, K=K,
                          residual_tol=residual_tol, eig_check=eig_check)


def certify_edges(m, rows, cols, w, v, rho, pinned, *, K, residual_tol, eig_check) -> Certificate:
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
    reach = reached_from(support.T.tocsr(), np.flatnonzero(pinned))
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

