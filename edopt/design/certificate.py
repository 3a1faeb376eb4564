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

from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..model.graphs import reached_from
from .rows import edges_of

__all__ = ["Certificate", "certify", "carry_rho", "certify_edges", "eig_check_at", "EIG_CHECK_MAX",
           "EIG_AUTO_MAX", "HURWITZ_TOL"]

#: Largest m for dense eigenvalue checks asked for (``eig_check=True``).
EIG_CHECK_MAX = 2000
#: Largest m for the dense eigenvalue checks by default (``eig_check=None``): above it the
#: structural verdict and the Collatz–Wielandt bracket decide (issue 30: the dense check
#: at m = 1000 cost 80× the design).
EIG_AUTO_MAX = 200
#: The eigenvalue route calls S Hurwitz only when its abscissa is below −HURWITZ_TOL
#: (S = (𝒜∘Ω)/ρ − I − B has O(1) entries; LAPACK's abscissa is accurate to ~1e-14 there,
#: and a band of 1e-9 keeps a rounding-level "rate" from passing as stability).
HURWITZ_TOL = 1e-9


def _abscissa(S: sp.csr_array) -> tuple[float | None, str | None]:
    """Largest real part of the eigenvalues of S (dense), or None and the reason why not.

    Never raises: a matrix with a non-finite entry (a ρ that overflowed) or one LAPACK
    does not converge on gives None with the reason, and the structural verdict decides.
    """
    if S.shape[0] > EIG_CHECK_MAX:
        return None, f"m = {S.shape[0]} > {EIG_CHECK_MAX}: no dense eigenvalue check"
    if not np.all(np.isfinite(S.data)):
        return None, "S has a non-finite entry: no dense eigenvalue check"
    try:
        return float(np.max(np.linalg.eigvals(S.toarray()).real)), None
    except (np.linalg.LinAlgError, MemoryError) as exc:
        return None, f"dense eigenvalues failed ({exc})"


def eig_check_at(m: int, eig_check: bool | None) -> bool:
    """Whether the dense checks run: on request (True, up to :data:`EIG_CHECK_MAX`), never
    (False), or by default (None) up to :data:`EIG_AUTO_MAX` agents."""
    if eig_check is None:
        return m <= EIG_AUTO_MAX
    return bool(eig_check) and m <= EIG_CHECK_MAX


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
    dynamics (lame); dense, by default for m <= EIG_AUTO_MAX, on request up to
    EIG_CHECK_MAX; ``eig_note`` says why it is None when it was due).  ``reachable``: every agent hears,
    through the support, from a pinned one.  ``hurwitz`` is decided by
    ``hurwitz_route``:

    - ``"structural"`` when Ω >= 0 and (sle) holds (residual <= ``residual_tol``): then S
      is Hurwitz **iff** ``reachable`` (proof in :func:`certify_edges`), whatever the
      weights' scale; ``hurwitz_eig`` is the eigenvalue verdict beside it, a cross-check.
      When not reachable the exact abscissa is 0 and ``rate`` is 0.
    - ``"eigenvalue"`` otherwise: Hurwitz iff abscissa < −:data:`HURWITZ_TOL`.
    - None (``hurwitz`` None) when neither applies (no eigen check at this size).

    ``rho_lower``/``rho_upper``/``rho_converged``: the Collatz–Wielandt bracket of ρ
    when edopt computed ρ (:func:`edopt.design.spectra.spectral_radius`); a ρ that did
    not converge fails ``ok`` (the design is consistent with the ρ it used, but that
    number is not ρ(𝒜)).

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
    eig_note: str | None = None  # why the dense checks did not run or failed
    # ρ as edopt computed it (None when the caller gave ρ): its Collatz–Wielandt bracket
    # and whether that met the tolerance (edopt.design.spectra.PerronRoot)
    rho_lower: float | None = None
    rho_upper: float | None = None
    rho_converged: bool | None = None
    # the network-aware objectives only (see :mod:`edopt.design.robust`): the value the
    # design achieves (step margin [s], delay margin [steps] or 1 − ρ), its bound over every
    # feasible design and the gap, the (h, d) designed for and ρ of the iteration there
    design_value: float | None = None
    design_bound: float | None = None
    design_gap: float | None = None
    design_sample: float | None = None
    design_delay: int | None = None
    design_radius: float | None = None
    # above edopt.design.robust.ROBUST_MAX (edopt.design.robustscale): a certified lower end
    # of design_value, and what is certified and what estimated
    design_lower: float | None = None
    design_note: str | None = None

    @property
    def ok(self) -> bool:
        """All that the Lemma and Theorem TH1 need: Ω >= 0, residual, irreducible, stable,
        and a ρ that converged when edopt computed it."""
        return bool(self.nonnegative and self.residual <= self.residual_tol and self.perron
                    and self.reachable and self.hurwitz is not False
                    and self.rho_converged is not False)

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["ok"] = self.ok
        return d


RHO_FIELDS = ("rho_lower", "rho_upper", "rho_converged")


def carry_rho(cert: Certificate, source: Certificate) -> Certificate:
    """``cert`` with the ρ bracket of ``source`` (a re-certification of the same ρ)."""
    return replace(cert, **{k: getattr(source, k) for k in RHO_FIELDS})


def certify(A, weights, v, rho: float, pinned, *, K: float = 1.0,
            residual_tol: float = 1e-9, eig_check: bool | None = None) -> Certificate:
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
    eig_check : bool or None
        Dense eigenvalue checks: on request (True), never (False), or up to
        :data:`EIG_AUTO_MAX` agents (None, the default); see :func:`eig_check_at`.
    """
    A = sp.csr_array(A, dtype=float)
    A.sum_duplicates()
    rows, cols = edges_of(A)
    Om = sp.csr_array(weights, dtype=float)
    w = np.asarray(Om[rows, cols]).ravel() if len(rows) else np.zeros(0)
    return certify_edges(A.shape[0], rows, cols, w, v, rho, pinned, K=K,
                          residual_tol=residual_tol, eig_check=eig_check)


def certify_edges(m, rows, cols, w, v, rho, pinned, *, K, residual_tol,
                  eig_check: bool | None = None, graph_strong: bool = False) -> Certificate:
    """:func:`certify` on an edge list with one weight per edge (the O(|E|) path).

    ``graph_strong``: the caller has found the graph of *all* the edges strongly
    connected (:func:`edopt.design.weights.design_graph` does, once); when every weight
    is positive the support is that graph, and no second search runs.  A strongly
    connected support with a pinned agent is reachable without a search either.  The
    dense checks run as :func:`eig_check_at` says (default: m <= :data:`EIG_AUTO_MAX`).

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
    rows, cols, w = np.asarray(rows), np.asarray(cols), np.asarray(w, float)
    res_vec = np.bincount(rows, weights=w * v[cols], minlength=m) - rho * v
    res_abs = float(np.max(np.abs(res_vec), initial=0.0))
    scale = float(np.max(np.abs(rho * v), initial=0.0)) or 1.0
    residual = res_abs / scale if np.isfinite(res_abs) else np.inf
    # the support is the pattern of positive weights: Perron–Frobenius needs nothing more
    used = w > 0
    n_used = int(used.sum())
    if m == 1 or (graph_strong and n_used == len(w)):
        irreducible = True  # the caller's one strong-connectivity pass of the same pattern
    else:
        support = sp.csr_array((np.ones(n_used), (rows[used], cols[used])), shape=(m, m))
        irreducible = connected_components(support, directed=True, connection="strong")[0] == 1
    if irreducible:
        reachable = bool(pinned.any())  # strongly connected: every agent hears every other
    else:
        # information flows sender -> receiver: BFS from pinned agents on the transpose
        reach = reached_from(sp.csr_array((np.ones(n_used), (cols[used], rows[used])),
                                          shape=(m, m)), np.flatnonzero(pinned))
        reachable = bool(reach.all())
    rows_with_edge = int(np.count_nonzero(np.bincount(rows, minlength=m)))
    nonneg = bool(np.all(w >= 0))
    eig = eig_check_at(m, eig_check)
    absc, eig_note = None, None
    if eig:
        AO = sp.csr_array((w, (rows, cols)), shape=(m, m))
        S = (AO / rho - sp.eye_array(m) - sp.diags_array(pinned.astype(float))).tocsr()
        absc, eig_note = _abscissa(S)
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
    if absc is not None and len(w):
        try:
            ev, V = np.linalg.eig(AO.toarray())
            k = int(np.argmax(ev.real))
            x = V[:, k].real
            x = x / x[np.argmax(np.abs(x))]
            eig_rho = float(ev[k].real)
            eig_err = float(np.max(np.abs(x - v / v[np.argmax(np.abs(v))])))
        except np.linalg.LinAlgError as exc:
            eig_note = f"dense Perron vector failed ({exc})"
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
        hurwitz_route=route, hurwitz_eig=hurwitz_eig, eig_note=eig_note)

