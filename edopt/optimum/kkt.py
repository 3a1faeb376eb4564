"""KKT residuals of a dispatch: edopt's own test that a point is the optimum.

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

The active-set polish that makes a solver's point exact is :mod:`edopt.optimum.polish`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ..model.problem import Problem, Segment

__all__ = ["KKT", "KKT_RTOL", "kkt_residuals", "residual_scales"]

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


def residual_scales(problem: Problem, seg: Segment, P, P_M, gamma, *, lam=None, D=None,
                    c=None) -> tuple[float, float]:
    """``price_scale`` [$/kWh] and ``power_scale`` [kW] of a point (see :class:`KKT`); NaN
    for a point with NaN entries.  ``lam``, ``D``, ``c`` (λ of P, the subgrid loads, Wρ)
    when the caller has them already."""
    c = seg.W @ seg.prices if c is None else c
    lam = 2 * problem.alpha * P + problem.beta if lam is None else lam
    D = problem.subgrid_sum(seg.loads) if D is None else D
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


def _complementarity(mult, s) -> float:
    """max |multiplier · slack|; an absent limit (slack inf) carries no multiplier: 0 where
    the multiplier is 0, inf where it is not (never inf·0)."""
    with np.errstate(invalid="ignore"):
        fin = np.isfinite(s)
        if fin.all():  # every limit present (the common case for DG limits): no masking
            return float(np.max(np.abs(mult * s), initial=0))
        prod = np.where(fin, mult * s, np.where(mult == 0, 0.0, np.inf))
    return float(np.max(np.abs(prod), initial=0))


def _max(x) -> float:
    return float(np.max(x, initial=0))


def kkt_residuals(problem: Problem, t: float, P, P_M, gamma, mu_lo, mu_hi, nu=None) -> KKT:
    """KKT residuals of a candidate primal-dual point (absolute, see :class:`KKT`).

    ``nu`` holds the coupled-limit multipliers (``pm_min``, ``pm_max`` (m,), ``ug_min``,
    ``ug_max`` (μ,)), entering P_M's stationarity c_j − γ_j − ν_lo,j + ν_hi,j
    + Σ_k w_jk (η_hi,k − η_lo,k) = 0.

    Each residual is one pass or a few over the DGs (no concatenated copies; a DG's
    violation max(p_min − P, P − p_max, 0) is the sum of the two one-sided violations, as
    p_min <= p_max), so the check costs a few times the closed form it certifies.
    """
    p = problem
    seg = p.segment_at(t)
    P, P_M, gamma = (np.asarray(x, float) for x in (P, P_M, gamma))
    mu_lo, mu_hi = np.asarray(mu_lo, float), np.asarray(mu_hi, float)
    nu = nu or {}
    zm, zu = np.zeros(p.m), np.zeros(p.mu)
    n_lo, n_hi = nu.get("pm_min", zm), nu.get("pm_max", zm)
    e_lo, e_hi = nu.get("ug_min", zu), nu.get("ug_max", zu)
    c0 = seg.W @ seg.prices
    c = c0 - n_lo + n_hi + seg.W @ (e_hi - e_lo)
    D = p.subgrid_sum(seg.loads)
    lam = 2 * p.alpha * P + p.beta
    g = gamma[p.dg_subgrid]
    stat = max(_max(np.abs(lam - g - mu_lo + mu_hi)), _max(np.abs(c - gamma)))
    bal = _max(np.abs(p.subgrid_sum(P) + P_M - D))
    PUG = seg.W.T @ P_M
    bounds = _nan_max([_max(p.p_min - P), _max(P - p.p_max),
                       _max(np.maximum(p.pm_min - P_M, 0) + np.maximum(P_M - p.pm_max, 0)),
                       _max(np.maximum(p.ug_min - PUG, 0) + np.maximum(PUG - p.ug_max, 0))])
    mults = (mu_lo, mu_hi, n_lo, n_hi, e_lo, e_hi)
    lows = [float(np.min(x, initial=0)) for x in mults]
    dual = float("nan") if any(np.isnan(lows)) else max(0.0, -min(lows))
    with np.errstate(invalid="ignore"):  # an absent limit: slack +inf (x finite)
        s_dg = (P - p.p_min, p.p_max - P)
        s_pm = (P_M - p.pm_min, p.pm_max - P_M)
        s_ug = (PUG - p.ug_min, p.ug_max - PUG)
    comp = 0.0
    for mult, sl in zip(mults, s_dg + s_pm + s_ug):
        comp = max(comp, _complementarity(mult, sl))
    coupled_mults = (n_lo, n_hi, e_lo, e_hi)
    if any(np.any(x != 0) for x in coupled_mults):
        kap_m, kap_u = _sensitivity(p, seg.W)
    else:  # κ·0 = 0 for every (finite) κ: the natural map is min(slack, 0)
        kap_m, kap_u = 0.0, 0.0
    natural = 0.0
    with np.errstate(invalid="ignore"):
        for mult, sl, kap in zip(coupled_mults, s_pm + s_ug, (kap_m, kap_m, kap_u, kap_u)):
            natural = max(natural, _max(np.abs(np.minimum(sl, kap * mult))))
    proj = np.abs(P - np.clip((g - p.beta) / (2 * p.alpha), p.p_min, p.p_max))
    projection = max(_max(proj), natural)
    ps, ws = residual_scales(p, seg, P, P_M, gamma, lam=lam, D=D, c=c0)
    return KKT(stat, bal, bounds, dual, comp, ps, ws, projection)
