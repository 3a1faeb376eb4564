"""``robust-step`` and ``fastest-sampled`` above :data:`~edopt.design.robust.ROBUST_MAX` agents.

The dense pattern search of :mod:`edopt.design.robust` costs a dense eigenvalue problem per
evaluation; here every number is O(|E|) or one sparse eigen-solve, so the objectives run at
10^3–10^4 agents (the bench rows ``bench_robust``).  The block is M = K(N − diag D),
N = (𝒜∘Ω)/ρ(𝒜), D = 1 + b (b: the pinned set), N v = v by eq. (sle); see
:mod:`edopt.design.robust` for how it enters the sampled loop (eqs. (MC), (ci1)).

**What is certified (valid whatever any eigen-solver returns).**

- *A lower bound on the design's step margin* (Gershgorin discs with a diagonal scaling).
  For any x > 0 the modes of M lie in the union of the discs |z + K D_i| <= K r_i,
  r_i = (N x)_i / x_i.  A disc lies in the stable disc |1 + h z| <= 1 (centre −1/h,
  radius 1/h) iff r_i <= D_i and K(D_i + r_i) <= 2/h; the boundary is then reached only
  at z = 0, which is no mode when some b_i > 0 (𝒜 strongly connected: D − N is an
  irreducibly diagonally dominant M-matrix).  :func:`step_lower` takes the best scaling.
  *Finding*: when some agent is unpinned, that best bound is 2/(K(1 + max D)) for every
  feasible design (x = v attains it; ρ(N) = 1 is fixed by the Lemma, so no scaling does
  better): the disc certificate cannot tell designs apart, and maximising it (the LP of
  the issue's plan) selects nothing.
- *An upper bound over every feasible design*: the trace bound h* <= 2m / (K Σ D_i) of
  :mod:`edopt.design.robust` (N has a zero diagonal, so Σ|Re μ| = K Σ D_i).
- *For ``fastest-sampled`` at d = 0 and h K max D <= 1*: I + hM is nonnegative, so its
  spectral radius is its Perron root 1 − h·rate(Ω) with rate = K(−abscissa(N − D)), the
  quantity ``fastest`` (:mod:`edopt.design.fastest`) maximises over the same product of row
  polytopes with a Collatz–Wielandt certificate.  Hence 1 − ρ = h·rate: the design is
  ``fastest``'s, the value is bracketed by h·[rate_lower, rate_upper] and h·rate_bound bounds
  1 − ρ of every feasible design — certified optimal up to ``fastest``'s gap.

**What is exact, and what estimated.**  The step margin the design achieves,
h*(Ω) = min over modes of 2|Re μ|/|μ|² (:func:`~edopt.design.sampling.step_margin`), is
computed from every mode (dense) up to :data:`DENSE_CHECK_MAX` agents.  Above, from the
:data:`MODES_K` modes of largest modulus (ARPACK, deterministic start vector): the modes
not returned have |μ| <= R (R the smallest modulus returned), and over the part of the
Gershgorin discs with |z| <= R the closed form :func:`tail_step` bounds their 2|Re μ|/|μ|²
from below.  When the modes found give a value at or below that bound, the unseen modes
cannot set the margin and the value is the exact margin *up to ARPACK's convergence*
(route ``sparse``); otherwise the value is the least over the modes found — an estimate
and an upper end of the margin (route ``estimate``).  With an unpinned agent the tail is
at most 1/K (its disc passes through 0), so a margin above 1/K is always ``estimate``.

**The design.**  The problem is not convex (the dense route's docstring).  edopt scores the
bounded min-norm, the uniform and the ``fastest`` designs, then the blends
(1 − t)·best + t·second (t ∈ :data:`BLENDS`; every row stays in its polytope), keeps the
largest margin found and, from :data:`DENSE_CHECK_MAX` to :data:`ASCENT_MAX` agents,
improves it by at most
:data:`ASCENT_STEPS` steps of a projected ascent along the critical mode's eigenvalue
gradient (:func:`ascend`; its evaluations are the sparse modes).  The result is not
claimed optimal: the certificate gives the value, the certified lower end, the bound and
the gap.  ``robust-delay`` has no scalable route: its scan solves a companion of size
m(d + 1) per delay and per evaluation.
"""
from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import ArpackNoConvergence, eigs

from ..errors import OptionError
from .rows import RowProblem, waterfill
from .spectra import perron_root

__all__ = ["SCALE_MAX", "MODES_K", "DENSE_CHECK_MAX", "BLENDS", "step_lower",
           "tail_step", "step_modes", "ascend", "scaled_step", "scaled_fastest_sampled"]

#: Largest number of agents of the scalable route (one sparse eigen-solve per candidate).
SCALE_MAX = 100_000
#: Modes of largest modulus the step margin is computed from, and ARPACK's Krylov size
#: (at 10^4 agents k = 24 with tol 1e-8 took 48 s against 1.7 s, the same value to 1e-13).
MODES_K = 8
NCV = 40
#: Largest block whose modes are computed dense (every mode: the value is exact).
DENSE_CHECK_MAX = 400
#: Bisection steps and relative width of the certified lower bound.
BISECT_STEPS = 40
BISECT_RTOL = 1e-6
#: Blend fractions between the best two candidate designs.
BLENDS = (0.25, 0.5, 0.75)
#: Accepted steps of the critical-mode ascent at most, its first step (relative to the
#: mean weight) and the step below which it stops.
ASCENT_STEPS = 12
ASCENT_STEP0 = 0.05
ASCENT_STEP_MIN = 1e-4
#: Largest block the ascent runs on (at 10^4 agents its LU factors and the modes of designs
#: near a tie took minutes: a bench run stopped after 500 s).
ASCENT_MAX = 2000
#: Relative safety on the certified lower bound (rounding of the row quantities).
SAFETY = 1e-12
#: ARPACK's relative tolerance on the modes (Ritz residuals).
ARPACK_TOL = 1e-6


def _D(rp: RowProblem) -> np.ndarray:
    b = np.zeros(rp.m) if rp.pinned is None else np.asarray(rp.pinned, float)
    return 1.0 + b


def _N(rp: RowProblem, w: np.ndarray) -> sp.csr_array:
    return sp.csr_array((w / rp.rho, (rp.rows, rp.cols)), shape=(rp.m, rp.m))


def _perron_upper(rp: RowProblem, w: np.ndarray, E: np.ndarray, x0=None):
    """(Collatz–Wielandt upper end of ρ(diag(1/E) N), the Perron vector)."""
    pr = perron_root(sp.diags_array(1.0 / E) @ _N(rp, w), tol=1e-10, x0=x0)
    return float(pr.upper), pr.x


def _E(rp: RowProblem, h: float) -> np.ndarray:
    D = _D(rp)
    return np.minimum(D, 2.0 / (h * rp.K) - D)


def step_lower(rp: RowProblem, w: np.ndarray) -> tuple[float, np.ndarray]:
    """(certified lower bound on the step margin of design ``w`` [s], its scaling x): the
    best Gershgorin disc bound over every diagonal scaling (module docstring), by bisection.

    The discs fit the stable disc at step h iff N x <= E_h∘x with E_h = min(D, 2/(hK) − D),
    which some x > 0 meets iff ρ(diag(1/E_h) N) <= 1 (Perron–Frobenius: N is irreducible);
    E_h falls as h grows, so the set of certified h is an interval, bisected on the
    Collatz–Wielandt *upper* end of that ρ (a certified yes).  At h₀ = 2/(K(1 + max D))
    E_h >= 1 and x = v certifies (N v = v): the bisection's floor.  **When some agent is
    unpinned this floor is the answer for every feasible design**: ρ(N) = 1 (the Lemma
    fixes N v = v), E_h = 1 on the unpinned rows and E_h < 1 on the rows of max D once
    h > h₀, so ρ(diag(1/E_h) N) > ρ(N) = 1 — no diagonal scaling certifies more, whatever
    Ω.  0 when no agent is pinned (then the block has a mode at 0).
    """
    D = _D(rp)
    if not np.any(D > 1.0):
        return 0.0, rp.v
    if np.any(D == 1.0):
        # ρ(N) = 1 for every feasible design (N v = v) and E_h <= 1 everywhere with E_h < 1
        # on the rows of max D once h > h₀: ρ(diag(1/E_h) N) > 1, so h₀ is the best bound
        return (1 - SAFETY) * 2.0 / (rp.K * float(np.max(D) + 1.0)), rp.v
    lo_h = (1 - SAFETY) * 2.0 / (rp.K * float(np.max(D) + 1.0))
    hi_h = 2.0 * rp.m / (rp.K * float(np.sum(D)))  # the trace bound: no design goes past it
    x_best = rp.v
    x = None
    for _ in range(BISECT_STEPS):
        mid = 0.5 * (lo_h + hi_h)
        E = _E(rp, mid)
        if np.any(E <= 0):
            hi_h = mid
            continue
        up, x = _perron_upper(rp, w, E, x0=x)
        if up <= 1.0 - SAFETY:
            lo_h, x_best = mid, x
        else:
            hi_h = mid
        if hi_h - lo_h <= BISECT_RTOL * hi_h:
            break
    return lo_h, x_best


def _radii(rp: RowProblem, w: np.ndarray, x: np.ndarray) -> np.ndarray:
    return _N(rp, w) @ x / x


def tail_step(K: float, D: np.ndarray, r: np.ndarray, R: float) -> float:
    """min of 2|Re z|/|z|² over the discs |z + K D_i| <= K r_i (r_i <= D_i) cut by |z| <= R.

    On disc i's boundary z = −a + ρe^{iφ} (a = K D_i, ρ = K r_i), with u = cos φ the value
    2(a − ρu)/(a² + ρ² − 2aρu) increases with u (its derivative has the sign of
    a² − ρ² >= 0), and |z| <= R ⇔ u >= u_R = (a² + ρ² − R²)/(2aρ); on the arc of |z| = R
    inside the disc the value −2cos θ/R is least at the arc's ends, the same points; the
    function is harmonic off 0, so the minimum over the cut disc is at u* = max(−1, u_R)
    (no point when u_R > 1).  inf when no disc meets the ball.
    """
    if not R > 0:
        return math.inf
    a, rho = K * D, K * r
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (a**2 + rho**2 - R**2) / (2 * a * rho)
        meets = u <= 1
        u = np.clip(u, -1.0, 1.0)
        den = a**2 + rho**2 - 2 * a * rho * u
        f = np.where(den > 0, 2 * (a - rho * u) / den, math.inf)
    # a disc of radius 0 is its centre, −a: value 2/a when |a| <= R
    f = np.where(rho > 0, f, np.where(a <= R, 2.0 / a, math.inf))
    meets = np.where(rho > 0, meets, a <= R)
    return float(np.min(f[meets])) if np.any(meets) else math.inf


def _h_of(mu: np.ndarray) -> float:
    if np.any(mu.real >= 0):
        return 0.0
    return float(np.min(2 * np.abs(mu.real) / np.abs(mu) ** 2))


def step_modes(rp: RowProblem, w: np.ndarray, x: np.ndarray | None = None
               ) -> tuple[float, float, str]:
    """(step margin, the tail bound of the unseen modes, route) of design ``w`` from its
    :data:`MODES_K` modes of largest modulus (module docstring): route ``sparse`` when the
    tail bound (discs scaled by x, default v) shows the unseen modes cannot set the
    margin, ``estimate`` when it does not (then the value is the least over the modes
    found, an upper end of the margin), ``dense`` up to :data:`DENSE_CHECK_MAX` agents."""
    D = _D(rp)
    M = (rp.K * (_N(rp, w) - sp.diags_array(D))).tocsr()
    if rp.m <= DENSE_CHECK_MAX:
        hd = _h_of(np.linalg.eigvals(M.toarray()))
        return hd, math.inf, "dense"
    try:
        mu = eigs(M, k=MODES_K, which="LM", tol=ARPACK_TOL, v0=np.ones(rp.m), ncv=NCV,
                  maxiter=50 * rp.m, return_eigenvectors=False)
    except ArpackNoConvergence as exc:  # pragma: no cover - reported, not hidden
        mu = exc.eigenvalues
        if len(mu) == 0:
            return math.nan, 0.0, "estimate"
    h = _h_of(mu)
    R = float(np.min(np.abs(mu)))
    tails = [tail_step(rp.K, D, np.ones(rp.m), R)]  # x = v: every r_i = 1
    if x is not None:
        r = _radii(rp, w, x)
        if np.all(r <= D * (1 + SAFETY)):
            tails.append(tail_step(rp.K, D, np.minimum(r * (1 + SAFETY), D), R))
    tail = max(tails)
    return h, tail, "sparse" if h <= tail else "estimate"


def _lm_modes(rp: RowProblem, w: np.ndarray):
    """(M, the MODES_K modes of largest modulus, their right eigenvectors, h of the least)."""
    M = (rp.K * (_N(rp, w) - sp.diags_array(_D(rp)))).tocsc()
    mu, X = eigs(M, k=MODES_K, which="LM", tol=ARPACK_TOL, v0=np.ones(rp.m), ncv=NCV,
                 maxiter=50 * rp.m)
    return M, mu, X, _h_of(mu)


def ascend(rp: RowProblem, w: np.ndarray) -> tuple[np.ndarray, float, int]:
    """Critical-mode ascent of the step margin from the feasible design ``w``: (design, its
    margin from the modes of largest modulus, evaluations).

    At the mode μ that sets h = −2 Re(1/μ), with right and left eigenvectors x, y (y by
    two steps of inverse iteration on Mᵀ − μ̄I, one sparse LU), a simple eigenvalue moves
    by dμ/dω_ij = (K/ρ) ȳ_i x_j / (yᴴx), so dh/dω = Re(2 dμ/μ²).  The step ω + s·g (g
    that gradient, scaled to max |g| = mean ω) is projected back onto each row's polytope
    by :func:`~edopt.design.rows.waterfill` (the Euclidean projection: clip(a + τv, lo,
    hi) with the row equation is its KKT form), so every iterate is feasible; a step is
    taken only when the margin of the modes found rises (then s grows by 1.5), else s
    halves.  Where two modes tie the gradient of one may not raise the min: the search
    then stops (s < :data:`ASCENT_STEP_MIN`).  Not a certificate: a local improvement,
    whose result is reported with :func:`step_modes` like any design.
    """
    from scipy.sparse.linalg import splu

    try:
        M, mu, X, h = _lm_modes(rp, w)
    except ArpackNoConvergence:  # pragma: no cover - keep the design as it is
        return w, math.nan, 1
    evals, accepted, s = 1, 0, ASCENT_STEP0
    scale = float(np.mean(w))
    while accepted < ASCENT_STEPS and s >= ASCENT_STEP_MIN and h > 0:
        i = int(np.argmin(2 * np.abs(mu.real) / np.abs(mu) ** 2))
        z, x = mu[i], X[:, i]
        try:
            lu = splu((M.T - np.conj(z) * sp.eye_array(rp.m)).tocsc().astype(complex))
        except RuntimeError:  # pragma: no cover - exactly singular: stop
            break
        y = np.ones(rp.m, complex)
        for _ in range(2):
            y = lu.solve(y)
            y /= np.linalg.norm(y)
        dmu = rp.K / rp.rho * np.conj(y[rp.rows]) * x[rp.cols] / np.vdot(y, x)
        g = np.real(2 * dmu / z**2)
        if not np.any(g):
            break
        g *= scale / np.max(np.abs(g))
        while s >= ASCENT_STEP_MIN:
            wn = waterfill(rp.rows, rp.m, w + s * g, rp.v_cols, rp.v_cols, rp.c, rp.lo, rp.hi)
            try:
                Mn, mun, Xn, hn = _lm_modes(rp, wn)
            except ArpackNoConvergence:  # pragma: no cover
                hn = -math.inf
            evals += 1
            if hn > h:
                w, M, mu, X, h = wn, Mn, mun, Xn, hn
                accepted += 1
                s *= 1.5
                break
            s /= 2
    return w, h, evals


def _candidates(rp: RowProblem) -> list[tuple[str, np.ndarray]]:
    from .fastest import fastest

    z = np.zeros(len(rp.rows))
    return [("min-norm", waterfill(rp.rows, rp.m, z, rp.v_cols, rp.v_cols, rp.c, rp.lo, rp.hi)),
            ("uniform", waterfill(rp.rows, rp.m, z, np.ones(len(rp.rows)), rp.v_cols, rp.c,
                                  rp.lo, rp.hi)),
            ("fastest", fastest(rp).weights)]


def _check_scale(rp: RowProblem, name: str) -> None:
    if rp.m > SCALE_MAX:
        raise OptionError(f"--objective {name}: at most {SCALE_MAX} agents (one sparse "
                          f"eigen-solve per candidate design), found {rp.m}")
    if rp.pinned is None or not np.any(np.asarray(rp.pinned, float) > 0):
        raise OptionError(f"pinned: objective {name!r} above the dense route's size needs a "
                          "pinned agent (b_i > 0), so that the block has no mode at 0 and "
                          "its Gershgorin certificate applies; found none")
    if not rp.lo > 0:
        raise OptionError(f"--lo: objective {name!r} needs lo > 0 (found {rp.lo!r}), so that "
                          "every design keeps 𝒜's strongly connected support")


def scaled_step(rp: RowProblem):
    """``robust-step`` for m > ROBUST_MAX (module docstring): the fields of
    :class:`edopt.design.robust.RobustResult` (which imports this module), as a dict."""
    _check_scale(rp, "robust-step")
    scored = []
    for label, w in _candidates(rp):
        h, _, route = step_modes(rp, w)
        scored.append((h, label, w))
    scored.sort(key=lambda s: -s[0])
    evals = len(scored)
    (_, l1, w1), (_, l2, w2) = scored[0], scored[1]
    for t in BLENDS:
        w = (1 - t) * w1 + t * w2
        h, _, route = step_modes(rp, w)
        evals += 1
        scored.append((h, f"{l1} + {t:g}·({l2} − {l1})", w))
    h0, label, w = max(scored, key=lambda s: s[0])
    if DENSE_CHECK_MAX < rp.m <= ASCENT_MAX:
        wa, ha, ev = ascend(rp, w)
        evals += ev
        if ha > h0:
            w, label = wa, f"{label}, then the critical-mode ascent"
    cert, x = step_lower(rp, w)
    h, tail, route = step_modes(rp, w, x)
    bound = 2.0 * rp.m / (rp.K * float(np.sum(_D(rp))))
    how = {"dense": "every mode, dense: exact",
           "sparse": f"the {MODES_K} largest modes, the rest bounded by the disc tail "
                     f"{tail:.6g} s: exact up to ARPACK's convergence",
           "estimate": f"the {MODES_K} largest modes (the disc tail {tail:.6g} s does not "
                       "exclude the rest): an estimate, an upper end of the margin"}[route]
    note = (f"scalable route; value from {how}; certified lower end {cert:.6g} s (Gershgorin "
            "discs, best diagonal scaling); bound: trace, over every feasible design")
    return dict(weights=w, objective="robust-step", value=float(h), bound=bound,
                gap=bound - float(h), spectral_radius=None, sample=None, delay=0, start=label,
                start_value=float(scored[0][0]), evaluations=evals + 1, sweeps=0, lo=rp.lo,
                hi=rp.hi, lower=float(cert), route=note)


def scaled_fastest_sampled(rp: RowProblem, h: float, d: int):
    """``fastest-sampled`` for m > ROBUST_MAX at d = 0 and h K max D <= 1 (module docstring):
    the ``fastest`` design, 1 − ρ = h·rate, certified both ways (RobustResult's fields)."""
    from .fastest import fastest

    _check_scale(rp, "fastest-sampled")
    D = _D(rp)
    if d != 0 or h * rp.K * float(np.max(D)) > 1:
        raise OptionError(f"sample/delay: objective 'fastest-sampled' above the dense route's "
                          f"size is certified for d = 0 and h·K·max(1 + b) <= 1 (I + hM "
                          f"nonnegative), found d = {d}, h·K·max(1 + b) = "
                          f"{h * rp.K * float(np.max(D)):.6g}")
    fr = fastest(rp)
    value = h * fr.rate
    bound = h * fr.rate_bound
    note = ("scalable route: I + hM >= 0, so ρ = 1 − h·rate (Perron root); the value's "
            f"certified bracket is h·[{fr.rate_lower:.6g}, {fr.rate_upper:.6g}] 1/s; bound: "
            "h·rate_bound of 'fastest' over every feasible design")
    return dict(weights=fr.weights, objective="fastest-sampled", value=float(value),
                bound=float(bound), gap=float(bound - value), spectral_radius=float(1.0 - value),
                sample=h, delay=0, start="fastest", start_value=float(value),
                evaluations=fr.iterations, sweeps=0, lo=rp.lo, hi=rp.hi,
                lower=float(h * fr.rate_lower), route=note)
