"""The one result layout of every execution model: :class:`Trajectory` and its segments.

The continuous model (:mod:`edopt.run.continuous`), the sampled model
(:mod:`edopt.run.sampled`) and the mango agents (:mod:`edopt.run.agents`) all return a
:class:`Trajectory`: per-agent series (k, T) on one time grid, one :class:`SegmentRun` per
segment of the plan, and what the run found (warnings, saturated DGs, switches).
Imports only :mod:`edopt.model` and :mod:`edopt.errors`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import OptionError
from ..model.problem import Problem

__all__ = ["LIMIT_TOL", "SegmentRun", "Trajectory"]

#: Tolerance [kW] before an unclipped output counts as past a limit (saturated).
LIMIT_TOL = 1e-6


@dataclass(frozen=True, eq=False)
class SegmentRun:
    """One segment as run: its plan (data, weights, certificates), the invariant's drift
    over the segment and the state just before the segment ends (x(t_end⁻))."""

    plan: object = field(repr=False)  # SegmentPlan
    invariant_drift: float  # max_t ‖I(t) − I(t_start)‖∞ over the segment [kW]
    state_end: np.ndarray

    @property
    def segment(self):
        return self.plan.segment

    @property
    def omega(self):
        return self.plan.omega

    @property
    def R(self):
        return self.plan.R

    @property
    def cert_omega(self):
        return self.plan.cert_omega

    @property
    def cert_R(self):
        return self.plan.cert_R


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A run of the scheme: ``time`` (T,), per-agent series (k, T), in file order.

    At an event time the grid holds two columns with the same time: the state just before
    the event, then just after.  :meth:`at` returns the state just before an event.  Every
    execution model returns this layout.
    """

    problem: Problem = field(repr=False)
    time: np.ndarray
    lam: np.ndarray
    chi: np.ndarray
    P_M: np.ndarray
    P_UG: np.ndarray
    segments: tuple[SegmentRun, ...]
    warnings: tuple[str, ...]
    method: str
    wall_time: float
    saturated: int = 0  # number of DGs that reach a limit at some time
    switches: int = 0  # saturation switches located by the piecewise-linear propagation
    plan: object = field(default=None, repr=False)  # the Plan that was run
    execution: dict = field(default_factory=lambda: {"model": "continuous"})

    @property
    def P(self) -> np.ndarray:
        """DG outputs P_i = clip((λ_i − β_i)/(2α_i), p_min, p_max) [kW], (n, T)."""
        return self.problem.output(self.lam)

    @property
    def loads(self) -> np.ndarray:
        """(n, T) bus loads in force at each column (pre-event columns: old loads)."""
        out = np.empty_like(self.lam)
        for k, seg in enumerate(self.segment_of_column()):
            out[:, k] = self.problem.segments[seg].loads
        return out

    def segment_of_column(self) -> np.ndarray:
        """(T,) index of the segment each column belongs to (a pre-event column: the old)."""
        starts = np.array([s.segment.t_start for s in self.segments])
        idx = np.searchsorted(starts, self.time, side="right") - 1
        dup = np.zeros(len(self.time), bool)
        dup[:-1] = self.time[:-1] == self.time[1:]
        return np.where(dup, idx - 1, idx)

    @property
    def balance(self) -> np.ndarray:
        """(m, T) supply–demand balance Σ_{i∈j} P_i + P_M,j − D_j [kW]."""
        p = self.problem
        return np.stack([p.subgrid_sum(c) for c in (self.P - self.loads).T], axis=1) + self.P_M

    def _state(self, k: int) -> dict:
        return {"t": float(self.time[k]), "lambda": self.lam[:, k], "P": self.P[:, k],
                "chi": self.chi[:, k], "P_M": self.P_M[:, k], "P_UG": self.P_UG[:, k]}

    def at(self, t: float) -> dict:
        """The state at time t (just before an event at t), interpolation-free: t must be
        a time of the trajectory (pass it to :func:`edopt.run.continuous.simulate` as a requested time)."""
        hits = np.flatnonzero(np.isclose(self.time, t, rtol=0, atol=1e-9))
        if len(hits) == 0:
            raise OptionError(f"t = {t!r} is not a simulated time; request it with "
                              "simulate(..., times=[...])")
        return self._state(int(hits[0]))

    def final(self) -> dict:
        return self._state(len(self.time) - 1)

    @property
    def invariant_drift(self) -> float:
        return max(s.invariant_drift for s in self.segments)

    def to_dict(self, times=()) -> dict:
        """JSON-safe summary: the run, its segments, and the states at ``times`` (the
        final state when empty)."""
        states = [self.at(t) for t in times] or [self.final()]
        return {"problem": self.problem.name, "method": self.method,
                "wall_time": self.wall_time, "invariant_drift": self.invariant_drift,
                "warnings": list(self.warnings),
                "segments": [{"t_start": r.segment.t_start, "t_end": r.segment.t_end,
                              "weights": r.segment.weights,
                              "certificate_omega_ok": r.cert_omega.ok,
                              "certificate_R_ok": r.cert_R.ok,
                              "invariant_drift": r.invariant_drift} for r in self.segments],
                "states": states}
