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
    """max of the values, NaN if any is NaN; a zero is +0 (a violation −min(slack) of a
    slack at 0 is −0, which would print as "-0.0e+00")."""
    v = np.asarray(values, float)
    return float("nan") if np.isnan(v).any() else float(v.max()) + 0.0


def residual_scales(problem: Problem, seg: Segment, P, P_M, gamma, *, lam=None, D=None,
                    c=None, PUG=None, sum_abs_P=None, lam_absmax=None) -> tuple[float, float]:
    """``price_scale`` [$/kWh] and ``power_scale`` [kW] of a point (see :class:`KKT`); NaN
    for a point with NaN entries.  ``lam``, ``D``, ``c``, ``PUG``, ``sum_abs_P``,
    ``lam_absmax`` (λ of P, the subgrid loads, Wρ, Wᵀ P_M, Σ_{i∈j}|P_i|, max|λ|) when the
    caller has them already."""
    c = seg.blended_prices if c is None else c
    D = problem.subgrid_loads(seg) if D is None else D
    PUG = seg.W.T @ P_M if PUG is None else PUG
    if sum_abs_P is None:
        sum_abs_P = problem.subgrid_sum(np.abs(P))
    if lam_absmax is None:
        lam_absmax = _absmax(2 * problem.alpha * P + problem.beta if lam is None else lam)
    ps = max(1.0, _absmax(gamma), _absmax(c), lam_absmax)
    ws = max(1.0, _max(np.abs(D) + sum_abs_P), _absmax(P_M), _absmax(PUG))
    if not (np.isfinite(ps) and np.isfinite(ws)):  # a NaN point: its residuals say NaN
        return float("nan"), float("nan")
    return ps, ws


def _sensitivity(problem: Problem, W) -> tuple[np.ndarray, np.ndarray]:
    """κ [kW per $/kWh] of each P_M,j and each P_UG,k to its multiplier (for the natural map)."""
    movable = problem.p_min < problem.p_max
    kap = problem.subgrid_sum(np.where(movable, 1 / (2 * problem.alpha), 0.0))
    return kap, (W**2).T @ kap


def _complementarity(mult, s, out=None, lo=None, hi=None) -> float:
    """max |multiplier · slack|; an absent limit (slack inf) carries no multiplier: 0 where
    the multiplier is 0, inf where it is not (never inf·0).  ``out``: a work array of the
    same length for the product; ``lo``, ``hi``: the multiplier's min and max if known."""
    lo = float(np.min(mult, initial=0)) if lo is None else lo
    hi = float(np.max(mult, initial=0)) if hi is None else hi
    if lo == 0 == hi:  # zero throughout (a NaN fails this): nothing to pair
        return 0.0
    with np.errstate(invalid="ignore"):
        fin = np.isfinite(s)
        if fin.all():  # every limit present (the common case for DG limits): no masking
            return _absmax(np.multiply(mult, s, out=out))
        prod = np.where(fin, mult * s, np.where(mult == 0, 0.0, np.inf))
    return _absmax(prod)


def _max(x) -> float:
    return float(np.max(x, initial=0))


def _absmax(x) -> float:
    """max_i |x_i| in two reductions and no temporary (0 when empty, NaN if one is NaN)."""
    if x.size == 0:
        return 0.0
    return abs(max(-float(x.min()), float(x.max())))


def kkt_residuals(problem: Problem, t: float, P, P_M, gamma, mu_lo, mu_hi, nu=None, *,
                  lam=None, g=None) -> KKT:
    """KKT residuals of a candidate primal-dual point (absolute, see :class:`KKT`).

    ``nu`` holds the coupled-limit multipliers (``pm_min``, ``pm_max`` (m,), ``ug_min``,
    ``ug_max`` (μ,)), entering P_M's stationarity c_j − γ_j − ν_lo,j + ν_hi,j
    + Σ_k w_jk (η_hi,k − η_lo,k) = 0.  ``lam`` (λ_i = 2α_iP_i + β_i) and ``g`` (γ of each
    DG's subgrid) when the caller has them already, computed by these formulas from this P
    and γ (the analytic route does): they are not recomputed.

    Cost (issue 30): the per-DG residuals in one blocked pass (:func:`_dg_residuals`: a
    block's arrays stay in cache), a maximum of |x| as two reductions, a violation
    max(p_min − P) as −min(P − p_min) (exact: IEEE subtraction is antisymmetric), no
    complementarity product for a block whose multiplier is zero (an interior optimum),
    Σ_{i∈j}|P_i| = Σ_{i∈j}P_i when no P_i is negative, Wρ and the subgrid loads cached per
    segment.  The plain transcription this must equal is in ``tests/test_kkt_fast.py``.
    """
    P, P_M, gamma = (np.asarray(x, float) for x in (P, P_M, gamma))
    mu_lo, mu_hi = np.asarray(mu_lo, float), np.asarray(mu_hi, float)
    return _assemble(problem, t, P, P_M, gamma, nu,
                     _dg_residuals(problem, P, gamma, mu_lo, mu_hi, lam, g))


def kkt_closed_form(problem: Problem, t: float, P, P_M, gamma, mu_lo, mu_hi, *, lam, g,
                    at_lo, at_hi, sum_P=None, overwrite_lam: bool = False) -> KKT:
    """:func:`kkt_residuals` of the point :func:`~edopt.optimum.analytic.analytic_optimum`
    builds, bit for bit, without the per-DG passes whose result that construction fixes.

    The point is P = min(max((g − β)/(2α), p_min), p_max) (these operations, in this
    order), λ = 2αP + β, μ_lo = max(λ − g, 0) at ``at_lo`` (the DGs with P <= p_min) and 0
    elsewhere, μ_hi = max(g − λ, 0) at ``at_hi`` (P >= p_max) and 0 elsewhere, with
    p_min <= p_max (checked on load).  Then, in IEEE arithmetic:

    - projection: clip((g − β)/(2α)) − P repeats P's own operations: exactly 0;
    - bounds: max(x, p_min) >= p_min and min(·, p_max) >= p_min, so P − p_min >= 0 and
      P − p_max <= 0: violations 0;
    - complementarity: μ_lo ≠ 0 only where P = p_min, a slack of exactly 0 (and a
      multiplier 0 where a limit is absent, slack inf): every product 0;
    - dual feasibility: every multiplier is a max with 0.

    What is left is computed as :func:`kkt_residuals` does: the stationarity
    λ − g − μ_lo + μ_hi (its correction only at the DGs at a limit: x − 0 + 0 = x, up to
    the sign of a zero, which |·| drops), max|λ|, min P, and the balance, coupled-limit
    and scale terms of the subgrids; ``sum_P`` is Σ_{i∈j} P_i (:meth:`Problem.subgrid_sum`
    of this P) when the caller has it; ``overwrite_lam`` lets the stationarity be formed
    in λ's array (a caller that needs λ no more).  ``tests/test_kkt_fast.py`` asserts
    equality with :func:`kkt_residuals` field for field.
    """
    lam_absmax = _absmax(lam)
    b = np.subtract(lam, g, out=lam if overwrite_lam else None)
    if len(at_lo):
        b[at_lo] -= mu_lo[at_lo]
    if len(at_hi):
        b[at_hi] += mu_hi[at_hi]
    dg = {"stationarity": _absmax(b), "viol_lo": 0.0, "viol_hi": 0.0, "complementarity": 0.0,
          "projection": 0.0, "lam_absmax": lam_absmax,
          "P_min": float(P.min()) if len(P) else 0.0, "mu_lo_min": 0.0, "mu_hi_min": 0.0}
    return _assemble(problem, t, P, P_M, gamma, None, dg, sum_P)


def _assemble(p: Problem, t: float, P, P_M, gamma, nu, dg: dict, sum_P=None) -> KKT:
    """The KKT residuals from the per-DG part ``dg`` (:func:`_dg_residuals`) and the
    subgrid and UG terms (balance, coupled limits, scales); ``sum_P`` as in
    :func:`kkt_closed_form`."""
    seg = p.segment_at(t)
    nu = nu or {}
    c0 = seg.blended_prices
    if nu:
        zm, zu = np.zeros(p.m), np.zeros(p.mu)
        n_lo, n_hi = nu.get("pm_min", zm), nu.get("pm_max", zm)
        e_lo, e_hi = nu.get("ug_min", zu), nu.get("ug_max", zu)
        coupled_mults = (n_lo, n_hi, e_lo, e_hi)
        c = c0 - n_lo + n_hi + seg.W @ (e_hi - e_lo)
    else:
        c = c0
    D = p.subgrid_loads(seg)
    # the coupled multipliers are the zeros above when no nu is given: nothing to scan
    lows = [dg["mu_lo_min"], dg["mu_hi_min"]]
    lows += [float(np.min(x, initial=0)) for x in coupled_mults] if nu else []
    dual = float("nan") if any(np.isnan(lows)) else max(0.0, -min(lows))
    stat = max(dg["stationarity"], _absmax(c - gamma))
    sum_P = p.subgrid_sum(P) if sum_P is None else sum_P
    bal = _absmax(sum_P + P_M - D)
    PUG = seg.W.T @ P_M
    comp = dg["complementarity"]
    if not nu and not p.has_coupled_limits:
        # every coupled limit absent: each slack is x − (−inf) or inf − x, +inf for finite
        # x and NaN for x NaN or ±inf, so the violations below are 0, or NaN (one pass)
        viol_pm, viol_ug = (0.0 if np.isfinite(x).all() else float("nan") for x in (P_M, PUG))
    else:
        with np.errstate(invalid="ignore"):  # an absent limit: slack +inf (x finite)
            s_pm = (P_M - p.pm_min, p.pm_max - P_M)
            s_ug = (PUG - p.ug_min, p.ug_max - PUG)
        # a violation is the negative part of a slack (at most one side of a limit pair is
        # negative, as min <= max): max_j(max(−s_lo, 0) + max(−s_hi, 0)) = max(−min s_lo, −min s_hi, 0)
        viol_pm, viol_ug = (_nan_max([0.0] + [-float(np.min(x, initial=0)) for x in sl])
                            for sl in (s_pm, s_ug))
    bounds = _nan_max([dg["viol_lo"], dg["viol_hi"], viol_pm, viol_ug])
    if nu:
        comp = _nan_max([comp] + [_complementarity(mult, sl)
                                  for mult, sl in zip(coupled_mults, s_pm + s_ug)])
    if nu and any(np.any(x != 0) for x in coupled_mults):
        kap_m, kap_u = _sensitivity(p, seg.W)
        natural = 0.0
        with np.errstate(invalid="ignore"):
            for mult, sl, kap in zip(coupled_mults, s_pm + s_ug, (kap_m, kap_m, kap_u, kap_u)):
                natural = max(natural, _max(np.abs(np.minimum(sl, kap * mult))))
    else:  # κ·0 = 0 for every (finite) κ: the natural map is min(slack, 0), the violations
        natural = _nan_max([viol_pm, viol_ug])
    projection = max(dg["projection"], natural)
    sum_abs_P = sum_P if not dg["P_min"] < 0 else None
    ps, ws = residual_scales(p, seg, P, P_M, gamma, lam_absmax=dg["lam_absmax"], D=D, c=c0, PUG=PUG,
                             sum_abs_P=sum_abs_P)
    return KKT(stat, bal, bounds, dual, comp, ps, ws, projection)


#: DGs per block of the per-DG residuals: a block's dozen work arrays (~0.7 MB) stay in a
#: core's L2 cache, so each of the check's passes reads cache, not memory (issue 30).
KKT_BLOCK = 16384


def _dg_residuals(p: Problem, P, gamma, mu_lo, mu_hi, lam=None, g=None) -> dict:
    """The per-DG residuals, block by block (:data:`KKT_BLOCK` DGs): max|λ − γ − μ_lo + μ_hi|,
    the violations max(p_min − P) = −min(P − p_min) and max(P − p_max), complementarity
    with the DG limits, the projection |P − clip((γ_j − β_i)/(2α_i), p_min, p_max)| (the
    operations of ``np.clip``: max with p_min, then min with p_max), max|λ|, min P and the
    least entry of each multiplier.

    Every entry is the same floating-point operation as on the whole arrays and min/max
    are exact in any order, so the blocks change no bit of the answer; NaN anywhere gives
    NaN.  A block whose multiplier is zero throughout takes no complementarity pass.
    """
    n = len(P)
    B = max(1, min(KKT_BLOCK, n))
    lb, buf, ub = np.empty(B), np.empty(B), np.empty(B)
    keys = ("stat", "lo", "hi", "proj", "lam", "P", "mlo", "mhi")
    lows: dict[str, list] = {k: [0.0] if k in ("mlo", "mhi") else [] for k in keys}
    highs: dict[str, list] = {k: [] for k in keys}
    comp = [0.0]
    idx = p.dg_subgrid
    al2, be, pmin, pmax = p.alpha_twice, p.beta, p.p_min, p.p_max
    with np.errstate(invalid="ignore"):  # an absent limit: slack ±inf (P finite)
        for s in range(0, n, B):
            e = min(s + B, n)
            k = e - s
            Ps, b, u, ml, mh = P[s:e], buf[:k], ub[:k], mu_lo[s:e], mu_hi[s:e]
            gs = gamma[idx[s:e]] if g is None else g[s:e]
            if lam is None:
                ls = np.multiply(al2[s:e], Ps, out=lb[:k])
                ls += be[s:e]
            else:
                ls = lam[s:e]
            for key, x in (("mlo", ml), ("mhi", mh), ("lam", ls), ("P", Ps)):
                lows[key].append(x.min())
                highs[key].append(x.max())
            np.subtract(ls, gs, out=b)
            b -= ml
            b += mh
            lows["stat"].append(b.min())
            highs["stat"].append(b.max())
            np.subtract(Ps, pmin[s:e], out=b)
            lows["lo"].append(b.min())
            comp.append(_complementarity(ml, b, u, lows["mlo"][-1], highs["mlo"][-1]))
            np.subtract(Ps, pmax[s:e], out=b)
            highs["hi"].append(b.max())
            comp.append(_complementarity(mh, np.negative(b, out=b), u, lows["mhi"][-1],
                                         highs["mhi"][-1]))
            np.subtract(gs, be[s:e], out=b)
            b /= al2[s:e]
            np.maximum(b, pmin[s:e], out=b)
            np.minimum(b, pmax[s:e], out=b)
            b -= Ps
            lows["proj"].append(b.min())
            highs["proj"].append(b.max())

    def lo_(key):  # min over blocks (NaN if one is NaN; 0 for no DG)
        return float(np.min(lows[key])) if lows[key] else 0.0

    def hi_(key):
        return float(np.max(highs[key])) if highs[key] else 0.0

    def absmax(key):
        return abs(max(-lo_(key), hi_(key)))

    def positive_part(x):
        return x if np.isnan(x) else max(0.0, x)
    return {"stationarity": absmax("stat"), "viol_lo": positive_part(-lo_("lo")),
            "viol_hi": positive_part(hi_("hi")), "complementarity": _nan_max(comp),
            "projection": absmax("proj"), "lam_absmax": absmax("lam"), "P_min": lo_("P"),
            "mu_lo_min": lo_("mlo"), "mu_hi_min": lo_("mhi")}
