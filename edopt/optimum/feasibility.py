"""Infeasibility of the coupled limits, with reasons edopt checks itself.

:func:`infeasibility` names the subgrid or UG whose limits cannot be met (interval tests
on the box of reachable exchanges P_M), and where several UGs' limits are infeasible only
jointly, a Farkas certificate from a phase-1 LP that edopt verifies independently.
"""
from __future__ import annotations

import numpy as np

from ..model.problem import Problem

__all__ = ["infeasibility"]


def infeasibility(problem: Problem, *, t: float = 0.0) -> list[str]:
    """Reasons the data at t is infeasible, naming the subgrid or UG (empty: feasible).

    Without coupled limits the problem is always feasible (P_M is free).  With them,
    subgrid j can balance only if [D_j − Σp_max, D_j − Σp_min] meets [pm_min, pm_max];
    UG k's output ranges over Σ_j w_jk·(that intersection) and must meet
    [ug_min, ug_max].  Where several UGs' limits are infeasible only jointly, a phase-1
    LP (scipy's HiGHS) finds multipliers y, and edopt checks the Farkas certificate
    itself: over every P_M the subgrids allow, Σ_k y_k P_UG,k stays above what the UG
    limits allow.  These tests are exact (the reachable P_M set is that box), so an
    empty list means feasible.
    """
    if not problem.has_coupled_limits:
        return []
    seg = problem.segment_at(t)
    D = problem.subgrid_sum(seg.loads)
    lo = np.maximum(D - problem.subgrid_sum(problem.p_max), problem.pm_min)
    hi = np.minimum(D - problem.subgrid_sum(problem.p_min), problem.pm_max)
    out = []
    for j in np.flatnonzero(lo > hi + 1e-9):
        out.append(f"subgrid {problem.subgrid_names[j]!r}: the exchange P_M must lie in "
                   f"[{problem.pm_min[j]:g}, {problem.pm_max[j]:g}] kW but the DG limits allow only "
                   f"[{D[j] - problem.subgrid_sum(problem.p_max)[j]:g}, "
                   f"{D[j] - problem.subgrid_sum(problem.p_min)[j]:g}] kW (D = {D[j]:g} kW)")
    if out:
        return out
    with np.errstate(invalid="ignore"):
        ulo = np.nansum(np.where(seg.W > 0, seg.W * lo[:, None], 0.0), axis=0)
        uhi = np.nansum(np.where(seg.W > 0, seg.W * hi[:, None], 0.0), axis=0)
    for k in np.flatnonzero((ulo > problem.ug_max + 1e-9) | (uhi < problem.ug_min - 1e-9)):
        out.append(f"utility grid {problem.ug_names[k]!r}: its output must lie in "
                   f"[{problem.ug_min[k]:g}, {problem.ug_max[k]:g}] kW but the subgrids' feasible "
                   f"exchanges give [{ulo[k]:g}, {uhi[k]:g}] kW")
    if out or problem.mu < 2:
        return out
    cert = _farkas(problem, seg.W, lo, hi)
    return [cert] if cert else []


def _box_min(g, lo, hi) -> float:
    """min over lo <= x <= hi of gᵀx (0·inf taken as 0; −inf if unbounded below)."""
    with np.errstate(invalid="ignore"):
        terms = np.where(g > 0, g * lo, np.where(g < 0, g * hi, 0.0))
    return float(np.sum(terms))


def _farkas(problem: Problem, W, lo, hi) -> str:
    """A checked certificate that the UG limits are jointly infeasible, or '' if feasible."""
    from scipy.optimize import linprog

    rh = np.flatnonzero(np.isfinite(problem.ug_max))
    rl = np.flatnonzero(np.isfinite(problem.ug_min))
    if not (len(rh) or len(rl)):
        return ""
    m, r = problem.m, len(rh) + len(rl)
    # phase 1: min Σ s  s.t.  Wᵀx − s <= ug_max (rows rh),  −Wᵀx − s <= −ug_min (rows rl)
    A = np.zeros((r, m + r))
    A[:len(rh), :m] = W[:, rh].T
    A[len(rh):, :m] = -W[:, rl].T
    A[:, m:] = -np.eye(r)
    b = np.concatenate([problem.ug_max[rh], -problem.ug_min[rl]])
    bounds = [(None if not np.isfinite(a) else a, None if not np.isfinite(z) else z)
              for a, z in zip(lo, hi)] + [(0, None)] * r
    res = linprog(np.r_[np.zeros(m), np.ones(r)], A_ub=A, b_ub=b, bounds=bounds, method="highs")
    scale = max(1.0, float(np.max(np.abs(np.r_[lo[np.isfinite(lo)], hi[np.isfinite(hi)]]),
                                  initial=0)))
    if res.status != 0 or res.fun <= 1e-9 * scale:
        return ""
    y = np.maximum(-np.asarray(res.ineqlin.marginals, float), 0.0)
    y /= max(float(np.max(y, initial=0)), 1e-300)
    y_hi, y_lo = y[:len(rh)], y[len(rh):]
    yk = np.zeros(problem.mu)
    np.add.at(yk, rh, y_hi)
    np.subtract.at(yk, rl, y_lo)
    # independent check: Σ_k yk_k P_UG,k = (W yk)ᵀ P_M >= its box minimum for every P_M the
    # subgrids allow, while the UG limits give Σ_k yk_k P_UG,k <= y_hi·ug_max − y_lo·ug_min
    g = W @ yk
    # an exact certificate has g_j = 0 where P_M,j is unbounded; the LP's y gives that
    # to rounding (~1e-17), which is snapped to 0 (relative threshold 1e-12)
    g[np.abs(g) <= 1e-12 * float(np.max(np.abs(W), initial=0)) * float(np.sum(np.abs(yk)))] = 0.0
    least = _box_min(g, lo, hi)
    most = float(y_hi @ problem.ug_max[rh] - y_lo @ problem.ug_min[rl])
    if not least > most + 1e-9 * scale * (1 + float(np.sum(y))):
        return ""
    ugs = ", ".join(f"{yk[k]:+.4g}·{problem.ug_names[k]!r}" for k in np.flatnonzero(yk))
    return (f"utility grids {', '.join(repr(problem.ug_names[k]) for k in np.flatnonzero(yk))}: "
            f"their output limits cannot be met together: for every exchange P_M the DG and "
            f"P_M limits allow, the combination {ugs} of UG outputs is at least {least:.6g} kW, "
            f"but their limits require at most {most:.6g} kW")
