"""The analytic optimum: the closed form of the KKT conditions (eq. (MCc)) without coupled limits."""
from __future__ import annotations

import time

import numpy as np

from ..errors import OptionError
from ..model.problem import Problem
from .kkt import kkt_closed_form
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
    p = problem
    seg = p.segment_at(t)
    gamma = np.array(seg.blended_prices)  # γ_j = W_jρ (eq. (MCc)), the result's own copy
    g = gamma[p.dg_subgrid]
    P = np.subtract(g, p.beta)  # clip((γ_j − β_i)/(2α_i), p_min, p_max) in place
    P /= p.alpha_twice
    np.maximum(P, p.p_min, out=P)
    np.minimum(P, p.p_max, out=P)
    sum_P = p.subgrid_sum(P)
    P_M = p.subgrid_loads(seg) - sum_P  # P_M,j = D_j − Σ_{i∈j} P_i
    lam = p.alpha_twice * P
    lam += p.beta
    (mu_lo, at_lo), (mu_hi, at_hi) = _bound_multipliers(p, P, lam, g)
    # α_iP_i² + β_iP_i = P_i(λ_i + β_i)/2: two dot products, no temporary
    obj = float(0.5 * (P @ lam + p.beta @ P) + gamma @ P_M)
    # the residuals this construction fixes (bounds, complementarity, projection, dual
    # feasibility: exactly 0) are not recomputed; the rest as kkt_residuals computes them
    kkt = kkt_closed_form(p, t, P, P_M, gamma, mu_lo, mu_hi, lam=lam, g=g, at_lo=at_lo,
                          at_hi=at_hi, sum_P=sum_P, overwrite_lam=True)
    return DispatchResult(p, t, "optimal", "analytic", obj, P, P_M, gamma, mu_lo,
                          mu_hi, kkt, 0.0, time.perf_counter() - t0, route="analytic")


def _bound_multipliers(p: Problem, P, lam, g):
    """((μ_lo, DGs at p_min), (μ_hi, DGs at p_max)): μ_lo = max(λ − γ, 0) where P is at
    p_min, μ_hi = max(γ − λ, 0) where it is at p_max, 0 elsewhere; only the DGs at a
    limit are visited (none, often)."""
    out = []
    for at, sign in ((np.flatnonzero(P <= p.p_min), 1.0), (np.flatnonzero(P >= p.p_max), -1.0)):
        mu = np.zeros(p.n)
        if len(at):
            mu[at] = np.maximum(sign * (lam[at] - g[at]), 0.0)
        out.append((mu, at))
    return out[0], out[1]
