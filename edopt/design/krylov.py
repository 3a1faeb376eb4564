"""Perron roots by a thick-restarted Arnoldi iteration (Krylov–Schur), certified by the
Collatz–Wielandt bracket: the hot path of ``fastest`` (issue 30).

At the optimum of :func:`~edopt.design.fastest.fastest` the matrix T(Ω) has a handful of
eigenvalues on an arc just inside ρ(T) (|λ₂|/ρ ≈ 0.98 on the benchmark graphs) and a bulk
well inside, so the power iteration needs hundreds of steps per Perron vector.  A Krylov
method builds the best polynomial in T it can from the same mat-vecs; with a thick
restart (Stewart, *A Krylov–Schur algorithm for large eigenproblems*, SIAM J. Matrix
Anal. Appl. 23, 2001) the Ritz vectors of the outliers are kept between restarts, the
outliers are deflated, and the iteration contracts at the bulk's rate instead.

Accuracy and the certificate.  The iteration runs in the basis D⁻¹ N D, D = diag(x0) of
the warm start (the previous design's Perron vector), where the Perron vector is ≈ 1 in
every entry: the orthonormal basis's absolute rounding is then a relative one in each
entry, as the Collatz–Wielandt bracket needs.  Each restart forms the Ritz vector x of
the rightmost Ritz value and checks

    min_i (N x)_i / x_i  <=  ρ(N)  <=  max_i (N x)_i / x_i

with a true product N x (not the Arnoldi relation), so the answer is certified whatever
the Krylov space's rounding.  When the bracket does not close within the restarts
allowed, :func:`perron_krylov` hands its best positive vector to
:func:`~edopt.design.spectra.perron_root` (power iteration and its fallbacks), so it
always answers as that does.
"""
from __future__ import annotations


import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from ..util.matvec import add_matvec, subtract_combination
from .spectra import PerronRoot, perron_root

__all__ = ["perron_krylov", "KRYLOV_DIM", "KRYLOV_KEEP", "KRYLOV_RESTARTS"]

#: Krylov space dimension at each restart (orthogonalisation costs ~2·m·dim² flops a cycle).
KRYLOV_DIM = 20
#: Schur vectors kept at a restart (the rightmost Ritz values: ρ and the outliers near it).
KRYLOV_KEEP = 8
#: Relative bracket width at which a vector spanning decades becomes the new basis.
REBALANCE_WIDTH = 1e-6
#: A Ritz vector with a sign change whose Ritz residual is below RITZ_RESIDUAL·θ moves the
#: basis to it, with its entries floored at ENTRY_FLOOR (the next decades are then resolved).
RITZ_RESIDUAL = 1e-10
ENTRY_FLOOR = 1e-13
#: A cycle that does not shrink the best bracket below STALL × itself has stalled ...
STALL = 0.5
#: ... and at a relative width below POLISH_WIDTH, POLISH_STEPS power steps finish.
POLISH_WIDTH = 1e-10
POLISH_STEPS = 100
#: Restarts before handing over to :func:`~edopt.design.spectra.perron_root`.
KRYLOV_RESTARTS = 60


def _matvec_into(N: sp.csr_array, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """y = N x written into y (N CSR of float64 with one index type, x and y contiguous)."""
    y.fill(0.0)
    add_matvec(N, x, y)
    return y


def _ritz_perron(H: np.ndarray):
    """The rightmost real Ritz value of H and its (real) eigenvector."""
    lam, Y = np.linalg.eig(H)
    real = np.abs(lam.imag) <= 1e-10 * np.maximum(np.abs(lam), 1e-300)
    cand = np.flatnonzero(real) if real.any() else np.arange(len(lam))
    k = cand[int(np.argmax(lam.real[cand]))]
    return float(lam[k].real), Y[:, k].real


def _polish(M, best, tol, steps):
    """Power steps on M from best's vector, bracket checked at each: (best, mat-vecs)."""
    x = best[2]
    y = M @ x
    for n in range(1, steps + 1):
        top = float(y.max())
        x = y / top
        y = M @ x
        with np.errstate(divide="ignore", invalid="ignore"):
            r = y / x
        lo_, hi_ = float(r.min()), float(r.max())
        if x.min() > 0 and hi_ - lo_ < best[1] - best[0]:
            best = (lo_, hi_, x)
        if best[1] - best[0] <= tol * max(abs(best[1]), 1e-300):
            break
    return best, n + 1


def perron_krylov(N, *, tol: float = 1e-13, x0=None, dim: int = KRYLOV_DIM,
                  keep: int = KRYLOV_KEEP, restarts: int = KRYLOV_RESTARTS,
                  shift: float | None = None) -> PerronRoot:
    """ρ(N), its Perron vector and a Collatz–Wielandt bracket, by Krylov–Schur.

    Parameters
    ----------
    N : (m, m) sparse or dense, nonnegative, irreducible
    tol : float
        Relative width of the bracket to reach.
    x0 : (m,) positive, optional
        Warm start; also the diagonal scaling the iteration runs in.
    dim, keep, restarts : int
        Krylov dimension, Schur vectors kept at a restart, restarts at most.
    shift : float or None
        Passed to :func:`~edopt.design.spectra.perron_root` if it takes over.

    Returns
    -------
    PerronRoot
        ``route = "krylov"`` when the bracket closed here; otherwise the answer of
        :func:`~edopt.design.spectra.perron_root` warm-started at the best vector found
        (its ``matvecs`` include this route's).
    """
    N = sp.csr_array(N, dtype=float)
    N.sum_duplicates()
    m = N.shape[0]
    dim = min(dim, m - 1)
    if dim < 4 or N.nnz == 0:
        return perron_root(N, tol=tol, x0=x0, shift=shift)
    lx = np.zeros(m)
    if x0 is not None:
        x0 = np.abs(np.asarray(x0, float))
        if x0.shape == (m,) and np.all(x0 > 0) and np.all(np.isfinite(x0)):
            lx = np.log(x0 / x0.max())
    rows = np.repeat(np.arange(m), np.diff(N.indptr))
    # D⁻¹ N D (entries N_ij x_j / x_i): the Perron vector is ≈ 1 here
    e = np.clip(lx[N.indices] - lx[rows], -745.0, 700.0)
    M = sp.csr_array((N.data * np.exp(e), N.indices, N.indptr), shape=N.shape)
    keep = max(1, min(keep, dim - 2))
    V = np.empty((dim + 1, m))
    H = np.zeros((dim + 1, dim))
    V[0] = 1.0 / np.sqrt(m)
    j0 = 0
    matvecs = 0
    best = (-np.inf, np.inf, np.ones(m))  # (lower, upper, x) of the narrowest bracket
    for cycle in range(1, restarts + 1):
        for j in range(j0, dim):
            w = _matvec_into(M, V[j], V[j + 1])  # formed in place as the next basis vector
            matvecs += 1
            Vj = V[: j + 1]
            h = Vj @ w
            subtract_combination(Vj, h, w)
            beta = float(np.linalg.norm(w))
            # classical Gram–Schmidt, again when it cancelled (DGKS): ‖w‖² = ‖h‖² + β²
            # before the projection, so β < ‖w‖/√2 is β < ‖h‖ (no pass for ‖w‖)
            if beta < float(np.linalg.norm(h)):
                h2 = Vj @ w
                subtract_combination(Vj, h2, w)
                h += h2
                beta = float(np.linalg.norm(w))
            H[: j + 1, j] = h
            H[j + 1, j] = beta
            if beta <= 1e-14 * float(np.abs(H[: j + 1, j]).max(initial=1.0)):
                w[:] = np.random.default_rng(j).random(m)  # invariant subspace: go on
                w -= (Vj @ w) @ Vj
                w -= (Vj @ w) @ Vj
                H[j + 1, j] = 0.0
                beta = float(np.linalg.norm(w))
            np.divide(w, beta, out=w)
        theta, y = _ritz_perron(H[:dim, :dim])
        x = y @ V[:dim]
        x = x if x.sum() > 0 else -x
        top = float(x.max())
        move = None  # a vector whose basis the iteration moves to (then restarts at 1)
        if top > 0 and x.min() > 0:
            x = x / top
            r = (M @ x) / x
            matvecs += 1
            lo_, hi_ = float(r.min()), float(r.max())
            stalled = hi_ - lo_ > STALL * (best[1] - best[0])
            if hi_ - lo_ < best[1] - best[0]:
                best = (lo_, hi_, x)
            if hi_ - lo_ <= tol * max(abs(hi_), 1e-300):
                break
            if stalled and best[1] - best[0] <= POLISH_WIDTH * hi_:
                # at the Krylov basis's rounding floor: a few power steps (each N x is
                # formed afresh, so their rounding is relative in every entry) finish
                best, n = _polish(M, best, tol, POLISH_STEPS)
                matvecs += n
                break
            if hi_ - lo_ <= REBALANCE_WIDTH * hi_ and x.min() < 0.5:
                move = x
        elif top > 0 and abs(H[dim, :dim] @ y) <= RITZ_RESIDUAL * abs(theta):
            # converged in 2-norm, but the smallest entries are rounding (a vector over
            # more decades than floating point resolves at once): resolve the next decades
            move = np.maximum(np.abs(x) / np.abs(x).max(), ENTRY_FLOOR)
        if move is not None:
            # x is right to a few digits but spans decades: move to the basis where it
            # is 1, so that the Krylov basis's rounding is relative in every entry
            # (else the bracket stalls near 1e-16 / min x), and restart there at 1
            old_lx, lx = lx, lx + np.log(move)
            lx -= lx.max()
            if np.isfinite(best[1] - best[0]):  # the same vector in the new basis
                with np.errstate(over="ignore", under="ignore"):
                    bx = best[2] * np.exp(np.clip(old_lx - lx, -745.0, 700.0))
                best = (best[0], best[1], bx / bx.max()) if np.all(bx > 0) and \
                    np.all(np.isfinite(bx)) else (-np.inf, np.inf, np.ones(m))
            e = np.clip(lx[N.indices] - lx[rows], -745.0, 700.0)
            M = sp.csr_array((N.data * np.exp(e), N.indices, N.indptr), shape=N.shape)
            V[0] = 1.0 / np.sqrt(m)
            H[:] = 0.0
            j0 = 0
            continue
        # thick restart: keep the Schur vectors of the `keep` rightmost Ritz values
        re_ = np.sort(np.linalg.eigvals(H[:dim, :dim]).real)[::-1]
        n = keep
        while n < dim - 1 and re_[n - 1] - re_[n] <= 1e-12 * abs(re_[0]):
            n += 1  # a conjugate pair (or a cluster) is kept whole
        cut = 0.5 * (re_[n - 1] + re_[n])
        try:
            S, Q, sdim = sla.schur(H[:dim, :dim], output="real",
                                   sort=lambda re, im: re > cut)
        except np.linalg.LinAlgError:
            sdim = 0
        if not 1 <= sdim < dim:  # rounding at the cut: an explicit restart at the Ritz vector
            z = y @ V[:dim]
            V[0] = z / np.linalg.norm(z)
            H[:] = 0.0
            j0 = 0
            continue
        b = H[dim, :dim] @ Q[:, :sdim]
        V[:sdim] = Q[:, :sdim].T @ V[:dim]
        V[sdim] = V[dim]
        H[:] = 0.0
        H[:sdim, :sdim] = S[:sdim, :sdim]
        H[sdim, :sdim] = b
        j0 = sdim
    lo_, hi_, x = best
    if np.isfinite(hi_ - lo_) and hi_ - lo_ <= tol * max(abs(hi_), 1e-300):
        with np.errstate(divide="ignore"):
            lxo = lx + np.log(x)
        lxo -= lxo.max()
        with np.errstate(under="ignore"):
            xo = np.exp(lxo)
        return PerronRoot(0.5 * (lo_ + hi_), xo, lo_, hi_, "krylov", cycle, True, lxo, matvecs)
    start = np.exp(lx + np.log(x)) if np.isfinite(hi_ - lo_) else x0
    r = perron_root(N, tol=tol, x0=start, shift=shift)
    return PerronRoot(r.rho, r.x, r.lower, r.upper, r.route, r.iterations, r.converged,
                      r.log_x, r.matvecs + matvecs)
