"""The closed-loop dynamics of the scheme and the routes that propagate them.

State x = [λ (n), χ (n), P_M (m), P_UG (μ)], DGs in file order.  With
S = (𝒜∘Ω)/ρ(𝒜) − I − B on the flexible agents (E selects them), N = diag(1/2α),
b̄ the flexible indicator and c = Wρ:

- MCs, eqs. (MC), (ci1) / (lam1), (ci) for flexible agents and (MC0) / (lam0) for the
  followers:  λ̇ = Λλ + K1·E B c,  Λ = K1 (E S Eᵀ − L̃);
- DG outputs P = clip(N(λ − β), p_min, p_max); while a DG is saturated its Ṗ_i = 0
  in the estimator and in P_M (see :mod:`edopt.saturate`);
- estimator, eq. (pm2):  χ̇ = −K2 L̃ χ + (1 − b̄)∘ΔṖ,
- exchange power, eq. (ER1):  Ṗ_M = −K2 𝒬ᵀ B̃ χ + 𝒬ᵀ(b̄∘ΔṖ),
  with the local mismatch rate ΔṖ = ḋ − Ṗ = ḋ − N λ̇ (the paper's −(1/2α)∘λ̇ when the
  loads are constant);
- UG allocation, eqs. (agg), (ci2):  Ṗ_UG = K2((G∘R)/ρ(G) − I − ℋ) P_UG + K2 ℋ Wᵀ P_M.

𝒜 and G are the graphs *in force* in the segment (:meth:`Problem.adjacency`: the file's
without the links an event took down), and each graph is normalised by its weights' own ρ
(``GraphDesign.rho``): the design's constant c of eq. (sle), which the ``local`` rule keeps
after a link failure (not ρ of the reduced graph).

Between events this is ẋ = M x + g, linear and time invariant, propagated exactly with
the matrix exponential of the augmented matrix [[M, g], [0, 0]] (dense ``expm`` for small
systems, ``expm_multiply`` on the sparse matrix otherwise).

**Load changes** (the paper is silent: eq. (pm1) has no load term).  edopt's choice: each
agent meters the load at its own bus, and the estimator integrates the *measured local
mismatch* ΔP_i = d_i − P_i instead of only −P_i.  A load step Δd_i is therefore an impulse
in ḋ: a follower adds Δd_i to its χ_i, the flexible agent adds its Δd_f to the subgrid's
P_M,j.  Both are local, one-shot actions a real VPP's agents can run, and they keep the
estimator's invariant 𝒬ᵀ(χ − ΔP) + P_M (Theorem TH21) unchanged, so every subgrid returns
to balance.  The invariant is conserved between events only if 1ᵀL_j = 0 (balanced
intra-cluster digraphs); :func:`simulate` warns when that fails.

Propagation routes (:data:`METHODS`): ``dense`` (``expm`` of the augmented matrix),
``krylov`` (one Arnoldi basis per segment with an a posteriori error estimate, falling
back to ``sparse``), ``sparse`` (``expm_multiply``), and every ``solve_ivp`` method as a
numerical cross-check.  With DG limits the exact routes go through the switched
(piecewise-linear) propagation.  :func:`propagate` is the one entry point.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.sparse.linalg import expm_multiply

from ..errors import OptionError, SimulationError
from ..model.problem import Problem, Segment

if TYPE_CHECKING:  # annotations only: the dynamics take any object with .weights, .rho
    from ..design.weights import GraphDesign

__all__ = ["closed_loop", "invariant", "integrate_ivp", "propagate", "power_coordinates",
           "resolve_method", "METHODS", "EXACT_METHODS", "IVP_METHODS", "DENSE_MAX",
           "split_state"]

#: Largest state dimension propagated with dense ``expm``; above it, Krylov.
DENSE_MAX = 1500
#: The exact routes (matrix exponential), and the ``solve_ivp`` methods (cross-checks).
EXACT_METHODS = ("dense", "krylov", "sparse")
IVP_METHODS = ("RK45", "RK23", "DOP853", "Radau", "BDF", "LSODA")
#: Every method name :func:`simulate` accepts, with a one-line description.
METHODS = {
    "auto": f"dense up to {DENSE_MAX} states, else krylov",
    "dense": "exact: scipy.linalg.expm of the augmented matrix",
    "krylov": "exact: one Arnoldi basis per segment, a posteriori error 1e-11 (else sparse)",
    "sparse": "exact: scipy.sparse.linalg.expm_multiply",
    **{m: f"numerical: scipy.integrate.solve_ivp({m!r}), rtol = atol = 1e-10" for m in IVP_METHODS},
}


def resolve_method(method: str, n_states: int) -> str:
    """The concrete route for ``method`` (``auto`` resolved); OptionError if unknown."""
    if method not in METHODS:
        raise OptionError(f"method: unknown propagation method {method!r}; choose one of "
                          + ", ".join(METHODS))
    if method == "auto":
        return "dense" if n_states <= DENSE_MAX else "krylov"
    return method


def power_coordinates(p: Problem) -> tuple[np.ndarray, np.ndarray]:
    """(scale, shift) with x_p = scale·(x − shift): the MC states become the unclipped
    outputs P̂ = (λ − β)/2α [kW], every other state is already in kW.

    Propagating in these coordinates shrinks ‖M‖₁ about 50× (1/2α ~ 150 couples λ into χ
    and P_M) and so the work of every route.
    """
    N = 2 * p.n + p.m + p.mu
    scale = np.concatenate([1.0 / (2 * p.alpha), np.ones(N - p.n)])
    shift = np.concatenate([p.beta, np.zeros(N - p.n)])
    return scale, shift


def mode_matrices(p: Problem, Mp: sp.csr_array, gp: np.ndarray):
    """``mats(active)`` for the mode-switching route :func:`_propagate_switched` (the
    previous route for DG limits, kept only as an independent reference for the tests of
    :mod:`edopt.saturate`): the closed loop (power coordinates) with
    the saturated DGs' Ṗ removed from (pm2) and (ER1); equals ``closed_loop(..., active)``
    transformed (a test checks it), at the cost of two sparse row scalings."""
    N = Mp.shape[0]
    fol = (~p.is_flexible).astype(float)
    Qflx = (p.Q.T @ sp.diags_array(p.is_flexible.astype(float))).tocsr()
    top, gtop = Mp[:p.n], gp[:p.n]  # dP̂/dt = top @ x + gtop, in every mode

    def mats(active):
        sat = (~active).astype(float)
        rows_chi = sp.diags_array(fol * sat) @ top
        rows_pm = Qflx @ sp.diags_array(sat) @ top
        C = sp.vstack([sp.csr_array((p.n, N)), rows_chi, rows_pm, sp.csr_array((p.mu, N))])
        cg = np.concatenate([np.zeros(p.n), fol * sat * gtop, Qflx @ (sat * gtop), np.zeros(p.mu)])
        return (Mp + C).tocsr(), gp + cg
    return mats


def propagate(p: Problem, Mp: sp.csr_array, gp: np.ndarray, x0: np.ndarray, rel: np.ndarray,
              method: str, *, progress=None) -> tuple[np.ndarray, int]:
    """States (N, len(rel)) at relative times ``rel`` of the segment's loop, in power
    coordinates, and the number of saturation switches located.

    ``method`` is a concrete route (see :func:`resolve_method`).  With DG limits the exact
    routes go through :func:`edopt.saturate.propagate_saturated` (the MC block is
    autonomous, every DG's switch times are found on the exact P̂_i(t), the rest is a fixed
    linear system driven by the clipped outputs); ``solve_ivp`` integrates the clipped
    right-hand side directly.  ``progress`` (callable(fraction)) is passed on.
    """
    if method in EXACT_METHODS:
        if p.has_dg_limits:
            from .saturate import propagate_saturated
            X, log = propagate_saturated(p, Mp, gp, x0, rel, method=method, progress=progress)
            return X, log.count
        return _propagate(Mp, gp, x0, rel, method), 0
    return integrate_ivp(Mp, gp, x0, rel, method=method,
                         saturation=p if p.has_dg_limits else None), 0


def split_state(p: Problem, x):
    """(λ, χ, P_M, P_UG) views of a stacked state (N,) or (N, T)."""
    n, m = p.n, p.m
    return x[:n], x[n:2 * n], x[2 * n:2 * n + m], x[2 * n + m:]


def closed_loop(problem: Problem, seg: Segment, omega: GraphDesign, R: GraphDesign,
                active: np.ndarray | None = None):
    """The affine closed loop ẋ = M x + g of one segment (sparse M, dense g).

    See the module docstring for the blocks; eqs. (lam1), (ci), (lam0), (pm2), (ER1),
    (agg), (ci2).  ``active`` (n,) bool marks the DGs inside their limits: a saturated DG's
    output does not change, so its Ṗ_i = 0 in (pm2)/(ER1) instead of λ̇_i/(2α_i).
    """
    p = problem
    n, m, mu = p.n, p.m, p.mu
    K1, K2 = p.K1, p.K2
    E = sp.csr_array((np.ones(m), (p.flexible, np.arange(m))), shape=(n, m))
    # the adjacency in force in this segment (links down removed), normalised by the
    # weights' own ρ (GraphDesign.rho: the design's constant c, eq. (MC)), not by ρ of it
    A_seg, G_seg = p.adjacency(seg)
    S = (sp.csr_array(A_seg.multiply(omega.weights)) / omega.rho - sp.eye_array(m)
         - sp.diags_array(p.pinned.astype(float)))
    Lam = K1 * (E @ S @ E.T - p.L_tilde)
    g_lam = K1 * (E @ (p.pinned * seg.target_prices))
    act = np.ones(n) if active is None else np.asarray(active, float)
    Nd = sp.diags_array(act / (2 * p.alpha))
    fol = sp.diags_array((~p.is_flexible).astype(float))
    flx = sp.diags_array(p.is_flexible.astype(float))
    chi_lam = -(fol @ Nd @ Lam)
    PM_lam = -(p.Q.T @ flx @ Nd @ Lam)
    GR = sp.csr_array(G_seg.multiply(R.weights)) / R.rho
    H = sp.diags_array(p.ug_pinned.astype(float))
    UG = K2 * (GR - sp.eye_array(mu) - H)
    UG_PM = K2 * (H @ sp.csr_array(seg.W.T))
    Z = None
    M = sp.block_array([
        [Lam, Z, Z, Z],
        [chi_lam, -K2 * p.L_tilde, Z, Z],
        [PM_lam, -K2 * (p.Q.T @ p.B_tilde), Z, Z],
        [sp.csr_array((mu, n)), Z, UG_PM, UG],
    ], format="csr")
    g = np.concatenate([g_lam, -(fol @ Nd) @ g_lam, -(p.Q.T @ flx @ Nd) @ g_lam, np.zeros(mu)])
    return M, g


def invariant(problem: Problem, lam, chi, P_M, loads) -> np.ndarray:
    """Theorem TH21's invariant 𝒬ᵀ(χ − ΔP) + P_M with ΔP = d − P (per subgrid) [kW],
    P the actual (clipped) outputs.  Works on (n,) or (n, T) columns (loads (n,) or (n, 1)
    broadcast)."""
    return problem.Q.T @ (chi - (loads - problem.output(lam))) + P_M


def _propagate(M: sp.csr_array, g: np.ndarray, x0: np.ndarray, rel: np.ndarray,
               method: str) -> np.ndarray:
    """States at relative times ``rel`` (sorted, >= 0) of ẋ = Mx + g from x0: (N, len(rel))."""
    N = M.shape[0]
    aug = sp.block_array([[M, sp.csr_array(g[:, None])],
                          [sp.csr_array((1, N)), sp.csr_array((1, 1))]], format="csc")
    z0 = np.append(x0, 1.0)
    out = np.empty((N, len(rel)))
    if method == "dense":
        Ad = aug.toarray()
        cache: dict[float, np.ndarray] = {}
        z, t_prev = z0, 0.0
        for k, t in enumerate(rel):
            h = float(t - t_prev)
            if h > 0:
                key = round(h, 12)
                if key not in cache:
                    cache[key] = sla.expm(Ad * h)
                z = cache[key] @ z
            out[:, k] = z[:N]
            t_prev = t
        return out
    if method == "krylov":
        Z = _krylov_expm(aug.tocsr(), z0, rel)
        if Z is not None:
            return Z[:N]
        method = "sparse"  # not converged within KRYLOV_MAX: fall back
    # sparse: uniform stretches go through expm_multiply's time-grid mode
    k = 0
    z, t_prev = z0, 0.0
    while k < len(rel):
        h = rel[k] - t_prev
        # longest uniform run starting at k with spacing h
        j = k + 1
        if h > 0:
            while j < len(rel) and abs((rel[j] - rel[j - 1]) - h) <= 1e-9 * max(h, 1.0):
                j += 1
        if h <= 0:
            out[:, k] = z[:N]
        elif j - k == 1:
            z = expm_multiply(aug * h, z)
            out[:, k] = z[:N]
        else:
            Z = expm_multiply(aug, z, start=0.0, stop=h * (j - k), num=j - k + 1, endpoint=True)
            out[:, k:j] = Z[1:, :N].T
            z = Z[-1]
        t_prev = rel[j - 1]
        k = j
    return out


#: Krylov dimensions tried by the ``krylov`` method before falling back to expm_multiply.
KRYLOV_DIMS = (40, 80, 160, 320)
#: Relative accuracy asked of the Krylov approximation (a posteriori estimate).
KRYLOV_TOL = 1e-11


def _krylov_expm(A: sp.csr_array, v: np.ndarray, ts: np.ndarray) -> np.ndarray | None:
    """e^{tA} v for every t in ts from one Arnoldi basis (Saad 1992).

    x(t) ≈ β V_k e^{t H_k} e_1; the a posteriori estimate
    β h_{k+1,k} |e_kᵀ e^{t H_k} e_1| (the residual of the Krylov ODE) must be below
    ``KRYLOV_TOL``·max(‖v‖∞, ‖x(t)‖∞) at every t, or the dimension is doubled; None if
    :data:`KRYLOV_DIMS` is exhausted.  Arnoldi with two passes of classical Gram–Schmidt.
    """
    n = len(v)
    kmax = KRYLOV_DIMS[-1]
    beta = float(np.linalg.norm(v))
    if beta == 0:
        return np.zeros((n, len(ts)))
    # breakdown is judged against ‖A‖ (h_{j+1,j} = ‖A v_j − …‖ for a unit v_j), never
    # against ‖v‖: from a large, nearly stationary state the latter declared an invariant
    # subspace after one step and froze the slow modes (5 kW off in P_UG at 1e5-kW loads)
    anorm = float(abs(A).sum(axis=1).max()) if A.nnz else 0.0
    V = np.empty((kmax + 1, n))
    H = np.zeros((kmax + 1, kmax))
    V[0] = v / beta
    j = 0
    for k in KRYLOV_DIMS:
        breakdown = False
        while j < k:
            w = A @ V[j]
            for _ in range(2):
                h = V[:j + 1] @ w
                w -= h @ V[:j + 1]
                H[:j + 1, j] += h
            H[j + 1, j] = np.linalg.norm(w)
            if H[j + 1, j] <= 1e-14 * anorm:  # (numerically) invariant subspace
                breakdown = True
                j += 1
                break
            V[j + 1] = w / H[j + 1, j]
            j += 1
        Hk = H[:j, :j]
        E = np.empty((j, len(ts)))
        t_prev, F = 0.0, np.eye(j)[:, 0]
        steps: dict[float, np.ndarray] = {}
        for c, t in enumerate(ts):  # march e^{t H} e_1 through the grid (small dense expm)
            if t > t_prev:
                key = round(float(t - t_prev), 12)
                if key not in steps:
                    steps[key] = sla.expm(Hk * key)
                F = steps[key] @ F
            E[:, c] = F
            t_prev = t
        X = beta * (V[:j].T @ E)
        # the a posteriori estimate decides, after a breakdown too (its h_{j+1,j} is tiny)
        est = beta * H[j, j - 1] * np.abs(E[-1])
        scale = max(float(np.max(np.abs(v))), float(np.max(np.abs(X))))
        if np.all(est <= KRYLOV_TOL * scale):
            return X
        if breakdown:
            return None  # cannot extend the basis: the caller falls back to expm_multiply
    return None


#: Tolerance [kW] on the unclipped output at a limit when deciding saturation.
SATURATION_TOL = 1e-9
#: Bisection steps locating a saturation switch inside an output interval.
SWITCH_BISECTIONS = 60


def _propagate_switched(p: Problem, mats, x0, rel, method, max_switches: int | None = None):
    """The previous mode-switching route for DG limits (a reference for tests only).

    ``mats(active)`` gives (M, g) for a set of unsaturated DGs.  The MC dynamics do not
    depend on saturation, so the unclipped outputs P̂ = x[:n] follow one linear law; the
    estimator and P_M see Ṗ_i = 0 for saturated DGs.  Between switches the loop is linear
    and propagated exactly; a switch (a DG reaching a limit, or its P̂ moving back inside)
    is detected on the output grid and located by the Illinois (regula falsi) method on
    that DG's P̂_i(t) − limit to 1e-12 s, each evaluation an exact propagation.  Excursions
    shorter than one output step are missed: keep the grid fine (the default 0.5 s is).
    Returns (states, number of switches).
    """
    n = p.n
    lo, hi = p.p_min, p.p_max
    tol = SATURATION_TOL
    cache: dict[bytes, tuple] = {}

    def get(active):
        key = np.packbits(active).tobytes()
        if key not in cache:
            M, g = mats(active)
            dense = None
            if method == "dense":
                N = M.shape[0]
                dense = np.zeros((N + 1, N + 1))
                dense[:N, :N] = M.toarray()
                dense[:N, N] = g
            cache[key] = (M, g, dense)
        return cache[key]

    def state(mode, x, tau):
        M, g, dense = mode
        if dense is not None:
            return (sla.expm(dense * tau) @ np.append(x, 1.0))[:-1]
        return _propagate(M, g, x, np.array([tau]), method)[:, 0]

    def status(x, mode):
        M, g, _ = mode
        Ph = x[:n]
        dP = (M @ x + g)[:n]  # the MC block is the same in every mode
        low = (Ph < lo - tol) | ((Ph <= lo + tol) & (dP <= 0))
        high = (Ph > hi + tol) | ((Ph >= hi - tol) & (dP >= 0))
        return ~(low | high)

    def wrong(X, active):
        Ph = X[:n] if X.ndim == 2 else X[:n, None]
        outside = (Ph < lo[:, None] - tol) | (Ph > hi[:, None] + tol)
        inside = (Ph > lo[:, None] + tol) & (Ph < hi[:, None] - tol)
        return (active[:, None] & outside) | (~active[:, None] & inside)

    def crossing(mode, x, a, b, xa, xb, active):
        """Earliest τ in (a, b] where some DG's mode is wrong (x at a: not wrong)."""
        for _ in range(50):
            i = int(np.flatnonzero(wrong(xb, active)[:, 0])[0])
            # the limit DG i crosses: the violated one (active) or the one it sat on
            ref = xb[i] if active[i] else xa[i]
            bound = lo[i] if abs(ref - lo[i]) < abs(ref - hi[i]) else hi[i]
            fa, fb = xa[i] - bound, xb[i] - bound
            ta, tb = a, b
            side = 0
            for _ in range(100):
                if tb - ta <= 1e-12 * max(1.0, tb):
                    break
                tm = tb - fb * (tb - ta) / (fb - fa) if fb != fa else 0.5 * (ta + tb)
                if not (ta < tm < tb):
                    tm = 0.5 * (ta + tb)
                fm = state(mode, x, tm)[i] - bound
                if (fm > 0) == (fb > 0):
                    tb, fb = tm, fm
                    if side == 1:
                        fa *= 0.5
                    side = 1
                else:
                    ta, fa = tm, fm
                    if side == -1:
                        fb *= 0.5
                    side = -1
            xt = state(mode, x, tb)
            # another DG may have switched earlier in (a, tb): look just before tb
            before = state(mode, x, ta)
            if not wrong(before, active).any():
                return tb, xt
            b, xb = ta, before
        return b, xb

    out = np.empty((len(x0), len(rel)))
    x, t_cur, k, switches = np.asarray(x0, float), 0.0, 0, 0
    first = get(np.ones(n, bool))
    active = status(x, first)
    limit = max_switches or 20 * n + 100
    chunk = 64  # propagate ahead in chunks: a switch discards only the rest of a chunk
    while k < len(rel):
        mode = get(active)
        M, g, _ = mode
        j = min(k + chunk, len(rel))
        X = _propagate(M, g, x, rel[k:j] - t_cur, method)
        bad = np.flatnonzero(wrong(X, active).any(axis=0))
        if len(bad) == 0:
            out[:, k:j] = X
            x, t_cur, k = X[:, -1], rel[j - 1], j
            chunk = min(chunk * 2, 4096)
            continue
        chunk = 64
        c = int(bad[0])
        out[:, k:k + c] = X[:, :c]
        a = rel[k + c - 1] - t_cur if c > 0 else 0.0
        xa = X[:, c - 1] if c > 0 else x
        tau, x = crossing(mode, x, a, rel[k + c] - t_cur, xa, X[:, c], active)
        t_cur += tau
        k += c
        new = status(x, first)
        switches += 1
        if switches > limit or np.array_equal(new, active):
            raise SimulationError(f"saturation switching did not settle at t = {t_cur:g} s "
                                  f"({switches} switches)")
        active = new
    return out, switches


def integrate_ivp(M, g, x0, t_eval, *, method: str = "RK45", rtol: float = 1e-10,
                  atol: float = 1e-10, saturation=None):
    """The same system with ``scipy.integrate.solve_ivp`` (an independent check).

    ``saturation = (problem, )`` integrates the clipped (piecewise-linear) loop directly:
    M and g are the all-active matrices in power coordinates, and at every right-hand-side
    evaluation a saturated DG's Ṗ is removed from the estimator and P_M rows.
    """
    from scipy.integrate import solve_ivp

    Ms = sp.csr_array(M)
    if saturation is not None:
        p = saturation
        n = p.n
        fol = (~p.is_flexible).astype(float)
        Qflx = (p.Q.T @ sp.diags_array(p.is_flexible.astype(float))).tocsr()
        lo, hi = p.p_min, p.p_max

        def rhs(t, x):
            dx = Ms @ x + g
            Ph, dP = x[:n], dx[:n]
            sat = ((Ph <= lo) & (dP < 0)) | ((Ph >= hi) & (dP > 0)) | (Ph < lo) | (Ph > hi)
            corr = np.where(sat, dP, 0.0)
            dx[n:2 * n] += fol * corr  # undo −(1 − b̄)∘Ṗ̂ for saturated DGs
            dx[2 * n:2 * n + p.m] += Qflx @ corr  # undo −𝒬ᵀ(b̄∘Ṗ̂)
            return dx
        sol = solve_ivp(rhs, (0.0, float(t_eval[-1])), x0, method=method, t_eval=t_eval,
                        rtol=rtol, atol=atol)
        if not sol.success:
            raise SimulationError(f"solve_ivp ({method}) failed: {sol.message}")
        return sol.y
    # LSODA takes a dense Jacobian only; BDF and Radau take the sparse one
    # LSODA takes a dense Jacobian, as a callable (scipy tests `jac or ...` on it)
    if method == "LSODA":
        Jd = Ms.toarray()
        extra = {"jac": lambda t, x: Jd}
    else:
        extra = {"jac": Ms} if method in ("BDF", "Radau") else {}
    sol = solve_ivp(lambda t, x: Ms @ x + g, (0.0, float(t_eval[-1])), x0, method=method,
                    t_eval=t_eval, rtol=rtol, atol=atol, **extra)
    if not sol.success:
        raise SimulationError(f"solve_ivp ({method}) failed: {sol.message}")
    return sol.y
