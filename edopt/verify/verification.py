"""Verification: a run of the scheme against the plan's ground truth, segment by segment.

``verify(plan, trajectory)`` runs every check of :mod:`edopt.verify.checks` on every segment:
the plan's centralized optimum of that segment's data against the run's state at the
segment's end (just before the next event).  Every check has a stable code, a value, a
tolerance and a verdict; a failed check is a finding, never an exception.

With limits on P_M or on the UG outputs (the coupled constraints) the optimum's γ_j is
no longer W_jρ where a limit binds, while the scheme's MC targets are W_jρ by
construction (eq. (ci)) and it has no input for those limits: it converges to the
optimum *without* them.  VF01/VF03/VF13 then fail by exactly that distance, and
:attr:`Verification.unreachable` (from the plan) quantifies it.  That is a limitation of
the scheme.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .checks import (CHECKS, DEFAULT_TOLERANCES, PHYSICAL, SETTLING_BAND, SegmentContext,
                     argmax_first, check_code, parse_tolerances)
from .rounding import printed_rounding
from ..errors import OptionError
from ..model.problem import Problem
from ..run.trajectory import Trajectory

__all__ = ["CHECKS", "DEFAULT_TOLERANCES", "SETTLING_BAND", "Check", "SegmentVerification",
           "Verification", "verify", "parse_tolerances"]


@dataclass(frozen=True)
class Check:
    code: str
    name: str
    value: float
    tolerance: float
    passed: bool
    ignored: bool = False
    where: str = ""  # the agent/subgrid/UG where the worst value occurs, or why it fails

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
    optimum: object = field(repr=False)  # the plan's DispatchResult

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
    plan: object = field(default=None, repr=False)
    #: per segment, what rounding the printed weights can explain (:mod:`.rounding`), or None
    rounding: tuple | None = field(default=None, repr=False)

    @property
    def passed(self) -> bool:
        return all(s.passed for s in self.segments)

    @property
    def failures(self) -> list[tuple[SegmentVerification, Check]]:
        return [(s, c) for s in self.segments for c in s.checks if not c.passed and not c.ignored]

    def worst(self) -> tuple[SegmentVerification, Check]:
        """The most telling check: the failed one furthest over its tolerance (value /
        tolerance), preferring the physical errors (VF01–VF07, VF11–VF14) to settling and
        certificates; when all pass, the physical check closest to its tolerance.

        Ties (ratios within :data:`~edopt.verify.checks.TIE_RTOL` of the largest, e.g. VF05
        and VF06 when the UG outputs miss both references by the same amount) go to the
        lowest code, then the earliest segment (:func:`~edopt.verify.checks.argmax_first`
        over the pool in that order), so the choice does not flip on arithmetic noise."""
        def ratio(c: Check) -> float:
            if not np.isfinite(c.value):
                return np.inf
            return c.value / c.tolerance if c.tolerance > 0 else (np.inf if c.value > 0 else 0.0)
        pairs = [(s, c) for s in self.segments for c in s.checks if not c.ignored]
        for pool in ([sc for sc in pairs if not sc[1].passed and sc[1].code in PHYSICAL],
                     [sc for sc in pairs if not sc[1].passed],
                     [sc for sc in pairs if sc[1].code in PHYSICAL], pairs):
            if pool:
                pool = sorted(pool, key=lambda sc: (sc[1].code, sc[0].index))
                return pool[argmax_first([ratio(c) for _, c in pool])]
        return self.segments[0], self.segments[0].checks[0]

    @property
    def unreachable(self) -> list[dict]:
        """Per segment where coupled limits bind: how far the optimum is from what the
        scheme can reach (the optimum without those limits).  Empty when none bind."""
        return self.plan.unreachable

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


def verify(plan, trajectory: Trajectory, *, tolerances: dict | None = None,
           ignore=()) -> Verification:
    """Check a run of the scheme against the plan's ground truth (see the module doc).

    A stage that takes the results of the two before it and builds neither:
    :func:`edopt.pipeline.verify_problem` chains plan → run → verify from a problem.

    Parameters
    ----------
    plan : Plan
        The plan that was run, with its ground truth (``edopt.plan(problem)``; a plan built
        with ``ground_truth=False`` gets it from :func:`edopt.design.plan.with_ground_truth`).
    trajectory : Trajectory
        The run of that plan (any execution model).
    tolerances : dict, optional
        Overrides, keyed by code or name (``{"VF01": 1e-8}``).
    ignore : iterable of str
        Checks kept in the report but out of the verdict.

    Raises
    ------
    OptionError
        ``plan`` is not a Plan, has no ground truth, or is not the plan the trajectory ran.
    """
    from ..design.plan import Plan

    if not isinstance(plan, Plan):
        raise OptionError(f"verify: expected the Plan that was run, found {type(plan).__name__} "
                          "(edopt.pipeline.verify_problem chains plan → run → verify from a problem)")
    if not isinstance(trajectory, Trajectory):
        raise OptionError(f"verify: expected the Trajectory of the run, found {type(trajectory).__name__}")
    if not plan.has_ground_truth:
        raise OptionError("verify: the plan has no ground truth (built with ground_truth=False); "
                          "add it with edopt.design.plan.with_ground_truth(plan)")
    pl = plan
    ran = getattr(trajectory, "plan", None)
    if ran is not None and ran is not pl and not all(
            a.omega is b.omega and a.R is b.R for a, b in zip(ran.segments, pl.segments, strict=True)):
        raise OptionError("verify: the trajectory ran another plan (other weights) than the "
                          "one given; verify the plan it ran (trajectory.plan)")
    p = pl.problem
    tol = dict(DEFAULT_TOLERANCES)
    tol.update({check_code(k): float(v) for k, v in (tolerances or {}).items()})
    ignored = tuple(sorted({check_code(c) for c in ignore}))
    tr = trajectory
    seg_of_col = tr.segment_of_column()
    segs = []
    for sp_, run in zip(pl.segments, tr.segments, strict=True):
        seg = sp_.segment
        ctx = SegmentContext(p, sp_, run, tr, np.flatnonzero(seg_of_col == seg.index))
        checks = []
        for code, spec in CHECKS.items():
            t = tol.get(code, spec.tolerance)
            if callable(t):
                t = t(ctx)
            value, ok, where = spec.fn(ctx, t)
            checks.append(Check(code, spec.name, float(value), float(t), bool(ok),
                                code in ignored, where))
        segs.append(SegmentVerification(seg.index, seg.t_start, seg.t_end, seg.weights,
                                        tuple(checks), sp_.optimum))
    return Verification(p, tuple(segs), tr, tol, ignored, pl.solver, pl, printed_rounding(pl))

