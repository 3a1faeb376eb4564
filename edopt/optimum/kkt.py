"""KKT residuals of a dispatch, and the active-set polish that makes a dispatch exact.

The centralized problem (eqs. (costfi), (balancej)) with its optional coupled limits::

    minimise   Σ_i (α_i P_i² + β_i P_i) + Σ_j c_j P_M,j          c = W ρ
    subject to D_j − Σ_{i∈j} P_i − P_M,j = 0                     (γ_j)
               p_min,i <= P_i <= p_max,i                          (μ_lo,i, μ_hi,i >= 0)
               pm_min,j <= P_M,j <= pm_max,j                      (ν_lo,j, ν_hi,j >= 0)
               ug_min,k <= Σ_j w_jk P_M,j <= ug_max,k             (η_lo,k, η_hi,k >= 0)

Its KKT conditions: λ_i = 2α_iP_i + β_i = γ_j + μ_lo,i − μ_hi,i for i ∈ j, and
c_j − γ_j − ν_lo,j + ν_hi,j + Σ_k w_jk (η_hi,k − η_lo,k) = 0 (eq. (MCc) when no coupled
limit binds: γ_j = W_jρ), with primal and dual feasibility and complementarity.  The
problem is strictly convex in P and P_M = D − 𝒬ᵀP, so these conditions are necessary and
sufficient, and a point that meets them to rounding *is* the optimum.

Given γ, the optimal outputs are P_i(γ) = clip((γ_j − β_i)/2α_i, p_min,i, p_max,i), so
P_M,j(γ_j) = D_j − Σ_{i∈j} P_i(γ_j) is piecewise linear: on a fixed classification of the
DGs (free or at a bound), P_M,j = a_j − κ_j γ_j with κ_j = Σ_{free i∈j} 1/2α_i.  A
subgrid whose P_M limit binds has γ_j = (a_j − b_j)/κ_j; the others have
γ_j = c_j + Σ_k w_jk η_k, with η the signed multipliers of the binding UG limits, found
from a |binding UGs| × |binding UGs| linear system.  :func:`polish` iterates this (a
primal-dual active-set method) from a solver's γ and active set until the active set
stops changing: O(n + m·μ + μ³) per iteration, one or two iterations from a solver's
point.  Without coupled limits the first iteration is the closed form γ = Wρ.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ..model.problem import Problem, Segment

__all__ = ["KKT", "KKT_RTOL", "Polished", "kkt_residuals", "polish", "start_from_point"]

#: A point is accepted as the optimum when every residual r with scale S (see :class:`KKT`)
#: satisfies r <= KKT_RTOL · S: about 4500 ulps of the data's magnitude, far above the
#: rounding of an exact (polished) point (~1e-15 · S) and far below a solver's
#: tolerance-limited error (a 3e-4 kW error on 10^3 kW data is 3e-7 · S).
KKT_RTOL = 1e-12


@dataclass(frozen=True)
class KKT:
    """KKT residuals of a dispatch, computed by edopt from the point itself (absolute).

    Units: ``stationarity`` and ``dual_feasibility`` in $/kWh, ``balance``, ``bounds`` and
    ``projection`` in kW, ``complementarity`` in $/h.  None is divided by a scale, so a
    residual cannot hide an error behind a large price or load.

    ``projection`` is the primal check that the others cannot replace: the distance [kW]
    between each DG's P_i and the output clip((γ_j − β_i)/2α_i, p_min, p_max) its
    subgrid's γ implies, and for each coupled limit the natural-map residual
    |min(slack, κ·multiplier)| [kW] with κ the limit's sensitivity [kW per $/kWh]
    (Σ_{i∈j} 1/2α_i for P_M,j; Σ_j w_jk² κ_j for P_UG,k).  A DG left 3e-4 kW inside a
    limit its optimum sits on, with a small α, shows stationarity 0, complementarity
    μ·slack ~ 1e-11 $/h, and projection 3e-4 kW.

    ``price_scale`` = max(1, max|γ|, max|λ|, max|Wρ|) [$/kWh] and ``power_scale`` =
    max(1, max_j(|D_j| + Σ_{i∈j}|P_i|), max|P_M|, max|P_UG|) [kW] are the magnitudes the
    rounding of an exact point scales with; :meth:`within` accepts a residual r when
    r <= rtol · scale (the product of both scales for complementarity).
    """

    stationarity: float  # max |λ_i − γ_j − μ_lo + μ_hi|, |c_j − γ_j − ν_lo + ν_hi + (Wη)_j|
    balance: float  # max_j |Σ P_i + P_M,j − D_j|
    bounds: float  # max violation of every limit (DG, P_M, UG output)
    dual_feasibility: float  # max(0, −multiplier)
    complementarity: float  # max |multiplier · slack|
    price_scale: float
    power_scale: float
    projection: float = 0.0  # max |P − clip((γ − β)/2α)|, natural map of coupled limits

    _UNITS: ClassVar[dict[str, str]] = {"stationarity": "$/kWh", "dual_feasibility": "$/kWh", "balance": "kW",
              "bounds": "kW", "projection": "kW", "complementarity": "$/h"}

    @property
    def worst(self) -> float:
        """The worst residual (each in its own unit, see the class docstring); NaN when any
        residual is NaN (Python's max would drop a NaN that is not first)."""
        return _nan_max([self.stationarity, self.balance, self.bounds, self.dual_feasibility,
                         self.complementarity, self.projection])

    def scale(self, name: str) -> float:
        """The magnitude residual ``name`` is compared with in :meth:`within`."""
        unit = self._UNITS[name]
        return {"$/kWh": self.price_scale, "kW": self.power_scale,
                "$/h": self.price_scale * self.power_scale}[unit]

    @property
    def worst_scaled(self) -> float:
        """max over residuals of residual / scale (unitless; accepted <= :data:`KKT_RTOL`)."""
        return _nan_max([getattr(self, k) / self.scale(k) for k in self._UNITS])

    @property
    def worst_name(self) -> str:
        """Name of the residual that gives :attr:`worst_scaled`."""
        return max(self._UNITS, key=lambda k: getattr(self, k) / self.scale(k))

    def within(self, rtol: float = KKT_RTOL) -> bool:
        """Every residual <= rtol · its scale (False if any is NaN)."""
        w = self.worst_scaled
        return bool(np.isfinite(w) and w <= rtol)

    def to_dict(self) -> dict:
        return {"stationarity": self.stationarity, "balance": self.balance,
                "bounds": self.bounds, "dual_feasibility": self.dual_feasibility,
                "complementarity": self.complementarity, "projection": self.projection,
                "worst": self.worst, "worst_scaled": self.worst_scaled,
                "price_scale": self.price_scale, "power_scale": self.power_scale,
                "units": dict(self._UNITS)}


def _nan_max(values) -> float:
    """max of the values, NaN if any is NaN."""
    v = np.asarray(values, float)
    return float("nan") if np.isnan(v).any() else float(v.max())


def _scales(problem: Problem, seg: Segment, P, P_M, gamma) -> tuple[float, float]:
    c = seg.W @ seg.prices
    lam = 2 * problem.alpha * P + problem.beta
    D = problem.subgrid_sum(seg.loads)
    ps = max(1.0, *(float(np.max(np.abs(x), initial=0)) for x in (gamma, lam, c)))
    ws = max(1.0, float(np.max(np.abs(D) + problem.subgrid_sum(np.abs(P)), initial=0)),
             float(np.max(np.abs(P_M), initial=0)),
             float(np.max(np.abs(seg.W.T @ P_M), initial=0)))
    if not (np.isfinite(ps) and np.isfinite(ws)):  # a NaN point: its residuals say NaN
        return float("nan"), float("nan")
    return ps, ws


def _sensitivity(problem: Problem, W) -> tuple[np.ndarray, np.ndarray]:
    """κ [kW per $/kWh] of each P_M,j and each P_UG,k to its multiplier (for the natural map)."""
    movable = problem.p_min < problem.p_max
    kap = problem.subgrid_sum(np.where(movable, 1 / (2 * problem.alpha), 0.0))
    return kap, (W**2).T @ kap


def kkt_residuals(problem: Problem, t: float, P, P_M, gamma, mu_lo, mu_hi, nu=None) -> KKT:
    """KKT residuals of a candidate primal-dual point (absolute, see :class:`KKT`).

    ``nu`` holds the coupled-limit multipliers (``pm_min``, ``pm_max`` (m,), ``ug_min``,
    ``ug_max`` (μ,)), entering P_M's stationarity c_j − γ_j − ν_lo,j + ν_hi,j
    + Σ_k w_jk (η_hi,k − η_lo,k) = 0.
    """
    p = problem
    seg = p.segment_at(t)
    P, P_M, gamma = (np.asarray(x, float) for x in (P, P_M, gamma))
    nu = nu or {}
    zm, zu = np.zeros(p.m), np.zeros(p.mu)
    n_lo, n_hi = nu.get("pm_min", zm), nu.get("pm_max", zm)
    e_lo, e_hi = nu.get("ug_min", zu), nu.get("ug_max", zu)
    c = seg.W @ seg.prices - n_lo + n_hi + seg.W @ (e_hi - e_lo)
    D = p.subgrid_sum(seg.loads)
    lam = 2 * p.alpha * P + p.beta
    g = gamma[p.dg_subgrid]
    stat = max(float(np.max(np.abs(lam - g - mu_lo + mu_hi), initial=0)),
               float(np.max(np.abs(c - gamma), initial=0)))
    bal = float(np.max(np.abs(p.subgrid_sum(P) + P_M - D), initial=0))
    PUG = seg.W.T @ P_M
    viol = np.concatenate([np.maximum(p.p_min - P, 0) + np.maximum(P - p.p_max, 0),
                           np.maximum(p.pm_min - P_M, 0) + np.maximum(P_M - p.pm_max, 0),
                           np.maximum(p.ug_min - PUG, 0) + np.maximum(PUG - p.ug_max, 0)])
    bounds = float(np.max(viol, initial=0))
    dual = float(np.max(np.maximum(-np.concatenate([mu_lo, mu_hi, n_lo, n_hi, e_lo, e_hi]), 0),
                        initial=0))

    def slack(x, lim, sign):
        with np.errstate(invalid="ignore"):
            return np.where(np.isfinite(lim), sign * (x - lim), np.inf)
    kap_m, kap_u = _sensitivity(p, seg.W)
    pairs = [(mu_lo, slack(P, p.p_min, 1), None), (mu_hi, slack(P, p.p_max, -1), None),
             (n_lo, slack(P_M, p.pm_min, 1), kap_m), (n_hi, slack(P_M, p.pm_max, -1), kap_m),
             (e_lo, slack(PUG, p.ug_min, 1), kap_u), (e_hi, slack(PUG, p.ug_max, -1), kap_u)]
    comp, natural = 0.0, 0.0
    with np.errstate(invalid="ignore"):
        for mult, s, kap in pairs:
            # an absent limit (slack inf) carries no multiplier: 0, not inf·0
            prod = np.where(np.isfinite(s), mult * s, np.where(mult == 0, 0.0, np.inf))
            comp = max(comp, float(np.max(np.abs(prod), initial=0)))
            if kap is not None:
                natural = max(natural, float(np.max(np.abs(np.minimum(s, kap * mult)),
                                                    initial=0)))
    proj = np.abs(P - np.clip((g - p.beta) / (2 * p.alpha), p.p_min, p.p_max))
    projection = max(float(np.max(proj, initial=0)), natural)
    ps, ws = _scales(p, seg, P, P_M, gamma)
    return KKT(stat, bal, bounds, dual, comp, ps, ws, projection)


@dataclass(frozen=True, eq=False)
class Polished:
    """A primal-dual point from :func:`polish` (arrays in file order)."""

    P: np.ndarray
    P_M: np.ndarray
    gamma: np.ndarray
    mu_lo: np.ndarray
    mu_hi: np.ndarray
    nu: dict
    iterations: int
    converged: bool
    changed: int  # DGs and coupled limits whose classification differs from the start's


def start_from_point(problem: Problem, seg: Segment, P_M, nu, *, rtol: float = 1e-6
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The coupled limits a solver's point treats as binding (signs −1 at min, +1 at max).

    A limit is taken as binding when its multiplier exceeds ``rtol`` (relative to the
    prices) or its slack is within ``rtol`` of the exchange's scale; :func:`polish`
    corrects whatever this guess gets wrong.
    """
    p = problem
    P_M = np.asarray(P_M, float)
    PUG = seg.W.T @ P_M
    c = seg.W @ seg.prices
    tp = rtol * max(1.0, float(np.max(np.abs(c), initial=0)))
    tw = rtol * max(1.0, float(np.max(np.abs(P_M), initial=0)), float(np.max(np.abs(PUG), initial=0)))

    def guess(x, lo, hi, m_lo, m_hi):
        with np.errstate(invalid="ignore"):
            at_hi = np.isfinite(hi) & ((m_hi > tp) | (hi - x <= tw))
            at_lo = np.isfinite(lo) & ((m_lo > tp) | (x - lo <= tw))
        act = np.zeros(len(x), np.int8)
        act[at_lo] = -1
        act[at_hi & (~at_lo | (m_hi >= m_lo))] = 1
        return act
    return (guess(P_M, p.pm_min, p.pm_max, nu["pm_min"], nu["pm_max"]),
            guess(PUG, p.ug_min, p.ug_max, nu["ug_min"], nu["ug_max"]))


def _price_for_output(p: Problem, J, T, start, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """γ_j with S_j(γ_j) = Σ_{i∈j} clip((γ_j − β_i)/2α_i, p_min, p_max) = T_j, for j in J.

    S_j is continuous, non-decreasing and piecewise linear with breakpoints
    β_i + 2α_i·p_min,i and β_i + 2α_i·p_max,i.  Outside its breakpoints it is linear, so
    the root there is explicit; between them a safeguarded Newton iteration (a bisection
    whenever Newton would leave the bracket, and every fourth step) lands on the root's
    linear piece, where Newton is exact.  Returns γ (start where not in J) and whether
    T_j is reachable at all.
    """
    m = p.m
    gamma = np.asarray(start, float).copy()
    reach = np.zeros(m, bool)
    if not np.any(J):
        return gamma, reach
    idx = np.flatnonzero(J[p.dg_subgrid])
    sub, al, be = p.dg_subgrid[idx], 2 * p.alpha[idx], p.beta[idx]
    lo, hi = p.p_min[idx], p.p_max[idx]

    def S(g):
        return np.bincount(sub, np.clip((g[sub] - be) / al, lo, hi), minlength=m)

    def slope(g):
        u = (g[sub] - be) / al
        return np.bincount(sub, np.where((u > lo) & (u < hi), 1 / al, 0.0), minlength=m)

    kl, kh = be + al * lo, be + al * hi  # the breakpoints (±inf for an absent limit)
    bmin, bmax = np.full(m, np.inf), np.full(m, -np.inf)
    for k in (kl, kh):
        f = np.isfinite(k)
        np.minimum.at(bmin, sub[f], k[f])
        np.maximum.at(bmax, sub[f], k[f])
    none = ~np.isfinite(bmin)  # no DG limit at all: S is linear everywhere
    bmin[none] = bmax[none] = gamma[none]
    s_lo, s_hi = S(bmin), S(bmax)
    movable = lo < hi
    below = np.bincount(sub, np.where(~np.isfinite(lo) & movable, 1 / al, 0.0), minlength=m)
    above = np.bincount(sub, np.where(~np.isfinite(hi) & movable, 1 / al, 0.0), minlength=m)
    with np.errstate(divide="ignore", invalid="ignore"):
        g_below = np.where(below > 0, bmin - (s_lo - T) / below, np.minimum(gamma, bmin))
        g_above = np.where(above > 0, bmax + (T - s_hi) / above, np.maximum(gamma, bmax))
    low, high = J & (T <= s_lo), J & (T >= s_hi) & ~(T <= s_lo)
    gamma[low], gamma[high] = g_below[low], g_above[high]
    reach[low] = (below[low] > 0) | (T[low] >= s_lo[low] - tol)
    reach[high] = (above[high] > 0) | (T[high] <= s_hi[high] + tol)
    mid = J & ~low & ~high
    reach[mid] = True
    if np.any(mid):
        a, z = bmin.copy(), bmax.copy()
        g = np.where(mid, np.clip(gamma, a, z), gamma)
        for k in range(200):
            s = S(g)
            # Newton on the root's piece is exact: stop at rounding, not at the tolerance
            done = ~mid | (np.abs(s - T) <= 1e-15 * np.maximum(1, np.abs(T))) | \
                (z - a <= 4e-16 * np.maximum(1, np.abs(g)))
            if np.all(done):
                break
            a = np.where(mid & (s <= T), g, a)
            z = np.where(mid & (s >= T), g, z)
            d = slope(g)
            with np.errstate(divide="ignore", invalid="ignore"):
                newton = g + (T - s) / d
            use = (d > 0) & (newton > a) & (newton < z) & (k % 4 != 3)
            g = np.where(done, g, np.where(use, newton, 0.5 * (a + z)))
        gamma[mid] = g[mid]
    return gamma, reach


def polish(problem: Problem, seg: Segment, gamma0, act_pm=None, act_ug=None, *,
           max_iter: int = 50, rtol: float = KKT_RTOL, one_at_a_time: bool = False
           ) -> Polished:
    """Solve the KKT system exactly on an active set, updating the set until it is stable.

    Parameters
    ----------
    problem, seg : Problem, Segment
        The data in force.
    gamma0 : (m,) array
        Starting subgrid prices γ [$/kWh] (a solver's dual of the balance, or W ρ); they
        fix the DGs' starting classification (free, at p_min, at p_max).
    act_pm, act_ug : (m,), (μ,) int arrays, optional
        Coupled limits binding at the start (−1 at the minimum, +1 at the maximum, 0 not
        binding); none by default.
    max_iter : int
        Active-set iterations before giving up (``converged`` False).
    one_at_a_time : bool
        Bind only the most violated coupled limit per iteration (for a start far from the
        optimum, e.g. γ = Wρ); by default every violated one.
    rtol : float
        Relative tolerance below which a limit's violation or a multiplier's wrong sign
        is rounding and does not change the active set.

    Returns
    -------
    Polished
        The point P(γ), P_M = D − 𝒬ᵀP(γ), γ and every multiplier, recomputed from the last
        γ; whether the active set settled; how many classifications changed.
    """
    p = problem
    W = seg.W
    c = W @ seg.prices
    D = p.subgrid_sum(seg.loads)
    two_a = 2 * p.alpha
    m, mu = p.m, p.mu
    act_pm = np.zeros(m, np.int8) if act_pm is None else np.array(act_pm, np.int8)
    act_ug = np.zeros(mu, np.int8) if act_ug is None else np.array(act_ug, np.int8)
    fixed_pm = p.pm_min == p.pm_max  # a fixed exchange's multiplier may have either sign
    fixed_ug = p.ug_min == p.ug_max
    gamma = np.asarray(gamma0, float).copy()
    start = None
    seen = set()
    converged = False
    it = 0
    eta = np.zeros(mu)
    nu_s = np.zeros(m)
    for it in range(1, max_iter + 1):
        u = (gamma[p.dg_subgrid] - p.beta) / two_a
        free = (u > p.p_min) & (u < p.p_max)
        side = np.where(free, 0, np.where(u >= p.p_max, 1, -1)).astype(np.int8)
        if start is None:
            start = (side.copy(), act_pm.copy(), act_ug.copy())
        key = (side.tobytes(), act_pm.tobytes(), act_ug.tobytes())
        if key in seen:
            break  # a cycle: keep the last point, the caller's residuals decide
        seen.add(key)
        kappa = p.subgrid_sum(np.where(free, 1 / two_a, 0.0))
        # on this classification P_M,j(γ_j) = a_j − κ_j γ_j
        a = D - p.subgrid_sum(np.where(free, -p.beta / two_a, np.clip(u, p.p_min, p.p_max)))
        b = np.where(act_pm > 0, p.pm_max, p.pm_min)
        # a binding P_M limit fixes its subgrid's price: Σ_{i∈j} P_i(γ_j) = D_j − b_j,
        # solved on the piecewise-linear curve itself (robust where every DG is at a bound)
        ps, ws = _scales(p, seg, np.clip(u, p.p_min, p.p_max), D, gamma)
        roots, reach = _price_for_output(p, act_pm != 0, D - b, gamma, rtol * ws)
        pin = (act_pm != 0) & reach
        ks = np.flatnonzero(act_ug)
        eta = np.zeros(mu)
        if len(ks):
            rest = ~pin
            Wr = W[rest][:, ks]
            M = Wr.T @ (kappa[rest, None] * Wr)
            target = np.where(act_ug[ks] > 0, p.ug_max[ks], p.ug_min[ks])
            rhs = Wr.T @ (a[rest] - kappa[rest] * c[rest]) + W[pin][:, ks].T @ b[pin] - target
            eta[ks] = np.linalg.lstsq(M, rhs, rcond=None)[0] if M.size else 0.0
        base = c + W @ eta
        new = base.copy()
        new[pin] = roots[pin]
        nu_s = np.where(pin, new - base, 0.0)
        gamma = new
        # the primal this γ implies, and the active-set update it calls for
        P = np.clip((gamma[p.dg_subgrid] - p.beta) / two_a, p.p_min, p.p_max)
        P_M = D - p.subgrid_sum(P)
        PUG = W.T @ P_M
        ps, ws = _scales(p, seg, P, P_M, gamma)
        tp, tw = rtol * ps, rtol * ws
        new_pm, new_ug = act_pm.copy(), act_ug.copy()
        new_pm[(act_pm != 0) & ~reach] = 0  # a limit P_M cannot reach never binds
        new_pm[(act_pm > 0) & (nu_s < -tp) & ~fixed_pm] = 0
        new_pm[(act_pm < 0) & (nu_s > tp) & ~fixed_pm] = 0
        new_ug[(act_ug > 0) & (eta < -tp) & ~fixed_ug] = 0
        new_ug[(act_ug < 0) & (eta > tp) & ~fixed_ug] = 0
        with np.errstate(invalid="ignore"):
            v_pm = np.where(act_pm == 0, np.maximum(P_M - p.pm_max, p.pm_min - P_M), -np.inf)
            v_ug = np.where(act_ug == 0, np.maximum(PUG - p.ug_max, p.ug_min - PUG), -np.inf)
        add_pm, add_ug = v_pm > tw, v_ug > tw
        if one_at_a_time and (np.any(add_pm) or np.any(add_ug)):
            # only the most violated limit: without a solver's start, adding every
            # violated one at once can bind more limits than P_M has freedom for
            worst = max(float(np.max(v_pm, initial=-np.inf)), float(np.max(v_ug, initial=-np.inf)))
            add_pm &= v_pm == worst
            add_ug &= (v_ug == worst) & ~np.any(add_pm)
        new_pm[add_pm] = np.where(P_M > p.pm_max, 1, -1)[add_pm]
        new_ug[add_ug] = np.where(PUG > p.ug_max, 1, -1)[add_ug]
        u = (gamma[p.dg_subgrid] - p.beta) / two_a
        side_new = np.where((u > p.p_min) & (u < p.p_max), 0,
                            np.where(u >= p.p_max, 1, -1)).astype(np.int8)
        # a DG whose unclipped output sits on its limit (to rounding) may be called either
        material = (side_new != side) & (np.abs(u - np.clip(u, p.p_min, p.p_max)) > tw)
        met = np.all(np.abs(PUG[ks] - np.where(act_ug[ks] > 0, p.ug_max[ks], p.ug_min[ks]))
                     <= tw) if len(ks) else True
        stable = (np.array_equal(new_pm, act_pm) and np.array_equal(new_ug, act_ug)
                  and not np.any(material) and met)
        act_pm, act_ug = new_pm, new_ug
        if stable:
            converged = True
            break
    g = gamma[p.dg_subgrid]
    P = np.clip((g - p.beta) / two_a, p.p_min, p.p_max)
    P_M = D - p.subgrid_sum(P)
    lam = two_a * P + p.beta
    u = (g - p.beta) / two_a
    mu_lo = np.where(u <= p.p_min, np.maximum(lam - g, 0.0), 0.0)
    mu_hi = np.where(u >= p.p_max, np.maximum(g - lam, 0.0), 0.0)
    # the multiplier of a binding limit sits on the side that binds (its sign error, if
    # any, shows in dual_feasibility); a fixed exchange's goes by its sign
    def on_hi(act, v, fixed):
        return (act != 0) & np.where(fixed, v > 0, act > 0)
    nu = {"pm_max": np.where(on_hi(act_pm, nu_s, fixed_pm), nu_s, 0.0),
          "pm_min": np.where((act_pm != 0) & ~on_hi(act_pm, nu_s, fixed_pm), -nu_s, 0.0),
          "ug_max": np.where(on_hi(act_ug, eta, fixed_ug), eta, 0.0),
          "ug_min": np.where((act_ug != 0) & ~on_hi(act_ug, eta, fixed_ug), -eta, 0.0)}
    side_end = np.where((u > p.p_min) & (u < p.p_max), 0, np.where(u >= p.p_max, 1, -1))
    changed = int(np.sum(side_end != start[0]) + np.sum(act_pm != start[1])
                  + np.sum(act_ug != start[2]))
    return Polished(P, P_M, gamma, mu_lo, mu_hi, nu, it, converged, changed)
