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

from ..errors import OptionError, SimulationError
from ..model.problem import Problem
from .continuous import inject_loads, run_inputs
from .loop import closed_loop, in_power_coordinates, invariant, power_coordinates, split_state, ug_allocation
from .trajectory import SegmentRun, Trajectory

__all__ = ["simulate_piecewise", "SEPARATION_TOL"]

#: Least distance between an eigenvalue of U and one of A_z, relative to ‖A_z‖ + ‖U‖,
#: for the Sylvester route; closer, the segment uses expm of the whole loop.
SEPARATION_TOL = 1e-6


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

    def expm(self, h: float) -> np.ndarray:
        key = round(h, 12)
        if key not in self.exp:
            self.exp[key] = sla.expm(self.A_z * h)
        return self.exp[key]


def _coupling(blk: _Block, U: np.ndarray, C_z: np.ndarray, EU: np.ndarray, EA: np.ndarray):
    """X(h) of the module docstring by Bartels–Stewart on the cached Schur form, or None when
    the spectra of U and A_z are not separated."""
    ev = np.linalg.eigvals(U)
    sep = np.min(np.abs(ev[:, None] - blk.diag[None, :]))
    if sep <= SEPARATION_TOL * (blk.norm + float(np.linalg.norm(U, 1))):
        return None
    Q = (EU @ C_z - C_z @ EA) @ blk.Z
    T = blk.T
    mu, N = Q.shape
    Y = np.zeros((mu, N), complex)
    eye = np.eye(mu)
    for j in range(N):
        rhs = Q[:, j] + Y[:, :j] @ T[:j, j]
        Y[:, j] = np.linalg.solve(U - T[j, j] * eye, rhs)
    return (Y @ blk.Z.conj().T).real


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
    EU = sla.expm(U * h)
    X = _coupling(blk, U, blk.C_z, EU, EA)
    if X is None:  # spectra too close: the whole augmented loop
        full = np.zeros((ny + 1 + mu,) * 2)
        full[:ny + 1, :ny + 1] = blk.A_z
        full[ny + 1:, :ny + 1] = blk.C_z
        full[ny + 1:, ny + 1:] = U
        F = sla.expm(full * h)
        EA, X, EU = F[:ny + 1, :ny + 1], F[ny + 1:, :ny + 1], F[ny + 1:, ny + 1:]
    pk = round(h, 12)
    if pk not in blk.powers:
        s = int(max(1, min(32, STACK_BYTES // (8 * (ny + 1) ** 2))))
        P = [EA]
        for _ in range(s - 1):
            P.append(EA @ P[-1])
        blk.powers[pk] = np.stack(P)
    out = (EA, X, EU, blk.powers[pk])
    blk.steps[key] = out
    return out


def simulate_piecewise(problem: Problem, plan, *, times=(), dt: float | None = None) -> Trajectory:
    """Run ``plan``'s closed loop over the horizon exactly (module docstring), reusing the
    matrix functions across segments.

    Parameters and result as :func:`edopt.run.continuous.simulate` (``method`` is
    ``"piecewise"``).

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
        while c < len(steps):  # runs of equal steps: the stacked powers of e^{A_z h} at once
            h = float(steps[c])
            k = c + 1
            while k < len(steps) and abs(steps[k] - h) <= 1e-12 * max(h, 1.0):
                k += 1
            EA, X, EU, powers = _step(blk, U, h, p.mu, ny)
            Z = np.empty((ny + 1, k - c + 1))
            Z[:, 0] = z
            for b in range(0, k - c, len(powers)):
                nb = min(len(powers), k - c - b)
                Z[:, b + 1:b + 1 + nb] = (powers[:nb] @ Z[:, b]).T
            Wz = X @ Z[:, :-1]
            for i in range(k - c):
                u = EU @ u + Wz[:, i]
                out[ny:, c + 1 + i] = u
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
    T = np.concatenate(cols_t)
    Xall = np.concatenate(cols_x, axis=1)
    lam, chi, PM, PUG = split_state(p, Xall)
    if not math.isfinite(float(np.max(np.abs(Xall), initial=0.0))):
        raise SimulationError("simulate_piecewise: the trajectory overflowed (an unstable loop)")
    return Trajectory(p, T, lam, chi, PM, PUG, tuple(runs), tuple(plan.warnings), "piecewise",
                      time.perf_counter() - t_wall, 0, 0, plan)
