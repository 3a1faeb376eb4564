"""The ground truth's result: :class:`DispatchResult`, the centralized optimum of one segment."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..model.problem import Problem, Segment
from .kkt import KKT

__all__ = ["DispatchResult"]


@dataclass(frozen=True, eq=False)
class DispatchResult:
    """The centralized optimum of one segment's data.

    Attributes are per DG (``P``, ``lam``, ``mu_lo``, ``mu_hi``: (n,)), per subgrid
    (``P_M``, ``gamma``, ``D``: (m,)) and per UG (``P_UG``: (μ,)), in file order.

    ``status`` is edopt's own, in cvxpy's words: ``optimal`` when edopt's residuals
    (``kkt``) are within :data:`~edopt.optimum.kkt.KKT_RTOL` of the data's scale whatever the
    solver said, ``optimal_inaccurate`` when no route got there (``warnings`` says why),
    ``infeasible`` only with a reason edopt checked (``message``).  ``solver`` names what
    produced the accepted point (a cvxpy solver, ``analytic`` or ``active-set``),
    ``route`` how (e.g. ``CLARABEL+polish``), ``solver_status`` that solver's own status,
    and ``attempts`` every route tried with its outcome.
    """

    problem: Problem = field(repr=False)
    t: float
    status: str
    solver: str
    objective: float
    P: np.ndarray
    P_M: np.ndarray
    gamma: np.ndarray
    mu_lo: np.ndarray
    mu_hi: np.ndarray
    kkt: KKT
    build_time: float = 0.0
    solve_time: float = 0.0
    message: str = ""
    nu: dict = field(default_factory=dict)  # coupled-limit multipliers: pm_min, pm_max (m,), ug_min, ug_max (μ,)
    route: str = ""
    solver_status: str = ""
    warnings: tuple[str, ...] = ()
    attempts: tuple[dict, ...] = ()
    polish_time: float = 0.0

    @property
    def lam(self) -> np.ndarray:
        """Marginal costs λ_i = 2α_i P_i + β_i [$/kWh]."""
        return 2 * self.problem.alpha * self.P + self.problem.beta

    @property
    def segment(self) -> Segment:
        return self.problem.segment_at(self.t)

    @property
    def D(self) -> np.ndarray:
        """Total load per subgrid D_j [kW]."""
        return self.problem.subgrid_sum(self.segment.loads)

    @property
    def P_UG_split(self) -> np.ndarray:
        """(m, μ) exchange between subgrid j and UG k: P_UG,k,j = w_jk P_M,j (Problem p2)."""
        return self.segment.W * self.P_M[:, None]

    @property
    def P_UG(self) -> np.ndarray:
        """UG outputs P_UG,k = Σ_j w_jk P_M,j [kW]."""
        return self.segment.W.T @ self.P_M

    @property
    def ok(self) -> bool:
        """A point is there to use: ``optimal`` or ``optimal_inaccurate`` (the best point
        any route gave, with ``warnings``); the stages that read the ground truth (plan,
        verify) take both, and say which it was."""
        return self.status in ("optimal", "optimal_inaccurate")

    @property
    def solved(self) -> bool:
        """Status ``optimal`` exactly: edopt's residuals are within tolerance.  What
        ``edopt solve``'s exit 0 means (``optimal_inaccurate`` exits 1, as its help says)."""
        return self.status == "optimal"

    def to_dict(self) -> dict:
        p = self.problem
        lam = self.lam
        return {
            "status": self.status, "message": self.message, "solver": self.solver,
            "route": self.route, "solver_status": self.solver_status,
            "warnings": list(self.warnings), "t": self.t, "objective": self.objective,
            "build_time": self.build_time, "solve_time": self.solve_time,
            "polish_time": self.polish_time,
            "subgrids": [{"name": nm, "gamma": self.gamma[j], "P_M": self.P_M[j],
                          "D": self.D[j]} for j, nm in enumerate(p.subgrid_names)],
            "dgs": [{"name": nm, "subgrid": p.subgrid_names[p.dg_subgrid[i]], "P": self.P[i],
                     "marginal_cost": lam[i]} for i, nm in enumerate(p.dg_names)],
            "utility_grids": [{"name": nm, "P": self.P_UG[k]} for k, nm in enumerate(p.ug_names)],
            "kkt": self.kkt.to_dict(),
            "attempts": [dict(a) for a in self.attempts],
        }
