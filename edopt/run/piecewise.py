"""The continuous model propagated exactly across many segments: :func:`simulate_piecewise`.

A day of 15-minute intervals (``problems/profiles/``) is 96 segments whose loops differ
little: the loads enter only through the events' injections, the prices only through g,
and a weight rule changes R at every load step but Ω only when the MC targets Wρ move.
The loop (power coordinates, :mod:`edopt.run.loop`) is block lower triangular,

    ẏ = A y + g_y,  u̇ = C y + U u,    y = (λ, χ, P_M),  u = P_UG,

A and g_y set by Ω and the targets, U by R (eq. (agg)), C = K2 ℋ Wᵀ on P_M.  With z = (y, 1)
and A_z = [[A, g_y], [0, 0]], one output step h is exactly

    z(t + h) = e^{A_z h} z(t),   u(t + h) = e^{U h} u(t) + X(h) z(t),
    X(h) = ∫₀ʰ e^{U(h−s)} C_z e^{A_z s} ds,  which solves  U X − X A_z = e^{U h} C_z − C_z e^{A_z h}

(differentiate X(h) both ways).  e^{A_z h} and the Schur form A_z = Z T Zᴴ are computed once
per distinct (Ω, targets, h) and reused across segments; each segment then solves the
Sylvester equation column by column on T (μ small: O(μ N²)).  When U and A_z share an
eigenvalue (within SEPARATION_TOL) the segment falls back to expm of the whole augmented
loop.  Same Trajectory layout and grid as :func:`edopt.run.continuous.simulate` (dense
route); DG limits are not supported here (the clipped loop switches modes).
"""
from __future__ import annotations

import math
import time

import numpy as np
import scipy.linalg as sla
from scipy.signal import lfilter

from ..errors import OptionError, SimulationError
from ..model.problem import Problem
from .continuous import inject_loads, run_inputs
from .loop import closed_loop, in_power_coordinates, invariant, power_coordinates, split_state, ug_allocation
from .trajectory import SegmentRun, Trajectory

__all__ = ["simulate_piecewise", "SEPARATION_TOL"]

#: Least distance between an eigenvalue of U and one of A_z, relative to ‖A_z‖ + ‖U‖,
#: for the Sylvester route; closer, the segment uses expm of the whole loop.
SEPARATION_TOL = 1e-6
#: Largest condition number of U's eigenvector matrix for the diagonalised UG route.
EIG_COND = 1e6


def _grid(t0: float, t1: float, dt: float, extra) -> np.ndarray:
    # the same grid as edopt.run.continuous (k equal steps, plus the requested times)
    k = max(int(np.ceil((t1 - t0) / dt - 1e-9)), 1)
    base = t0 + (t1 - t0) * np.arange(k + 1) / k
    ex = [t for t in extra if t0 < t < t1]
    return np.unique(np.concatenate([base, ex]))


class _Block:
    """The y-block of one (Ω, targets) pair: A_z, its complex Schur form, e^{A_z h} by h."""

    def __init__(self, A_z: np.ndarray):
        self.A_z = A_z
        self.T, self.Z = sla.schur(A_z.astype(complex), output="complex")
        self.diag = np.diag(self.T)
        self.norm = float(np.linalg.norm(A_z, 1))
        self.exp: dict[float, np.ndarray] = {}
        self.steps: dict = {}
        self.powers: dict = {}
        self.grams: dict = {}

    def gram(self, h: float, Q: np.ndarray, C_z: np.ndarray, idx: np.ndarray):
        """(G(h), C_z φ(h)): G = ∫₀ʰ e^{Bᵀs} Q e^{B s} ds on the autonomous (λ, 1) block B of
        A_z (rows/columns ``idx``; the cost reads only λ) and φ = ∫₀ʰ e^{A_z s} ds, by a
        Taylor series at h/2^k (h/2^k ‖A_z‖₁ <= 1/16) and k doublings,
        G(2h) = G(h) + E(h)ᵀ G(h) E(h), C_zφ(2h) = C_zφ(h) (I + E(h))."""
        key = round(h, 12)
        if key in self.grams:
            return self.grams[key]
        half = self.grams.get(round(h / 2, 12))
        if half is not None:
            G, Cp = half
            E = self.expm(h / 2)
            Eb = E[np.ix_(idx, idx)]
            out = (G + Eb.T @ G @ Eb, Cp + Cp @ E)
        else:
            k = max(0, int(np.ceil(np.log2(max(h * self.norm * 16, 1.0)))))
            h0 = h / 2**k
            A = self.A_z
            B = A[np.ix_(idx, idx)]
            S, CA = Q.copy(), C_z.copy()
            G, Cp = h0 * S, h0 * CA
            coef = h0
            for j in range(1, 40):
                S = B.T @ S + S @ B
                CA = CA @ A
                coef *= h0 / (j + 1)
                G, Cp = G + coef * S, Cp + coef * CA
                if coef * max(np.abs(S).max(), np.abs(CA).max(), 1e-300) <= 1e-17 * max(np.abs(G).max(), 1e-300):
                    break
            E = self.expm(h0)
            for _ in range(k):
                Eb = E[np.ix_(idx, idx)]
                G, Cp = G + Eb.T @ G @ Eb, Cp + Cp @ E
                E = E @ E
            out = (G, Cp)
        self.grams[key] = out
        return out

    def expm(self, h: float) -> np.ndarray:
        """e^{A_z h}, cached; by one squaring when e^{A_z h/2} is cached (geometric grids)."""
        key = round(h, 12)
        if key not in self.exp:
            half = self.exp.get(round(h / 2, 12))
            self.exp[key] = half @ half if half is not None else sla.expm(self.A_z * h)
        return self.exp[key]


def _eig_U(U: np.ndarray):
    """(eigenvalues, V, V⁻¹) of U when it is diagonalisable with cond(V) <= EIG_COND, else None."""
    lam, V = np.linalg.eig(U)
    if np.linalg.cond(V) > EIG_COND:
        return None
    return lam, V, np.linalg.inv(V)


def _coupling(blk: _Block, U: np.ndarray, C_z: np.ndarray, EU: np.ndarray, EA: np.ndarray, eig):
    """X(h) of the module docstring by Bartels–Stewart on the cached Schur form A_z = Z T Zᴴ
    (with U = V Λ V⁻¹: one triangular solve per UG, X̃_l (λ_l I − T) = Q̃_l), or None when
    the spectra of U and A_z are not separated."""
    ev = np.linalg.eigvals(U) if eig is None else eig[0]
    sep = np.min(np.abs(ev[:, None] - blk.diag[None, :]))
    if sep <= SEPARATION_TOL * (blk.norm + float(np.linalg.norm(U, 1))):
        return None
    Q = (EU @ C_z - C_z @ EA) @ blk.Z
    T = blk.T
    mu, N = Q.shape
    if eig is not None:
        lam, V, Vi = eig
        Qt = Vi @ Q
        Y = np.empty((mu, N), complex)
        for k in range(mu):
            Y[k] = sla.solve_triangular(lam[k] * np.eye(N) - T, Qt[k], trans="T")
        return (V @ Y @ blk.Z.conj().T).real
    Y = np.zeros((mu, N), complex)
    eye = np.eye(mu)
    for j in range(N):
        rhs = Q[:, j] + Y[:, :j] @ T[:j, j]
        Y[:, j] = np.linalg.solve(U - T[j, j] * eye, rhs)
    return (Y @ blk.Z.conj().T).real


def _ug_run(u0: np.ndarray, EU: np.ndarray, Wz: np.ndarray, eig, h: float) -> np.ndarray:
    """u_{i+1} = e^{Uh} u_i + Wz[:, i] for every column of Wz: (μ, k) states u_1..u_k
    (diagonalised: one first-order recursion per eigenvalue, scipy.signal.lfilter)."""
    if eig is not None:
        lam, V, Vi = eig
        a = np.exp(lam * h)
        ut, wt = Vi @ u0, Vi @ Wz
        out = np.empty(wt.shape, complex)
        for k in range(len(a)):
            out[k], _ = lfilter([1.0], [1.0, -a[k]], wt[k], zi=[a[k] * ut[k]])
        return (V @ out).real
    out = np.empty(Wz.shape)
    u = u0
    for i in range(Wz.shape[1]):
        u = EU @ u + Wz[:, i]
        out[:, i] = u
    return out


#: Powers of e^{A_z h} stacked per run of equal steps (memory: STACK · N² doubles).
STACK_BYTES = 64 * 2**20


def _step(blk: _Block, U: np.ndarray, h: float, mu: int, ny: int):
    """(e^{A_z h}, X(h), e^{U h}, stacked powers e^{A_z h j}, j = 1..s) for one step h,
    cached on ``blk`` by (h, U)."""
    key = (round(h, 12), U.tobytes())
    hit = blk.steps.get(key)
    if hit is not None:
        return hit
    EA = blk.expm(h)
    eig = _eig_U(U)
    EU = sla.expm(U * h) if eig is None else (eig[1] @ np.diag(np.exp(eig[0] * h)) @ eig[2]).real
    X = _coupling(blk, U, blk.C_z, EU, EA, eig)
    if X is None:  # spectra too close: the whole augmented loop
        full = np.zeros((ny + 1 + mu,) * 2)
        full[:ny + 1, :ny + 1] = blk.A_z
        full[ny + 1:, :ny + 1] = blk.C_z
        full[ny + 1:, ny + 1:] = U
        F = sla.expm(full * h)
        EA, X, EU = F[:ny + 1, :ny + 1], F[ny + 1:, :ny + 1], F[ny + 1:, ny + 1:]
        eig = None
    out = (EA, X, EU, eig)
    blk.steps[key] = out
    return out


def _powers(blk: _Block, EA: np.ndarray, h: float, run: int) -> np.ndarray:
    """e^{A_z h j}, j = 1..s, stacked (s <= run and within STACK_BYTES), cached on ``blk``."""
    s = int(max(1, min(32, run, STACK_BYTES // (8 * EA.shape[0] ** 2))))
    pk = round(h, 12)
    have = blk.powers.get(pk)
    if have is None or len(have) < s:
        P = [EA]
        for _ in range(s - 1):
            P.append(EA @ P[-1])
        blk.powers[pk] = have = np.stack(P)
    return have


def simulate_piecewise(problem: Problem, plan, *, times=(), dt: float | None = None,
                       cost: bool = False) -> Trajectory:
    """Run ``plan``'s closed loop over the horizon exactly (module docstring), reusing the
    matrix functions across segments.

    Parameters and result as :func:`edopt.run.continuous.simulate` (``method`` is
    ``"piecewise"``).  With ``cost``, ``execution["cost_integral_usd"]`` holds each segment's
    exact ∫ C(t) dt / 3600 [$] of the dispatch's cost rate
    C = Σ_i (α_i P_i² + β_i P_i) + ρᵀ P_UG [$/h] (eq. (cost) of the day study), from the
    Gramian G(h) of each step and ∫ P_UG = U⁻¹(e^{Uh} − I) u + U⁻¹(X(h) − C_z φ(h)) z.

    Raises
    ------
    OptionError
        Bad plan, time or step (:func:`~edopt.run.continuous.run_inputs`), or a problem with
        DG limits (use ``simulate``).
    """
    t_wall = time.perf_counter()
    p = problem
    if p.has_dg_limits:
        raise OptionError("simulate_piecewise: the problem has DG limits (the clipped loop "
                          "switches modes); use edopt.simulate")
    plan, times, dt = run_inputs(p, plan, times=times, dt=dt)
    ny = 2 * p.n + p.m
    scale, shift = power_coordinates(p)
    init = p.initial
    x = np.concatenate([init.lam, init.chi, init.P_M, init.P_UG])
    cols_t, cols_x, runs = [], [], []
    blocks: dict = {}
    integrals: list[float] = []
    lam_idx = np.append(np.arange(p.n), ny)  # (λ, 1): the block the cost reads
    Qz = np.zeros((p.n + 1, p.n + 1))  # C = P̂ᵀ diag(α) P̂ + βᵀP̂ (+ ρᵀ P_UG): P̂ = y[:n]
    Qz[:p.n, :p.n] = np.diag(p.alpha)
    Qz[:p.n, p.n] = Qz[p.n, :p.n] = p.beta / 2
    for sp_ in plan.segments:
        seg = sp_.segment
        x = inject_loads(p, x, seg)
        w = sp_.omega.weights
        key = (w.data.tobytes(), w.indices.tobytes(), w.indptr.tobytes(), sp_.omega.rho, seg.target_prices.tobytes(),
               id(p.adjacency(seg)[0]), seg.W.tobytes())
        blk = blocks.get(key)
        A_seg, G_seg = p.adjacency(seg)
        if blk is None:
            M, g = closed_loop(p, seg, sp_.omega, sp_.R)
            Mp, gp = in_power_coordinates(M, g, scale, shift)
            Mp = Mp.toarray()
            A_z = np.zeros((ny + 1, ny + 1))
            A_z[:ny, :ny] = Mp[:ny, :ny]
            A_z[:ny, ny] = gp[:ny]
            blk = blocks[key] = _Block(A_z)
            blk.C_z = np.zeros((p.mu, ny + 1))
            blk.C_z[:, :ny] = Mp[ny:, :ny]
        U = ug_allocation(p, G_seg, sp_.R).toarray()
        grid = _grid(seg.t_start, seg.t_end, dt, times)
        z = np.append(scale[:ny] * (x[:ny] - shift[:ny]), 1.0)
        u = x[ny:].copy()
        out = np.empty((ny + p.mu, len(grid)))
        out[:ny, 0], out[ny:, 0] = z[:ny], u
        steps = np.diff(grid)
        c = 0
        acc = 0.0
        while c < len(steps):  # runs of equal steps: the stacked powers of e^{A_z h} at once
            h = float(steps[c])
            k = c + 1
            while k < len(steps) and abs(steps[k] - h) <= 1e-12 * max(h, 1.0):
                k += 1
            EA, X, EU, eig = _step(blk, U, h, p.mu, ny)
            powers = _powers(blk, EA, h, k - c)
            Z = np.empty((ny + 1, k - c + 1))
            Z[:, 0] = z
            for b in range(0, k - c, len(powers)):
                nb = min(len(powers), k - c - b)
                Z[:, b + 1:b + 1 + nb] = (powers[:nb] @ Z[:, b]).T
            out[ny:, c + 1:k + 1] = _ug_run(u, EU, X @ Z[:, :-1], eig, h)
            if cost:  # exact ∫ C dt over these steps (module docstring)
                G, Cp = blk.gram(h, Qz, blk.C_z, lam_idx)
                Zs = Z[:, :-1]
                Zl = Zs[lam_idx]
                Us = np.concatenate([u[:, None], out[ny:, c + 1:k]], axis=1)
                r = np.linalg.solve(U.T, seg.prices)  # ρᵀU⁻¹
                acc += float(np.sum(Zl * (G @ Zl)) + r @ ((EU - np.eye(p.mu)) @ Us).sum(axis=1)
                             + r @ ((X - Cp) @ Zs).sum(axis=1))
            u = out[ny:, k]
            out[:ny, c + 1:k + 1] = Z[:ny, 1:]
            z = Z[:, -1]
            c = k
        Xs = out / scale[:, None] + shift[:, None]
        lam, chi, PM, _ = split_state(p, Xs)
        inv = invariant(p, lam, chi, PM, seg.loads[:, None])
        drift = float(np.max(np.abs(inv - inv[:, :1]), initial=0.0))
        cols_t.append(grid)
        cols_x.append(Xs)
        x = Xs[:, -1].copy()
        runs.append(SegmentRun(sp_, drift, x.copy()))
        integrals.append(acc / 3600.0)
    T = np.concatenate(cols_t)
    Xall = np.concatenate(cols_x, axis=1)
    lam, chi, PM, PUG = split_state(p, Xall)
    if not math.isfinite(float(np.max(np.abs(Xall), initial=0.0))):
        raise SimulationError("simulate_piecewise: the trajectory overflowed (an unstable loop)")
    execution = {"model": "continuous", "route": "piecewise"}
    if cost:
        execution["cost_integral_usd"] = integrals
    return Trajectory(p, T, lam, chi, PM, PUG, tuple(runs), tuple(plan.warnings), "piecewise",
                      time.perf_counter() - t_wall, 0, 0, plan, execution)
