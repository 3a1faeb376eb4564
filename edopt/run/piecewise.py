"""The continuous model propagated exactly across many segments: :func:`simulate_piecewise`.

A day of 15-minute intervals (``problems/profiles/``) is 96 segments whose loops differ
little: the loads enter only through the events' injections, the prices only through g,
and a weight rule changes R at every load step but Ω only when the MC targets Wρ move.
The loop (power coordinates, :mod:`edopt.run.loop`) is block lower triangular,

    ẏ = A y + g_y,  u̇ = C y + U u,    y = (λ, χ, P_M),  u = P_UG,

A and g_y set by Ω and the targets, U by R (eq. (agg)), C = K2 ℋ Wᵀ on P_M.  With
z = (y, σ) (a constant state σ = ‖g_y‖₁/‖A‖₁, so that g_y/σ keeps ‖A_z‖ at the loop's own
scale) and A_z = [[A, g_y/σ], [0, 0]], C_z = [C, 0]:

- z on the output grid is exactly z(t + h) = e^{A_z h} z(t).  e^{A_z h} is computed once per
  distinct (Ω, targets) block and step h (the geometric refinement after each event: one
  squaring per step) and reused across segments; a run of equal steps is advanced by blocks
  of columns, e^{A_z h w} times w known columns (w = 1, 2, 4, …, WIDTH), one BLAS-3 product
  per block instead of one matrix-vector product per step.
- u: if Y solves the Sylvester equation U Y − Y A_z = −C_z, then w = u − Y z obeys ẇ = U w,
  so u = Y z + e^{U t} w(0) exactly.  Y is one solve per (block, U): on the complex Schur
  form U = Q T Qᴴ (μ small) row by row from the last, Ỹ_k (T_kk I − A_z) = (−Qᴴ C_z)_k −
  Σ_{j>k} T_kj Ỹ_j, by a sparse LU of T_kk I − A_z (dense below DENSE_MAX).  A_z's spectrum,
  for the separation test, is that of its strongly connected components' diagonal blocks.
  When an eigenvalue of U is within SEPARATION_TOL of one of A_z, or Y amplifies C_z by more
  than AMPLIFY, the segment falls back to expm of the whole augmented loop,
  u(t + h) = e^{U h} u(t) + X(h) z(t) with X(h) = ∫₀ʰ e^{U(h−s)} C_z e^{A_z s} ds read off it.
- the cost integral (``cost``): Σ zᵀ G(h) z over the steps, G the Gramian of the (λ, σ) block
  (:meth:`_Block.gram`), and ∫ u = U⁻¹(Δu − C_z ∫ z) with ∫ z = φ(h) z per step.

Same Trajectory layout and grid as :func:`edopt.run.continuous.simulate` (dense route);
DG limits are not supported here (the clipped loop switches modes).
"""
from __future__ import annotations

import math
import time

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse import csgraph

from ..errors import OptionError, SimulationError
from ..model.problem import Problem
from .continuous import inject_loads, run_inputs
from .loop import closed_loop, in_power_coordinates, invariant, power_coordinates, split_state
from .trajectory import SegmentRun, Trajectory

__all__ = ["simulate_piecewise", "spectrum", "SEPARATION_TOL", "AMPLIFY", "DENSE_MAX"]

#: Least distance between an eigenvalue of U and one of A_z, relative to ‖A‖₁ + ‖U‖₁
#: (A: A_z without its g column), for the Sylvester route; closer, or when the solution Y
#: amplifies C_z by more than AMPLIFY (relative to that scale), the segment uses expm of
#: the whole augmented loop.
SEPARATION_TOL = 1e-9
AMPLIFY = 1e6
#: Largest loop solved densely for Y (:meth:`_Block.ug`); larger, by sparse LU.
DENSE_MAX = 300


def spectrum(A) -> np.ndarray:
    """The eigenvalues of a square matrix (dense or sparse) as those of the diagonal blocks of
    its strongly connected components (a reducible matrix's spectrum is theirs).  On the
    closed loop: the flexible agents' MCs together, each subgrid's followers, each subgrid's
    estimator, the P_M states and the UGs apart, so a 100-subgrid loop needs eigenvalue
    problems of about m states instead of one of 2n + m."""
    S = sp.csr_array(A)
    dense = A.toarray() if sp.issparse(A) else np.asarray(A)
    _, lab = csgraph.connected_components(S, directed=True, connection="strong")
    order = np.argsort(lab, kind="stable")
    out = []
    for idx in np.split(order, np.flatnonzero(np.diff(lab[order])) + 1):
        D = dense[np.ix_(idx, idx)]
        out.append(np.linalg.eigvals(D) if len(idx) > 1 else D[0].astype(complex))
    return np.concatenate(out)


def _ug_dense(p: Problem, G_seg, R) -> np.ndarray:
    """:func:`~edopt.run.loop.ug_allocation` (eq. (agg)) as a dense μ×μ array, built densely
    (μ is small; the sparse constructions cost more than the day's propagation)."""
    GR = G_seg.toarray() * (R.weights.toarray() if sp.issparse(R.weights) else np.asarray(R.weights))
    return p.K2 * (GR / R.rho - np.eye(p.mu) - np.diag(p.ug_pinned.astype(float)))


def _grid(t0: float, t1: float, dt: float, extra) -> np.ndarray:
    # the same grid as edopt.run.continuous (k equal steps, plus the requested times)
    k = max(int(np.ceil((t1 - t0) / dt - 1e-9)), 1)
    base = t0 + (t1 - t0) * np.arange(k + 1) / k
    ex = [t for t in extra if t0 < t < t1]
    return np.unique(np.concatenate([base, ex]))


class _Block:
    """The y-block of one (Ω, targets) pair: A_z (dense and sparse), its spectrum, e^{A_z h}
    by h, the Gramians by h and the UG solutions Y by U."""

    def __init__(self, A_z: np.ndarray, n: int | None = None):
        self.A_z = A_z
        ny = A_z.shape[0] - 1
        # (n, 2n, ny) when A_z has the loop's zero blocks (module docstring): λ on λ only,
        # χ on (λ, χ), no column on P_M, the constant's row zero; then e^{A_z h} has them too
        # (with the identity on P_M) and :meth:`apply` skips them
        self.tri = None
        if n is not None and 2 * n <= ny and not (np.any(A_z[:n, n:ny]) or np.any(A_z[n:2 * n, 2 * n:ny])
                                                  or np.any(A_z[:, 2 * n:ny]) or np.any(A_z[ny])):
            self.tri = (n, 2 * n, ny)
        self.A_sp = sp.csc_array(A_z)
        self.norm = float(np.linalg.norm(A_z, 1))
        self.spec_norm = float(np.linalg.norm(A_z[:, :-1], 1))  # without g: the spectrum's scale
        self._spec = None
        self.exp: dict[float, np.ndarray] = {}
        self.steps: dict = {}
        self.grams: dict = {}
        self.ugs: dict = {}

    def spectrum(self) -> np.ndarray:
        """The eigenvalues of A_z (:func:`spectrum`), cached."""
        if self._spec is None:
            self._spec = spectrum(self.A_z)
        return self._spec

    def ug(self, U: np.ndarray):
        """Y (μ, N+1) with U Y − Y A_z = −C_z, so that u − Y z obeys the free UG loop
        (ẇ = U w, module docstring): by the complex Schur form U = Q T Qᴴ, one sparse LU of
        T_kk I − A_z per row from the last; None when the spectra are not separated."""
        key = U.tobytes()
        if key in self.ugs:
            return self.ugs[key]
        T, Q = sla.schur(U.astype(complex), output="complex")
        ev = np.diag(T)
        sep = float(np.min(np.abs(ev[:, None] - self.spectrum()[None, :])))
        scale = self.spec_norm + float(np.linalg.norm(U, 1))
        Y = None
        if sep > SEPARATION_TOL * scale:
            F = -(Q.conj().T @ self.C_z)
            Yt = np.zeros(F.shape, complex)
            for k in range(len(ev) - 1, -1, -1):
                rhs = F[k] - T[k, k + 1:] @ Yt[k + 1:]
                if len(rhs) <= DENSE_MAX:
                    Yt[k] = np.linalg.solve((ev[k] * np.eye(len(rhs)) - self.A_z).T, rhs)
                else:
                    eye = sp.identity(len(rhs), format="csc")
                    Yt[k] = spla.splu((ev[k] * eye - self.A_sp).tocsc()).solve(rhs, trans="T")
            Y = (Q @ Yt).real
            # u = Y z + w cancels digits when Y is large (near resonance): at most AMPLIFY
            if np.abs(Y).sum(axis=1).max() * scale > AMPLIFY * max(np.abs(self.C_z).sum(axis=1).max(), 1e-300):
                Y = None
        self.ugs[key] = Y
        return Y

    def gram(self, h: float, Q: np.ndarray, C_z: np.ndarray, idx: np.ndarray):
        """(G(h), C_z φ(h)): G = ∫₀ʰ e^{Bᵀs} Q e^{B s} ds on the autonomous (λ, σ) block B of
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

    def apply(self, t: float, Z: np.ndarray) -> np.ndarray:
        """e^{A_z t} @ Z, on the nonzero blocks only when A_z has the loop's structure."""
        E = self.expm(t)
        if self.tri is None:
            return E @ Z
        n1, n2, ny = self.tri
        out = np.empty_like(Z)
        c = Z[ny:ny + 1]
        out[:n1] = E[:n1, :n1] @ Z[:n1] + E[:n1, ny:ny + 1] * c
        out[n1:n2] = E[n1:n2, :n2] @ Z[:n2] + E[n1:n2, ny:ny + 1] * c
        out[n2:ny] = E[n2:ny, :n2] @ Z[:n2] + Z[n2:ny] + E[n2:ny, ny:ny + 1] * c
        out[ny] = Z[ny]
        return out

    def expm(self, h: float) -> np.ndarray:
        """e^{A_z h}, cached; by one squaring when e^{A_z h/2} is cached (geometric grids)."""
        key = round(h, 12)
        if key not in self.exp:
            half = self.exp.get(round(h / 2, 12))
            self.exp[key] = half @ half if half is not None else sla.expm(self.A_z * h)
        return self.exp[key]


def _ug_run(u0: np.ndarray, EU: np.ndarray, Wz: np.ndarray) -> np.ndarray:
    """u_{i+1} = e^{Uh} u_i + Wz[:, i] for every column of Wz: (μ, k) states u_1..u_k."""
    out = np.empty(Wz.shape)
    u = u0
    for i in range(Wz.shape[1]):
        u = EU @ u + Wz[:, i]
        out[:, i] = u
    return out


#: Memory for the powers e^{A_z h 2^j} of one step h that :func:`_advance` keeps.
STACK_BYTES = 64 * 2**20
#: Widest block of output columns advanced by one matrix product.
WIDTH = 32


def _step(blk: _Block, U: np.ndarray, h: float, mu: int, ny: int):
    """(X(h), e^{U h}) of one step h from expm of the whole augmented loop (the fallback when
    U and A_z share an eigenvalue: :meth:`_Block.ug` is None), cached on ``blk`` by (h, U)."""
    key = (round(h, 12), U.tobytes())
    if any(k[1] != key[1] for k in blk.steps):  # a new U (a rule that redesigns R): drop the old
        blk.steps.clear()
    hit = blk.steps.get(key)
    if hit is None:
        half = blk.steps.get((round(h / 2, 12), key[1]))
        if half is not None:  # geometric grids: one squaring
            F = half[2] @ half[2]
        else:
            full = np.zeros((ny + 1 + mu,) * 2)
            full[:ny + 1, :ny + 1] = blk.A_z
            full[ny + 1:, :ny + 1] = blk.C_z
            full[ny + 1:, ny + 1:] = U
            F = sla.expm(full * h)
        hit = blk.steps[key] = (F[ny + 1:, :ny + 1], F[ny + 1:, ny + 1:], F)
    return hit[:2]


def _advance(apply, h: float, z: np.ndarray, run: int, cap: int = WIDTH) -> np.ndarray:
    """(N, run + 1): z, e^{A h} z, …, e^{A h run} z by doubling, columns
    [w, 2w) = e^{A h w} · columns [0, w) for w = 1, 2, 4, … up to ``cap``, then blocks of
    ``cap`` columns by e^{A h cap}: one matrix–matrix product per block (BLAS 3) instead
    of one matrix–vector product per step.  ``apply(t, Z)`` gives e^{A t} Z (cached
    squarings: :meth:`_Block.apply`)."""
    Z = np.empty((len(z), run + 1))
    Z[:, 0] = z
    done, w = 0, 1
    while done < run:
        nb = min(w, run - done)
        Z[:, done + 1:done + 1 + nb] = apply(h * w, Z[:, done + 1 - w:done + 1 - w + nb])
        done += nb
        if w < cap and done + 1 >= 2 * w:
            w *= 2
    return Z


def _width(N: int) -> int:
    """The widest block of :func:`_advance` whose powers fit in STACK_BYTES."""
    cap = 1
    while cap < WIDTH and (int(np.log2(cap)) + 2) * 8 * N * N <= STACK_BYTES:
        cap *= 2
    return cap


class _Expm:
    """(t, Z) ↦ e^{U t} Z for a small matrix U; e^{U t} cached, by one squaring when
    e^{U t/2} is cached."""

    def __init__(self, U: np.ndarray):
        self.U, self.cache = U, {}

    def __call__(self, t: float, Z: np.ndarray) -> np.ndarray:
        key = round(t, 12)
        if key not in self.cache:
            half = self.cache.get(round(t / 2, 12))
            self.cache[key] = half @ half if half is not None else sla.expm(self.U * t)
        return self.cache[key] @ Z


def simulate_piecewise(problem: Problem, plan, *, times=(), dt: float | None = None,
                       cost: bool = False) -> Trajectory:
    """Run ``plan``'s closed loop over the horizon exactly (module docstring), reusing the
    matrix functions across segments.

    Parameters and result as :func:`edopt.run.continuous.simulate` (``method`` is
    ``"piecewise"``).  With ``cost``, ``execution["cost_integral_usd"]`` holds each segment's
    exact ∫ C(t) dt / 3600 [$] of the dispatch's cost rate
    C = Σ_i (α_i P_i² + β_i P_i) + ρᵀ P_UG [$/h] (eq. (cost) of the day study), from the
    Gramian G(h) of each step and ∫ P_UG = U⁻¹(Δu − C_z φ(h) z) (module docstring).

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
    for sp_ in plan.segments:
        seg = sp_.segment
        x = inject_loads(p, x, seg, sp_.handover)  # load step; join: hand-over
        w = sp_.omega.weights
        key = (w.data.tobytes(), w.indices.tobytes(), w.indptr.tobytes(), sp_.omega.rho, seg.target_prices.tobytes(),
               id(p.adjacency(seg)[0]), seg.W.tobytes(),
               None if seg.active is None else np.asarray(seg.active, bool).tobytes())
        blk = blocks.get(key)
        A_seg, G_seg = p.adjacency(seg)
        if blk is None:
            M, g = closed_loop(p, seg, sp_.omega, sp_.R)
            Mp, gp = in_power_coordinates(M, g, scale, shift)
            Mp = Mp.toarray()
            A_z = np.zeros((ny + 1, ny + 1))
            A_z[:ny, :ny] = Mp[:ny, :ny]
            # the constant state is σ, not 1: g/σ keeps ‖A_z‖ at the loop's own scale (the
            # squarings of expm and of the Gramians grow with log ‖A_z h‖)
            sigma = max(float(np.abs(gp[:ny]).sum()) / max(float(np.linalg.norm(Mp[:ny, :ny], 1)), 1e-300), 1.0)
            A_z[:ny, ny] = gp[:ny] / sigma
            blk = blocks[key] = _Block(A_z, p.n)
            blk.C_z = np.zeros((p.mu, ny + 1))
            blk.C_z[:, :ny] = Mp[ny:, :ny]
            blk.sigma = sigma
            # C = P̂ᵀ diag(α) P̂ + βᵀP̂ (+ ρᵀ P_UG) on (P̂, σ), P̂ = y[:n]
            blk.Qz = np.zeros((p.n + 1, p.n + 1))
            blk.Qz[:p.n, :p.n] = np.diag(p.alpha)
            blk.Qz[:p.n, p.n] = blk.Qz[p.n, :p.n] = p.beta / (2 * sigma)
        U = _ug_dense(p, G_seg, sp_.R)
        grid = _grid(seg.t_start, seg.t_end, dt, times)
        steps = np.diff(grid)
        Zg = np.empty((ny + 1, len(grid)))  # z on the grid
        Zg[:, 0] = np.append(scale[:ny] * (x[:ny] - shift[:ny]), blk.sigma)
        # runs of equal steps (c, k, h), each advanced by blocks of columns (_advance)
        cuts = np.flatnonzero(np.abs(np.diff(steps)) > 1e-12 * np.maximum(steps[1:], 1.0)) + 1
        bounds = np.concatenate([[0], cuts, [len(steps)]]).astype(int)
        seg_runs = [(int(c), int(k), float(steps[c])) for c, k in zip(bounds[:-1], bounds[1:])]
        width = _width(ny + 1)
        for c, k, h in seg_runs:
            Zg[:, c:k + 1] = _advance(blk.apply, h, Zg[:, c], k - c, width)
        out = np.empty((ny + p.mu, len(grid)))
        out[:ny] = Zg[:ny]
        Y = blk.ug(U)
        if Y is not None:  # u = Y z + w, ẇ = U w (module docstring)
            Wg = np.empty((p.mu, len(grid)))
            Wg[:, 0] = x[ny:] - Y @ Zg[:, 0]
            eu = _Expm(U)
            for c, k, h in seg_runs:
                Wg[:, c:k + 1] = _advance(eu, h, Wg[:, c], k - c)
            out[ny:] = Y @ Zg + Wg
        else:
            out[ny:, 0] = x[ny:]
            for c, k, h in seg_runs:
                X, EU = _step(blk, U, h, p.mu, ny)
                out[ny:, c + 1:k + 1] = _ug_run(out[ny:, c], EU, X @ Zg[:, c:k])
        acc = 0.0
        if cost:  # exact ∫ C dt (module docstring)
            r = np.linalg.solve(U.T, seg.prices)  # ρᵀU⁻¹
            for c, k, h in seg_runs:
                G, Cp = blk.gram(h, blk.Qz, blk.C_z, lam_idx)
                Zl = Zg[lam_idx, c:k]
                acc += float(np.sum(Zl * (G @ Zl)) + r @ (out[ny:, k] - out[ny:, c]
                                                           - Cp @ Zg[:, c:k].sum(axis=1)))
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
