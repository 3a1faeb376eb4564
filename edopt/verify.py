"""Verification: the simulated scheme against the centralized optimum, segment by segment.

For each segment between events, the centralized optimum of that segment's data (cvxpy,
Clarabel by default) is compared with the simulated state at the segment's end (just
before the next event).  Every check has a stable code, a value, a tolerance and a
verdict; a failed check is a finding, never an exception.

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
                               tolerance is the segment's length (inf: never settled)
VF09    omega_certificate      ‖(𝒜∘Ω)v − ρv‖∞/‖ρv‖∞ for the Ω in force and this segment's
                               v = Wρ; fails also if not irreducible or not Hurwitz
VF10    R_certificate          the same for R, G, ℋ and v = Wᵀ P_M*
VF11    invariant_drift        max over the segment of |𝒬ᵀ(χ − ΔP) + P_M − its start| [kW]
VF12    ground_truth_kkt       the centralized solve's own worst KKT residual (relative)
VF13    coupled_limits         max violation of the P_M and UG-output limits [kW] (0 when
                               the problem has none)
======  =====================  ==========================================================

With limits on P_M or on the UG outputs (the coupled constraints) the optimum's γ_j is
no longer W_jρ where a limit binds, while the scheme's MC targets are W_jρ by
construction (eq. (ci)) and it has no input for those limits: it converges to the
optimum *without* them.  VF01/VF03/VF13 then fail by exactly that distance, and
:attr:`Verification.unreachable` quantifies it.  That is a limitation of the scheme.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .centralized import DispatchResult, solve_centralized
from .errors import OptionError
from .problem import Problem
from .simulate import Trajectory, simulate

__all__ = ["CHECKS", "DEFAULT_TOLERANCES", "Check", "SegmentVerification", "Verification",
           "verify", "parse_tolerances"]

#: code -> (name, unit, message template)
CHECKS: dict[str, tuple[str, str, str]] = {
    "VF01": ("mc_consensus", "$/kWh", "MC multi-consensus error max|λ_i − γ_j|"),
    "VF02": ("dg_output", "kW", "DG output error max|P_i − P_i*|"),
    "VF03": ("exchange_power", "kW", "exchange power error max|P_M,j − P_M,j*|"),
    "VF04": ("balance", "kW", "subgrid supply–demand imbalance max|ΣP_i + P_M,j − D_j|"),
    "VF05": ("ug_allocation", "kW", "UG allocation error max|P_UG,k − Σ_j w_jk P_M,j|"),
    "VF06": ("ug_optimum", "kW", "UG output error to the optimum max|P_UG,k − P_UG,k*|"),
    "VF07": ("estimator", "kW", "estimated mismatch max|χ_i| (should → 0)"),
    "VF08": ("settling", "s", "settling time into a 1 % band (tolerance: the segment's length)"),
    "VF09": ("omega_certificate", "", "Ω certificate residual for this segment's target Wρ"),
    "VF10": ("R_certificate", "", "R certificate residual for this segment's target Wᵀ P_M*"),
    "VF11": ("invariant_drift", "kW", "drift of the estimator invariant 𝒬ᵀ(χ − ΔP) + P_M"),
    "VF12": ("ground_truth_kkt", "", "worst relative KKT residual of the centralized solve"),
    "VF13": ("coupled_limits", "kW", "violation of the limits on P_M and on UG outputs"),
}
#: Default tolerances: a converged, correct design passes them by orders of magnitude
#: (paper Case 1: VF01 ~1e-12, VF03 ~1e-9).  VF08 uses the segment's length.
DEFAULT_TOLERANCES: dict[str, float] = {
    "VF01": 1e-6, "VF02": 1e-4, "VF03": 1e-4, "VF04": 1e-4, "VF05": 1e-4, "VF06": 1e-4,
    "VF07": 1e-4, "VF09": 1e-9, "VF10": 1e-9, "VF11": 1e-6, "VF12": 1e-7, "VF13": 1e-4,
}
SETTLING_BAND = 0.01
_NAME_TO_CODE = {v[0]: k for k, v in CHECKS.items()}


def parse_tolerances(items) -> dict[str, float]:
    """``["NAME=VALUE", ...]`` (NAME a code like VF01 or a name like mc_consensus)."""
    out = {}
    for it in items or ():
        if "=" not in it:
            raise OptionError(f"--tol: expected NAME=VALUE, found {it!r}")
        k, v = it.split("=", 1)
        code = _code(k.strip())
        try:
            val = float(v)
        except ValueError:
            raise OptionError(f"--tol {k}: expected a number, found {v!r}") from None
        if not val >= 0:
            raise OptionError(f"--tol {k}: must be >= 0, found {v!r}")
        out[code] = val
    return out


def _code(key: str) -> str:
    k = key.upper()
    if k in CHECKS:
        return k
    if key in _NAME_TO_CODE:
        return _NAME_TO_CODE[key]
    raise OptionError(f"unknown check {key!r}; codes: {', '.join(CHECKS)}; names: "
                      f"{', '.join(_NAME_TO_CODE)}")


@dataclass(frozen=True)
class Check:
    code: str
    name: str
    value: float
    tolerance: float
    passed: bool
    ignored: bool = False
    where: str = ""  # the agent/subgrid/UG where the worst value occurs

    def to_dict(self) -> dict:
        return {"code": self.code, "name": self.name, "value": self.value,
                "tolerance": self.tolerance, "passed": self.passed, "ignored": self.ignored,
                "where": self.where}


@dataclass(frozen=True, eq=False)
class SegmentVerification:
    index: int
    t_start: float
    t_end: float
    weights: str
    checks: tuple[Check, ...]
    optimum: DispatchResult = field(repr=False)

    @property
    def passed(self) -> bool:
        return all(c.passed or c.ignored for c in self.checks)

    def check(self, code: str) -> Check:
        return next(c for c in self.checks if c.code == code)

    def to_dict(self) -> dict:
        return {"index": self.index, "t_start": self.t_start, "t_end": self.t_end,
                "weights": self.weights, "passed": self.passed,
                "checks": [c.to_dict() for c in self.checks]}


@dataclass(frozen=True, eq=False)
class Verification:
    problem: Problem = field(repr=False)
    segments: tuple[SegmentVerification, ...]
    trajectory: Trajectory = field(repr=False)
    tolerances: dict
    ignored: tuple[str, ...]
    solver: str

    @property
    def passed(self) -> bool:
        return all(s.passed for s in self.segments)

    @property
    def failures(self) -> list[tuple[SegmentVerification, Check]]:
        return [(s, c) for s in self.segments for c in s.checks if not c.passed and not c.ignored]

    def worst(self) -> tuple[SegmentVerification, Check]:
        """The most telling check: the failed one furthest over its tolerance (value /
        tolerance), preferring the physical errors (VF01–VF07, VF11, VF12) to settling and
        certificates; when all pass, the physical check closest to its tolerance."""
        physical = {"VF01", "VF02", "VF03", "VF04", "VF05", "VF06", "VF07", "VF11", "VF12"}

        def ratio(c: Check) -> float:
            if not np.isfinite(c.value):
                return np.inf
            return c.value / c.tolerance if c.tolerance > 0 else (np.inf if c.value > 0 else 0.0)
        pairs = [(s, c) for s in self.segments for c in s.checks if not c.ignored]
        for pool in ([sc for sc in pairs if not sc[1].passed and sc[1].code in physical],
                     [sc for sc in pairs if not sc[1].passed],
                     [sc for sc in pairs if sc[1].code in physical], pairs):
            if pool:
                return max(pool, key=lambda sc: ratio(sc[1]))
        return self.segments[0], self.segments[0].checks[0]

    @property
    def unreachable(self) -> list[dict]:
        """Per segment where coupled limits bind: how far the optimum is from what the
        scheme can reach (the optimum without those limits).  Empty when none bind."""
        from .centralized import analytic_optimum

        p = self.problem
        out = []
        if not p.has_coupled_limits:
            return out
        for s in self.segments:
            o = s.optimum
            if not o.ok:
                continue
            free = analytic_optimum(p, t=s.t_start, ignore_coupled=True)
            dg = np.abs(o.gamma - free.gamma)
            j = int(np.argmax(dg))
            if dg[j] <= 1e-9:
                continue
            binding = [f"P_M of {p.subgrid_names[k]!r} at {lim:g} kW" for k, lim in
                       [(k, p.pm_min[k]) for k in np.flatnonzero(np.isclose(o.P_M, p.pm_min, atol=1e-6))]
                       + [(k, p.pm_max[k]) for k in np.flatnonzero(np.isclose(o.P_M, p.pm_max, atol=1e-6))]]
            binding += [f"output of UG {p.ug_names[k]!r} at {lim:g} kW" for k, lim in
                        [(k, p.ug_min[k]) for k in np.flatnonzero(np.isclose(o.P_UG, p.ug_min, atol=1e-6))]
                        + [(k, p.ug_max[k]) for k in np.flatnonzero(np.isclose(o.P_UG, p.ug_max, atol=1e-6))]]
            out.append({"t_start": s.t_start, "t_end": s.t_end, "binding": binding,
                        "gamma_gap": float(dg[j]), "gamma_gap_at": p.subgrid_names[j],
                        "gamma": float(o.gamma[j]), "W_rho": float(free.gamma[j]),
                        "cost_optimum": o.objective, "cost_scheme_target": free.objective,
                        "P_M_gap": float(np.max(np.abs(o.P_M - free.P_M)))})
        return out

    @property
    def settling_time(self) -> float:
        """The largest VF08 value over the segments [s]."""
        return max(s.check("VF08").value for s in self.segments)

    def to_dict(self) -> dict:
        return {"problem": self.problem.name, "passed": self.passed, "solver": self.solver,
                "tolerances": self.tolerances, "ignored": list(self.ignored),
                "warnings": list(self.trajectory.warnings),
                "unreachable": self.unreachable,
                "segments": [s.to_dict() for s in self.segments]}


def _worst(values, names) -> tuple[float, str]:
    values = np.abs(np.asarray(values, float))
    if values.size == 0:
        return 0.0, ""
    k = int(np.nanargmax(values)) if np.any(np.isfinite(values)) else 0
    return float(values[k]), str(names[k])


def verify(problem: Problem, *, tolerances: dict | None = None, ignore=(),
           solver: str = "CLARABEL", objective: str | None = None,
           trajectory: Trajectory | None = None) -> Verification:
    """Simulate (unless ``trajectory`` is given) and check every segment (see module doc)."""
    p = problem
    tol = dict(DEFAULT_TOLERANCES)
    tol.update({_code(k): float(v) for k, v in (tolerances or {}).items()})
    ignored = tuple(sorted({_code(c) for c in ignore}))
    tr = trajectory if trajectory is not None else simulate(p, objective=objective)
    seg_of_col = tr._segment_of_column()
    segs = []
    for run in tr.segments:
        seg = run.segment
        opt = solve_centralized(p, t=seg.t_start, solver=solver)
        n, m = p.n, p.m
        x = run.state_end
        lam, chi, PM, PUG = x[:n], x[n:2 * n], x[2 * n:2 * n + m], x[2 * n + m:]
        P = p.output(lam)  # the DGs' actual (clipped) outputs
        D = p.subgrid_sum(seg.loads)
        vals = {
            "VF01": _worst(lam - opt.gamma[p.dg_subgrid], p.dg_names),
            "VF02": _worst(P - opt.P, p.dg_names),
            "VF03": _worst(PM - opt.P_M, p.subgrid_names),
            "VF04": _worst(p.subgrid_sum(P) + PM - D, p.subgrid_names),
            "VF05": _worst(PUG - seg.W.T @ PM, p.ug_names),
            "VF06": _worst(PUG - opt.P_UG, p.ug_names),
            "VF07": _worst(chi, p.dg_names),
            "VF09": (run.cert_omega.residual, "" if run.cert_omega.ok else _cert_why(run.cert_omega)),
            "VF10": (run.cert_R.residual, "" if run.cert_R.ok else _cert_why(run.cert_R)),
            "VF11": (run.invariant_drift, ""),
            "VF12": (opt.kkt.worst if opt.ok else np.inf, opt.status),
            "VF13": _worst(np.concatenate([
                np.maximum(p.pm_min - PM, 0) + np.maximum(PM - p.pm_max, 0),
                np.maximum(p.ug_min - PUG, 0) + np.maximum(PUG - p.ug_max, 0)]),
                list(p.subgrid_names) + list(p.ug_names)),
        }
        cols = np.flatnonzero(seg_of_col == seg.index)
        vals["VF08"] = (_settling(p, tr, cols, opt, seg.t_start), "")
        checks = []
        for code in CHECKS:
            value, where = vals[code]
            t = (seg.t_end - seg.t_start) if code == "VF08" else tol[code]
            ok = bool(np.isfinite(value) and value <= t)
            if code == "VF09":
                ok = ok and run.cert_omega.ok
            if code == "VF10":
                ok = ok and run.cert_R.ok
            if code == "VF08":
                ok = bool(value < t)
            checks.append(Check(code, CHECKS[code][0], float(value), float(t), ok,
                                code in ignored, where))
        segs.append(SegmentVerification(seg.index, seg.t_start, seg.t_end, seg.weights,
                                        tuple(checks), opt))
    return Verification(p, tuple(segs), tr, tol, ignored, solver)


def _cert_why(c) -> str:
    why = []
    if c.residual > c.residual_tol:
        why.append("target is not the Perron vector")
    if not c.irreducible:
        why.append("support not strongly connected")
    if c.hurwitz is False:
        why.append("not Hurwitz")
    if not c.reachable:
        why.append("an agent hears no pinned agent")
    return "; ".join(why)


def _settling(p: Problem, tr: Trajectory, cols, opt: DispatchResult, t0: float) -> float:
    """First time (from t0) after which λ, P_M, P_UG stay within 1 % of the optimum's scale."""
    if len(cols) == 0:
        return np.inf
    g = opt.gamma[p.dg_subgrid]
    e_lam = np.max(np.abs(tr.lam[:, cols] - g[:, None]), axis=0) / max(np.max(np.abs(g)), 1e-12)
    e_pm = np.max(np.abs(tr.P_M[:, cols] - opt.P_M[:, None]), axis=0) / max(np.max(np.abs(opt.P_M)), 1e-12)
    e_ug = np.max(np.abs(tr.P_UG[:, cols] - opt.P_UG[:, None]), axis=0) / max(np.max(np.abs(opt.P_UG)), 1e-12)
    err = np.maximum(np.maximum(e_lam, e_pm), e_ug)
    outside = np.flatnonzero(err > SETTLING_BAND)
    times = tr.time[cols]
    if len(outside) == 0:
        return 0.0
    last = outside[-1]
    if last == len(cols) - 1:
        return np.inf
    return float(times[last + 1] - t0)
