"""The unclipped outputs P̂ of the clipped loop on one step, and the switches they make.

The MC dynamics, eqs. (MC), (ci1), (MC0), involve λ alone, so in power coordinates the
unclipped outputs P̂ = (λ − β)/2α follow one autonomous linear law dP̂/dt = Λ P̂ + g_λ
whatever the limits.  :class:`OutputLaw` holds that law and gives, per step:

- P̂'s Taylor polynomial Σ a_r s^r (a_{r+1} = Λ a_r /(r+1)), the order chosen a posteriori
  with the rigorous Lagrange bound |remainder| <= e^{μ⁺ h} ‖a_{R+1}‖ h^{R+1}, for the
  ∞-norm and for a weighted norm ‖x‖_w = max |x_i|/w_i with w near the Perron vector of
  Λ's comparison matrix (μ_w near the spectral abscissa), the smaller bound taken
  (:meth:`OutputLaw.taylor`);
- every switch as a sign change of a polynomial p_i(s) − limit on [0, h], none missed
  (:func:`sign_pieces`, :meth:`OutputLaw.switches`);
- the certificate that no DG can reach a limit before the horizon
  (:meth:`OutputLaw.quiet`).

Used by :mod:`edopt.run.clipped`; imports only :mod:`edopt.errors`.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from ..errors import SolverError

__all__ = ["R_CAP", "SIGN_TOL", "TAYLOR_TOL", "OutputLaw", "amax", "horner", "shift",
           "sign_pieces"]

#: Bound on the Taylor remainder of P̂ per step, relative to max(1, ‖P̂‖∞).
TAYLOR_TOL = 1e-14
#: Highest Taylor order of P̂ on one step; above it the step is halved.
R_CAP = 20
#: Relative band in which the sign of P̂_i − limit counts as undecided (rounding level).
SIGN_TOL = 1e-13

#: Power iterations for the weights of the norm in which the MC law contracts.
WEIGHT_ITERATIONS = 60
#: Orders of the Taylor series tested per block (their coefficients computed together).
TAYLOR_BLOCK = 4
#: Largest number of DGs whose MC matrix Λ is applied dense in the Taylor recursion.
DENSE_LAM = 300


def _exp(x: float) -> float:
    """e^x for the remainder bounds, +inf past the float range (a bound that large fails
    and the step is halved; math.exp would raise OverflowError)."""
    return math.inf if x > 700.0 else math.exp(x)


def amax(x: np.ndarray) -> float:
    """‖x‖∞ without a temporary."""
    return float(max(x.max(initial=0.0), -x.min(initial=0.0)))


def horner(C: np.ndarray, s) -> np.ndarray:
    """Σ_r C[r] s^r column-wise; C (R+1, k), s scalar or (k,)."""
    out = C[-1].copy()
    for r in range(C.shape[0] - 2, -1, -1):
        out = out * s + C[r]
    return out


@lru_cache(maxsize=64)
def _binomials(R: int) -> tuple[np.ndarray, np.ndarray]:
    """B[i, d] = binom(i + d, i) for i + d <= R, else 0 (exact integers as floats), and
    the row index min(i + d, R) of the coefficient it multiplies."""
    B = np.zeros((R + 1, R + 1))
    for i in range(R + 1):
        for d in range(R + 1 - i):
            B[i, d] = math.comb(i + d, i)
    J = np.minimum(np.arange(R + 1)[:, None] + np.arange(R + 1)[None, :], R)
    return B, J


def shift(C: np.ndarray, s) -> np.ndarray:
    """Coefficients of q(σ) = p(s + σ): q_i = Σ_d binom(i + d, i) s^d c_{i+d}, one
    contraction for all i (the synthetic division took R(R + 1)/2 vector operations)."""
    R = C.shape[0] - 1
    if R == 0:
        return C.copy()
    B, J = _binomials(R)
    C2 = C.reshape(R + 1, -1)
    sd = np.broadcast_to(np.asarray(s, float), C.shape[1:]).reshape(1, -1) \
        ** np.arange(R + 1)[:, None]
    return np.einsum("id,dk,idk->ik", B, sd, C2[J]).reshape(C.shape)


def sign_pieces(C: np.ndarray, lim: np.ndarray, h: float, eta: np.ndarray):
    """Sign pieces of f_k(s) = Σ_r C[r, k] s^r − lim_k on [0, h], no sign change missed
    (the switches of :meth:`OutputLaw.switches`).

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
                f_mid = horner(c[:, sel], L[sel] / 2)
                items.append(idx[sel])
                starts.append(s0[sel])
                signs.append(np.where(np.abs(f_mid) <= e[sel], 0, np.sign(f_mid)))
        if mono.any():
            cm, Lm, em = c[:, mono], L[mono], e[mono]
            fa, fb = cm[0], horner(cm, Lm)
            root = (fa * fb < 0) & (np.abs(fa) > em) & (np.abs(fb) > em)
            # no interior sign change: the sign of the piece is that of f0 + fL
            nr = ~root
            if nr.any():
                tot = fa[nr] + fb[nr]
                items.append(idx[mono][nr])
                starts.append(s0[mono][nr])
                signs.append(np.where(np.abs(tot) <= em[nr], 0, np.sign(tot)))
            if root.any():
                x = _newton_roots(cm[:, root], Lm[root], fa[root], fb[root], h)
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
        cr_ = shift(cl, half)
        idx = np.concatenate([idx[sub], idx[sub]])
        s0 = np.concatenate([s0[sub], s0[sub] + half])
        L = np.concatenate([half, half])
        c = np.concatenate([cl, cr_], axis=1)
        e = np.concatenate([e[sub], e[sub]])
    if not items:
        return np.zeros(0, int), np.zeros(0), np.zeros(0)
    return np.concatenate(items), np.concatenate(starts), np.concatenate(signs)


def _newton_roots(cr: np.ndarray, Lr: np.ndarray, fa: np.ndarray, fb: np.ndarray,
                  h: float) -> np.ndarray:
    """The one root in (0, L) of each polynomial Σ_r cr[r, k] s^r, strictly monotone on
    [0, L] with values fa, fb of opposite signs at the ends: safeguarded Newton (a step
    leaving the bracket is a bisection), to rounding: until the bracket closes, the step
    falls below rounding, or |f(x)| is within the rounding of its own evaluation
    (4 (R + 1) ε Σ|c_r x^r|)."""
    a, b = np.zeros(len(Lr)), Lr.copy()
    fa_, fb_ = fa, fb
    x = a - fa_ * (b - a) / (fb_ - fa_)
    R = cr.shape[0] - 1
    pows = np.arange(R + 1)[:, None]
    dcr = pows[1:] * cr[1:]  # the derivative's coefficients
    acr = np.abs(cr)
    done = np.zeros(len(x), bool)
    for _ in range(60):
        # f and f' as sums of c_r x^r: two contractions (Horner took 2R vector operations)
        X = x[None, :] ** pows
        fx = np.einsum("rk,rk->k", cr, X)
        # |f(x)| at the rounding of its own evaluation: x is a root of the computed
        # polynomial to rounding, further steps only move it by noise
        noise = 4 * (R + 1) * 2.2e-16 * np.einsum("rk,rk->k", acr, np.abs(X))
        left = np.sign(fx) == np.sign(fa_)
        a = np.where(left, x, a)
        fa_ = np.where(left, fx, fa_)
        b = np.where(left, b, x)
        dfx = np.einsum("rk,rk->k", dcr, X[:-1]) if R else np.zeros(len(x))
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = x - fx / dfx
        bad = ~((xn > a) & (xn < b)) | ~np.isfinite(xn)
        xn = np.where(bad, 0.5 * (a + b), xn)
        # bracket closed, exact zero, or a Newton step below rounding
        done |= (b - a <= 4e-16 * (h + 1)) | (np.abs(fx) <= noise) | \
            (np.abs(xn - x) <= 1e-15 * (h + 1))
        x = np.where(done, x, xn)
        if done.all():
            break
    return x


class OutputLaw:
    """The MC law dP̂/dt = Λ P̂ + g_λ of the unclipped outputs and the DGs' limits.

    Parameters
    ----------
    Lam : sparse (n, n)
        Λ in power coordinates (the MC rows of the closed loop).
    g_lam : ndarray (n,)
    alpha : ndarray (n,)
        The DGs' cost coefficients (the power iteration of the weights starts from 1/2α).
    p_min, p_max : ndarray (n,)
        The limits [kW]; a DG with p_min = p_max is fixed.
    """

    def __init__(self, Lam, g_lam: np.ndarray, alpha: np.ndarray, p_min, p_max):
        self.n = Lam.shape[0]
        self.Lam = sp.csr_array(Lam)
        # the operator of the Taylor recursion: dense below DENSE_LAM (no sparse overhead)
        self.Lam_mv = self.Lam.toarray() if self.n <= DENSE_LAM else self.Lam
        self.g_lam = np.asarray(g_lam, float).copy()
        self.alpha = np.asarray(alpha, float)
        d = self.Lam.diagonal()
        absL = abs(self.Lam)
        self.mu_inf = float(np.max(d + absL.sum(axis=1) - np.abs(d), initial=0.0))
        self._weights(d, absL)
        self.lo = np.asarray(p_min, float)
        self.hi = np.asarray(p_max, float)
        self.fixed = self.lo == self.hi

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
        w = 1.0 / (2 * self.alpha)  # uniform in λ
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

    # -- one step -------------------------------------------------------------------------
    def taylor(self, P0: np.ndarray, h: float):
        """Taylor coefficients of P̂ at the step start and the longest h/2^q they cover.

        Remainder bound: the smaller of e^{μ∞⁺h}‖a_{R+1}‖∞ h^{R+1} and
        e^{μ_w⁺h} max(w)‖a_{R+1}‖_w h^{R+1}."""
        tol = TAYLOR_TOL * max(1.0, float(np.abs(P0).max(initial=0.0)))
        Lam = self.Lam_mv
        v = Lam @ P0 + self.g_lam
        a = [P0, v]
        w = self.w
        nrm = [0.0, amax(v)]  # ‖a_r‖∞
        nrw = [0.0, float(np.max(np.abs(v) / w, initial=0.0))]  # ‖a_r‖_w
        mi, mw = max(self.mu_inf, 0.0), max(self.mu_w, 0.0)
        hh = h
        while True:
            if not hh > 1e-9 * h:
                raise SolverError("saturate: the Taylor series of the MC dynamics does not "
                                  "converge (non-finite state?)")
            ei, ew = _exp(mi * hh), _exp(mw * hh) * self.w_max
            # the smallest order R <= R_CAP whose remainder bound holds, tested a block of
            # TAYLOR_BLOCK orders at a time (the same bounds as one at a time)
            for R0 in range(1, R_CAP + 1, TAYLOR_BLOCK):
                Rs = range(R0, min(R0 + TAYLOR_BLOCK, R_CAP + 1))
                while len(a) < Rs[-1] + 2:
                    a.append(Lam @ a[-1] / len(a))
                if len(nrm) < len(a):
                    new = np.abs(np.array(a[len(nrm):]))
                    nrm += [float(x) for x in new.max(axis=1, initial=0.0)]
                    nrw += [float(x) for x in (new / w).max(axis=1, initial=0.0)]
                for R in Rs:
                    p_ = hh ** (R + 1)
                    if ei * nrm[R + 1] * p_ <= tol or ew * nrw[R + 1] * p_ <= tol:
                        return np.array(a[:R + 1]), hh
            hh /= 2

    def quiet(self, P: np.ndarray, v: np.ndarray, T_rem: float) -> bool:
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

    def switches(self, A: np.ndarray, h: float, stat: np.ndarray):
        """Statuses on the first piece, end statuses, and the switches inside (0, h).

        ``A`` holds P̂'s Taylor coefficients on the step (:meth:`taylor`), ``stat`` the
        statuses (−1 at p_min, 0 free, +1 at p_max) before it; the switches are
        (s, dg, side, entering) in time order."""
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
            it, s0, sg = sign_pieces(A[:, cand], lim[cand], h, eta)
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
