"""One Krylov (Arnoldi) propagation of a linear time-invariant loop ẋ = Mx + g.

The ``krylov`` route of :mod:`edopt.run.linear` and the clipped loop's switch-free tail
(:mod:`edopt.run.clipped`) both go through :func:`krylov_affine`: one Arnoldi basis of M
from the motion r0 = Mx0 + g (Saad 1992), x(t) = x0 + t φ₁(tM) r0, with

- Arnoldi by classical Gram–Schmidt (two matrix–vector products with the basis, BLAS-2
  streams over it, no per-vector loop) with the DGKS reorthogonalisation test: a second
  pass only when the first removed more than 1 − 1/√2 of the vector's norm (Daniel,
  Gragg, Kaufman & Stewart 1976, as ARPACK does), which keeps the basis orthogonal to
  rounding at half the memory traffic of always two passes;
- the estimate checked at every dimension of :data:`KRYLOV_DIMS` (steps of 8, then of
  16 to 64), so the basis stops within a few vectors of the dimension it needs (the cost
  of Arnoldi grows as its square, the output projection as the dimension);
- the breakdown rule: h_{j+1,j} <= :data:`BREAKDOWN_TOL`·‖M‖∞ is an invariant subspace.
  It is judged against ‖M‖ (h_{j+1,j} = ‖M v_j − …‖ for a unit v_j), never against the
  state's size: from a large, nearly stationary state that declared an invariant subspace
  after one step and froze the slow modes (5 kW off in P_UG at 1e5-kW loads);
- the a posteriori estimate β h_{k+1,k} max_{s<=t} |e_kᵀ u(s)| (the residual of the
  Krylov ODE u' = Hu + e₁) <= :data:`KRYLOV_TOL`·max(1, ‖x0‖∞) at every output time.  The
  estimate always decides, after a breakdown too (its h_{j+1,j} is tiny then).

Starting from r0 and not from an augmented [x0; 1] resolves the increments relative to the
motion, so a nearly stationary state is propagated as accurately as a moving one.
Imports nothing of edopt.
"""
from __future__ import annotations

import math

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.linalg.blas import dgemm

from ..util.matvec import add_matvec, compact, subtract_combination

__all__ = ["BREAKDOWN_TOL", "KRYLOV_DIMS", "KRYLOV_TOL", "REORTH_ETA", "krylov_affine", "krylov_windows"]

#: Krylov dimensions at which the a posteriori estimate is checked, the last one before
#: giving up (the caller falls back or subdivides).  A check costs one small dense expm of
#: the Hessenberg matrix per distinct output step, far less than the Arnoldi steps between.
KRYLOV_DIMS = (16, 24, 32, 40, 48, 56, 64, 72, 80, 96, 112, 128, 160, 192, 256, 320)
#: DGKS test: reorthogonalise when the first Gram–Schmidt pass leaves less than this
#: fraction of the vector's norm.
REORTH_ETA = 1 / math.sqrt(2)
#: The estimate must be this far below the tolerance (it is an estimate, not a bound;
#: checked at close dimensions it would otherwise stop right at the tolerance).
ESTIMATE_MARGIN = 10.0
#: Fewest output rows projected per GEMM when progress is reported.
PROJ_ROWS = 32
#: Relative accuracy asked of the Krylov approximation (a posteriori estimate).
KRYLOV_TOL = 1e-11
#: h_{j+1,j} below this times ‖M‖∞: the basis spans an invariant subspace (breakdown).
BREAKDOWN_TOL = 1e-14


def _arnoldi_step(M, V: np.ndarray, H: np.ndarray, j: int) -> None:
    """Column j of H and row j + 1 of V (unnormalised if h_{j+1,j} = 0): M V[j], formed
    in V[j + 1], orthogonalised against V[:j+1] by classical Gram–Schmidt, a second pass
    when the DGKS test (:data:`REORTH_ETA`) asks for it.  Each pass is two gemv over the
    basis and nothing else: w −= hV accumulates in place, and the norm before a pass is
    not taken, since ‖w‖² = ‖h‖² + ‖w − hV‖² (w's part in the basis is hV)."""
    w = V[j + 1]
    if sp.issparse(M):
        w.fill(0.0)
        add_matvec(M, V[j], w)
    else:
        np.matmul(M, V[j], out=w)
    Vj = V[:j + 1]
    for _ in range(2):
        h = Vj @ w
        subtract_combination(Vj, h, w)
        H[:j + 1, j] += h
        after = float(np.linalg.norm(w))
        if after > REORTH_ETA * math.hypot(after, float(np.linalg.norm(h))):
            break
    H[j + 1, j] = after
    if after > 0:
        w /= after


def _project(U: np.ndarray, Vj: np.ndarray, x0: np.ndarray, out: np.ndarray) -> None:
    """out = x0 + U Vj (rows) as one BLAS-3 GEMM accumulating into out (C = UV + C):
    no temporary of out's size, one pass over it."""
    out[:] = x0
    r = dgemm(1.0, Vj.T, U.T, 1.0, out.T, overwrite_c=True)
    if not np.shares_memory(r, out):  # out not contiguous: BLAS worked on a copy
        out[:] = r.T


def _phi_path(H: np.ndarray, j: int, ts: np.ndarray) -> np.ndarray:
    """u(t) = t φ₁(t H_j) e₁ at every t in ts (rows), the affine Krylov ODE u' = Hu + e₁
    marched through ts by small dense ``expm`` of [[H_j, e₁], [0, 0]], one per step."""
    Ha = np.zeros((j + 1, j + 1))
    Ha[:j, :j] = H[:j, :j]
    Ha[0, j] = 1.0
    U = np.empty((len(ts), j))
    t_prev, z = 0.0, np.eye(j + 1)[j]
    steps: dict[float, np.ndarray] = {}
    for c, t in enumerate(ts):
        if t > t_prev:
            key = round(float(t - t_prev), 12)
            if key not in steps:
                steps[key] = sla.expm(Ha * key)
            z = steps[key] @ z
        U[c] = z[:j]
        t_prev = t
    return U


def krylov_affine(M, g: np.ndarray, x0: np.ndarray, ts: np.ndarray, out: np.ndarray,
                  dims=KRYLOV_DIMS, progress=None) -> int | None:
    """Rows of ``out`` = x(ts) for ẋ = Mx + g, x(0) = x0, as x0 + t φ₁(tM) r0, r0 = Mx0 + g.

    Parameters
    ----------
    M : sparse or ndarray (N, N)
    g, x0 : ndarray (N,)
    ts : ndarray
        Sorted times >= 0 relative to x0 [s].
    out : ndarray (len(ts), N)
        Written in place (rows: contiguous writes).
    dims : tuple of int
        Krylov dimensions tried in turn (default :data:`KRYLOV_DIMS`).
    progress : callable, optional
        ``progress(fraction)`` while the rows are written (every 1 %, or every
        :data:`PROJ_ROWS` rows when that is more).

    Returns
    -------
    int or None
        The dimension used, or None if ``dims`` is exhausted (or the motion is not finite)
        without meeting the estimate.
    """
    N = len(x0)
    r0 = M @ x0 + g
    beta = float(np.linalg.norm(r0))
    if not np.isfinite(beta):
        return None
    if beta == 0:
        out[:] = x0
        return 1
    if sp.issparse(M):  # float64 CSR with one index type: its products into the basis
        M = compact(sp.csr_array(M, dtype=float))
    anorm = float(abs(sp.csr_array(M)).sum(axis=1).max(initial=0.0))
    kmax = dims[-1]
    V = np.empty((kmax + 1, N))
    H = np.zeros((kmax + 1, kmax))
    V[0] = r0 / beta
    j = 0
    # the estimate is the Krylov ODE's residual, not a bound on the error: accept it
    # ESTIMATE_MARGIN below the tolerance (the error it misses is then well within)
    tol = KRYLOV_TOL * max(1.0, float(np.max(np.abs(x0)))) / ESTIMATE_MARGIN
    for k in dims:
        breakdown = False
        while j < k:
            _arnoldi_step(M, V, H, j)
            j += 1
            if H[j, j - 1] <= BREAKDOWN_TOL * anorm:  # (numerically) invariant subspace
                breakdown = True
                break
        U = _phi_path(H, j, ts)
        est = beta * H[j, j - 1] * np.maximum.accumulate(np.abs(U[:, -1]))
        if np.all(est <= tol):
            U *= beta
            # one GEMM for all rows (each row chunk re-reads the whole basis, so small
            # chunks make the projection memory bound); with progress, >= PROJ_ROWS rows
            step = len(ts) if progress is None else max(PROJ_ROWS, math.ceil(len(ts) / 100))
            for c0 in range(0, len(ts), step):
                c1 = min(c0 + step, len(ts))
                _project(U[c0:c1], V[:j], x0, out[c0:c1])
                if progress is not None:
                    progress(c1 / len(ts))
            return j
        if breakdown:
            return None  # the basis cannot be extended and the estimate fails
    return None


def krylov_windows(M, g: np.ndarray, x: np.ndarray, ts: np.ndarray, out: np.ndarray,
                   progress, window: float = math.inf) -> bool:
    """Rows of ``out`` = x(ts) of ẋ = Mx + g from x, by :func:`krylov_affine` in time windows.

    The first window is ``window`` [s] long (default: all of ``ts``); a window whose basis
    does not converge within :data:`KRYLOV_DIMS` is halved, each window starting from the
    last state of the previous one.  ``progress(fraction)`` as the rows are written.
    False if a single output step does not converge.
    """
    M = sp.csr_array(M)
    W = window
    c0, base, z = 0, 0.0, np.asarray(x, float)
    while c0 < len(ts):
        c1 = c0 + 1
        while c1 < len(ts) and ts[c1] - base <= W:
            c1 += 1
        used = krylov_affine(M, g, z, ts[c0:c1] - base, out[c0:c1], KRYLOV_DIMS,
                             lambda f: progress((c0 + f * (c1 - c0)) / len(ts)))
        if used is None:
            if c1 - c0 == 1:
                return False
            W = min(W, float(ts[c1 - 1] - base)) / 2  # an infinite window halves too
            continue
        z = out[c1 - 1]
        base = float(ts[c1 - 1])
        c0 = c1
        progress(c0 / len(ts))
    return True
