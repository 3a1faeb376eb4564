"""Infeasibility of the coupled limits, with reasons edopt checks itself.

:func:`infeasibility` names the subgrid or UG whose limits cannot be met (interval tests
on the box of reachable exchanges P_M), and where the limits are infeasible only jointly
(or by less than the interval tests' 1e-9 kW), an exact certificate: the feasibility of
the coupled limits in the shared variables P_M decided in exact rational arithmetic on
the data's floats (:func:`joint_infeasibility`, Fourier–Motzkin elimination per connected
component of the subgrid–UG graph of W), with a float phase-1 LP and a Farkas certificate
that edopt verifies only where a component is too large for exact elimination.
"""
from __future__ import annotations

from fractions import Fraction

import numpy as np

from ..model.problem import Problem

__all__ = ["infeasibility", "joint_infeasibility"]

#: Exact elimination is used for a component of at most this many subgrids ...
EXACT_MAX_SUBGRIDS = 32
#: ... and while the elimination holds at most this many inequalities.
EXACT_MAX_ROWS = 4000


def infeasibility(problem: Problem, *, t: float = 0.0) -> list[str]:
    """Reasons the data at t is infeasible, naming the subgrid or UG (empty: feasible).

    Without coupled limits the problem is always feasible (P_M is free).  With them,
    subgrid j can balance only if [D_j − Σp_max, D_j − Σp_min] meets [pm_min, pm_max];
    UG k's output ranges over Σ_j w_jk·(that intersection) and must meet
    [ug_min, ug_max].  Where several UGs' limits are infeasible only jointly, a phase-1
    LP (scipy's HiGHS) finds multipliers y, and edopt checks the Farkas certificate
    itself: over every P_M the subgrids allow, Σ_k y_k P_UG,k stays above what the UG
    limits allow.  These tests are exact (the reachable P_M set is that box), so an
    empty list means feasible.  The joint test is done in exact arithmetic first
    (:func:`joint_infeasibility`), so a gap of any size, 1e-12 of the scale included, is
    found; the phase-1 LP is used only where that is too large.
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
    if out:
        return out
    exact = joint_infeasibility(problem, t=t)
    if exact is not None:
        return exact
    if problem.mu < 2:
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


# --------------------------------------------------------------------------- exact route
def _exact_box(problem: Problem, loads) -> list[tuple]:
    """Per subgrid: (lo, hi, lo's source, hi's source) of P_M,j in exact arithmetic.

    lo = max(D_j − Σ p_max, pm_min_j), hi = min(D_j − Σ p_min, pm_max_j); None is ∓∞.
    """
    m = problem.m
    D = [Fraction(0)] * m
    smax: list = [Fraction(0)] * m
    smin: list = [Fraction(0)] * m
    for i, j in enumerate(problem.dg_subgrid):
        D[j] += Fraction(float(loads[i]))
        a, z = float(problem.p_min[i]), float(problem.p_max[i])
        smax[j] = None if smax[j] is None or not np.isfinite(z) else smax[j] + Fraction(z)
        smin[j] = None if smin[j] is None or not np.isfinite(a) else smin[j] + Fraction(a)
    out = []
    for j in range(m):
        lo = (D[j] - smax[j], "the DG limits (D − Σp_max)") if smax[j] is not None else (None, "")
        hi = (D[j] - smin[j], "the DG limits (D − Σp_min)") if smin[j] is not None else (None, "")
        a, z = float(problem.pm_min[j]), float(problem.pm_max[j])
        if np.isfinite(a) and (lo[0] is None or Fraction(a) >= lo[0]):
            lo = (Fraction(a), "pm_min")
        if np.isfinite(z) and (hi[0] is None or Fraction(z) <= hi[0]):
            hi = (Fraction(z), "pm_max")
        out.append((lo[0], hi[0], lo[1], hi[1]))
    return out


def _components(W: np.ndarray) -> list[tuple[list[int], list[int]]]:
    """Connected components (subgrids, UGs) of the bipartite graph W_jk ≠ 0."""
    m, mu = W.shape
    seen_j, seen_k, out = [False] * m, [False] * mu, []
    for start in range(m):
        if seen_j[start]:
            continue
        js, ks, stack = [], [], [start]
        seen_j[start] = True
        while stack:
            j = stack.pop()
            js.append(j)
            for k in np.flatnonzero(W[j] != 0):
                if not seen_k[k]:
                    seen_k[k] = True
                    ks.append(int(k))
                    for j2 in np.flatnonzero(W[:, k] != 0):
                        if not seen_j[j2]:
                            seen_j[j2] = True
                            stack.append(int(j2))
        out.append((sorted(js), sorted(ks)))
    out += [([], [k]) for k in range(mu) if not seen_k[k]]  # a UG no subgrid feeds: P_UG = 0
    return out


def _eliminate(rows: list, variables: list[int]):
    """Fourier–Motzkin on rows (coefficients {var: Fraction}, b, {label: multiplier}) of
    a·x <= b.  Returns the multipliers of a contradiction 0 <= b < 0, {} if feasible, or
    None when the elimination grows past :data:`EXACT_MAX_ROWS`."""
    rows = _dedupe(rows)
    todo = list(variables)
    while True:
        for a, b, y in rows:
            if not a and b < 0:
                return y
        if not todo:
            return {}
        # eliminate the variable that makes the fewest new rows
        def cost(v):
            pos = sum(1 for a, _, _ in rows if a.get(v, 0) > 0)
            return pos * sum(1 for a, _, _ in rows if a.get(v, 0) < 0)
        v = min(todo, key=cost)
        todo.remove(v)
        pos = [r for r in rows if r[0].get(v, 0) > 0]
        neg = [r for r in rows if r[0].get(v, 0) < 0]
        new = [r for r in rows if r[0].get(v, 0) == 0]
        if len(new) + len(pos) * len(neg) > EXACT_MAX_ROWS:
            return None
        for ap, bp, yp in pos:
            sp_ = 1 / ap[v]
            for an, bn, yn in neg:
                sn = -1 / an[v]
                a = {u: ap.get(u, 0) * sp_ + an.get(u, 0) * sn for u in set(ap) | set(an)
                     if u != v}
                a = {u: c for u, c in a.items() if c != 0}
                y = {lab: yp.get(lab, 0) * sp_ + yn.get(lab, 0) * sn for lab in set(yp) | set(yn)}
                new.append((a, bp * sp_ + bn * sn, y))
        rows = _dedupe(new)


def _dedupe(rows: list) -> list:
    """Rows scaled to max |coefficient| 1, the tightest b kept per coefficient vector."""
    best: dict = {}
    for a, b, y in rows:
        if a:
            s = 1 / max(abs(c) for c in a.values())
            a, b, y = {u: c * s for u, c in a.items()}, b * s, {k: c * s for k, c in y.items()}
        elif b >= 0:
            continue  # 0 <= b: always true
        key = tuple(sorted(a.items()))
        if key not in best or b < best[key][1]:
            best[key] = (a, b, y)
    return list(best.values())


def _component_rows(problem: Problem, W, box, js, ks) -> tuple[list, dict]:
    """The inequalities of one component and each label's (original a, b) for the check."""
    rows, orig = [], {}

    def add(label, a, b):
        orig[label] = (a, b)
        rows.append((a, b, {label: Fraction(1)}))
    for j in js:
        lo, hi, _, _ = box[j]
        if hi is not None:
            add(("hi", j), {j: Fraction(1)}, hi)
        if lo is not None:
            add(("lo", j), {j: Fraction(-1)}, -lo)
    for k in ks:
        col = {j: Fraction(float(W[j, k])) for j in js if W[j, k] != 0}
        if np.isfinite(problem.ug_max[k]):
            add(("ug_max", k), col, Fraction(float(problem.ug_max[k])))
        if np.isfinite(problem.ug_min[k]):
            add(("ug_min", k), {j: -c for j, c in col.items()}, -Fraction(float(problem.ug_min[k])))
    return rows, orig


def _checked(y: dict, orig: dict) -> bool:
    """Farkas check of y, exactly: y >= 0, Σ y·a = 0 and Σ y·b < 0."""
    if any(c < 0 for c in y.values()):
        return False
    tot: dict = {}
    for lab, c in y.items():
        for u, coef in orig[lab][0].items():
            tot[u] = tot.get(u, 0) + c * coef
    return all(c == 0 for c in tot.values()) and sum(c * orig[lab][1] for lab, c in y.items()) < 0


def _limit_text(problem: Problem, box, label) -> str:
    kind, i = label
    if kind in ("ug_min", "ug_max"):
        op, val = (">=", problem.ug_min[i]) if kind == "ug_min" else ("<=", problem.ug_max[i])
        return f"P_UG of {problem.ug_names[i]!r} {op} {val:.12g} kW ({kind})"
    lo, hi, src_lo, src_hi = box[i]
    op, val, src = (">=", lo, src_lo) if kind == "lo" else ("<=", hi, src_hi)
    return f"P_M of {problem.subgrid_names[i]!r} {op} {float(val):.12g} kW ({src})"


def joint_infeasibility(problem: Problem, *, t: float = 0.0) -> list[str] | None:
    """The coupled limits' feasibility decided exactly: reasons (empty: feasible), or None
    where a component is too large for exact elimination.

    With the balance equalities the shared variables are the exchanges P_M,j, each in the
    interval [lo_j, hi_j] its DG and P_M limits allow, and each UG output is
    P_UG,k = Σ_j w_jk P_M,j within [ug_min_k, ug_max_k].  The data's floats are taken as
    exact rationals; the system is split into the connected components of W's
    subgrid–UG graph, and each is decided by Fourier–Motzkin elimination in
    :class:`fractions.Fraction` (a component with one subgrid is an intersection of
    intervals).  A contradiction comes with its multipliers, a Farkas certificate that is
    checked again exactly against the original limits; the reason names those limits and
    the gap in kW (the UG limits' combination with the largest multiplier 1).

    Parameters
    ----------
    problem : Problem
    t : float
        Time [s] whose data (loads, W) is used.

    Returns
    -------
    list of str or None
        One reason per infeasible component ([] when all are feasible), or None when some
        component has more than :data:`EXACT_MAX_SUBGRIDS` subgrids or its elimination
        more than :data:`EXACT_MAX_ROWS` rows (the caller's float route decides).
    """
    seg = problem.segment_at(t)
    W = np.asarray(seg.W, float)
    box = _exact_box(problem, seg.loads)
    out, unknown = [], False
    for js, ks in _components(W):
        if len(js) > EXACT_MAX_SUBGRIDS:
            unknown = True
            continue
        rows, orig = _component_rows(problem, W, box, js, ks)
        y = _eliminate(rows, js)
        if y is None:
            unknown = True
            continue
        y = {lab: c for lab, c in y.items() if c != 0}
        if not y:
            continue
        if not _checked(y, orig):  # cannot happen with exact arithmetic; never claim it
            unknown = True
            continue
        out.append(_reason(problem, box, y, orig))
    if unknown and not out:
        return None
    return out


def _reason(problem: Problem, box, y: dict, orig: dict) -> str:
    """The certificate in words: the limits with their multipliers, and the gap."""
    top = max(y.values())
    y = {lab: c / top for lab, c in y.items()}
    gap = -sum(c * orig[lab][1] for lab, c in y.items())
    order = sorted(y, key=lambda lab: (lab[0] not in ("ug_min", "ug_max"), lab[1], lab[0]))
    limits = "; ".join(f"{float(y[lab]):.6g} × ({_limit_text(problem, box, lab)})" for lab in order)
    ugs = sorted({lab[1] for lab in y if lab[0] in ("ug_min", "ug_max")})
    sgs = sorted({lab[1] for lab in y if lab[0] in ("lo", "hi")})
    if ugs:
        who = (f"utility grid {problem.ug_names[ugs[0]]!r}: its output limits cannot be met"
               if len(ugs) == 1 else
               f"utility grids {', '.join(repr(problem.ug_names[k]) for k in ugs)}: their "
               "output limits cannot be met together")
    else:
        who = (f"subgrid {problem.subgrid_names[sgs[0]]!r}: its exchange limits cannot be met"
               if len(sgs) == 1 else "subgrids " + ", ".join(
                   repr(problem.subgrid_names[j]) for j in sgs) + ": their exchange limits "
               "cannot be met together")
    return (f"{who} (exact arithmetic on the data): no exchange P_M satisfies {limits}; "
            f"this combination of them gives 0 <= −{float(gap):.6g} kW (infeasible by "
            f"{float(gap):.3g} kW)")
