"""The active-set polish that makes a dispatch exact (a primal-dual active-set method).

Given γ, the optimal outputs are P_i(γ) = clip((γ_j − β_i)/2α_i, p_min,i, p_max,i), so
P_M,j(γ_j) = D_j − Σ_{i∈j} P_i(γ_j) is piecewise linear: on a fixed classification of the
DGs (free or at a bound), P_M,j = a_j − κ_j γ_j with κ_j = Σ_{free i∈j} 1/2α_i.  A
subgrid whose P_M limit binds has γ_j = (a_j − b_j)/κ_j; the others have
γ_j = c_j + Σ_k w_jk η_k, with η the signed multipliers of the binding UG limits, found
from a |binding UGs| × |binding UGs| linear system.  :func:`polish` iterates this (a
primal-dual active-set method) from a solver's γ and active set until the active set
stops changing: O(n + m·μ + μ³) per iteration, one or two iterations from a solver's
point.  Without coupled limits the first iteration is the closed form γ = Wρ.  The point
it returns is judged by :func:`edopt.optimum.kkt.kkt_residuals`, not by the polish.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model.problem import Problem, Segment
from .kkt import KKT_RTOL, residual_scales

__all__ = ["Polished", "polish", "start_from_point"]


@dataclass(frozen=True, eq=False)
class Polished:
    """A primal-dual point from :func:`polish` (arrays in file order)."""

    P: np.ndarray
    P_M: np.ndarray
    gamma: np.ndarray
    mu_lo: np.ndarray
    mu_hi: np.ndarray
    nu: dict
    iterations: int
    converged: bool
    changed: int  # DGs and coupled limits whose classification differs from the start's


def start_from_point(problem: Problem, seg: Segment, P_M, nu, *, rtol: float = 1e-6
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The coupled limits a solver's point treats as binding (signs −1 at min, +1 at max).

    A limit is taken as binding when its multiplier exceeds ``rtol`` (relative to the
    prices) or its slack is within ``rtol`` of the exchange's scale; :func:`polish`
    corrects whatever this guess gets wrong.
    """
    p = problem
    P_M = np.asarray(P_M, float)
    PUG = seg.W.T @ P_M
    c = seg.W @ seg.prices
    tp = rtol * max(1.0, float(np.max(np.abs(c), initial=0)))
    tw = rtol * max(1.0, float(np.max(np.abs(P_M), initial=0)), float(np.max(np.abs(PUG), initial=0)))

    def guess(x, lo, hi, m_lo, m_hi):
        with np.errstate(invalid="ignore"):
            at_hi = np.isfinite(hi) & ((m_hi > tp) | (hi - x <= tw))
            at_lo = np.isfinite(lo) & ((m_lo > tp) | (x - lo <= tw))
        act = np.zeros(len(x), np.int8)
        act[at_lo] = -1
        act[at_hi & (~at_lo | (m_hi >= m_lo))] = 1
        return act
    return (guess(P_M, p.pm_min, p.pm_max, nu["pm_min"], nu["pm_max"]),
            guess(PUG, p.ug_min, p.ug_max, nu["ug_min"], nu["ug_max"]))


def _price_for_output(p: Problem, J, T, start, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """γ_j with S_j(γ_j) = Σ_{i∈j} clip((γ_j − β_i)/2α_i, p_min, p_max) = T_j, for j in J.

    S_j is continuous, non-decreasing and piecewise linear with breakpoints
    β_i + 2α_i·p_min,i and β_i + 2α_i·p_max,i.  Outside its breakpoints it is linear, so
    the root there is explicit; between them a safeguarded Newton iteration (a bisection
    whenever Newton would leave the bracket, and every fourth step) lands on the root's
    linear piece, where Newton is exact.  Returns γ (start where not in J) and whether
    T_j is reachable at all.
    """
    m = p.m
    gamma = np.asarray(start, float).copy()
    reach = np.zeros(m, bool)
    if not np.any(J):
        return gamma, reach
    idx = np.flatnonzero(J[p.dg_subgrid])
    sub, al, be = p.dg_subgrid[idx], 2 * p.alpha[idx], p.beta[idx]
    lo, hi = p.p_min[idx], p.p_max[idx]

    def S(g):
        return np.bincount(sub, np.clip((g[sub] - be) / al, lo, hi), minlength=m)

    def slope(g):
        u = (g[sub] - be) / al
        return np.bincount(sub, np.where((u > lo) & (u < hi), 1 / al, 0.0), minlength=m)

    kl, kh = be + al * lo, be + al * hi  # the breakpoints (±inf for an absent limit)
    bmin, bmax = np.full(m, np.inf), np.full(m, -np.inf)
    for k in (kl, kh):
        f = np.isfinite(k)
        np.minimum.at(bmin, sub[f], k[f])
        np.maximum.at(bmax, sub[f], k[f])
    none = ~np.isfinite(bmin)  # no DG limit at all: S is linear everywhere
    bmin[none] = bmax[none] = gamma[none]
    s_lo, s_hi = S(bmin), S(bmax)
    movable = lo < hi
    below = np.bincount(sub, np.where(~np.isfinite(lo) & movable, 1 / al, 0.0), minlength=m)
    above = np.bincount(sub, np.where(~np.isfinite(hi) & movable, 1 / al, 0.0), minlength=m)
    with np.errstate(divide="ignore", invalid="ignore"):
        g_below = np.where(below > 0, bmin - (s_lo - T) / below, np.minimum(gamma, bmin))
        g_above = np.where(above > 0, bmax + (T - s_hi) / above, np.maximum(gamma, bmax))
    low, high = J & (T <= s_lo), J & (T >= s_hi) & ~(T <= s_lo)
    gamma[low], gamma[high] = g_below[low], g_above[high]
    reach[low] = (below[low] > 0) | (T[low] >= s_lo[low] - tol)
    reach[high] = (above[high] > 0) | (T[high] <= s_hi[high] + tol)
    mid = J & ~low & ~high
    reach[mid] = True
    if np.any(mid):
        a, z = bmin.copy(), bmax.copy()
        g = np.where(mid, np.clip(gamma, a, z), gamma)
        for k in range(200):
            s = S(g)
            # Newton on the root's piece is exact: stop at rounding, not at the tolerance
            done = ~mid | (np.abs(s - T) <= 1e-15 * np.maximum(1, np.abs(T))) | \
                (z - a <= 4e-16 * np.maximum(1, np.abs(g)))
            if np.all(done):
                break
            a = np.where(mid & (s <= T), g, a)
            z = np.where(mid & (s >= T), g, z)
            d = slope(g)
            with np.errstate(divide="ignore", invalid="ignore"):
                newton = g + (T - s) / d
            use = (d > 0) & (newton > a) & (newton < z) & (k % 4 != 3)
            g = np.where(done, g, np.where(use, newton, 0.5 * (a + z)))
        gamma[mid] = g[mid]
    return gamma, reach

@dataclass(frozen=True, eq=False)
class _Data:
    """The data :func:`polish` works on, computed once: c = Wρ, D, 2α, fixed limits."""

    p: Problem
    seg: Segment
    W: np.ndarray
    c: np.ndarray
    D: np.ndarray
    two_a: np.ndarray
    fixed_pm: np.ndarray  # a fixed exchange's multiplier may have either sign
    fixed_ug: np.ndarray


def _classify(d: _Data, gamma) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unclipped outputs u = (γ_j − β_i)/2α_i, the free DGs, and each DG's side (−1, 0, +1)."""
    p = d.p
    u = (gamma[p.dg_subgrid] - p.beta) / d.two_a
    free = (u > p.p_min) & (u < p.p_max)
    side = np.where(free, 0, np.where(u >= p.p_max, 1, -1)).astype(np.int8)
    return u, free, side


def _solve_on_set(d: _Data, gamma, u, free, act_pm, act_ug, rtol: float):
    """γ, η, ν (signed) on this classification and active set, and which P_M limits are
    reachable at all."""
    p, W, c, D, two_a = d.p, d.W, d.c, d.D, d.two_a
    kappa = p.subgrid_sum(np.where(free, 1 / two_a, 0.0))
    # on this classification P_M,j(γ_j) = a_j − κ_j γ_j
    a = D - p.subgrid_sum(np.where(free, -p.beta / two_a, np.clip(u, p.p_min, p.p_max)))
    b = np.where(act_pm > 0, p.pm_max, p.pm_min)
    # a binding P_M limit fixes its subgrid's price: Σ_{i∈j} P_i(γ_j) = D_j − b_j,
    # solved on the piecewise-linear curve itself (robust where every DG is at a bound)
    ps, ws = residual_scales(p, d.seg, np.clip(u, p.p_min, p.p_max), D, gamma)
    roots, reach = _price_for_output(p, act_pm != 0, D - b, gamma, rtol * ws)
    pin = (act_pm != 0) & reach
    ks = np.flatnonzero(act_ug)
    eta = np.zeros(p.mu)
    if len(ks):
        rest = ~pin
        Wr = W[rest][:, ks]
        M = Wr.T @ (kappa[rest, None] * Wr)
        target = np.where(act_ug[ks] > 0, p.ug_max[ks], p.ug_min[ks])
        rhs = Wr.T @ (a[rest] - kappa[rest] * c[rest]) + W[pin][:, ks].T @ b[pin] - target
        eta[ks] = np.linalg.lstsq(M, rhs, rcond=None)[0] if M.size else 0.0
    base = c + W @ eta
    new = base.copy()
    new[pin] = roots[pin]
    nu_s = np.where(pin, new - base, 0.0)
    return new, eta, nu_s, reach, ks


def _update_set(d: _Data, gamma, side, act_pm, act_ug, eta, nu_s, reach, ks, rtol: float,
                one_at_a_time: bool):
    """The active-set update the primal of γ calls for, and whether the set is stable."""
    p, W, D, two_a, fixed_pm, fixed_ug = d.p, d.W, d.D, d.two_a, d.fixed_pm, d.fixed_ug
    # the primal this γ implies, and the active-set update it calls for
    P = np.clip((gamma[p.dg_subgrid] - p.beta) / two_a, p.p_min, p.p_max)
    P_M = D - p.subgrid_sum(P)
    PUG = W.T @ P_M
    ps, ws = residual_scales(p, d.seg, P, P_M, gamma)
    tp, tw = rtol * ps, rtol * ws
    new_pm, new_ug = act_pm.copy(), act_ug.copy()
    new_pm[(act_pm != 0) & ~reach] = 0  # a limit P_M cannot reach never binds
    new_pm[(act_pm > 0) & (nu_s < -tp) & ~fixed_pm] = 0
    new_pm[(act_pm < 0) & (nu_s > tp) & ~fixed_pm] = 0
    new_ug[(act_ug > 0) & (eta < -tp) & ~fixed_ug] = 0
    new_ug[(act_ug < 0) & (eta > tp) & ~fixed_ug] = 0
    with np.errstate(invalid="ignore"):
        v_pm = np.where(act_pm == 0, np.maximum(P_M - p.pm_max, p.pm_min - P_M), -np.inf)
        v_ug = np.where(act_ug == 0, np.maximum(PUG - p.ug_max, p.ug_min - PUG), -np.inf)
    add_pm, add_ug = v_pm > tw, v_ug > tw
    if one_at_a_time and (np.any(add_pm) or np.any(add_ug)):
        # only the most violated limit: without a solver's start, adding every
        # violated one at once can bind more limits than P_M has freedom for
        worst = max(float(np.max(v_pm, initial=-np.inf)), float(np.max(v_ug, initial=-np.inf)))
        add_pm &= v_pm == worst
        add_ug &= (v_ug == worst) & ~np.any(add_pm)
    new_pm[add_pm] = np.where(P_M > p.pm_max, 1, -1)[add_pm]
    new_ug[add_ug] = np.where(PUG > p.ug_max, 1, -1)[add_ug]
    u, _, side_new = _classify(d, gamma)
    # a DG whose unclipped output sits on its limit (to rounding) may be called either
    material = (side_new != side) & (np.abs(u - np.clip(u, p.p_min, p.p_max)) > tw)
    met = np.all(np.abs(PUG[ks] - np.where(act_ug[ks] > 0, p.ug_max[ks], p.ug_min[ks]))
                 <= tw) if len(ks) else True
    stable = (np.array_equal(new_pm, act_pm) and np.array_equal(new_ug, act_ug)
              and not np.any(material) and met)
    return new_pm, new_ug, stable


def _final_point(d: _Data, gamma, act_pm, act_ug, nu_s, eta, start, it: int,
                 converged: bool) -> Polished:
    """The point P(γ), P_M = D − 𝒬ᵀP(γ) and every multiplier, recomputed from the last γ."""
    p, D, two_a, fixed_pm, fixed_ug = d.p, d.D, d.two_a, d.fixed_pm, d.fixed_ug
    g = gamma[p.dg_subgrid]
    P = np.clip((g - p.beta) / two_a, p.p_min, p.p_max)
    P_M = D - p.subgrid_sum(P)
    lam = two_a * P + p.beta
    u = (g - p.beta) / two_a
    mu_lo = np.where(u <= p.p_min, np.maximum(lam - g, 0.0), 0.0)
    mu_hi = np.where(u >= p.p_max, np.maximum(g - lam, 0.0), 0.0)
    # the multiplier of a binding limit sits on the side that binds (its sign error, if
    # any, shows in dual_feasibility); a fixed exchange's goes by its sign
    def on_hi(act, v, fixed):
        return (act != 0) & np.where(fixed, v > 0, act > 0)
    nu = {"pm_max": np.where(on_hi(act_pm, nu_s, fixed_pm), nu_s, 0.0),
          "pm_min": np.where((act_pm != 0) & ~on_hi(act_pm, nu_s, fixed_pm), -nu_s, 0.0),
          "ug_max": np.where(on_hi(act_ug, eta, fixed_ug), eta, 0.0),
          "ug_min": np.where((act_ug != 0) & ~on_hi(act_ug, eta, fixed_ug), -eta, 0.0)}
    side_end = np.where((u > p.p_min) & (u < p.p_max), 0, np.where(u >= p.p_max, 1, -1))
    changed = int(np.sum(side_end != start[0]) + np.sum(act_pm != start[1])
                  + np.sum(act_ug != start[2]))
    return Polished(P, P_M, gamma, mu_lo, mu_hi, nu, it, converged, changed)


def polish(problem: Problem, seg: Segment, gamma0, act_pm=None, act_ug=None, *,
           max_iter: int = 50, rtol: float = KKT_RTOL, one_at_a_time: bool = False
           ) -> Polished:
    """Solve the KKT system exactly on an active set, updating the set until it is stable.

    Parameters
    ----------
    problem, seg : Problem, Segment
        The data in force.
    gamma0 : (m,) array
        Starting subgrid prices γ [$/kWh] (a solver's dual of the balance, or W ρ); they
        fix the DGs' starting classification (free, at p_min, at p_max).
    act_pm, act_ug : (m,), (μ,) int arrays, optional
        Coupled limits binding at the start (−1 at the minimum, +1 at the maximum, 0 not
        binding); none by default.
    max_iter : int
        Active-set iterations before giving up (``converged`` False).
    one_at_a_time : bool
        Bind only the most violated coupled limit per iteration (for a start far from the
        optimum, e.g. γ = Wρ); by default every violated one.
    rtol : float
        Relative tolerance below which a limit's violation or a multiplier's wrong sign
        is rounding and does not change the active set.

    Returns
    -------
    Polished
        The point P(γ), P_M = D − 𝒬ᵀP(γ), γ and every multiplier, recomputed from the last
        γ; whether the active set settled; how many classifications changed.
    """
    p = problem
    d = _Data(p, seg, seg.W, seg.W @ seg.prices, p.subgrid_sum(seg.loads), 2 * p.alpha,
              p.pm_min == p.pm_max, p.ug_min == p.ug_max)
    act_pm = np.zeros(p.m, np.int8) if act_pm is None else np.array(act_pm, np.int8)
    act_ug = np.zeros(p.mu, np.int8) if act_ug is None else np.array(act_ug, np.int8)
    gamma = np.asarray(gamma0, float).copy()
    start = None
    seen = set()
    converged = False
    it = 0
    eta = np.zeros(p.mu)
    nu_s = np.zeros(p.m)
    for it in range(1, max_iter + 1):
        u, free, side = _classify(d, gamma)
        if start is None:
            start = (side.copy(), act_pm.copy(), act_ug.copy())
        key = (side.tobytes(), act_pm.tobytes(), act_ug.tobytes())
        if key in seen:
            break  # a cycle: keep the last point, the caller's residuals decide
        seen.add(key)
        gamma, eta, nu_s, reach, ks = _solve_on_set(d, gamma, u, free, act_pm, act_ug, rtol)
        act_pm_new, act_ug_new, stable = _update_set(d, gamma, side, act_pm, act_ug, eta, nu_s,
                                                     reach, ks, rtol, one_at_a_time)
        act_pm, act_ug = act_pm_new, act_ug_new
        if stable:
            converged = True
            break
    return _final_point(d, gamma, act_pm, act_ug, nu_s, eta, start, it, converged)
