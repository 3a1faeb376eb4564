"""Exact propagation of the closed loop with DG limits (the clipped loop), at scale.

The structure used (checked on the matrices, see :class:`_ClippedLoop`):

- the MC dynamics, eqs. (MC), (ci1), (MC0), involve λ alone, so in power coordinates the
  unclipped outputs P̂ = (λ − β)/2α follow one autonomous linear law
  dP̂/dt = Λ P̂ + g_λ whatever the limits;
- the limits enter the rest of the loop only through the outputs P(t) = clip(P̂(t)): a
  saturated DG has Ṗ_i = 0 in the estimator (pm2) and in (ER1).  With x_r = [χ, P_M, P_UG]
  the clipped loop reads x_r' = A x_r − E Ṗ with E = [diag(1 − b̄); 𝒬ᵀ diag(b̄); 0], so
  y = x_r + E P obeys the *fixed* linear system  y' = A y − A E P(t)  driven by the known
  input P(t) (eqs. (pm2), (ER1), (agg), (ci2));
- A is block diagonal by subgrid (L̃ and 𝒬ᵀB̃ act within a subgrid) except for the UG
  rows, which only receive: each subgrid's local system [z_j, w_j, u_j] is small.

The algorithm, per step of length h (the output intervals, split so that ‖hA_j‖∞ <= 8):

1. P̂ on the step is its Taylor polynomial Σ a_r s^r (a_{r+1} = Λ a_r /(r+1)), the order
   chosen a posteriori with the rigorous Lagrange bound
   |remainder| <= e^{μ⁺ h} ‖a_{R+1}‖ h^{R+1}  (P̂^{(R+1)} solves the homogeneous system, so
   ‖P̂^{(R+1)}(ξ)‖ <= e^{μ ξ}‖P̂^{(R+1)}(0)‖), for the ∞-norm (μ∞, the ∞-log-norm) and for
   the weighted norm ‖x‖_w = max |x_i|/w_i with w near the Perron vector of Λ's
   comparison matrix (μ_w near the spectral abscissa, < 0 for a stable scheme), the
   smaller bound taken;
2. every switch is a sign change of a polynomial p_i(s) − limit on [0, h]: a DG with
   |a_{0,i} − limit| > Σ_{r>=1} |a_{r,i}| h^r cannot reach the limit (the bound is the
   polynomial's total variation); the others are isolated by subdivision until each piece
   is excluded the same way or p_i is strictly monotone on it (|a_1| > Σ r|a_r| L^{r−1}),
   where a sign change is bracketed and located by safeguarded Newton.  No root of the
   computed P̂ is missed, whatever the output grid (:func:`_sign_pieces`);
3. y is advanced exactly: y(h) = e^{hA} y(0) + Σ_r Ψ_r p_r with Ψ_r = ∫_0^h e^{A(h−s)}(−AE)s^r ds
   per subgrid, p_r the Taylor coefficients of P with the statuses at the step start.
   Subgrids with identical local blocks (F_loc, G_loc) share one (n_j+1)-row propagator,
   applied to all of them as one GEMM; their UG rows differ only by the coupling c_j
   (the UG rows read c_j·P_M,j), so the UG response is Σ_q U_q (Σ_j c_jq x_j) through μ
   unit templates U_q; other subgrids go through per-subgrid stacks (einsum).  The
   propagators are cached per step length (uniform grids have one or two).  Each switch
   at s* inside the step adds the response of its own subgrid to σ(p_i(s) − limit) on
   [s*, h] (a small Taylor recursion).  No mode enumeration, no global switching iteration;
4. the switch-free tail: at the start of a step after a step without switches, if every
   DG is farther from its limits than |P̂_i(t+τ) − P̂_i(t)| <= ∫_0^τ |v_i| can reach,
   bounded by min(w_i‖v‖_w, ‖v‖∞)·∫_0^{T−t} e^{μσ}dσ with v = dP̂/dt (v' = Λv), no DG
   can switch before the horizon (:meth:`_ClippedLoop._quiet`, with a rounding margin);
   the rest is the fixed-status loop, linear and time invariant, propagated exactly from
   one Arnoldi basis (x(t) = x0 + tφ₁(tM)(Mx0 + g), :func:`_krylov_window`) or by dense
   ``expm`` for small loops.  A test puts a crossing late, after a long quiet stretch.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from ..errors import OptionError, SolverError
from ..model.problem import Problem

__all__ = ["R_CAP", "TAYLOR_TOL", "THETA_MAX", "SwitchLog", "propagate_saturated"]

#: Bound on the Taylor remainder of P̂ per step, relative to max(1, ‖P̂‖∞).
TAYLOR_TOL = 1e-14
#: Largest ‖h A_j‖∞ of a step (the φ-function and correction series are summed directly;
#: their rounding grows like e^θ·eps, 3e-13 at 8).
THETA_MAX = 8.0
#: Highest Taylor order of P̂ on one step; above it the step is halved.
R_CAP = 20
#: Relative band in which the sign of P̂_i − limit counts as undecided (rounding level).
SIGN_TOL = 1e-13

#: Power iterations for the weights of the norm in which the MC law contracts.
WEIGHT_ITERATIONS = 60
#: Subgrids with identical local blocks share one propagator from this many on.
SHARE_MIN = 8
#: Bound on the memory of the cached propagators [bytes].
CACHE_BYTES = 256 * 2**20
#: Largest number of DGs whose MC matrix Λ is applied dense in the Taylor recursion.
DENSE_LAM = 300
#: Largest state dimension whose switch-free tail is propagated with dense expm.
TAIL_DENSE_MAX = 400
#: First time window [s] of the Krylov propagation of the switch-free tail (halved on failure).
TAIL_WINDOW = math.inf

_METHODS = ("auto", "dense", "sparse", "krylov")


@dataclass(frozen=True, eq=False)
class SwitchLog:
    """The saturation switches of one propagation, in time order.

    ``times`` [s] relative to the segment start, ``dgs`` the DG indices, ``limits``
    −1 (p_min) or +1 (p_max), ``entering`` True when the DG becomes saturated.
    """

    times: np.ndarray
    dgs: np.ndarray
    limits: np.ndarray
    entering: np.ndarray

    @property
    def count(self) -> int:
        return len(self.times)

    def events(self) -> list[tuple[float, int, str]]:
        """(t, dg, kind) with kind ``enter_min``, ``leave_min``, ``enter_max``, ``leave_max``."""
        return [(float(t), int(i), ("enter_" if e else "leave_") + ("min" if lim < 0 else "max"))
                for t, i, lim, e in zip(self.times, self.dgs, self.limits, self.entering)]

    def of(self, dg: int) -> np.ndarray:
        """Switch times of one DG."""
        return self.times[self.dgs == dg]



def _exp(x: float) -> float:
    """e^x for the remainder bounds, +inf past the float range (a bound that large fails
    and the step is halved; math.exp would raise OverflowError)."""
    return math.inf if x > 700.0 else math.exp(x)

def propagate_saturated(p: Problem, Mp, gp: np.ndarray, x0: np.ndarray, rel: np.ndarray, *,
                        method: str = "auto", progress=None) -> tuple[np.ndarray, SwitchLog]:
    """States of the clipped loop at the times ``rel`` and its switches.

    Parameters
    ----------
    p : Problem
    Mp, gp : sparse (N, N), ndarray (N,)
        The all-active closed loop ẋ = Mp x + gp in power coordinates (as built by
        ``simulate``): x = [P̂ (n), χ (n), P_M (m), P_UG (μ)], P̂ = (λ − β)/2α unclipped.
    x0 : ndarray (N,)
        Initial state in the same coordinates.
    rel : ndarray
        Sorted output times >= 0 relative to the segment start (rel[0] may be 0).
    method : str
        ``auto`` (``dense``, ``sparse`` and ``krylov`` are accepted and mean the same: the
        propagation is exact in every case).
    progress : callable, optional
        Called with the fraction of the horizon done (0..1), nondecreasing, each time it
        has grown by 1 % (at most ~100 calls; the tail's Arnoldi basis, built once, is
        not subdivided), and with 1.0 at the end.

    Returns
    -------
    X : ndarray (N, len(rel))
        States (P̂ unclipped; a saturated DG's output is its limit, ``clip(P̂)``).
    log : SwitchLog
    """
    if method not in _METHODS:
        raise OptionError(f"method: expected one of {_METHODS}, found {method!r}")
    rel = np.asarray(rel, float)
    if rel.ndim != 1 or len(rel) == 0 or not np.all(np.isfinite(rel)) or rel[0] < 0 \
            or np.any(np.diff(rel) < 0):
        raise OptionError("rel: output times must be a non-empty sorted array of finite times >= 0")
    loop = _ClippedLoop(p, Mp, gp)
    x0 = np.asarray(x0, float)
    if x0.shape != (loop.N,):
        raise OptionError(f"x0: expected shape ({loop.N},), found {x0.shape}")
    return loop.run(x0, rel, progress)


# ---------------------------------------------------------------------------- polynomials
def _amax(x: np.ndarray) -> float:
    """‖x‖∞ without a temporary."""
    return float(max(x.max(initial=0.0), -x.min(initial=0.0)))


def _horner(C: np.ndarray, s) -> np.ndarray:
    """Σ_r C[r] s^r column-wise; C (R+1, k), s scalar or (k,)."""
    out = C[-1].copy()
    for r in range(C.shape[0] - 2, -1, -1):
        out = out * s + C[r]
    return out


def _dhorner(C: np.ndarray, s) -> np.ndarray:
    R = C.shape[0] - 1
    if R == 0:
        return np.zeros(C.shape[1])
    out = R * C[R]
    for r in range(R - 1, 0, -1):
        out = out * s + r * C[r]
    return out


def _shift(C: np.ndarray, s) -> np.ndarray:
    """Coefficients of q(σ) = p(s + σ) (Taylor shift by repeated synthetic division)."""
    c = C.copy()
    R = c.shape[0] - 1
    for i in range(R):
        for j in range(R - 1, i - 1, -1):
            c[j] += s * c[j + 1]
    return c


def _sign_pieces(C: np.ndarray, lim: np.ndarray, h: float, eta: np.ndarray):
    """Sign pieces of f_k(s) = Σ_r C[r, k] s^r − lim_k on [0, h], no sign change missed.

    A piece [s0, s0 + L] whose |f(s0)| exceeds the total variation Σ_{r>=1}|c_r| L^r of
    the polynomial (re-centred at s0) has the sign of f(s0); a piece on which f is strictly
    monotone (|c_1| > Σ_{r>=2} r|c_r| L^{r−1}) has at most one root, bracketed by the end
    values and located by safeguarded Newton; any other piece is halved.  Values within
    ``eta`` of 0 give sign 0 (undecided).  Returns (item, start, sign) arrays, pieces in
    no particular order, and the root locations as starts of pieces.
    """
    k = C.shape[1]
    items, starts, signs = [], [], []
    idx = np.arange(k)
    s0 = np.zeros(k)
    L = np.full(k, h)
    c = C.copy()
    c[0] = c[0] - lim
    e = eta.copy()
    for depth in range(60):
        if len(idx) == 0:
            break
        R = c.shape[0] - 1
        pw = L[None, :] ** np.arange(R + 1)[:, None]
        ac = np.abs(c) * pw
        var = ac[1:].sum(axis=0)
        f0 = c[0]
        excl = np.abs(f0) > var + e
        # strictly monotone: |f'(σ)| >= |c1| − Σ r|c_r| σ^{r−1} > 0 on [0, L]
        dvar = (np.arange(2, R + 1)[:, None] * ac[2:] / np.maximum(L, 1e-300)).sum(axis=0) \
            if R >= 2 else np.zeros(len(idx))
        mono = ~excl & (np.abs(c[1]) > dvar) if R >= 1 else np.zeros(len(idx), bool)
        # flat within rounding, or a root cluster below resolution: one (undecided) piece
        tiny = ~excl & ~mono & ((var <= e) | (L <= 1e-12 * h) | (depth == 59))
        # excluded pieces and too-small ones (a root cluster below resolution): one sign
        for sel in (excl, tiny):
            if sel.any():
                f_mid = _horner(c[:, sel], L[sel] / 2)
                items.append(idx[sel])
                starts.append(s0[sel])
                signs.append(np.where(np.abs(f_mid) <= e[sel], 0, np.sign(f_mid)))
        if mono.any():
            cm, Lm, em = c[:, mono], L[mono], e[mono]
            fa, fb = cm[0], _horner(cm, Lm)
            root = (fa * fb < 0) & (np.abs(fa) > em) & (np.abs(fb) > em)
            # no interior sign change: the sign of the piece is that of f0 + fL
            nr = ~root
            if nr.any():
                tot = fa[nr] + fb[nr]
                items.append(idx[mono][nr])
                starts.append(s0[mono][nr])
                signs.append(np.where(np.abs(tot) <= em[nr], 0, np.sign(tot)))
            if root.any():
                cr, Lr = cm[:, root], Lm[root]
                a, b = np.zeros(root.sum()), Lr.copy()
                fa_, fb_ = fa[root], fb[root]
                x = a - fa_ * (b - a) / (fb_ - fa_)
                for _ in range(60):
                    fx = _horner(cr, x)
                    left = np.sign(fx) == np.sign(fa_)
                    a = np.where(left, x, a)
                    fa_ = np.where(left, fx, fa_)
                    b = np.where(left, b, x)
                    dfx = _dhorner(cr, x)
                    with np.errstate(divide="ignore", invalid="ignore"):
                        xn = x - fx / dfx
                    bad = ~((xn > a) & (xn < b)) | ~np.isfinite(xn)
                    xn = np.where(bad, 0.5 * (a + b), xn)
                    # bracket closed, exact zero, or a Newton step below rounding
                    done = (b - a <= 4e-16 * (h + 1)) | (fx == 0) | \
                        (np.abs(xn - x) <= 1e-15 * (h + 1))
                    x = np.where(done, x, xn)
                    if done.all():
                        break
                ii = idx[mono][root]
                ss = s0[mono][root]
                items += [ii, ii]
                starts += [ss, ss + x]
                signs += [np.sign(fa[root]), np.sign(fb[root])]
        sub = ~excl & ~mono & ~tiny
        if not sub.any():
            break
        half = L[sub] / 2
        cl = c[:, sub]
        cr_ = _shift(cl, half)
        idx = np.concatenate([idx[sub], idx[sub]])
        s0 = np.concatenate([s0[sub], s0[sub] + half])
        L = np.concatenate([half, half])
        c = np.concatenate([cl, cr_], axis=1)
        e = np.concatenate([e[sub], e[sub]])
    if not items:
        return np.zeros(0, int), np.zeros(0), np.zeros(0)
    return np.concatenate(items), np.concatenate(starts), np.concatenate(signs)


def _phi_psi(F: np.ndarray, G: np.ndarray, h: float, K: int):
    """Φ = e^{hF} and Ψ_k = ∫_0^h e^{F(h−s)} G s^k ds (k < K) for a stack of blocks.

    F (B, d, d), G (B, d, s) with ‖hF‖∞ <= THETA_MAX: φ_K(hF) by its series, then
    φ_k = hF φ_{k+1} + I/k! down to φ_0 = e^{hF}, and Ψ_k = k! h^{k+1} φ_{k+1}(hF) G.
    Returns Φ (B, d, d) and Ψ (K, B, d, s).
    """
    Z = h * F
    d = F.shape[1]
    eye = np.broadcast_to(np.eye(d), Z.shape)
    th = max(h * float(np.abs(F).sum(axis=2).max(initial=0.0)), 1e-300)
    phi = eye / math.factorial(K)
    T = phi.copy()
    for j in range(1, 200):
        T = Z @ T / (j + K)
        phi = phi + T
        if th ** j * math.factorial(K) / math.factorial(j + K) < 1e-18:
            break
    Psi = np.empty((K,) + G.shape)
    for k in range(K - 1, -1, -1):
        Psi[k] = math.factorial(k) * h ** (k + 1) * (phi @ G)
        phi = Z @ phi + eye / math.factorial(k)
    return phi, Psi


@dataclass(eq=False)
class _Batch:
    """Subgrids of one size s propagated together.

    ``shared``: every member has the same local block (F_loc, G_loc, e), so one
    (s+1)-row propagator serves all (a GEMM) and the UG rows go through μ templates
    weighted by each member's UG coupling c_j; otherwise per-member stacks (einsum).
    """

    s: int
    J: np.ndarray      # subgrids (G,)
    dgs: np.ndarray    # (G, s) DG indices
    loc: np.ndarray    # (G, s + 1) indices in y of [χ of the DGs, P_M,j]
    C: np.ndarray      # (G, μ) UG coupling: the UG rows read c_j·P_M,j
    Floc: np.ndarray   # (1 or G, s+1, s+1)
    Gloc: np.ndarray   # (1 or G, s+1, s)
    Evec: np.ndarray   # (1 or G, s): P_M,j = y_w − e·P_j
    shared: bool
    norm: float = 0.0


class _ClippedLoop:
    """The clipped loop split into the P̂ law and per-subgrid systems y_j' = A_j y_j + G_j P_j."""

    def __init__(self, p: Problem, Mp, gp):
        n, m, mu = p.n, p.m, p.mu
        N = 2 * n + m + mu
        Mp = sp.csr_array(Mp)
        gp = np.asarray(gp, float)
        if Mp.shape != (N, N) or gp.shape != (N,):
            raise OptionError(f"Mp, gp: expected shapes ({N}, {N}) and ({N},), "
                              f"found {Mp.shape} and {gp.shape}")
        self.p, self.n, self.m, self.mu, self.N = p, n, m, mu, N
        self.Mp, self.gp = Mp, gp
        self.Lam = Mp[:n, :n].tocsr()
        # the operator of the Taylor recursion: dense below DENSE_LAM (no sparse overhead)
        self.Lam_mv = self.Lam.toarray() if n <= DENSE_LAM else self.Lam
        self.g_lam = gp[:n].copy()
        if Mp[:n, n:].nnz and np.abs(Mp[:n, n:].data).max() > 0:
            raise OptionError("Mp: the MC rows (eqs. (MC), (MC0)) must not depend on χ, P_M, P_UG")
        fol = (~p.is_flexible).astype(float)
        E = sp.vstack([sp.diags_array(fol),
                       (p.Q.T @ sp.diags_array(p.is_flexible.astype(float))),
                       sp.csr_array((mu, n))]).tocsr()
        self.E = E
        A = Mp[n:, n:].tocsr()
        C = Mp[n:, :n].tocsr()
        # all-active loop: x_r' = A x_r − E dP̂/dt, i.e. C = −EΛ and g_r = −E g_λ
        res = C + E @ self.Lam
        scale = max(1.0, float(np.abs(C.data).max(initial=0.0)))
        gres = gp[n:] + E @ self.g_lam
        if (res.nnz and np.abs(res.data).max() > 1e-12 * scale) or \
                np.abs(gres).max(initial=0.0) > 1e-12 * max(1.0, np.abs(gp).max()):
            raise OptionError("Mp, gp: not the all-active closed loop of this problem in power "
                              "coordinates (χ and P_M rows must be −(1−b̄)∘dP̂/dt and −𝒬ᵀ(b̄∘dP̂/dt))")
        self.A = A
        G = -(A @ E).tocsr()
        d = self.Lam.diagonal()
        absL = abs(self.Lam)
        self.mu_inf = float(np.max(d + absL.sum(axis=1) - np.abs(d), initial=0.0))
        self._weights(d, absL)
        self.lo = np.asarray(p.p_min, float)
        self.hi = np.asarray(p.p_max, float)
        self.fixed = self.lo == self.hi
        self._blocks(A, G)
        self._cache: dict[float, tuple] = {}

    # -- a weighted norm in which the MC law contracts -----------------------------------
    def _weights(self, d, absL):
        """w > 0 and μ_w = max_i (Λ_ii + Σ_{l≠i} |Λ_il| w_l/w_i), the log-norm of Λ for
        ‖x‖_w = max_i |x_i|/w_i, so ‖e^{τΛ}‖_w <= e^{μ_w τ} (any w > 0 gives a valid
        bound; w near the Perron vector of the comparison matrix makes μ_w near the
        spectral abscissa, about −0.05 s⁻¹ where μ∞ is +1.9 s⁻¹ on random_problem)."""
        n = self.n
        Cm = sp.csr_array(absL)
        Cm.setdiag(d)
        c = max(float(-d.min(initial=0.0)), 0.0)
        w = 1.0 / (2 * np.asarray(self.p.alpha, float))  # uniform in λ
        best = (self.mu_inf, np.ones(n))
        for it in range(WEIGHT_ITERATIONS + 1):
            if it % 20 == 0 or it == WEIGHT_ITERATIONS:
                with np.errstate(divide="ignore", invalid="ignore"):
                    mw = float(np.max((Cm @ w) / w, initial=-np.inf))
                if np.all(w > 0) and np.isfinite(mw) and mw < best[0]:
                    best = (mw, w.copy())
            w = Cm @ w + c * w
            top = float(w.max(initial=0.0))
            if not top > 0 or not np.isfinite(top):
                break
            w /= top
        self.mu_w, self.w = best
        self.w_max = float(self.w.max(initial=1.0))

    # -- per-subgrid dense blocks of the y-system --------------------------------------
    def _blocks(self, A, G):
        p, n, m, mu = self.p, self.n, self.m, self.mu
        sub = np.asarray(p.dg_subgrid)
        sizes = np.bincount(sub, minlength=m)
        order = np.argsort(sub, kind="stable")
        first = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        pos = np.empty(n, int)
        pos[order] = np.arange(n) - first[sub[order]]
        ny = n + m + mu
        ysub = np.concatenate([sub, np.arange(m), np.full(mu, -1)])
        yloc = np.concatenate([pos, sizes, np.zeros(mu, int)])
        ug = np.arange(ny) >= n + m
        Ac = A.tocoo()
        r, c, v = Ac.row, Ac.col, Ac.data
        nz = v != 0
        bad = nz & ~ug[r] & (ug[c] | (ysub[r] != ysub[c]))
        if bad.any():
            raise OptionError("Mp: the estimator/P_M rows couple two subgrids or read P_UG; "
                              "L̃ and 𝒬ᵀB̃ must act within each subgrid (eqs. (pm2), (ER1))")
        if np.any(nz & ug[r] & (c < n)):
            raise OptionError("Mp: the UG rows read χ; eqs. (agg), (ci2) read P_M only")
        self.A_UU = A[n + m:, n + m:].toarray()
        Gc = G.tocoo()
        gr, gcol, gv = Gc.row, Gc.col, Gc.data
        if np.any((gv != 0) & ~ug[gr] & (ysub[gr] != sub[gcol])):
            raise OptionError("Mp: the input of subgrid systems is not subgrid-local")
        Ec = self.E.tocoo()
        Cfull = np.zeros((m, mu))
        sel = ug[r] & (c >= n) & (c < n + m)
        np.add.at(Cfull, (c[sel] - n, r[sel] - (n + m)), v[sel])
        self.batches: list[_Batch] = []
        for s in np.unique(sizes):
            J = np.flatnonzero(sizes == s)
            if s == 0:
                continue
            gi = np.full(m, -1)
            gi[J] = np.arange(len(J))
            Floc = np.zeros((len(J), s + 1, s + 1))
            sel = ~ug[r] & (gi[np.maximum(ysub[r], 0)] >= 0) & nz
            np.add.at(Floc, (gi[ysub[r[sel]]], yloc[r[sel]], yloc[c[sel]]), v[sel])
            Gloc = np.zeros((len(J), s + 1, s))
            sel = ~ug[gr] & (gi[sub[gcol]] >= 0)
            np.add.at(Gloc, (gi[sub[gcol[sel]]], yloc[gr[sel]], pos[gcol[sel]]), gv[sel])
            Evec = np.zeros((len(J), s))
            sel = (Ec.row >= n) & (Ec.row < n + m) & (gi[np.clip(Ec.row - n, 0, m - 1)] >= 0)
            np.add.at(Evec, (gi[Ec.row[sel] - n], pos[Ec.col[sel]]), Ec.data[sel])
            dgs = first[J][:, None] + np.arange(s)[None, :]
            dgs = order[dgs]
            loc = np.concatenate([dgs, (n + J)[:, None]], axis=1)
            key = np.concatenate([Floc.reshape(len(J), -1), Gloc.reshape(len(J), -1), Evec],
                                 axis=1)
            if np.all(key == key[0]):  # the common case: one class (no sort of the rows)
                cls, cnt = np.zeros(len(J), int), np.array([len(J)])
            else:
                _, cls, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
                cls = cls.ravel()
            rest = np.zeros(len(J), bool)
            for q in range(len(cnt)):
                mem = np.flatnonzero(cls == q)
                if cnt[q] >= SHARE_MIN:
                    k0 = mem[0]
                    self.batches.append(_Batch(s, J[mem], dgs[mem], loc[mem], Cfull[J[mem]],
                                               Floc[k0:k0 + 1], Gloc[k0:k0 + 1],
                                               Evec[k0:k0 + 1], True))
                else:
                    rest[mem] = True
            if rest.any():
                mem = np.flatnonzero(rest)
                self.batches.append(_Batch(s, J[mem], dgs[mem], loc[mem], Cfull[J[mem]],
                                           Floc[mem], Gloc[mem], Evec[mem], False))
        sub_batch = np.full(m, -1)
        sub_row = np.full(m, -1)
        for b_i, b in enumerate(self.batches):
            sub_batch[b.J] = b_i
            sub_row[b.J] = np.arange(len(b.J))
            Ff, Gf = self._full(b, np.arange(len(b.J)))
            b.norm = float(np.abs(Ff).sum(axis=2).max(initial=0.0))
            if b.shared:
                Ft, _ = self._template(b)
                b.norm = max(b.norm, float(np.abs(Ft).sum(axis=2).max(initial=0.0)))
        self.sub_batch, self.sub_row, self.pos = sub_batch, sub_row, pos
        self.F_norm = max((b.norm for b in self.batches), default=0.0)
        self.F_norm = max(self.F_norm, float(np.abs(self.A_UU).sum(axis=1).max(initial=0.0)))

    def _full(self, b: _Batch, rows: np.ndarray):
        """Full blocks [ξ_j (s+1); u (μ)] of the members ``rows`` of a batch:
        F = [[F_loc, 0], [c_j e_wᵀ, A_UU]], G = [[G_loc], [−c_j eᵀ]]."""
        s, mu = b.s, self.mu
        k = len(rows)
        pick = (lambda X: np.broadcast_to(X[0], (k,) + X.shape[1:])) if b.shared else \
            (lambda X: X[rows])
        F = np.zeros((k, s + 1 + mu, s + 1 + mu))
        F[:, :s + 1, :s + 1] = pick(b.Floc)
        F[:, s + 1:, s] = b.C[rows]
        F[:, s + 1:, s + 1:] = self.A_UU
        G = np.zeros((k, s + 1 + mu, s))
        G[:, :s + 1] = pick(b.Gloc)
        G[:, s + 1:] = -b.C[rows][:, :, None] * pick(b.Evec)[:, None, :]
        return F, G

    def _template(self, b: _Batch):
        """The shared block with μ unit UG templates: [ξ (s+1); U_q (μ) for q < μ], where
        U_q' = A_UU U_q + e_q (ξ_w − e·P); member j's UG response is Σ_q c_jq U_q."""
        s, mu = b.s, self.mu
        d = s + 1 + mu * mu
        F = np.zeros((1, d, d))
        F[0, :s + 1, :s + 1] = b.Floc[0]
        G = np.zeros((1, d, s))
        G[0, :s + 1] = b.Gloc[0]
        for q in range(mu):
            o = s + 1 + q * mu
            F[0, o:o + mu, o:o + mu] = self.A_UU
            F[0, o + q, s] = 1.0
            G[0, o + q] = -b.Evec[0]
        return F, G

    def _propagators(self, h: float):
        """Per batch the propagators of step h, and e^{hA_UU} (cached per step length)."""
        key = float(f"{h:.13g}")
        if key in self._cache:
            return self._cache[key]
        K = R_CAP + 1
        s_, mu = None, self.mu
        out = []
        eUU = None
        for b in self.batches:
            s_ = b.s
            if b.shared:
                F, G = self._template(b)
                Phi, Psi = _phi_psi(F, G, h, K)
                Phi, Psi = Phi[0], Psi[:, 0]
                U = s_ + 1 + np.arange(mu * mu)
                # (ξ rows) and templates [q, a, ...]
                out.append((Phi[:s_ + 1, :s_ + 1], Psi[:, :s_ + 1],
                            Phi[U, :s_ + 1].reshape(mu, mu, s_ + 1),
                            Psi[:, U].reshape(K, mu, mu, s_)))
                if eUU is None:
                    eUU = Phi[s_ + 1:s_ + 1 + mu, s_ + 1:s_ + 1 + mu].copy()
            else:
                F, G = self._full(b, np.arange(len(b.J)))
                Phi, Psi = _phi_psi(F, G, h, K)
                out.append((Phi[:, :s_ + 1, :s_ + 1], Psi[:, :, :s_ + 1],
                            Phi[:, s_ + 1:, :s_ + 1], Psi[:, :, s_ + 1:]))
                if eUU is None:
                    eUU = Phi[0, s_ + 1:, s_ + 1:].copy()
        if eUU is None:
            eUU = sla.expm(h * self.A_UU)
        size = sum(sum(a.nbytes for a in o) for o in out)
        if len(self._cache) > 16 or size * (len(self._cache) + 1) > CACHE_BYTES:
            self._cache.clear()
        self._cache[key] = (out, eUU)
        return out, eUU

    # -- one step -------------------------------------------------------------------------
    def _taylor(self, P0: np.ndarray, h: float):
        """Taylor coefficients of P̂ at the step start and the longest h/2^q they cover.

        Remainder bound: the smaller of e^{μ∞⁺h}‖a_{R+1}‖∞ h^{R+1} and
        e^{μ_w⁺h} max(w)‖a_{R+1}‖_w h^{R+1}."""
        tol = TAYLOR_TOL * max(1.0, float(np.abs(P0).max(initial=0.0)))
        Lam = self.Lam_mv
        v = Lam @ P0 + self.g_lam
        a = [P0, v]
        w = self.w
        nrm = [0.0, _amax(v)]
        nrw: dict[int, float] = {}  # the w-norms, computed only where the ∞-bound fails
        mi, mw = max(self.mu_inf, 0.0), max(self.mu_w, 0.0)

        def ok(R, hh):
            p_ = hh ** (R + 1)
            if _exp(mi * hh) * nrm[R + 1] * p_ <= tol:
                return True
            if R + 1 not in nrw:
                nrw[R + 1] = float(np.max(np.abs(a[R + 1]) / w, initial=0.0))
            return _exp(mw * hh) * self.w_max * nrw[R + 1] * p_ <= tol

        hh = h
        while True:
            if not hh > 1e-9 * h:
                raise SolverError("saturate: the Taylor series of the MC dynamics does not "
                                  "converge (non-finite state?)")
            for R in range(1, R_CAP + 1):
                while len(a) < R + 2:
                    a.append(Lam @ a[-1] / len(a))
                    nrm.append(_amax(a[-1]))
                if ok(R, hh):
                    return np.array(a[:R + 1]), hh
            hh /= 2

    def _quiet(self, P: np.ndarray, v: np.ndarray, T_rem: float) -> bool:
        """True if no DG can reach a limit in [t, t + T_rem] (a certificate).

        v = dP̂/dt solves v' = Λv, so |P̂_i(t+τ) − P̂_i(t)| <= ∫_0^τ |v_i| <=
        min(w_i ‖v‖_w I(μ_w), ‖v‖∞ I(μ∞)) with I(μ) = ∫_0^{T_rem} e^{μσ} dσ; every DG
        farther than that from its limits (with a rounding margin) keeps its status."""
        if T_rem <= 0:
            return True
        free = ~self.fixed & (np.isfinite(self.lo) | np.isfinite(self.hi))
        if not free.any():
            return True

        def integral(mu):
            if mu * T_rem > 700:
                return math.inf
            return T_rem if abs(mu * T_rem) < 1e-12 else math.expm1(mu * T_rem) / mu
        # rounding of v = ΛP̂ + g (a few ulps of the row sums) and of P̂ itself
        slack = 1e-14 * (float(np.abs(P).max(initial=0.0)) * max(self.mu_inf, 1.0)
                         * 8 + float(np.abs(self.g_lam).max(initial=0.0)))
        vinf = float(np.abs(v).max(initial=0.0)) + slack
        vw = float(np.max(np.abs(v) / self.w, initial=0.0)) + slack / float(self.w.min())
        bi, bw = vinf * integral(self.mu_inf), vw * integral(self.mu_w)
        with np.errstate(invalid="ignore"):
            dist = np.minimum(np.abs(P - self.lo), np.abs(P - self.hi))
        marg = 1e-12 * np.maximum(1.0, np.abs(P))
        dist = dist[free] - marg[free]
        return bool(np.all((dist > bi) | (dist > self.w[free] * bw)))

    def _switches(self, A: np.ndarray, h: float, stat: np.ndarray):
        """Statuses on the first piece, end statuses, and the switches inside (0, h)."""
        lo, hi = self.lo, self.hi
        a0 = A[0]
        var = (np.abs(A[1:]) * (h ** np.arange(1, A.shape[0]))[:, None]).sum(axis=0)
        st0 = np.where(a0 < lo, -1, np.where(a0 > hi, 1, 0)).astype(np.int8)
        st0[self.fixed] = -1
        sw = []
        pieces = []
        for side, lim in ((-1, lo), (1, hi)):
            cand = np.flatnonzero((np.abs(a0 - lim) <= var) & ~self.fixed)
            if len(cand) == 0:
                continue
            eta = SIGN_TOL * np.maximum(1.0, np.maximum(np.abs(lim[cand]), np.abs(a0[cand])))
            it, s0, sg = _sign_pieces(A[:, cand], lim[cand], h, eta)
            # saturated sign: f = P̂ − lim < 0 at p_min, > 0 at p_max
            order = np.lexsort((s0, it))
            it, s0, sg = it[order], s0[order], sg[order]
            # undecided pieces keep the sign before them (hysteresis at the limit)
            prev = np.where(stat[cand] == side, side, -side).astype(float)
            res = sg.copy()
            newi = it[1:] != it[:-1]
            firstp = np.concatenate([[True], newi])
            res[firstp & (res == 0)] = prev[it[firstp & (res == 0)]]
            # forward fill inside each item (its first piece is now decided)
            last = np.maximum.accumulate(np.where(res != 0, np.arange(len(res)), 0))
            res = res[last]
            satur = res == side
            fi = np.flatnonzero(firstp)
            k_ = cand[it[fi]]
            st0[k_] = np.where(satur[fi], side, np.where(st0[k_] == side, 0, st0[k_]))
            li = np.flatnonzero(np.concatenate([newi, [True]]))
            pieces.append((side, cand, it, s0, satur, li, firstp))
        st1 = st0.copy()
        for side, cand, it, s0, satur, li, firstp in pieces:
            k_ = cand[it[li]]
            st1[k_] = np.where(satur[li], side, np.where(st1[k_] == side, 0, st1[k_]))
            ch = np.flatnonzero(~firstp & (satur != np.concatenate([[False], satur[:-1]])))
            for q in ch:
                s = s0[q]
                if s > 0:
                    sw.append((s, int(cand[it[q]]), side, bool(satur[q])))
        sw.sort()
        return st0, st1, sw

    def run(self, x0: np.ndarray, rel: np.ndarray, progress=None):
        n = self.n
        lo, hi = self.lo, self.hi
        P = x0[:n].copy()
        y = x0[n:] + self.E @ np.clip(P, lo, hi)
        buf = np.empty((len(rel), self.N))  # row per output time: contiguous writes
        stat = np.where(P < lo, -1, np.where(P > hi, 1, 0)).astype(np.int8)
        stat[self.fixed] = -1
        log = ([], [], [], [])
        h_max = THETA_MAX / self.F_norm if self.F_norm > 0 else np.inf
        t = 0.0
        first = True
        T_end = float(rel[-1])
        span = T_end if T_end > 0 else 1.0
        rep = _Progress(progress)
        tail = None
        calm = True
        for k, t_out in enumerate(rel):
            L = float(t_out - t)
            if L > 0:
                nsub = max(1, math.ceil(L / h_max - 1e-9))
                ell = L / nsub
                for q in range(nsub):
                    t_goal = t + ell if q < nsub - 1 else float(t_out)
                    cur = ell  # halved by _taylor in a transient: lengths stay ell/2^q
                    while t < t_goal:
                        A, hh = self._taylor(P, min(cur, t_goal - t))
                        # the certificate is tried once a step had no switch (cheap then)
                        if calm and self._quiet(P, A[1], T_end - t):
                            tail = t
                            break
                        cur = min(cur, hh)
                        end = t + hh
                        if t_goal - end < 1e-9 * hh:
                            hh, end = t_goal - t, t_goal
                        nlog = len(log[0])
                        P, y, stat = self._step(A, hh, P, y, stat, t, log, first)
                        calm = len(log[0]) == nlog
                        first = False
                        t = end
                        rep(t / span)
                    if tail is not None:
                        break
                if tail is not None:
                    break
                t = float(t_out)
            buf[k, :n] = P
            buf[k, n:] = y - self.E @ np.clip(P, lo, hi)
            rep(float(t_out) / span)
        if tail is not None:
            x = np.concatenate([P, y - self.E @ np.clip(P, lo, hi)])
            # the certificate keeps every free DG strictly on one side of its limits
            active = (P > lo) & (P < hi) & ~self.fixed
            if not self._tail(x, active, rel[k:] - tail, buf[k:],
                              lambda f: rep((tail + f * (T_end - tail)) / span)):
                raise SolverError("saturate: the propagation of the switch-free tail did not "
                                  "converge")
        rep(1.0, force=True)
        order = np.argsort(np.array(log[0]), kind="stable")
        sw = SwitchLog(np.array(log[0], float)[order], np.array(log[1], int)[order],
                       np.array(log[2], int)[order], np.array(log[3], bool)[order])
        return buf.T, sw

    def _tail(self, x, active, ts, out, progress) -> bool:
        """States at ``ts`` (>= 0, from x) of the fixed-status loop into the rows of ``out``:
        the closed loop with the saturated DGs' Ṗ removed (:func:`dynamics.mode_matrices`),
        linear and time invariant, by dense ``expm`` (small) or one Arnoldi basis."""
        from .dynamics import mode_matrices
        M, g = mode_matrices(self.p, self.Mp, self.gp)(active)
        if self.N <= TAIL_DENSE_MAX:
            return _dense_rows(M, g, x, ts, out, progress)
        return _krylov_rows(M, g, x, ts, out, progress)

    def _step(self, A, h, P, y, stat, t, log, first=False):
        lo, hi = self.lo, self.hi
        n, m = self.n, self.m
        st0, st1, sw = self._switches(A, h, stat)
        if first:  # the initial status is that of the first piece: no switch at t = 0
            stat = st0
        # switches at the step start (a root exactly on the knot)
        for i in np.flatnonzero((st0 != stat) & ~self.fixed):
            for side in (-1, 1):
                if (stat[i] == side) != (st0[i] == side):
                    log[0].append(t)
                    log[1].append(int(i))
                    log[2].append(side)
                    log[3].append(bool(st0[i] == side))
        props, eUU = self._propagators(h)
        R1 = A.shape[0]
        act = st0 == 0
        Pin = A * act
        Pin[0] = np.where(act, A[0], np.where(st0 < 0, lo, hi))
        u = y[n + m:]
        u_new = eUU @ u
        y_new = y.copy()
        for b, (Phl, Psl, TPh, TPs) in zip(self.batches, props):
            Yl = y[b.loc]
            P3 = Pin[:, b.dgs]  # (R+1, G, s)
            if b.shared:
                Yn = Yl @ Phl.T + np.tensordot(P3, Psl[:R1], axes=([0, 2], [0, 2]))
                Zy = b.C.T @ Yl
                Zp = np.einsum("gq,rgs->qrs", b.C, P3)
                u_new += np.einsum("qab,qb->a", TPh, Zy) + \
                    np.einsum("rqas,qrs->a", TPs[:R1], Zp)
            else:
                Yn = np.einsum("gab,gb->ga", Phl, Yl) + \
                    np.einsum("rgas,rgs->ga", Psl[:R1], P3)
                u_new += np.einsum("gab,gb->a", TPh, Yl) + \
                    np.einsum("rgas,rgs->a", TPs[:R1], P3)
            y_new[b.loc] = Yn
        y_new[n + m:] = u_new
        if sw:
            for s, i, side, entering in sw:
                log[0].append(t + s)
                log[1].append(i)
                log[2].append(side)
                log[3].append(entering)
            self._corrections(A, h, sw, y_new)
        P_new = _horner(A, h)
        return P_new, y_new, st1

    def _corrections(self, A, h, sw, y):
        """Add each switch's response: input σ(p_i(s) − lim) on [s*, h] in its subgrid."""
        p = self.p
        n, m = self.n, self.m
        s_ = np.array([w[0] for w in sw])
        i_ = np.array([w[1] for w in sw])
        lim = np.where(np.array([w[2] for w in sw]) < 0, self.lo[i_], self.hi[i_])
        sig = np.where(np.array([w[3] for w in sw]), -1.0, 1.0)
        C = _shift(A[:, i_], s_)  # re-centre p_i at s*
        C[0] -= lim
        C *= sig
        tau = np.maximum(h - s_, 0.0)
        sub = np.asarray(p.dg_subgrid)[i_]
        bat = self.sub_batch[sub]
        for b_i, b in enumerate(self.batches):
            sel = np.flatnonzero(bat == b_i)
            if len(sel) == 0:
                continue
            F, Gf = self._full(b, self.sub_row[sub[sel]])
            F = F * tau[sel][:, None, None]
            gcol = Gf[np.arange(len(sel)), :, self.pos[i_[sel]]]
            cs = C[:, sel] * (tau[sel][None, :] ** np.arange(C.shape[0])[:, None])
            R = cs.shape[0] - 1
            th = max(float(np.abs(F).sum(axis=2).max(initial=0.0)), 1e-300)
            term = np.zeros_like(gcol)
            tot = np.zeros_like(gcol)
            # f' = A f + g c(σ), f(0) = 0, on σ ∈ [0, τ]; term_q = f_q τ^q:
            # term_{q+1} = (τA term_q + g c_q τ^{q+1})/(q+1); past the input's degree the
            # terms shrink by th/(q+1) each, so stop when they are below rounding
            # (tested every 4th term: each test costs as much as a term)
            for q in range(400):
                nxt = np.einsum("kab,kb->ka", F, term)
                if q <= R:
                    nxt += gcol * (cs[q] * tau[sel])[:, None]
                term = nxt / (q + 1)
                tot += term
                if q > R and q % 4 == 0 and th / (q + 2) < 0.5 and \
                        _amax(term) <= 1e-17 * _amax(tot):
                    break
            s1 = b.s + 1
            np.add.at(y, b.loc[self.sub_row[sub[sel]]], tot[:, :s1])
            y[n + m:] += tot[:, s1:].sum(axis=0)


class _Progress:
    """Calls ``fn(fraction)`` each time the fraction has grown by 1 % (and at the end)."""

    def __init__(self, fn):
        self.fn, self.last = fn, -1.0

    def __call__(self, f, force=False):
        if self.fn is not None and (force or f >= self.last + 0.01):
            self.last = f
            self.fn(min(1.0, max(0.0, float(f))))


def _dense_rows(M, g, x, ts, out, progress) -> bool:
    """out[c] = state at ts[c] of ẋ = Mx + g from x: ``expm`` of the augmented matrix,
    one per distinct step (the ``dense`` route of :mod:`edopt.dynamics`)."""
    N = M.shape[0]
    aug = np.zeros((N + 1, N + 1))
    aug[:N, :N] = sp.csr_array(M).toarray()
    aug[:N, N] = g
    z, t_prev = np.append(x, 1.0), 0.0
    cache: dict[float, np.ndarray] = {}
    for c, t in enumerate(ts):
        if t > t_prev:
            key = round(float(t - t_prev), 12)
            if key not in cache:
                cache[key] = sla.expm(aug * key)
            z = cache[key] @ z
        out[c] = z[:N]
        t_prev = t
        progress((c + 1) / len(ts))
    return True


def _krylov_rows(M, g, x, ts, out, progress) -> bool:
    """out[c] = state at ts[c] of ẋ = Mx + g from x, in time windows.

    The first window is the whole tail; a window whose basis does not converge within
    ``KRYLOV_DIMS`` is halved (each window starts from the last state of the previous
    one, :func:`_krylov_window`).  False if a single output step does not converge.
    """
    from .dynamics import KRYLOV_DIMS
    M = sp.csr_array(M)
    W = TAIL_WINDOW
    c0, base, z = 0, 0.0, np.asarray(x, float)
    while c0 < len(ts):
        c1 = c0 + 1
        while c1 < len(ts) and ts[c1] - base <= W:
            c1 += 1
        used = _krylov_window(M, g, z, ts[c0:c1] - base, out[c0:c1], KRYLOV_DIMS,
                              lambda f: progress((c0 + f * (c1 - c0)) / len(ts)))
        if used is None:
            if c1 - c0 == 1:
                return False
            W /= 2
            continue
        z = out[c1 - 1]
        base = float(ts[c1 - 1])
        c0 = c1
        progress(c0 / len(ts))
    return True


def _krylov_window(M, g, x0, ts, out, dims, progress=None):
    """Rows of out = x(ts) for ẋ = Mx + g, x(0) = x0, as x0 + t φ₁(tM) r0, r0 = Mx0 + g.

    One Arnoldi basis of M from r0 (Saad 1992), so the increments are resolved relative to
    the motion ‖r0‖ and not to ‖x0‖: an augmented start vector [x0; 1] makes a nearly
    stationary state look like an invariant subspace (h_{21} <= 1e-13 β) and freezes it.
    t φ₁(tH)e₁ is the affine Krylov ODE u' = Hu + e₁ marched through ts by small dense
    expm; a posteriori estimate β h_{k+1,k} max_{s<=t}|e_kᵀu(s)| <= KRYLOV_TOL·max(1, ‖x0‖∞)
    (the scheme of :func:`edopt.dynamics._krylov_expm`).  Returns the dimension used, or
    None if ``dims`` is exhausted."""
    from .dynamics import KRYLOV_TOL
    N = len(x0)
    r0 = M @ x0 + g
    beta = float(np.linalg.norm(r0))
    if beta == 0 or not np.isfinite(beta):
        if not np.isfinite(beta):
            return None
        out[:] = x0
        return 1
    kmax = dims[-1]
    V = np.empty((kmax + 1, N))
    H = np.zeros((kmax + 1, kmax))
    V[0] = r0 / beta
    j = 0
    tol = KRYLOV_TOL * max(1.0, float(np.max(np.abs(x0))))
    for k in dims:
        breakdown = False
        while j < k:
            w = M @ V[j]
            for _ in range(2):
                hc = V[:j + 1] @ w
                w -= hc @ V[:j + 1]
                H[:j + 1, j] += hc
            H[j + 1, j] = np.linalg.norm(w)
            if H[j + 1, j] <= 1e-13 * max(1.0, float(np.abs(H[:j + 1, j]).max())):
                breakdown = True  # invariant subspace: exact
                j += 1
                break
            V[j + 1] = w / H[j + 1, j]
            j += 1
        Ha = np.zeros((j + 1, j + 1))
        Ha[:j, :j] = H[:j, :j]
        Ha[0, j] = 1.0
        U = np.empty((len(ts), j))
        t_prev, zv = 0.0, np.eye(j + 1)[j]
        steps: dict[float, np.ndarray] = {}
        for c, t in enumerate(ts):
            if t > t_prev:
                key = round(float(t - t_prev), 12)
                if key not in steps:
                    steps[key] = sla.expm(Ha * key)
                zv = steps[key] @ zv
            U[c] = zv[:j]
            t_prev = t
        est = beta * H[j, j - 1] * np.maximum.accumulate(np.abs(U[:, -1]))
        if breakdown or np.all(est <= tol):
            U *= beta
            step = max(1, -(-len(ts) // 100))  # rows in chunks: progress every 1 %
            for c0 in range(0, len(ts), step):
                c1 = min(c0 + step, len(ts))
                np.matmul(U[c0:c1], V[:j], out=out[c0:c1])
                out[c0:c1] += x0
                if progress is not None:
                    progress(c1 / len(ts))
            return j
    return None
