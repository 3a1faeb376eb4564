"""The closed-loop consensus scheme and its exact propagation between events.

State x = [λ (n), χ (n), P_M (m), P_UG (μ)], DGs in file order.  With
S = (𝒜∘Ω)/ρ(𝒜) − I − B on the flexible agents (E selects them), N = diag(1/2α),
b̄ the flexible indicator and c = Wρ:

- MCs, eqs. (MC), (ci1) / (lam1), (ci) for flexible agents and (MC0) / (lam0) for the
  followers:  λ̇ = Λλ + K1·E B c,  Λ = K1 (E S Eᵀ − L̃);
- DG outputs P = clip(N(λ − β), p_min, p_max); while a DG is saturated its Ṗ_i = 0
  in the estimator and in P_M (see :func:`_propagate_switched`);
- estimator, eq. (pm2):  χ̇ = −K2 L̃ χ + (1 − b̄)∘ΔṖ,
- exchange power, eq. (ER1):  Ṗ_M = −K2 𝒬ᵀ B̃ χ + 𝒬ᵀ(b̄∘ΔṖ),
  with the local mismatch rate ΔṖ = ḋ − Ṗ = ḋ − N λ̇ (the paper's −(1/2α)∘λ̇ when the
  loads are constant);
- UG allocation, eqs. (agg), (ci2):  Ṗ_UG = K2((G∘R)/ρ(G) − I − ℋ) P_UG + K2 ℋ Wᵀ P_M.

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
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.sparse.linalg import expm_multiply

from .errors import DesignError, OptionError
from .problem import Problem, Segment
from .weights import Certificate, GraphDesign, certify, design_weights

__all__ = ["Trajectory", "SegmentRun", "closed_loop", "simulate", "integrate_ivp",
           "DENSE_MAX", "invariant", "write_trajectory"]

#: Largest state dimension propagated with dense ``expm``; above it, Krylov.
DENSE_MAX = 1500
#: Largest m for which simulate() runs the certificates' dense eigen checks (spectral
#: abscissa, Perron vector); above it the certificate relies on irreducibility and
#: reachability (which imply Hurwitz once the Perron condition holds) and says
#: ``hurwitz = None``.  ``edopt weights`` checks up to EIG_CHECK_MAX = 2000.
SIM_EIG_CHECK_MAX = 300
#: Tolerance [kW] before an unclipped output counts as past a limit (saturated).
LIMIT_TOL = 1e-6


@dataclass(frozen=True, eq=False)
class SegmentRun:
    """One segment of a simulation: its data, the weights in force, and their certificates
    *against this segment's own targets* (a ``fixed`` weight after a price change fails)."""

    segment: Segment
    omega: GraphDesign
    R: GraphDesign
    cert_omega: Certificate
    cert_R: Certificate
    invariant_drift: float  # max_t ‖I(t) − I(t_start)‖∞ over the segment [kW]
    state_end: np.ndarray  # state just before the segment ends (x(t_end⁻))


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A simulated trajectory: ``time`` (T,), per-agent series (k, T), in file order.

    At an event time the grid holds two columns with the same time: the state just before
    the event, then just after.  :meth:`at` returns the state just before an event.
    """

    problem: Problem = field(repr=False)
    time: np.ndarray
    lam: np.ndarray
    chi: np.ndarray
    P_M: np.ndarray
    P_UG: np.ndarray
    segments: tuple[SegmentRun, ...]
    warnings: tuple[str, ...]
    method: str
    wall_time: float
    saturated: int = 0  # number of DGs that reach a limit at some time
    switches: int = 0  # saturation switches located by the piecewise-linear propagation

    @property
    def P(self) -> np.ndarray:
        """DG outputs P_i = clip((λ_i − β_i)/(2α_i), p_min, p_max) [kW], (n, T)."""
        return self.problem.output(self.lam)

    @property
    def loads(self) -> np.ndarray:
        """(n, T) bus loads in force at each column (pre-event columns: old loads)."""
        out = np.empty_like(self.lam)
        for k, seg in enumerate(self._segment_of_column()):
            out[:, k] = self.problem.segments[seg].loads
        return out

    def _segment_of_column(self) -> np.ndarray:
        starts = np.array([s.segment.t_start for s in self.segments])
        idx = np.searchsorted(starts, self.time, side="right") - 1
        # a duplicated event time: the first column is pre-event
        dup = np.zeros(len(self.time), bool)
        dup[:-1] = self.time[:-1] == self.time[1:]
        return np.where(dup, idx - 1, idx)

    @property
    def balance(self) -> np.ndarray:
        """(m, T) supply–demand balance Σ_{i∈j} P_i + P_M,j − D_j [kW]."""
        p = self.problem
        return np.stack([p.subgrid_sum(c) for c in (self.P - self.loads).T], axis=1) + self.P_M

    def at(self, t: float) -> dict:
        """The state at time t (just before an event at t), interpolation-free: t must be
        a time of the trajectory (pass it to :func:`simulate` as a requested time)."""
        hits = np.flatnonzero(np.isclose(self.time, t, rtol=0, atol=1e-9))
        if len(hits) == 0:
            raise OptionError(f"--at: t = {t!r} is not a simulated time; request it in simulate(times=...)")
        k = hits[0]
        return {"t": float(self.time[k]), "lambda": self.lam[:, k], "P": self.P[:, k],
                "chi": self.chi[:, k], "P_M": self.P_M[:, k], "P_UG": self.P_UG[:, k]}

    def final(self) -> dict:
        k = len(self.time) - 1
        return {"t": float(self.time[k]), "lambda": self.lam[:, k], "P": self.P[:, k],
                "chi": self.chi[:, k], "P_M": self.P_M[:, k], "P_UG": self.P_UG[:, k]}

    @property
    def invariant_drift(self) -> float:
        return max(s.invariant_drift for s in self.segments)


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
    S = (sp.csr_array(p.A.multiply(omega.weights)) / omega.rho - sp.eye_array(m)
         - sp.diags_array(p.pinned.astype(float)))
    Lam = K1 * (E @ S @ E.T - p.L_tilde)
    g_lam = K1 * (E @ (p.pinned * seg.target_prices))
    act = np.ones(n) if active is None else np.asarray(active, float)
    Nd = sp.diags_array(act / (2 * p.alpha))
    fol = sp.diags_array((~p.is_flexible).astype(float))
    flx = sp.diags_array(p.is_flexible.astype(float))
    chi_lam = -(fol @ Nd @ Lam)
    PM_lam = -(p.Q.T @ flx @ Nd @ Lam)
    GR = sp.csr_array(p.G.multiply(R.weights)) / R.rho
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
    P the actual (clipped) outputs."""
    return problem.subgrid_sum(chi - (loads - problem.output(lam))) + P_M


def _split(p: Problem, x):
    n, m = p.n, p.m
    return x[:n], x[n:2 * n], x[2 * n:2 * n + m], x[2 * n + m:]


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
            if H[j + 1, j] <= 1e-13 * beta:  # invariant subspace: exact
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
        if breakdown:
            return X
        est = beta * H[j, j - 1] * np.abs(E[-1])
        scale = max(float(np.max(np.abs(v))), float(np.max(np.abs(X))))
        if np.all(est <= KRYLOV_TOL * scale):
            return X
    return None


#: Tolerance [kW] on the unclipped output at a limit when deciding saturation.
SATURATION_TOL = 1e-9
#: Bisection steps locating a saturation switch inside an output interval.
SWITCH_BISECTIONS = 60


def _propagate_switched(p: Problem, mats, x0, rel, method, max_switches: int | None = None):
    """Exact piecewise-linear propagation with DG saturation (power coordinates).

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
            raise RuntimeError(f"saturation switching did not settle at t = {t_cur:g} s")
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
            raise RuntimeError(sol.message)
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
        raise RuntimeError(sol.message)
    return sol.y


def _grid(t0: float, t1: float, dt: float, extra) -> np.ndarray:
    k = max(int(np.ceil((t1 - t0) / dt - 1e-9)), 1)
    base = t0 + (t1 - t0) * np.arange(k + 1) / k
    ex = [t for t in extra if t0 < t < t1]
    return np.unique(np.concatenate([base, ex]))


def simulate(problem: Problem, *, times=(), dt: float | None = None,
             method: str = "auto", objective: str | None = None) -> Trajectory:
    """Simulate the closed-loop scheme over the horizon, events applied with their rules.

    Parameters
    ----------
    problem : Problem
    times : iterable of float
        Extra output times [s] (each appears exactly in the trajectory).
    dt : float, optional
        Output grid step [s] (default horizon/2400, 0.5 s on the paper's 1200 s; for more
        than 10^5 states horizon/240, to bound memory).
    method : ``auto`` | ``dense`` | ``krylov`` | ``sparse`` | ``RK45`` | ``LSODA`` | ...
        ``auto``: dense ``expm`` up to :data:`DENSE_MAX` states, else ``krylov`` (one
        Arnoldi basis per segment, a posteriori error control, falling back to
        ``sparse`` = ``expm_multiply``).
        A ``solve_ivp`` method name integrates numerically instead (for cross-checks).
    objective : str, optional
        Weight-design objective for the initial design and every ``redesign``.
    """
    t_wall = time.perf_counter()
    p = problem
    times = sorted(float(t) for t in times)
    for t in times:
        if not 0 <= t <= p.horizon:
            raise OptionError(f"--at: t = {t!r} outside [0, horizon = {p.horizon!r}]")
    N = 2 * p.n + p.m + p.mu
    dt = (p.horizon / (2400 if N <= 100_000 else 240)) if dt is None else float(dt)
    if not dt > 0:
        raise OptionError(f"dt must be > 0, found {dt!r}")
    N = 2 * p.n + p.m + p.mu
    if method == "auto":
        method = "dense" if N <= DENSE_MAX else "krylov"
    # propagate in power coordinates P = (λ − β)/2α: every state in kW, which shrinks
    # ‖M‖₁ ~50× (1/2α ~ 150 couples λ into χ and P_M) and so the work of every method
    scale = np.concatenate([1.0 / (2 * p.alpha), np.ones(N - p.n)])
    shift = np.concatenate([p.beta, np.zeros(N - p.n)])
    Dm, Di = sp.diags_array(scale), sp.diags_array(1.0 / scale)
    warnings = []
    if not p.cluster_balanced.all():
        bad = [p.subgrid_names[j] for j in np.flatnonzero(~p.cluster_balanced)]
        warnings.append("intra-cluster digraph not balanced (1ᵀL_j != 0) in subgrid(s) "
                        + ", ".join(map(repr, bad[:10])) + ": the estimator's invariant "
                        "𝒬ᵀ(χ − ΔP) + P_M is not conserved, so P_M need not converge to the "
                        "power mismatch and the subgrid need not balance")
    init = p.initial
    x = np.concatenate([init.lam, init.chi, init.P_M, init.P_UG])
    cols_t, cols_x, runs = [], [], []
    switches = 0
    fol = (~p.is_flexible).astype(float)
    Qflx = (p.Q.T @ sp.diags_array(p.is_flexible.astype(float))).tocsr()
    om = R = None
    for seg in p.segments:
        eig = p.m <= SIM_EIG_CHECK_MAX
        if seg.index == 0:
            d = design_weights(p, t=0.0, objective=objective, eig_check=eig)
            om, R = d.omega, d.R
        else:
            prev = p.segments[seg.index - 1]
            if seg.loads is not prev.loads:  # load step: local injection (module docstring)
                dd = seg.loads - prev.loads
                x = x.copy()
                x[p.n:2 * p.n] += np.where(p.is_flexible, 0.0, dd)
                x[2 * p.n:2 * p.n + p.m] += p.subgrid_sum(np.where(p.is_flexible, dd, 0.0))
            if seg.weights == "redesign":
                try:
                    d = design_weights(p, t=seg.t_start, objective=objective, eig_check=eig)
                except DesignError as exc:
                    if not str(exc).startswith("R:"):
                        raise
                    # the Lemma cannot give R a non-positive target: Ω is redesigned, R kept
                    warnings.append(f"t = {seg.t_start:g} s: {exc}; R is kept from the previous "
                                    "segment, so the UG allocation cannot follow the new targets")
                    d = design_weights(p, t=seg.t_start, objective=objective, eig_check=eig,
                                       ug_target=R.v)
                om, R = d.omega, d.R
            elif seg.weights == "explicit":
                if seg.omega is not None:
                    om = _given(p.A, seg.omega, seg.target_prices, om.rho, p.pinned, p.K1)
                if seg.R is not None:
                    R = _given(p.G, seg.R, R.v, R.rho, p.ug_pinned, p.K2)
        from .centralized import analytic_optimum
        ug_target = analytic_optimum(p, t=seg.t_start, ignore_coupled=True).P_UG
        cert_om = certify(p.A, om.weights, seg.target_prices, om.rho, p.pinned, K=p.K1,
                          eig_check=eig)
        cert_R = certify(p.G, R.weights, ug_target, R.rho, p.ug_pinned, K=p.K2)
        M, g = closed_loop(p, seg, om, R)
        grid = _grid(seg.t_start, seg.t_end, dt, times)
        rel = grid - seg.t_start
        Mp = (Dm @ M @ Di).tocsr()
        gp = scale * (M @ shift + g)
        xp = scale * (x - shift)
        if p.has_dg_limits and method in ("dense", "sparse", "krylov"):
            top, gtop = Mp[:p.n], gp[:p.n]  # dP̂/dt = top @ x + gtop, in every mode

            def mats(active, Mp=Mp, gp=gp, top=top, gtop=gtop):
                # a saturated DG's Ṗ leaves (pm2) and (ER1): add back what the all-active
                # matrix subtracts; equal to closed_loop(..., active) in power coordinates
                sat = (~active).astype(float)
                rows_chi = sp.diags_array(fol * sat) @ top
                rows_pm = Qflx @ sp.diags_array(sat) @ top
                C = sp.vstack([sp.csr_array((p.n, N)), rows_chi, rows_pm, sp.csr_array((p.mu, N))])
                cg = np.concatenate([np.zeros(p.n), fol * sat * gtop, Qflx @ (sat * gtop), np.zeros(p.mu)])
                return (Mp + C).tocsr(), gp + cg
            Xp, nsw = _propagate_switched(p, mats, xp, rel, method)
            switches += nsw
        elif method in ("dense", "sparse", "krylov"):
            Xp = _propagate(Mp, gp, xp, rel, method)
        else:
            Xp = integrate_ivp(Mp, gp, xp, rel, method=method,
                               saturation=p if p.has_dg_limits else None)
        X = Xp / scale[:, None] + shift[:, None]
        lam, chi, PM, _ = _split(p, X)
        inv = np.stack([invariant(p, lam[:, k], chi[:, k], PM[:, k], seg.loads)
                        for k in range(X.shape[1])], axis=1)
        drift = float(np.max(np.abs(inv - inv[:, :1]), initial=0.0))
        cols_t.append(grid)
        cols_x.append(X)
        x = X[:, -1].copy()
        runs.append(SegmentRun(seg, om, R, cert_om, cert_R, drift, x.copy()))
    T = np.concatenate(cols_t)
    X = np.concatenate(cols_x, axis=1)
    lam, chi, PM, PUG = _split(p, X)
    Ph = (lam - p.beta[:, None]) / (2 * p.alpha[:, None])
    sat = np.any((Ph > p.p_max[:, None] + LIMIT_TOL) | (Ph < p.p_min[:, None] - LIMIT_TOL), axis=1)
    return Trajectory(p, T, lam, chi, PM, PUG, tuple(runs), tuple(warnings),
                      method, time.perf_counter() - t_wall, int(sat.sum()), switches)


def _given(A, W, v, rho, pinned, K) -> GraphDesign:
    Wm = sp.csr_array(np.asarray(W, float))
    return GraphDesign("explicit", "given", Wm, np.asarray(v, float), rho,
                       certify(A, Wm, v, rho, pinned, K=K), 0.0)


#: Largest number of CSV columns written by :func:`write_trajectory` (NPZ always).
CSV_MAX_COLUMNS = 5000


def write_trajectory(tr: Trajectory, out) -> None:
    """Write a trajectory into directory ``out``, each file complete or not at all.

    - ``trajectory.npz``: ``time`` (T,), ``lambda``, ``P``, ``chi`` (n, T), ``P_M`` (m, T),
      ``P_UG`` (μ, T), and the names ``dg_names``, ``subgrid_names``, ``ug_names``;
    - ``trajectory.csv`` (when it has at most CSV_MAX_COLUMNS columns): a header row
      ``t, lambda[DG], ..., P[DG], ..., chi[DG], ..., P_M[SG], ..., P_UG[UG], ...`` and one
      row per output time (an event time appears twice: before, then after);
    - ``final.json``: the state at the horizon, keyed by name.
    """
    import io as _io
    import json
    from pathlib import Path

    from .io import to_jsonable, write_atomic

    p = tr.problem
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    buf = _io.BytesIO()
    np.savez_compressed(buf, time=tr.time, **{"lambda": tr.lam}, P=tr.P, chi=tr.chi,
                        P_M=tr.P_M, P_UG=tr.P_UG, dg_names=np.array(p.dg_names),
                        subgrid_names=np.array(p.subgrid_names), ug_names=np.array(p.ug_names))
    write_atomic(out / "trajectory.npz", buf.getvalue())
    ncols = 1 + 3 * p.n + p.m + p.mu
    if ncols <= CSV_MAX_COLUMNS:
        head = (["t"] + [f"lambda[{d}]" for d in p.dg_names] + [f"P[{d}]" for d in p.dg_names]
                + [f"chi[{d}]" for d in p.dg_names] + [f"P_M[{s}]" for s in p.subgrid_names]
                + [f"P_UG[{u}]" for u in p.ug_names])
        data = np.vstack([tr.time[None, :], tr.lam, tr.P, tr.chi, tr.P_M, tr.P_UG]).T
        sio = _io.StringIO()
        np.savetxt(sio, data, delimiter=",", header=",".join(head), comments="", fmt="%.12g")
        write_atomic(out / "trajectory.csv", sio.getvalue())
    f = tr.final()
    final = {"t": f["t"],
             "dgs": [{"name": d, "lambda": f["lambda"][i], "P": f["P"][i], "chi": f["chi"][i]}
                     for i, d in enumerate(p.dg_names)],
             "subgrids": [{"name": s, "P_M": f["P_M"][j]} for j, s in enumerate(p.subgrid_names)],
             "utility_grids": [{"name": u, "P": f["P_UG"][k]} for k, u in enumerate(p.ug_names)]}
    write_atomic(out / "final.json", json.dumps(to_jsonable(final), indent=1))
