"""The verification checks: one registry, each check registered once with its stable code.

A check is a function of one segment's :class:`SegmentContext` (the plan of the segment,
its ground truth, the state at the segment's end and the trajectory's columns in it) and
its tolerance; it returns ``(value, passed, where)``.  Facts (certificates, residuals) come
from earlier stages; the check alone decides pass or fail against *its* tolerance, so
``--tol`` and ``--ignore`` reach every check.

======  =====================  ==========================================================
code    name                   value (at the segment's end unless stated)
======  =====================  ==========================================================
VF01    mc_consensus           max_i |λ_i − γ_j| [$/kWh] (multi-consensus on W_jρ)
VF02    dg_output              max_i |P_i − P_i*| [kW]
VF03    exchange_power         max_j |P_M,j − P_M,j*| [kW]
VF04    balance                max_j |Σ_{i∈j} P_i + P_M,j − D_j| [kW]
VF05    ug_allocation          max_k |P_UG,k − Σ_j w_jk P_M,j| [kW] (tracks the VPP reference)
VF06    ug_optimum             max_k |P_UG,k − P_UG,k*| [kW]
VF07    estimator              max_i |χ_i| [kW] (χ → 0, Theorem TH21)
VF08    settling               time [s] after the segment's start from which λ, P_M and
                               P_UG stay within 1 % of their optimum's scale; the
                               default tolerance is the segment's length (inf: never)
VF09    omega_certificate      ‖(𝒜∘Ω)v − ρv‖∞/‖ρv‖∞ for the Ω in force and this segment's
                               v = Wρ; fails also if Ω has a negative entry, its support
                               is not strongly connected, an agent hears no pinned agent,
                               or the loop is not Hurwitz
VF10    R_certificate          the same for R, G, ℋ and v = Wᵀ P_M*
VF11    invariant_drift        max over the segment of |𝒬ᵀ(χ − ΔP) + P_M − its start| [kW];
                               tolerance max(1e-6 kW, 1e-10·max_j |D_j|); at a subgrid
                               join or leave also its jump across the event
                               (:mod:`edopt.verify.plug`)
VF12    ground_truth_kkt       the centralized solve's worst KKT residual over its scale
VF13    coupled_limits         max violation of the P_M and UG-output limits [kW] (0 when
                               the problem has none)
VF14    mc_containment         max_i distance of λ_i outside [min_k ρ_k, max_k ρ_k] [$/kWh]
                               (0 inside): each MC a convex combination of the UG prices,
                               as the paper's Table I and Conclusion claim; W_jρ is one
                               by construction (W's rows are convex), so the optimum
                               without coupled limits satisfies it
VF15    divergence             growth modulus of the error per step when the run stopped
                               diverging at or before the segment's end (sampled runs,
                               :mod:`edopt.run.sampled`); 0 when it did not; fails if it did
======  =====================  ==========================================================

A new check is one :func:`register` entry here plus its tests.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import numpy as np

from ..model.scales import invariant_drift_tolerance
from .plug import handover_jump
from ..errors import OptionError

__all__ = ["CheckSpec", "CHECKS", "DEFAULT_TOLERANCES", "SETTLING_BAND", "SegmentContext",
           "register", "check_code", "parse_tolerances", "PHYSICAL", "TIE_RTOL", "NOISE_FACTOR",
           "noise_floor", "argmax_first"]

#: Settling band of VF08: 1 % of the optimum's scale.
SETTLING_BAND = 0.01


class CheckSpec(NamedTuple):
    """A registered check: ``CHECKS[code]``.  The first three fields index as before
    (``CHECKS[code][1]`` is the unit)."""

    name: str
    unit: str
    message: str
    tolerance: object  # float, or a function of the SegmentContext (scale-aware defaults)
    physical: bool  # an error of the dispatch itself (preferred when naming the worst)
    fn: Callable


#: code -> CheckSpec, in report order.
CHECKS: dict[str, CheckSpec] = {}


def register(code: str, name: str, unit: str, message: str, *, tolerance: float | None,
             physical: bool = True):
    """Register ``fn(ctx, tol) -> (value, passed, where)`` under a stable code."""
    def deco(fn):
        if code in CHECKS:
            raise ValueError(f"check {code} registered twice")
        CHECKS[code] = CheckSpec(name, unit, message, tolerance, physical, fn)
        return fn
    return deco


@dataclass(frozen=True, eq=False)
class SegmentContext:
    """What a check may read about one segment (all computed by earlier stages)."""

    problem: object = field(repr=False)
    plan: object = field(repr=False)  # SegmentPlan
    run: object = field(repr=False)  # SegmentRun
    trajectory: object = field(repr=False)
    cols: np.ndarray  # the trajectory's columns in this segment

    @property
    def optimum(self):
        return self.plan.optimum

    @property
    def segment(self):
        return self.plan.segment

    @property
    def length(self) -> float:
        return self.segment.t_end - self.segment.t_start

    def state(self):
        """(λ, χ, P_M, P_UG, P) at the segment's end (P the clipped outputs).

        A subgrid out of the scheme in this segment (:mod:`edopt.design.plug`) is frozen
        and judged by no check: its entries are the optimum's (λ = γ, χ = 0, P_M, P), so
        every error there is 0."""
        p = self.problem
        n, m = p.n, p.m
        x = self.run.state_end
        lam, chi, PM, P = x[:n], x[n:2 * n], x[2 * n:2 * n + m], p.output(x[:n])
        if self.segment.partial and self.optimum is not None:
            on_dg, on = self.on_dg, np.asarray(self.segment.active, bool)
            opt = self.optimum
            lam = np.where(on_dg, lam, opt.gamma[p.dg_subgrid])
            chi, P = np.where(on_dg, chi, 0.0), np.where(on_dg, P, opt.P)
            PM = np.where(on, PM, opt.P_M)
        return lam, chi, PM, x[2 * n + m:], P

    @property
    def on_dg(self) -> np.ndarray:
        """(n,) bool: the DGs of the subgrids in the scheme in this segment."""
        act = self.segment.active
        return np.ones(self.problem.n, bool) if act is None else np.asarray(act, bool)[self.problem.dg_subgrid]


#: The one tie rule of every ``where`` (and of the worst check, :meth:`Verification.worst`,
#: and the report's largest value): values within TIE_RTOL of the largest, relatively, or
#: within an absolute ``atol`` (a check's noise floor, :data:`NOISE_FACTOR` × tolerance) are
#: a tie, broken by file order (then code, then segment).  1e-6 is the precision the JSON
#: and CSV files are written at (6 significant digits), far above the integrator's noise:
#: the four DGs of one subgrid share one MC at steady state only to ~5e-9 of the error
#: (case1-printed: VF01 4.2168953e-05 at DG3, DG2, DG4, DG1 in that order), so a 1e-9 rule
#: picked SG4.DG3 on one machine and SG4.DG2 on another.
TIE_RTOL = 1e-6
#: A check value below NOISE_FACTOR × its tolerance is arithmetic noise: it is written as
#: that floor ("< floor"), and differences below the floor do not decide a ``where``.
NOISE_FACTOR = 1e-3


def noise_floor(tol) -> float | None:
    """NOISE_FACTOR × ``tol`` (None without a finite positive tolerance)."""
    return tol * NOISE_FACTOR if tol is not None and np.isfinite(tol) and tol > 0 else None


def argmax_first(values, *, rtol: float = TIE_RTOL, atol: float = 0.0) -> int:
    """Index of the largest of ``values``, the first in file order among near-ties: every
    value >= top − max(rtol·|top|, atol) ties with the largest ``top``; NaN never wins (0
    for an empty or all-NaN input).

    Examples
    --------
    >>> argmax_first([1.0, 3.0, 3.0 * (1 + 1e-8), 2.0])
    1
    """
    values = np.asarray(values, float)
    if values.size == 0 or np.all(np.isnan(values)):
        return 0
    top = float(np.nanmax(values))
    thr = top - max(rtol * abs(top), atol) if np.isfinite(top) else top
    return int(np.argmax(values >= thr))


def _worst(values, names, tol: float | None = None) -> tuple[float, str]:
    """The largest |value| and its name (:func:`argmax_first`; differences below the noise
    floor of ``tol`` are ties)."""
    values = np.abs(np.asarray(values, float))
    if values.size == 0:
        return 0.0, ""
    k = argmax_first(values, atol=noise_floor(tol) or 0.0)
    return float(values[k]), str(names[k])


def _le(value: float, tol: float) -> bool:
    return bool(np.isfinite(value) and value <= tol)


def _error_check(code, name, unit, message, tolerance, compute):
    """A check whose value is the largest |error| over agents, passed when <= tol;
    ``compute(ctx)`` gives the errors and the agents' names (:func:`_worst` picks)."""
    @register(code, name, unit, message, tolerance=tolerance)
    def fn(ctx, tol):
        value, where = _worst(*compute(ctx), tol)
        return value, _le(value, tol), where
    return fn


_p = lambda c: c.problem  # noqa: E731
_error_check("VF01", "mc_consensus", "$/kWh", "MC multi-consensus error max|λ_i − γ_j|", 1e-6,
             lambda c: (c.state()[0] - c.optimum.gamma[_p(c).dg_subgrid], _p(c).dg_names))
_error_check("VF02", "dg_output", "kW", "DG output error max|P_i − P_i*|", 1e-4,
             lambda c: (c.state()[4] - c.optimum.P, _p(c).dg_names))
_error_check("VF03", "exchange_power", "kW", "exchange power error max|P_M,j − P_M,j*|", 1e-4,
             lambda c: (c.state()[2] - c.optimum.P_M, _p(c).subgrid_names))
_error_check("VF04", "balance", "kW", "subgrid supply–demand imbalance max|ΣP_i + P_M,j − D_j|",
             1e-4, lambda c: (_p(c).subgrid_sum(c.state()[4]) + c.state()[2]
                                    - _p(c).subgrid_sum(c.segment.loads), _p(c).subgrid_names))
_error_check("VF05", "ug_allocation", "kW", "UG allocation error max|P_UG,k − Σ_j w_jk P_M,j|",
             1e-4, lambda c: (c.state()[3] - c.segment.W.T @ c.state()[2], _p(c).ug_names))
_error_check("VF06", "ug_optimum", "kW", "UG output error to the optimum max|P_UG,k − P_UG,k*|",
             1e-4, lambda c: (c.state()[3] - c.optimum.P_UG, _p(c).ug_names))
_error_check("VF07", "estimator", "kW", "estimated mismatch max|χ_i| (should → 0)", 1e-4,
             lambda c: (c.state()[1], _p(c).dg_names))


@register("VF08", "settling", "s", "settling time into a 1 % band (tolerance: the segment's length)",
          tolerance=lambda ctx: ctx.length, physical=False)
def _settling(ctx, tol):
    """First time (from the segment's start) after which λ, P_M, P_UG stay within 1 % of
    the optimum's scale; inf when the last column is still outside."""
    p, tr, opt, cols = ctx.problem, ctx.trajectory, ctx.optimum, ctx.cols
    if len(cols) == 0:
        return np.inf, False, ""
    g = opt.gamma[p.dg_subgrid]

    def rel(X, ref):
        return np.max(np.abs(X[:, cols] - ref[:, None]), axis=0) / max(np.max(np.abs(ref)), 1e-12)
    lam, PM = tr.lam, tr.P_M
    if ctx.segment.partial:  # the subgrids in the scheme only
        on = np.asarray(ctx.segment.active, bool)
        lam, g, PM = lam[ctx.on_dg], g[ctx.on_dg], PM[on]
        opt_PM = opt.P_M[on]
    else:
        opt_PM = opt.P_M
    err = np.maximum(np.maximum(rel(lam, g), rel(PM, opt_PM)), rel(tr.P_UG, opt.P_UG))
    outside = np.flatnonzero(err > SETTLING_BAND)
    if len(outside) == 0:
        value = 0.0
    elif outside[-1] == len(cols) - 1:
        value = np.inf
    else:
        value = float(tr.time[cols][outside[-1] + 1] - ctx.segment.t_start)
    return value, bool(value < tol), ""


def _certificate_check(cert, tol) -> tuple[float, bool, str]:
    """The certificate's facts, decided against this check's tolerance on the residual."""
    why = []
    if not cert.residual <= tol:
        why.append("target is not the Perron vector")
    if not cert.nonnegative:
        why.append("negative weight")
    if not cert.irreducible:
        why.append("support not strongly connected")
    if cert.hurwitz is False:
        why.append("not Hurwitz")
    if not cert.reachable:
        why.append("an agent hears no pinned agent")
    return float(cert.residual), not why, "; ".join(why)


register("VF09", "omega_certificate", "", "Ω certificate residual for this segment's target Wρ",
         tolerance=1e-9, physical=False)(lambda ctx, tol: _certificate_check(ctx.plan.cert_omega, tol))
register("VF10", "R_certificate", "", "R certificate residual for this segment's target Wᵀ P_M*",
         tolerance=1e-9, physical=False)(lambda ctx, tol: _certificate_check(ctx.plan.cert_R, tol))


def _drift_tolerance(ctx) -> float:
    """:func:`edopt.model.scales.invariant_drift_tolerance` of the segment's loads."""
    return invariant_drift_tolerance(ctx.problem, ctx.segment.loads)


@register("VF11", "invariant_drift", "kW", "drift of the estimator invariant 𝒬ᵀ(χ − ΔP) + P_M",
          tolerance=_drift_tolerance)
def _drift(ctx, tol):
    """The drift within the segment; at a join or leave also the jump across the event
    (:func:`edopt.verify.plug.handover_jump`: the conserved quantity of the new set)."""
    v = float(ctx.run.invariant_drift)
    if ctx.segment.membership_changed:
        jump, where = handover_jump(ctx)
        if jump > v:
            return jump, _le(jump, tol), where
    return v, _le(v, tol), ""


@register("VF12", "ground_truth_kkt", "",
          "worst KKT residual of the centralized solve, each over its data scale",
          tolerance=1e-9)
def _kkt(ctx, tol):
    """The ground truth's own certificate: edopt's absolute KKT residuals (stationarity in
    $/kWh, balance/bounds/projection in kW, complementarity in $/h), each divided by the
    data's price or power scale; a polished point is at rounding level (~1e-13)."""
    opt = ctx.optimum
    if not opt.ok:
        return np.inf, False, f"{opt.status}: {opt.message}".rstrip(": ")
    v = float(opt.kkt.worst_scaled)
    route = getattr(opt, "route", opt.solver)
    return v, _le(v, tol), f"{route}; worst: {opt.kkt.worst_name}"


@register("VF13", "coupled_limits", "kW", "violation of the limits on P_M and on UG outputs",
          tolerance=1e-4)
def _coupled(ctx, tol):
    p = ctx.problem
    _, _, PM, PUG, _ = ctx.state()
    v, where = _worst(np.concatenate([
        np.maximum(p.pm_min - PM, 0) + np.maximum(PM - p.pm_max, 0),
        np.maximum(p.ug_min - PUG, 0) + np.maximum(PUG - p.ug_max, 0)]),
        list(p.subgrid_names) + list(p.ug_names), tol)
    return v, _le(v, tol), where


@register("VF14", "mc_containment", "$/kWh",
          "MC outside the UG price interval [min ρ, max ρ] (containment)", tolerance=1e-6)
def _containment(ctx, tol):
    """Largest excursion of any DG's MC outside [min ρ, max ρ] of the segment's prices."""
    p = ctx.problem
    lam = ctx.state()[0]
    rho = np.asarray(ctx.segment.prices, float)
    lo, hi = float(rho.min()), float(rho.max())
    above, below = lam - hi, lo - lam
    exc = np.maximum(np.maximum(above, below), 0.0)
    if ctx.segment.partial:  # the subgrids in the scheme only
        exc = np.where(np.asarray(ctx.segment.active, bool)[p.dg_subgrid], exc, 0.0)
    if exc.size == 0 or not np.any(exc > 0):
        return 0.0, True, ""
    i = argmax_first(exc, atol=noise_floor(tol) or 0.0)
    side = f"above max ρ = {hi:g}" if above[i] > 0 else f"below min ρ = {lo:g}"
    value = float(exc[i])
    return value, _le(value, tol), f"{p.subgrid_names[p.dg_subgrid[i]]} ({side} $/kWh)"


@register("VF15", "divergence", "", "the run diverged (growth modulus of the error per step)",
          tolerance=1.0)
def _divergence(ctx, tol):
    """A sampled run that stopped because its state exceeded the bound: fails with the
    growth modulus (finite), not with nan or overflow in the other checks."""
    tr = ctx.trajectory
    t = getattr(tr, "diverged_at", None)
    if t is None or t > ctx.segment.t_end + 1e-9 and ctx.segment.index < len(tr.segments) - 1:
        return 0.0, True, ""
    g = getattr(tr, "growth", None)
    g = float(g) if g is not None and np.isfinite(g) else float(np.finfo(float).max)
    return g, False, (f"run stopped at t = {t:g} s (max|x| > {getattr(tr, 'bound', np.inf):.3g}); "
                      f"error grows ×{g:.6g} per step")


#: Default tolerances that are plain numbers (VF08's is the segment's length, VF11's scales
#: with the loads: see their functions).  A converged, correct design passes them by orders
#: of magnitude (paper Case 1: VF01 ~1e-12, VF03 ~1e-9).
DEFAULT_TOLERANCES: dict[str, float] = {c: s.tolerance for c, s in CHECKS.items()
                                        if not callable(s.tolerance)}
#: The checks that measure the dispatch itself (preferred when naming the worst failure).
PHYSICAL = frozenset(c for c, s in CHECKS.items() if s.physical)
_NAME_TO_CODE = {s.name: c for c, s in CHECKS.items()}


def check_code(key: str) -> str:
    """The code of a check given by code (``VF01``, any case) or name (``mc_consensus``)."""
    k = key.upper()
    if k in CHECKS:
        return k
    if key in _NAME_TO_CODE:
        return _NAME_TO_CODE[key]
    raise OptionError(f"unknown check {key!r}; codes: {', '.join(CHECKS)}; names: "
                      f"{', '.join(_NAME_TO_CODE)}")


def parse_tolerances(items) -> dict[str, float]:
    """``["NAME=VALUE", ...]`` (NAME a code like VF01 or a name like mc_consensus)."""
    out = {}
    for it in items or ():
        if "=" not in it:
            raise OptionError(f"tolerance: expected NAME=VALUE, found {it!r}")
        k, v = it.split("=", 1)
        code = check_code(k.strip())
        try:
            val = float(v)
        except ValueError:
            raise OptionError(f"tolerance {k}: expected a number, found {v!r}") from None
        if not val >= 0:
            raise OptionError(f"tolerance {k}: must be >= 0, found {v!r}")
        out[code] = val
    return out
