"""Perron roots and spectral abscissae that always answer, with a certified bracket.

Every route ends with a Collatz–Wielandt bracket: for a nonnegative matrix N and any
positive vector x,

    min_i (N x)_i / x_i  <=  ρ(N)  <=  max_i (N x)_i / x_i

(Collatz 1942, Wielandt 1950; Horn & Johnson, *Matrix Analysis*, 2nd ed., Cor. 8.1.29),
so a returned root comes with its own proof of accuracy, whichever route produced the
vector.

**A balanced basis.**  A Perron vector can span more than the floating-point range (a
clique with a long directed tail: x decays like ρ⁻ᵏ along the tail, 40⁻²⁰⁰ ≈ 1e-320).
Every route therefore works on a diagonal similarity D⁻¹ N D, D = diag(eˡ), with the
log-scale l kept apart (:class:`_Scaled`): D⁻¹ N D is nonnegative with the same spectrum,
and its bracket at x is N's bracket at D x, so nothing is lost.  When an iterate is
rescaled (only as often as the range needs, :func:`_power`) and its smallest entry is
below :data:`RESCALE_MIN`, the iterate is absorbed into l (the iteration goes on,
mathematically unchanged, at x = 1).  The answer carries ``log_x``
(finite everywhere) beside ``x = exp(log_x)``, which may underflow to 0 where the true
vector is below 1e-308.

The routes, tried in order (:func:`perron_root`):

1. ``dense``: LAPACK eig for m <= :data:`DENSE_RHO_MAX`, kept when its bracket closes;
2. ``power``: power iteration on N + sI in preallocated buffers, stopped by the bracket
   (checked every few steps: a check costs a few vector passes, see :func:`_power`).  With ``shift=None`` s = 0
   first (fastest when N is primitive: on a random sparse digraph the spectrum beyond ρ
   fills a disk, for which the plain power iteration is the optimal polynomial method),
   and s = :data:`AUTO_SHIFT`·ρ (N + sI is primitive for any irreducible N and s > 0)
   when the bracket does not contract at s = 0 within :data:`AUTO_PROBE` steps (a
   periodic graph);
3. ``shift-invert``: inverse iteration on (σI − N)⁻¹ with σ above the bracket's upper
   end, when the power iteration predicts too many steps (a long near-periodic cycle);
4. ARPACK for m <= :data:`ARPACK_MAX`, more power steps, ``dense`` on the balanced
   matrix for m <= :data:`DENSE_FALLBACK_MAX`, and finally the best bracket reached
   (``converged = False``).

No route raises on a nonnegative input: the caller gets an answer and its bracket, and
must look at ``converged`` (``docs/explanation/perron.md``).
"""
from __future__ import annotations

import math
import warnings
import dataclasses
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..util.matvec import add_matvec, compact

__all__ = ["PerronRoot", "perron_root", "spectral_radius", "metzler_abscissa",
           "DENSE_RHO_MAX", "DENSE_FALLBACK_MAX", "RHO_TOL"]

#: Largest m for which ρ comes from a dense eigen-decomposition first.
DENSE_RHO_MAX = 200
#: Largest m for the dense fallback when the sparse routes cannot answer.
DENSE_FALLBACK_MAX = 2000
#: Largest m for the ARPACK fallback (above it ARPACK's restarts cost minutes).
ARPACK_MAX = 100_000
#: Power iterations tried before the iteration's own contraction estimate decides whether
#: to go on or to switch to shift-invert.
POWER_PROBE = 300
#: Steps at shift 0 before ``shift=None`` judges the contraction (and may move to s = 1).
AUTO_PROBE = 24
#: Contraction per step at shift 0 above which ``shift=None`` moves to s = 1.
AUTO_SLOW = 0.9
#: The shift ``shift=None`` moves to, relative to the bracket's upper end.
AUTO_SHIFT = 0.5
#: Largest LU size (entries) the shift-invert route may allocate (~0.5 GB).
ENVELOPE_MAX = 60_000_000
#: An iterate whose smallest entry (max 1) falls below this is absorbed into the basis.
RESCALE_MIN = 1e-100
#: Relative bracket width :func:`spectral_radius` asks for by default: ρ(𝒜) is the
#: normalisation of eq. (MC), printed to 10 digits; the design uses the value it is given,
#: so any accuracy is consistent, and 1e-11 saves ~8 power steps over 1e-13.
RHO_TOL = 1e-11
#: perron_root scales a matrix whose largest entry is below this up by a power of two.
TINY_SCALE = 2.0 ** -64


@dataclass(frozen=True, eq=False)
class PerronRoot:
    """ρ(N) of a nonnegative N, its Perron vector and the Collatz–Wielandt bracket.

    ``lower <= rho <= upper`` is certified by the positive vector exp(``log_x``)
    (normalised to max 1); ``x = exp(log_x)`` may hold zeros where that vector is below
    the floating-point range.  ``route`` names the method that produced the vector;
    ``converged`` says the relative width met the requested tolerance; ``matvecs``
    counts products with N (a dense solve counts 0).
    """

    rho: float
    x: np.ndarray
    lower: float
    upper: float
    route: str
    iterations: int
    converged: bool
    log_x: np.ndarray | None = None
    matvecs: int = 0

    @property
    def width(self) -> float:
        """Relative width (upper − lower)/upper of the bracket."""
        return float((self.upper - self.lower) / max(abs(self.upper), 1e-300))

    def to_dict(self) -> dict:
        """The root, its bracket and how it was found (JSON-safe, without the vector)."""
        return {"rho": self.rho, "lower": self.lower, "upper": self.upper,
                "width": self.width, "converged": self.converged, "route": self.route,
                "iterations": self.iterations, "matvecs": self.matvecs}


class _Scaled:
    """N in the basis D⁻¹ N D, D = diag(eˡ) (module docstring): ``M`` and the log-scale l."""

    def __init__(self, N: sp.csr_array):
        self.N = N
        self.l = np.zeros(N.shape[0])
        self.M = N
        self._rows = None
        self.matvecs = 0
        self.flat = True  # l = 0: this basis is N's own

    def product(self, x: np.ndarray, y: np.ndarray, s: float) -> None:
        """y <- (M + sI) x in the buffer y: scipy's C kernel behind ``M @ x``, without
        the new array (a new 8 MB array costs a tenth of a product at 10^6)."""
        self.matvecs += 1
        if s:
            np.multiply(x, s, out=y)
        else:
            y.fill(0.0)
        add_matvec(self.M, x, y)  # y += M x

    def to(self, lx: np.ndarray) -> None:
        """Move to the basis D = diag(exp(lx)) (then the vector exp(lx) is x = 1 here)."""
        lx = lx - lx.max()
        if np.array_equal(lx, self.l):
            return
        if self._rows is None:
            self._rows = np.repeat(np.arange(self.N.shape[0]), np.diff(self.N.indptr))
        self.l = lx
        self.flat = False
        # entry (i, j) of D⁻¹ N D is N_ij x_j / x_i <= (N x)_i / x_i: bounded near x*;
        # the clip only guards a wild start
        e = np.clip(lx[self.N.indices] - lx[self._rows], -745.0, 700.0)
        self.M = sp.csr_array((self.N.data * np.exp(e), self.N.indices, self.N.indptr),
                              shape=self.N.shape)

    def absorb(self, x: np.ndarray) -> np.ndarray:
        """Absorb the positive iterate x into the basis; returns x = 1 in the new one."""
        self.to(self.l + np.log(x))
        return np.ones(len(x))

    def log_of(self, x: np.ndarray) -> np.ndarray:
        """log of the vector x (this basis) in N's basis, max 0 (−inf where x = 0)."""
        with np.errstate(divide="ignore"):
            lx = self.l + np.log(np.abs(x))
        top = float(np.max(lx, initial=-np.inf))
        return lx - top if np.isfinite(top) else np.zeros(len(x))

    def vector(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(exp(log x), log x) of :meth:`log_of`; in N's own basis without the exp, and
        in x's place (x is a buffer the caller gives away)."""
        x = np.abs(x, out=x)  # x is the iteration's own buffer
        top = float(np.max(x, initial=0.0))
        if not self.flat or not (np.isfinite(top) and top > 0):
            lx = self.log_of(x)
            with np.errstate(under="ignore"):
                return np.exp(lx), lx
        xn = np.divide(x, top, out=x)
        with np.errstate(divide="ignore"):
            return xn, np.log(xn)


def _bracket(M, x: np.ndarray, y=None) -> tuple[float, float, np.ndarray]:
    """Collatz–Wielandt bounds of M at x (x normalised to max 1); (−inf, inf) if x ≯ 0."""
    x = np.abs(np.asarray(x, float).real)
    top = float(np.max(x, initial=0.0))
    if not np.isfinite(top) or top == 0.0:
        return -np.inf, np.inf, np.ones(len(x))
    x = x / top
    if np.any(x <= 0):
        return -np.inf, np.inf, x
    r = ((M @ x) if y is None else y / top) / x
    return float(r.min()), float(r.max()), x


def _power(B: _Scaled, x, tol, max_iter, shift, probe: bool = True):
    """Power iteration on B.M + s·I from x (this basis, positive), stopped by the bracket.

    ``shift=None``: s = 0, and s = AUTO_SHIFT·upper if the bracket has not contracted by
    :data:`AUTO_SLOW` per step after :data:`AUTO_PROBE` steps.  Returns (lower, upper,
    x, iterations, converged, left): with ``probe``, after :data:`POWER_PROBE` steps the
    bracket's observed contraction predicts the steps ``left``; if that exceeds
    10·POWER_PROBE the iteration stops so that the caller may choose a faster route.

    A step is one product into a preallocated buffer and nothing else.  The bracket is
    checked at steps 1 and 2, then every 4 steps, and once it contracts by less than
    :data:`AUTO_SLOW` per step at 3/4 of the steps its contraction predicts are left (at
    most :data:`CHECK_GAP`).  The iterate is rescaled only when needed: a check at x with
    bracket [lo, hi] bounds every later iterate componentwise, lo^k x <= (N + sI)^k x <=
    hi^k x (N + sI nonnegative), so log-bounds on the largest and smallest entries are
    carried from check to check, and the iterate is normalised (its smallest entry looked
    at, absorbed into the basis below :data:`RESCALE_MIN`) only when they would leave
    [1e-290, 1e300], or span more than 250 decades, before the next check, or cannot be
    carried (s < 0).
    """
    auto = shift is None
    s = 0.0 if auto else float(shift)
    m = len(x)
    x = np.asarray(x, dtype=float)  # a buffer from here on (every caller passes its own)
    y = np.empty(m)
    bufs = (x, y, np.empty(m))  # the iterate, the product, the last checked (or scratch)
    lo_, hi_, xc = -np.inf, np.inf, x  # the last check: xc certifies [lo_, hi_]
    widths: list[tuple[int, float]] = []  # (step, width) at each check since the last shift
    period = None
    # at s = 0 a tail of length L is flushed exactly in L steps: wait that long (bounded)
    patience = max(POWER_PROBE, min(B.N.shape[0], 10 * POWER_PROBE)) if auto else POWER_PROBE
    # log of bounds on the iterate's largest and smallest entries
    with np.errstate(divide="ignore"):
        lmax, lmin = math.log(max(float(x.max()), 1e-300)), float(np.log(max(float(x.min()), 0.0)))
    gap, it, check = 4, 0, 1
    while it < max_iter:
        it += 1
        if it < check and it < max_iter:  # a plain step: y <- (M + sI) x, nothing else
            B.product(x, y, s)
            x, y = y, x
            continue
        B.product(x, y, 0.0)
        r = next(b for b in bufs if b is not x and b is not y)  # xc is x from here on
        with np.errstate(divide="ignore", invalid="ignore"):
            np.divide(y, x, out=r)
        lo_, hi_, xc = float(r.min()), float(r.max()), x
        w = hi_ - lo_
        if w <= tol * max(abs(hi_), 1e-300):
            return lo_, hi_, x, it, True, 0.0
        widths.append((it, w))
        i0, w0 = widths[len(widths) // 2]  # contraction over the later half
        gap = 4
        if it - i0 >= 8 and np.isfinite(w) and w0 > 0:
            q = (w / w0) ** (1.0 / (it - i0)) if w > 0 else 0.0
            need = tol * max(abs(hi_), 1e-300) / max(w, 1e-300)
            left = math.log(need) / math.log(q) if 0 < q < 1 else math.inf
            if q < AUTO_SLOW:
                gap = max(1, min(CHECK_GAP, int(0.75 * left)))
            if auto and s == 0.0 and it >= AUTO_PROBE and not q < AUTO_SLOW \
                    and period is None:
                # not contracting at s = 0: periodic (then N + sI, primitive for any
                # s > 0; s = ρ/2 maps −ρ to ρ/2), or a long tail still being
                # flushed (exactly, in as many steps as it is long: keep s = 0)
                period = _period(B.N)
                if period > 1:
                    s, widths = AUTO_SHIFT * hi_, []
            elif probe and it >= patience and left > 10 * POWER_PROBE:
                return lo_, hi_, x, it, False, left
        if s:
            np.multiply(x, s, out=r)
            y += r
        # bounds on the iterates z_j = (N + sI)^j y, j = 0 .. gap (the next check's
        # product): z_j <= (hi + s)^(j+1) x, z_j >= (lo + s)^(j+1) x
        lg_hi, lg_lo = _log_pos(hi_ + s), _log_pos(lo_ + s)
        gap = 1 if it < 2 or s < 0 else gap
        lmax, lmin = lmax + lg_hi, lmin + lg_lo
        if s < 0 or not _carried(lmax, lmin, lg_hi, lg_lo, gap):
            top = float(y.max())  # rescale: the bounds would not last until the next check
            if not (np.isfinite(top) and top > 0):
                break
            if s < 0 and not y.min() > 0:
                s = 0.0  # a shift below the diagonal lost positivity: back to N itself
                xc = next(b for b in bufs if b is not x and b is not y)
                np.copyto(xc, x)  # x stays the iterate: keep the checked copy apart
                lmax, lmin = lmax - lg_hi, lmin - lg_lo
                check = it + 1
                continue
            np.divide(y, top, out=y)
            low = float(y.min())
            if low < RESCALE_MIN:
                if not low > 0:
                    break  # a zero entry: reducible input, the bracket cannot close
                np.divide(x, y, out=x)  # the checked vector in the new basis
                x /= x.max()
                B.absorb(y)
                y.fill(1.0)
                low = 1.0
            # y = z_0 exactly in [low, 1]; x <= y/(lo + s) and x >= y/(hi + s)
            lmax, lmin = lg_hi - lg_lo, math.log(low) + lg_lo - lg_hi
            if not _carried(lmax, lmin, lg_hi, lg_lo, gap):
                gap = 1
        lmax, lmin = lmax + (gap - 1) * lg_hi, lmin + (gap - 1) * lg_lo  # of z_(gap-1)
        xc, x = x, y
        y = next(b for b in bufs if b is not x and b is not xc)
        check = it + gap
    return lo_, hi_, xc, it, False, math.inf


#: Most steps between two bracket checks (the prediction of the steps left may be off).
CHECK_GAP = 16
# the range the iterate's entries must stay in between two rescalings: absolute, and
# relative (smallest / largest: so that the vector normalised to max 1 keeps no zeros)
_LOG_BIG, _LOG_SMALL, _LOG_SPREAD = (d * math.log(10.0) for d in (300.0, -290.0, -250.0))


def _log_pos(v: float) -> float:
    return math.log(v) if v > 0 and math.isfinite(v) else math.nan


def _carried(lmax: float, lmin: float, lg_hi: float, lg_lo: float, k: int) -> bool:
    """Whether log-bounds [lmin, lmax] on an iterate's entries, growing by at most lg_hi
    and at least lg_lo (logs of the shifted bracket) per step, stay in range (above) for
    k more steps (False when a bound is unknown: nan)."""
    return bool(lmax + k * max(lg_hi, 0.0) < _LOG_BIG and lmin + k * min(lg_lo, 0.0) > _LOG_SMALL
                and lmin - lmax + k * (lg_lo - lg_hi) > _LOG_SPREAD)


def _period(N) -> int:
    """Period of the graph of N (gcd of its cycle lengths; 1: primitive when irreducible).

    With BFS levels from node 0, every edge i → j (N_ij != 0) has level_i + 1 − level_j
    divisible by the period, and the gcd of these is the period (Jarvis & Shier 1996).
    One BFS, in C; edges that node 0 does not reach are left out.
    """
    from scipy.sparse.csgraph import shortest_path

    level = shortest_path(N, unweighted=True, indices=0, directed=True)
    r = np.repeat(np.arange(N.shape[0]), np.diff(N.indptr))
    c = N.indices
    ok = np.isfinite(level[r]) & np.isfinite(level[c])
    d = np.abs(level[r[ok]] + 1 - level[c[ok]]).astype(np.int64)
    g = int(np.gcd.reduce(d)) if len(d) else 0
    return g if g > 0 else 1


def _arpack(M, x, tol):
    """ARPACK's rightmost eigenvector (Arnoldi, warm-started at x), phase-normalised."""
    from scipy.sparse.linalg import eigs

    m = M.shape[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, V = eigs(M, k=1, which="LR", tol=tol, v0=x, ncv=min(m - 1, 40), maxiter=max(10 * m, 1000))
    y = V[:, 0]
    y = y / y[np.argmax(np.abs(y))]  # a complex phase would make the real part meaningless
    return y.real


def _envelope_lu(Np, sigma):
    """LU of σI − N in reverse Cuthill–McKee order, without pivoting.

    σI − N is a nonsingular M-matrix for σ > ρ(N), so Gaussian elimination needs no
    pivoting (every Schur complement stays an M-matrix), and without pivoting the fill
    stays inside the envelope of the ordering: memory is known before factoring.
    """
    from scipy.sparse.linalg import splu

    m = Np.shape[0]
    return splu((sigma * sp.eye_array(m, format="csc") - Np).tocsc(), permc_spec="NATURAL",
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
    return perm, envelope


def _shift_invert(M, x, lower, upper, tol, perm, max_iter: int = 60):
    """Inverse iteration x ← (σI − M)⁻¹x with σ > ρ(M) (above the CW upper bound).

    M is the balanced matrix (same pattern as N, so N's ordering ``perm`` serves).
    """
    Np = sp.csc_array(M[perm][:, perm])
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    gap = max(upper - lower, 1e-6 * max(abs(upper), 1.0))
    sigma = upper + gap
    lu = _envelope_lu(Np, sigma)
    best = (lower, upper, x)
    for it in range(1, max_iter + 1):
        y = lu.solve(x[perm])[inv]
        lo_, hi_, x = _bracket(M, y)
        if not np.isfinite(hi_):  # lost positivity to rounding: refactor closer above ρ
            x = best[2]
            sigma = best[1] + 0.5 * (sigma - best[1])
            lu = _envelope_lu(Np, sigma)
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
            lu = _envelope_lu(Np, sigma)
    return best[0], best[1], best[2], max_iter, False


def _dense(M) -> np.ndarray:
    D = M.toarray() if sp.issparse(M) else np.asarray(M, float)
    w, V = np.linalg.eig(D)
    k = int(np.argmax(w.real))
    return np.abs(V[:, k].real)


def perron_root(N, *, tol: float = 1e-13, max_iter: int = 100_000, x0=None,
                shift: float | None = None) -> PerronRoot:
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
    shift : float or None
        Power iteration runs on N + shift·I; None (default) tries 0 and moves to
        :data:`AUTO_SHIFT`·ρ if that does not contract (any s > 0 makes an irreducible N
        primitive).  A negative shift is tried while the iterate stays positive.

    Returns
    -------
    PerronRoot
        Never raises for a nonnegative square input; see the module docstring for the
        order of the routes.
    """
    N = compact(sp.csr_array(N, dtype=float))
    # tiny entries: scale up by a power of two (exact; ρ(2^e N) = 2^e ρ(N)) so that the LU
    # of shift-invert and the dense fallback do not underflow (at 1e-200 the power route
    # ran 10^5 products into the dense fallback)
    top = float(np.max(N.data, initial=0.0)) if N.nnz else 0.0
    e = -int(np.frexp(top)[1]) if 0.0 < top < TINY_SCALE else 0
    if e:
        up = sp.csr_array((np.ldexp(N.data, e), N.indices, N.indptr), shape=N.shape)
        s_ = None if shift is None else float(np.ldexp(shift, e))
        r = perron_root(up, tol=tol, max_iter=max_iter, x0=x0, shift=s_)
        return dataclasses.replace(r, rho=float(np.ldexp(r.rho, -e)),
                                   lower=float(np.ldexp(r.lower, -e)),
                                   upper=float(np.ldexp(r.upper, -e)))
    m = N.shape[0]
    if m == 0:
        return PerronRoot(0.0, np.zeros(0), 0.0, 0.0, "empty", 0, True, np.zeros(0))
    if N.nnz == 0:
        return PerronRoot(0.0, np.ones(m), 0.0, 0.0, "zero", 0, True, np.zeros(m))
    B = _Scaled(N)
    cands = []  # (lower, upper, log x, route, iterations)

    def done(lo_, hi_, lx, route, it, conv, x=None):
        rho = 0.5 * (lo_ + hi_) if np.isfinite(hi_) and np.isfinite(lo_) else float(hi_)
        if x is None:
            with np.errstate(under="ignore"):
                x = np.exp(lx)
        return PerronRoot(float(rho), x, float(lo_), float(hi_), route, int(it), bool(conv),
                          lx, B.matvecs)

    def ok(lo_, hi_):
        # 10·tol: a dense eigenvector's bracket is as good as rounding allows
        return bool(np.isfinite(lo_) and np.isfinite(hi_)
                    and hi_ - lo_ <= 10 * tol * max(abs(hi_), 1e-300))

    def power(x, n, probe=True):
        lo_, hi_, x, it, conv, left = _power(B, x, tol, n, shift, probe)
        x, lx = B.vector(x)
        return lo_, hi_, lx, it, conv, left, x

    if m <= DENSE_RHO_MAX:
        lo_, hi_, x = _bracket(N, _dense(N))
        if ok(lo_, hi_):
            # polish with a few power steps: the bracket certifies it either way
            plo, phi, plx, it, conv, _, px = power(x.copy(), 50, probe=False)  # x is kept
            if phi - plo < hi_ - lo_:
                return done(plo, phi, plx, "dense", it, True, px)
            return done(lo_, hi_, B.log_of(x), "dense", 0, True)
        if np.isfinite(hi_ - lo_):
            cands.append((lo_, hi_, B.log_of(x), "dense", 0))
    x = np.ones(m)
    if x0 is not None:
        x0 = np.abs(np.asarray(x0, float))
        if x0.shape == (m,) and np.all(x0 > 0) and np.all(np.isfinite(x0)):
            x = x0 / x0.max()
            if x.min() < RESCALE_MIN:
                x = B.absorb(x)
    lo_, hi_, lx, it, conv, left, px = power(x, max_iter)
    if conv:
        return done(lo_, hi_, lx, "power", it, True, px)
    cands.append((lo_, hi_, lx, "power", it))
    # power iteration is slow here: shift-invert when its LU is cheaper than the power
    # steps still needed (a long cycle: tiny envelope), else Arnoldi, else keep iterating
    if np.isfinite(hi_) and np.isfinite(lo_):
        try:
            perm, envelope = _rcm(N)
            lu_cost = envelope * (envelope / m + 1.0)  # ~ flops of a banded LU
            if 2 * envelope + m <= ENVELOPE_MAX and lu_cost < left * (N.nnz + m):
                B.to(lx)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    slo, shi, sx, sit, sconv = _shift_invert(B.M, np.ones(m), lo_, hi_, tol, perm)
                if sconv:
                    return done(slo, shi, B.log_of(sx), "shift-invert", it + sit, True)
                cands.append((slo, shi, B.log_of(sx), "shift-invert", it + sit))
        except (MemoryError, RuntimeError, ValueError, np.linalg.LinAlgError):
            pass
    finite = [c for c in cands if np.isfinite(c[1] - c[0])]
    best = min(finite, key=lambda c: c[1] - c[0], default=None)
    if best is not None:
        B.to(best[2])  # the balanced basis of the best vector so far
    if m <= ARPACK_MAX:
        try:
            ax = _arpack(B.M, np.ones(m), tol)
            alo, ahi, ax = _bracket(B.M, ax)
            if np.isfinite(ahi) and not ok(alo, ahi):  # polish: a few power steps from near x*
                alo, ahi, ax, _, _, _ = _power(B, ax, tol, 200, shift, probe=False)
            if ok(alo, ahi):
                return done(alo, ahi, B.log_of(ax), "arpack", it, True)
            if np.isfinite(ahi - alo):
                cands.append((alo, ahi, B.log_of(ax), "arpack", it))
        except Exception:  # ARPACK's no-convergence and friends: go on  # noqa: BLE001
            pass
    finite = [c for c in cands if np.isfinite(c[1] - c[0])]
    best = min(finite, key=lambda c: c[1] - c[0], default=None)
    if best is not None and it < max_iter:
        B.to(best[2])
        plo, phi, plx, pit, pconv, _, px = power(np.ones(m), max_iter - it, probe=False)
        if pconv:
            return done(plo, phi, plx, "power", it + pit, True, px)
        if np.isfinite(phi - plo):
            cands.append((plo, phi, plx, "power", it + pit))
    finite = [c for c in cands if np.isfinite(c[1] - c[0])]
    best = min(finite, key=lambda c: c[1] - c[0], default=None)
    if best is not None:
        B.to(best[2])  # the balanced basis of the best vector so far
    if m <= DENSE_FALLBACK_MAX:
        try:
            dlo, dhi, dx = _bracket(B.M, _dense(B.M))
            if ok(dlo, dhi):
                return done(dlo, dhi, B.log_of(dx), "dense", it, True)
            if np.isfinite(dhi - dlo):
                cands.append((dlo, dhi, B.log_of(dx), "dense", it))
        except (MemoryError, np.linalg.LinAlgError):
            pass
    finite = [c for c in cands if np.isfinite(c[0]) and np.isfinite(c[1])]
    lo_, hi_, lx, route, it = min(finite, key=lambda c: c[1] - c[0]) if finite else cands[-1]
    return done(lo_, hi_, lx, route, it, ok(lo_, hi_))


def spectral_radius(A, *, tol: float = RHO_TOL, max_iter: int = 100_000) -> PerronRoot:
    """ρ(𝒜) with its Collatz–Wielandt bracket and ``converged`` flag, for a nonnegative 𝒜.

    :func:`perron_root` at the tolerance :data:`RHO_TOL`; it always answers (dense eig,
    power iteration in a balanced basis, shift-invert, dense fallback, ARPACK).  A caller
    that uses ``.rho`` must look at ``.converged``: a root that did not converge is only
    known to lie in [``.lower``, ``.upper``].
    """
    return perron_root(A, tol=tol, max_iter=max_iter)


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
                      r.converged, r.log_x, r.matvecs)
