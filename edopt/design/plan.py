"""The plan: everything decided before the scheme runs, once, per segment between events.

``plan(problem)`` walks the problem's segments and, for each, records the data in force,
the centralized optimum (cvxpy ground truth, with the coupled limits), the point the
scheme can reach (the optimum *without* the limits on P_M and on the UG outputs, which
the scheme cannot see), the targets Wρ (eq. (MCc)) and Wᵀ P_M*, the communication
weights Ω and R chosen by the event's weight rule, their certificates against this
segment's own targets, and every decision with its reason.  Every execution model
(the continuous loop of :mod:`edopt.run.continuous`, later sampled or message-passing agents)
runs *the same* plan; verification reads its optimum; nothing downstream re-solves or
re-designs.

The weight rules at an event (``fixed | redesign | explicit | renormalize | local``,
with link failures and repairs) are one registry, :data:`edopt.design.events.RULES`;
their meaning is documented there.  ``plan`` looks the event's rule up, hands it the
segment's context, and certifies what it returns against the segment's targets.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp

from ..optimum.result import DispatchResult
from ..optimum.solvers import DEFAULT_SOLVER  # the ground truth's default solver (re-exported)
from ..errors import DesignError
from ..model.problem import Problem, Segment
from ..model.scales import invariant_drift_tolerance
from .certificate import EIG_AUTO_MAX, Certificate, carry_rho, certify
from .events import Decision, RuleContext, remember, rule_for
from .plug import Handover, certify_active, handover_of, reachable, segment_optimum
from .weights import GraphDesign

__all__ = ["Plan", "SegmentPlan", "Decision", "plan", "with_ground_truth", "conditioning_warning",
           "EIG_CHECK_MAX_PLAN", "DEFAULT_SOLVER"]

#: Largest m for which the plan's certificates run the dense eigen checks (spectral
#: abscissa, Perron vector): the certificates' default; above it the structural verdict
#: (Ω >= 0, (sle), reachability) and the Collatz–Wielandt bracket decide.
EIG_CHECK_MAX_PLAN = EIG_AUTO_MAX


@dataclass(frozen=True, eq=False)
class SegmentPlan:
    """The plan of one segment ``[t_start, t_end)``.

    Attributes
    ----------
    segment : Segment
        The data in force (prices, loads, W, the event's weight rule).
    optimum : DispatchResult or None
        The centralized ground truth (cvxpy) with every limit; None when the plan was
        built with ``ground_truth=False``.
    reachable : DispatchResult
        The analytic optimum without the coupled limits: the point the scheme is built to
        reach (its MC targets are W_jρ by construction, eq. (ci)).
    omega, R : GraphDesign
        The weights in force on 𝒜 and G.
    cert_omega, cert_R : Certificate
        Their certificates against *this* segment's targets Wρ and Wᵀ P_M* (a ``fixed``
        weight after a price change fails here).
    decisions : tuple of Decision
    warnings : tuple of str
    """

    segment: Segment
    optimum: DispatchResult | None = field(repr=False)
    reachable: DispatchResult = field(repr=False)
    omega: GraphDesign = field(repr=False)
    R: GraphDesign = field(repr=False)
    cert_omega: Certificate = field(repr=False)
    cert_R: Certificate = field(repr=False)
    decisions: tuple[Decision, ...] = ()
    warnings: tuple[str, ...] = ()
    handover: Handover | None = None  # the estimator correction at a join/leave (design.plug)

    @property
    def index(self) -> int:
        return self.segment.index

    @property
    def target_prices(self) -> np.ndarray:
        """The MC targets W ρ [$/kWh] (eq. (MCc))."""
        return self.segment.target_prices

    @property
    def ug_target(self) -> np.ndarray:
        """The UG targets Wᵀ P_M* [kW] of the reachable point (R's Perron vector)."""
        return self.reachable.P_UG

    @property
    def unreachable(self) -> dict | None:
        """Where coupled limits bind at the optimum: how far it is from what the scheme can
        reach (None when none bind or there is no ground truth)."""
        o, free = self.optimum, self.reachable
        p = free.problem
        if o is None or not p.has_coupled_limits or not o.ok:
            return None
        dg = np.abs(o.gamma - free.gamma)
        j = int(np.argmax(dg))
        if dg[j] <= 1e-9:
            return None
        binding = []
        for lims, vals, names, what in ((("pm_min", "pm_max"), o.P_M, p.subgrid_names, "P_M of"),
                                        (("ug_min", "ug_max"), o.P_UG, p.ug_names, "output of UG")):
            for lim_name in lims:
                lim = getattr(p, lim_name)
                for k in np.flatnonzero(np.isclose(vals, lim, rtol=0.0, atol=1e-6)):
                    binding.append(f"{what} {names[k]!r} at {lim[k]:g} kW")
        return {"t_start": self.segment.t_start, "t_end": self.segment.t_end,
                "binding": binding, "gamma_gap": float(dg[j]),
                "gamma_gap_at": p.subgrid_names[j], "gamma": float(o.gamma[j]),
                "W_rho": float(free.gamma[j]), "cost_optimum": o.objective,
                "cost_scheme_target": free.objective,
                "P_M_gap": float(np.max(np.abs(o.P_M - free.P_M)))}

    def to_dict(self) -> dict:
        s = self.segment
        return {"index": s.index, "t_start": s.t_start, "t_end": s.t_end, "weights": s.weights,
                "target_prices": s.target_prices, "ug_target": self.ug_target,
                "omega": {"objective": self.omega.objective, "method": self.omega.method,
                          "rho": self.omega.rho, "certificate": self.cert_omega.to_dict()},
                "R": {"objective": self.R.objective, "method": self.R.method,
                      "rho": self.R.rho, "certificate": self.cert_R.to_dict()},
                "optimum": None if self.optimum is None else
                {"status": self.optimum.status, "solver": self.optimum.solver,
                 "objective": self.optimum.objective, "kkt_worst": self.optimum.kkt.worst},
                "decisions": [d.to_dict() for d in self.decisions],
                "warnings": list(self.warnings), "unreachable": self.unreachable,
                **({"handover": self.handover.to_dict()} if self.handover else {})}


@dataclass(frozen=True, eq=False)
class Plan:
    """The designed scheme for a problem: one :class:`SegmentPlan` per segment."""

    problem: Problem = field(repr=False)
    segments: tuple[SegmentPlan, ...]
    objective: str
    solver: str | None
    warnings: tuple[str, ...]
    build_time: float = 0.0

    @property
    def unreachable(self) -> list[dict]:
        return [u for u in (s.unreachable for s in self.segments) if u is not None]

    @property
    def has_ground_truth(self) -> bool:
        return all(s.optimum is not None for s in self.segments)

    def segment(self, index: int) -> SegmentPlan:
        return self.segments[index]

    def to_dict(self) -> dict:
        return {"problem": self.problem.name, "objective": self.objective,
                "solver": self.solver, "warnings": list(self.warnings),
                "segments": [s.to_dict() for s in self.segments]}


def _slow_warnings(seg, out) -> list[str]:
    """A certified design whose slowest mode cannot decay within the segment: stable, so
    the certificate passes, but its time constant 1/rate exceeds the segment's length
    (the mode keeps more than e⁻¹ of its start at the next event), so the scheme cannot
    settle there whatever the horizon's checks find."""
    span = seg.t_end - seg.t_start
    msgs = []
    for graph, gd in (("Ω", out.omega), ("R", out.R)):
        rate = gd.certificate.rate
        if rate is not None and rate > 0 and np.isfinite(span) and rate * span < 1.0:
            msgs.append(f"t = {seg.t_start:g} s: {graph}'s slowest mode decays at {rate:.3g} 1/s "
                        f"(time constant {1 / rate:.3g} s), longer than the segment "
                        f"({span:g} s): certified stable, but it cannot settle before the next event")
    return msgs


def _unbalanced_warning(p: Problem) -> str | None:
    if p.cluster_balanced.all():
        return None
    bad = [p.subgrid_names[j] for j in np.flatnonzero(~p.cluster_balanced)]
    return ("intra-cluster digraph not balanced (1ᵀL_j != 0) in subgrid(s) "
            + ", ".join(map(repr, bad[:10])) + ": the estimator's invariant "
            "𝒬ᵀ(χ − ΔP) + P_M is not conserved, so P_M need not converge to the "
            "power mismatch and the subgrid need not balance")


#: Warn when the rounding drift predicted by :func:`conditioning_warning` exceeds this
#: fraction of that tolerance (the measured drift is 1–7 times the prediction).
DRIFT_WARN_FRACTION = 0.1


def conditioning_warning(p: Problem) -> str | None:
    """A warning when double precision alone may fail VF11 (issue 25, item 8): the loop's
    rates scale with K = max(K1, K2), so rounding drifts the estimator invariant by about
    ε·K·T·max_j |D_j| over a segment of T seconds (measured within ×7 of that on paper
    Case 1 with K1 = 1e6, 1e9 and a horizon of 1e12 s; the committed problems stay more
    than 200 times below the threshold).  The worst segment is named; None when it is
    more than :data:`DRIFT_WARN_FRACTION` below the tolerance."""
    K = max(p.K1, p.K2)
    worst = None
    for seg in p.segments:
        D = float(np.max(np.abs(p.subgrid_sum(seg.loads)), initial=0.0))
        T = seg.t_end - seg.t_start
        est = float(np.finfo(float).eps) * K * T * D
        tol = invariant_drift_tolerance(p, seg.loads)  # VF11's default tolerance
        if est > DRIFT_WARN_FRACTION * tol and (worst is None or est / tol > worst[0]):
            worst = (est / tol, seg, T, est, tol)
    if worst is None:
        return None
    _, seg, T, est, tol = worst
    return (f"conditioning: max(K1, K2)·T = {K:g} × {T:g} s = {K * T:.3g} in the segment from "
            f"t = {seg.t_start:g} s, so double-precision rounding alone may drift the "
            f"estimator invariant by about ε·K·T·max|D| = {est:.2g} kW, against VF11's default "
            f"tolerance {tol:.2g} kW: a VF11 FAIL there may be conditioning, not the scheme; "
            "lower K1/K2 or the horizon (rescale the time unit)")


def plan(problem: Problem, *, objective: str | None = None, solver: str | None = None,
         ground_truth: bool = True) -> Plan:
    """Design the scheme for every segment of ``problem`` (see the module docstring).

    Parameters
    ----------
    problem : Problem
    objective : str, optional
        Weight-design objective for the initial design and every ``redesign`` (default:
        the file's ``[weights] objective``).
    solver : str, optional
        The ground truth's cvxpy solver (default :data:`DEFAULT_SOLVER`).
    ground_truth : bool
        Solve the centralized optimum of each segment (needed by verification; a
        simulation alone does not need it).

    Returns
    -------
    Plan

    Raises
    ------
    DesignError
        The initial weights cannot be designed (graph not strongly connected, a UG target
        <= 0 at t = 0, infeasible bounds).
    OptionError
        Unknown objective or solver.
    """
    t0 = time.perf_counter()
    p = problem
    # the same gate as `edopt validate`: what cannot be designed fails here, named
    errors = [d for d in p.diagnose() if d.severity == "error"]
    if errors:
        raise DesignError("; ".join(map(str, errors)), records=[d.issue for d in errors])
    solver = solver or DEFAULT_SOLVER
    objective = objective or p.weights.objective
    eig = p.m <= EIG_CHECK_MAX_PLAN
    warnings: list[str] = []
    for w in (_unbalanced_warning(p), conditioning_warning(p)):
        if w:
            warnings.append(w)
    segs: list[SegmentPlan] = []
    om = R = None
    A_prev, G_prev = p.A, p.G
    mem_om = mem_R = None  # each edge's last weight while up (set by the first segment)
    for seg in p.segments:
        reach = reachable(p, seg)
        A_seg, G_seg = p.adjacency(seg)
        seg_warn: list[str] = []
        if seg.links_changed:
            seg_warn += [f"t = {seg.t_start:g} s: {d.message}" for d in p.diagnose_links(seg)
                         if d.severity == "warning"]
        ctx = RuleContext(p, seg, objective, eig, reach.P_UG, A_seg, G_seg, A_prev, G_prev,
                          om, R, mem_om, mem_R)
        out = rule_for(seg)(ctx)
        om, R = out.omega, out.R
        seg_warn += out.warnings
        seg_warn += _slow_warnings(seg, out)
        if seg.index == 0:
            mem_om, mem_R = sp.csr_array(om.weights), sp.csr_array(R.weights)
        mem_om, mem_R = remember(mem_om, A_seg, om.weights), remember(mem_R, G_seg, R.weights)
        A_prev, G_prev = A_seg, G_seg
        warnings += seg_warn
        segs.append(_segment_plan(ctx, out, reach, solver if ground_truth else None,
                                  tuple(seg_warn)))
    return Plan(p, tuple(segs), objective, solver.upper() if ground_truth else None, tuple(warnings),
                time.perf_counter() - t0)


def _segment_plan(ctx: RuleContext, out, reach: DispatchResult, solver: str | None,
                  warnings: tuple[str, ...]) -> SegmentPlan:
    """The segment's plan: the rule's weights certified against this segment's targets on
    the graphs in force, and the ground truth solved by ``solver`` (None: not solved)."""
    p, seg = ctx.problem, ctx.segment
    om, R = out.omega, out.R
    cert_om = carry_rho(certify_active(seg, ctx.A, om.weights, seg.target_prices, om.rho,
                                       p.pinned, K=p.K1, eig_check=ctx.eig_check),
                        om.certificate)
    cert_R = carry_rho(certify(ctx.G, R.weights, ctx.ug_target, R.rho, p.ug_pinned, K=p.K2,
                               eig_check=True), R.certificate)
    if seg.partial:  # the design's own certificate: on the subgrids in the scheme too
        om = replace(om, certificate=cert_om)
    opt = segment_optimum(p, seg, solver) if solver is not None else None
    return SegmentPlan(seg, opt, reach, om, R, cert_om, cert_R, out.decisions, warnings,
                       handover_of(seg))


def with_ground_truth(pl: Plan, *, solver: str | None = None) -> Plan:
    """The same plan (same weights, decisions, certificates) with each segment's
    centralized optimum solved by ``solver`` (default :data:`DEFAULT_SOLVER`)."""
    solver = solver or DEFAULT_SOLVER
    p = pl.problem
    segs = tuple(replace(s, optimum=segment_optimum(p, s.segment, solver))
                 for s in pl.segments)
    return replace(pl, segments=segs, solver=solver.upper())
