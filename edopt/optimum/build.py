"""The centralized cluster ED problem as a cvxpy model, built and not solved.

Problem (eqs. (costfi), (balancej)), for the data in force at a time t::

    minimise   Σ_i (α_i P_i² + β_i P_i) + Σ_j (W_j ρ) P_M,j
    subject to D_j − Σ_{i∈j} P_i − P_M,j = 0        (multiplier γ_j)
               p_min,i <= P_i <= p_max,i           (multipliers μ_lo,i, μ_hi,i >= 0)

plus optional limits on P_M,j and on the UG outputs (the coupled limits).  The balance is
written ``D − 𝒬ᵀP − P_M == 0`` so that cvxpy's dual value is +γ_j (with
``𝒬ᵀP + P_M == D`` it would be −γ_j): stationarity in P_M,j gives γ_j = W_j ρ
(eq. (MCc)), and in P_i gives λ_i = 2α_iP_i + β_i = γ_j + μ_lo,i − μ_hi,i.

Building the model (:func:`build_model`) is kept apart from solving it
(:mod:`edopt.optimum.solve`), so tests can inspect it (``is_dcp()``, ``is_qp()``).

The cost is written ``α @ square(P)``: cvxpy hands the QP solver P's n variables and a
diagonal quadratic form (at 10^5 DGs 125 k variables, 225 k rows, 325 k nonzeros for
Clarabel), where ``sum_squares(multiply(√α, P))`` adds n auxiliary variables and n rows
(225 k / 325 k / 525 k) for the same optimum.

The data enter as constants, not as cvxpy parameters: cvxpy 1.9's DPP path for a QP
extracts the objective's coefficients as a dense (variables × parameters) array
(``coeff_extractor``, "TODO keep sparse"), so a model with the loads and prices as
parameters takes seconds to compile at 10^4 DGs (a tenth of a second canonicalised with
constants) and does not fit in memory at 10^5, while a re-solve saves only milliseconds at
the paper's size.  A segment is re-canonicalised instead.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np

from ..model.problem import Problem

__all__ = ["CentralizedModel", "build_model"]


@dataclass(frozen=True, eq=False)
class CentralizedModel:
    """A built (not yet solved) cvxpy model of one segment."""

    problem: Problem
    t: float
    cvx: cp.Problem
    P: cp.Variable
    P_M: cp.Variable
    balance: cp.Constraint
    lower: cp.Constraint | None
    upper: cp.Constraint | None
    lower_idx: np.ndarray
    upper_idx: np.ndarray
    coupled: dict = field(default_factory=dict)  # name -> (constraint, index array)


def build_model(problem: Problem, *, t: float = 0.0) -> CentralizedModel:
    """Build the cvxpy model of the data in force at time t (eqs. (costfi), (balancej))."""
    seg = problem.segment_at(t)
    n, m = problem.n, problem.m
    P = cp.Variable(n, name="P")
    P_M = cp.Variable(m, name="P_M")
    c = seg.W @ seg.prices
    D = problem.subgrid_sum(seg.loads)
    cost = problem.alpha @ cp.square(P) + problem.beta @ P + c @ P_M
    balance = D - problem.Q.T @ P - P_M == 0
    cons = [balance]
    lo_idx = np.flatnonzero(np.isfinite(problem.p_min))
    hi_idx = np.flatnonzero(np.isfinite(problem.p_max))
    lower = upper = None
    if len(lo_idx):
        lower = P[lo_idx] >= problem.p_min[lo_idx]
        cons.append(lower)
    if len(hi_idx):
        upper = P[hi_idx] <= problem.p_max[hi_idx]
        cons.append(upper)
    coupled = {}
    PUG = seg.W.T @ P_M
    for key, lim, expr, sense in (("pm_min", problem.pm_min, P_M, ">="),
                                  ("pm_max", problem.pm_max, P_M, "<="),
                                  ("ug_min", problem.ug_min, PUG, ">="),
                                  ("ug_max", problem.ug_max, PUG, "<=")):
        idx = np.flatnonzero(np.isfinite(lim))
        if len(idx):
            con = expr[idx] >= lim[idx] if sense == ">=" else expr[idx] <= lim[idx]
            coupled[key] = (con, idx)
            cons.append(con)
    return CentralizedModel(problem, t, cp.Problem(cp.Minimize(cost), cons), P, P_M,
                            balance, lower, upper, lo_idx, hi_idx, coupled)
