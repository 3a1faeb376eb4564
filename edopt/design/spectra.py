"""Perron roots and spectral abscissae that always answer, with a certified bracket.

Every route ends with a Collatz–Wielandt bracket: for a nonnegative matrix N and any
positive vector x,

    min_i (N x)_i / x_i  <=  ρ(N)  <=  max_i (N x)_i / x_i

(Collatz 1942, Wielandt 1950; Horn & Johnson, *Matrix Analysis*, 2nd ed., Cor. 8.1.29),
so a returned root comes with its own proof of accuracy, whichever route produced the
vector.  The routes, tried in order (:func:`perron_root`):

1. ``dense``: LAPACK eig for m <= :data:`DENSE_RHO_MAX`;
2. ``power``: power iteration on the primitive N + sI (s = 1), stopped by the bracket.
   Fast on well-connected graphs (random digraphs converge in tens of iterations), slow
   when the spectrum crowds the Perron root: on a long near-periodic cycle the ratio
   |λ₂ + 1| / (ρ + 1) is 1 − O(1/m²), i.e. ~10⁸ iterations at m = 5000;
3. ``shift-invert``: inverse iteration on (σI − N)⁻¹ with σ above the bracket's upper end.
   For σ > ρ(N) that inverse is a nonnegative matrix (an M-matrix inverse) whose Perron
   root 1/(σ − ρ) strictly dominates, so the iterate stays positive and converges at the
   ratio (σ − ρ)/|σ − λ₂|, whatever the cycle structure; σ tracks the bracket down;
4. ``dense`` again for m <= :data:`DENSE_FALLBACK_MAX` when a sparse LU is impossible,
   then ARPACK, and finally the best bracket reached so far (``converged = False``).

No route raises on a nonnegative input: the caller gets an answer and its bracket.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

__all__ = ["PerronRoot", "perron_root", "spectral_radius", "metzler_abscissa",
           "DENSE_RHO_MAX", "DENSE_FALLBACK_MAX"]

#: Largest m for which ρ comes from a dense eigen-decomposition first.
DENSE_RHO_MAX = 200
#: Largest m for the dense fallback when the sparse routes cannot answer.
DENSE_FALLBACK_MAX = 2000
#: Power iterations tried before the iteration's own contraction estimate decides whether
#: to go on or to switch to shift-invert.
POWER_PROBE = 300
#: Largest LU size (entries) the shift-invert route may allocate (~0.5 GB).
ENVELOPE_MAX = 60_000_000


@dataclass(frozen=True, eq=False)
class PerronRoot:
    """ρ(N) of a nonnegative N, its Perron vector and the Collatz–Wielandt bracket.

    ``lower <= rho <= upper`` is certified by the positive vector ``x`` (normalised to
    max 1) whenever ``x > 0``; ``route`` names the method that produced ``x``;
    ``converged`` says the relative width met the requested tolerance.
    """

    rho: float
    x: np.ndarray
    lower: float
    upper: float
    route: str
    iterations: int
    converged: bool

    @property
    def width(self) -> float:
        """Relative width (upper − lower)/upper of the bracket."""
        return float((self.upper - self.lower) / max(abs(self.upper), 1e-300))


def _bracket(N, x: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Collatz–Wielandt bounds of N at x (x normalised to max 1); (−inf, inf) if x ≯ 0."""
    x = np.abs(np.asarray(x, float).real)
    top = float(np.max(x, initial=0.0))
    if not np.isfinite(top) or top == 0.0:
        return -np.inf, np.inf, np.ones(len(x))
    x = x / top
    if np.any(x <= 0):
        return -np.inf, np.inf, x
    r = (N @ x) / x
    return float(r.min()), float(r.max()), x


def _power(N, x, tol, max_iter, shift: float = 1.0, probe: bool = True):
    """Power iteration on N + shift·I from x; stops early when it would take too long.

    Returns (lower, upper, x, iterations, converged, left).  With ``probe``, after
    :data:`POWER_PROBE` steps the bracket's observed contraction per step predicts the
    steps ``left``; if that exceeds 10·POWER_PROBE the caller may choose a faster route.
    """
    lo_, hi_, x = _bracket(N, x)
    widths = []
    for it in range(1, max_iter + 1):
        y = N @ x
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = y / x
        lo_, hi_ = float(ratio.min()), float(ratio.max())
        if hi_ - lo_ <= tol * max(abs(hi_), 1e-300):
            return lo_, hi_, x, it, True, 0.0
        widths.append(hi_ - lo_)
        x = y + shift * x
        x = x / x.max()
        if probe and (it == POWER_PROBE or (it > POWER_PROBE and it % 1000 == 0)):
            w_then, w_now = widths[-POWER_PROBE // 2], widths[-1]
            q = (w_now / w_then) ** (1.0 / (POWER_PROBE // 2 - 1)) if w_then > 0 else 0.0
            need = tol * max(abs(hi_), 1e-300) / max(w_now, 1e-300)
            left = math.log(need) / math.log(q) if 0 < q < 1 else math.inf
            if left > 10 * POWER_PROBE:
                return lo_, hi_, x, it, False, left
    return lo_, hi_, x, max_iter, False, math.inf


def _arpack(N, x, tol):
    """ARPACK's rightmost eigenvector (Arnoldi, warm-started at x), phase-normalised."""
    from scipy.sparse.linalg import eigs

    m = N.shape[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, V = eigs(N, k=1, which="LR", tol=tol, v0=x, ncv=min(m - 1, 40), maxiter=max(10 * m, 1000))
    y = V[:, 0]
    y = y / y[np.argmax(np.abs(y))]  # a complex phase would make the real part meaningless
    return y.real


def _envelope_lu(Mc, sigma):
    """LU of σI − N in reverse Cuthill–McKee order, without pivoting.

    σI − N is a nonsingular M-matrix for σ > ρ(N), so Gaussian elimination needs no
    pivoting (every Schur complement stays an M-matrix), and without pivoting the fill
    stays inside the envelope of the ordering: memory is known before factoring.
    """
    from scipy.sparse.linalg import splu

    N, _ = Mc
    m = N.shape[0]
    return splu((sigma * sp.eye_array(m, format="csc") - N).tocsc(), permc_spec="NATURAL",
                diag_pivot_thresh=0.0, options={"SymmetricMode": False})


def _rcm(N):
    """N permuted by reverse Cuthill–McKee, the permutation, and its envelope size."""
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    pattern = sp.csr_array((N != 0).astype(np.int8))
    sym = (pattern + pattern.T).tocsr()
    perm = reverse_cuthill_mckee(sym, symmetric_mode=True)
    P = sym[perm][:, perm].tocsr()
    rows = np.repeat(np.arange(P.shape[0]), np.diff(P.indptr))
    first = np.full(P.shape[0], np.iinfo(np.int64).max)
    np.minimum.at(first, rows, P.indices)
    first = np.minimum(first, np.arange(P.shape[0]))
    envelope = int(np.sum(np.arange(P.shape[0]) - first))
    return sp.csc_array(N[perm][:, perm]), perm, envelope


def _shift_invert(N, x, lower, upper, tol, max_iter: int = 60, rcm=None):
    """Inverse iteration x ← (σI − N)⁻¹x with σ > ρ(N) (above the CW upper bound).

    Raises MemoryError when the LU's envelope exceeds :data:`ENVELOPE_MAX` (a graph that
    mixes fast enough for power iteration to be slow is rare; one with a huge envelope
    is left to the next route); :func:`perron_root` catches it.
    """
    Np, perm, envelope = _rcm(N) if rcm is None else rcm
    if 2 * envelope + N.shape[0] > ENVELOPE_MAX:
        raise MemoryError(f"shift-invert LU envelope {envelope} too large")
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    gap = max(upper - lower, 1e-6 * max(abs(upper), 1.0))
    sigma = upper + gap
    lu = _envelope_lu((Np, perm), sigma)
    best = (lower, upper, x)
    for it in range(1, max_iter + 1):
        y = lu.solve(x[perm])[inv]
        lo_, hi_, x = _bracket(N, y)
        if not np.isfinite(hi_):  # lost positivity to rounding: refactor closer above ρ
            x = best[2]
            sigma = best[1] + 0.5 * (sigma - best[1])
            lu = _envelope_lu((Np, perm), sigma)
            continue
        if hi_ - lo_ < best[1] - best[0]:
            best = (lo_, hi_, x)
        if hi_ - lo_ <= tol * max(abs(hi_), 1e-300):
            return lo_, hi_, x, it, True
        # move σ down towards ρ (always strictly above the certified upper bound) when
        # that speeds the contraction by a worthwhile factor
        new = hi_ + max(hi_ - lo_, 1e-14 * max(abs(hi_), 1.0))
        if (sigma - hi_) > 4.0 * (new - hi_):
            sigma = new
            lu = _envelope_lu((Np, perm), sigma)
    return best[0], best[1], best[2], max_iter, False


def _dense(N) -> np.ndarray:
    M = N.toarray() if sp.issparse(N) else np.asarray(N, float)
    w, V = np.linalg.eig(M)
    k = int(np.argmax(w.real))
    return np.abs(V[:, k].real)


def perron_root(N, *, tol: float = 1e-13, max_iter: int = 100_000, x0=None,
                shift: float = 1.0) -> PerronRoot:
    """ρ(N), its Perron vector and a Collatz–Wielandt bracket, for a nonnegative N.

    Parameters
    ----------
    N : (m, m) sparse or dense, nonnegative
        Irreducible for the bracket to close (a reducible N may leave ``x`` with zeros:
        the answer then says ``converged = False``).
    tol : float
        Relative width of the bracket to reach.
    max_iter : int
        Power iterations at most.
    x0 : (m,) positive, optional
        Warm start (e.g. the previous Perron vector of a nearby matrix).
    shift : float
        Power iteration runs on N + shift·I (1 makes any irreducible N primitive; 0 is
        faster when N is known to be primitive and its second eigenvalue is real).

    Returns
    -------
    PerronRoot
        Never raises for a nonnegative square input; see the module docstring for the
        order of the routes.
    """
    N = sp.csr_array(N, dtype=float)
    m = N.shape[0]
    if m == 0:
        return PerronRoot(0.0, np.zeros(0), 0.0, 0.0, "empty", 0, True)
    if N.nnz == 0:
        return PerronRoot(0.0, np.ones(m), 0.0, 0.0, "zero", 0, True)
    cands = []  # (lower, upper, x, route, iterations)

    def done(lo_, hi_, x, route, it, conv):
        rho = 0.5 * (lo_ + hi_) if np.isfinite(hi_) and np.isfinite(lo_) else float(hi_)
        return PerronRoot(float(rho), x / max(float(x.max()), 1e-300), float(lo_), float(hi_),
                          route, int(it), bool(conv))

    def ok(lo_, hi_):
        # 10·tol: a dense eigenvector's bracket is as good as rounding allows
        return bool(np.isfinite(lo_) and np.isfinite(hi_)
                    and hi_ - lo_ <= 10 * tol * max(abs(hi_), 1e-300))

    if m <= DENSE_RHO_MAX:
        lo_, hi_, x = _bracket(N, _dense(N))
        if ok(lo_, hi_):
            # polish with a few power steps: the bracket certifies it either way
            plo, phi, px, it, conv, _ = _power(N, x, tol, 50, probe=False)
            if phi - plo < hi_ - lo_:
                return done(plo, phi, px, "dense", it, True)
            return done(lo_, hi_, x, "dense", 0, True)
        cands.append((lo_, hi_, x, "dense", 0))
    x = np.ones(m) if x0 is None else np.abs(np.asarray(x0, float))
    if not np.all(x > 0):
        x = np.ones(m)
    lo_, hi_, x, it, conv, left = _power(N, x, tol, max_iter, shift)
    if conv:
        return done(lo_, hi_, x, "power", it, True)
    cands.append((lo_, hi_, x, "power", it))
    # power iteration is slow here: shift-invert when its LU is cheaper than the power
    # steps still needed (a long cycle: tiny envelope), else Arnoldi, else keep iterating
    if np.isfinite(hi_) and np.isfinite(lo_):
        try:
            Np, perm, envelope = _rcm(N)
            lu_cost = envelope * (envelope / m + 1.0)  # ~ flops of a banded LU
            if 2 * envelope + m <= ENVELOPE_MAX and lu_cost < left * (N.nnz + m):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    slo, shi, sx, sit, sconv = _shift_invert(N, x, lo_, hi_, tol,
                                                             rcm=(Np, perm, envelope))
                if sconv:
                    return done(slo, shi, sx, "shift-invert", it + sit, True)
                cands.append((slo, shi, sx, "shift-invert", it + sit))
        except (MemoryError, RuntimeError, ValueError, np.linalg.LinAlgError):
            pass
    try:
        ax = _arpack(N, x, tol)
        alo, ahi, ax = _bracket(N, ax)
        if np.isfinite(ahi) and not ok(alo, ahi):  # polish: a few power steps from near x*
            alo, ahi, ax, pit, _, _ = _power(N, ax, tol, 200, shift, probe=False)
        if ok(alo, ahi):
            return done(alo, ahi, ax, "arpack", it, True)
        cands.append((alo, ahi, ax, "arpack", it))
    except Exception:  # ARPACK's no-convergence and friends: go on  # noqa: BLE001
        pass
    best = min((c for c in cands if np.isfinite(c[1] - c[0])), key=lambda c: c[1] - c[0],
               default=None)
    if best is not None and it < max_iter:
        plo, phi, px, pit, pconv, _ = _power(N, best[2], tol, max_iter - it, shift,
                                             probe=False)
        if pconv:
            return done(plo, phi, px, "power", it + pit, True)
        cands.append((plo, phi, px, "power", it + pit))
    if m <= DENSE_FALLBACK_MAX:
        try:
            dlo, dhi, dx = _bracket(N, _dense(N))
            if ok(dlo, dhi):
                return done(dlo, dhi, dx, "dense", 0, True)
            cands.append((dlo, dhi, dx, "dense", 0))
        except (MemoryError, np.linalg.LinAlgError):
            pass
    finite = [c for c in cands if np.isfinite(c[0]) and np.isfinite(c[1])]
    lo_, hi_, x, route, it = min(finite, key=lambda c: c[1] - c[0]) if finite else cands[-1]
    return done(lo_, hi_, x, route, it, ok(lo_, hi_))


def spectral_radius(A, *, tol: float = 1e-13, max_iter: int = 100_000) -> tuple[float, np.ndarray]:
    """ρ(𝒜) and its Perron vector (max 1), for a nonnegative irreducible 𝒜.

    :func:`perron_root` without the bracket; it always answers (dense eig, power
    iteration with the Collatz–Wielandt bracket, shift-invert, dense fallback, ARPACK).
    """
    r = perron_root(A, tol=tol, max_iter=max_iter)
    return r.rho, r.x


def metzler_abscissa(S, *, tol: float = 1e-12, x0=None) -> PerronRoot:
    """Spectral abscissa of a Metzler matrix S (off-diagonal >= 0), as a PerronRoot.

    S + sI is nonnegative for s = −min_i S_ii, and abscissa(S) = ρ(S + sI) − s
    (Perron–Frobenius: the eigenvalue of largest real part of a Metzler matrix is real).
    The returned root, bracket and vector are those of S itself (shifted back).
    """
    S = sp.csr_array(S, dtype=float)
    s = max(float(-S.diagonal().min(initial=0.0)), 0.0) + 1.0
    r = perron_root(S + s * sp.eye_array(S.shape[0], format="csr"), tol=tol, x0=x0)
    return PerronRoot(r.rho - s, r.x, r.lower - s, r.upper - s, r.route, r.iterations,
                      r.converged)
