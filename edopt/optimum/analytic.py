"""The analytic optimum: the closed form of the KKT conditions (eq. (MCc)) without coupled limits."""
from __future__ import annotations

import time

import numpy as np

from ..errors import OptionError
from ..model.problem import Problem
from .kkt import kkt_residuals
from .result import DispatchResult

__all__ = ["analytic_optimum"]


def analytic_optimum(problem: Problem, *, t: float = 0.0,
                     ignore_coupled: bool = False) -> DispatchResult:
    """The closed-form optimum from the KKT conditions (eq. (MCc)).

    Since P_M,j is free, stationarity in P_M,j fixes γ_j = W_j ρ; then each DG is at
    P_i = clip((γ_j − β_i)/(2α_i), p_min,i, p_max,i) and P_M,j = D_j − Σ_{i∈j} P_i.
    Bound multipliers: μ_lo = max(λ − γ, 0) at p_min, μ_hi = max(γ − λ, 0) at p_max.

    With limits on P_M or on the UG outputs there is no such closed form (γ_j ≠ W_jρ where
    one binds): an :class:`OptionError` unless ``ignore_coupled``, which gives the optimum
    *without* those limits — the point the distributed scheme is built to reach.
    """
    if problem.has_coupled_limits and not ignore_coupled:
        raise OptionError("no closed-form optimum with limits on P_M or on UG outputs; "
                          "use solve_centralized (cvxpy)")
    t0 = time.perf_counter()
    seg = problem.segment_at(t)
    gamma = seg.W @ seg.prices
    g = gamma[problem.dg_subgrid]
    P = np.clip((g - problem.beta) / (2 * problem.alpha), problem.p_min, problem.p_max)
    P_M = problem.subgrid_sum(seg.loads - P)
    lam = 2 * problem.alpha * P + problem.beta
    mu_lo = np.where(P <= problem.p_min, np.maximum(lam - g, 0.0), 0.0)
    mu_hi = np.where(P >= problem.p_max, np.maximum(g - lam, 0.0), 0.0)
    obj = float(np.sum(problem.alpha * P**2 + problem.beta * P) + gamma @ P_M)
    kkt = kkt_residuals(problem, t, P, P_M, gamma, mu_lo, mu_hi)
    return DispatchResult(problem, t, "optimal", "analytic", obj, P, P_M, gamma, mu_lo,
                          mu_hi, kkt, 0.0, time.perf_counter() - t0, route="analytic")
