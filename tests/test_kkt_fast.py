"""The blocked KKT check (issue 30) equals a plain transcription of the KKT conditions.

``reference_kkt`` below is the check as it was before it was made fast: one numpy line per
residual over whole arrays, no blocks, no skipped passes.  The fast check must give every
field *bit for bit* (NaN where the reference has NaN) on points built to hit each branch:
interior optima, DGs at both limits with multipliers, absent (infinite) limits, coupled
limits with their multipliers, NaN entries, negative outputs, blocks that do not divide n.
"""
from dataclasses import replace

import numpy as np
import pytest

from edopt import analytic_optimum
from edopt.model.synth import random_problem
from edopt.optimum import kkt as K


def _mx(x):
    return float(np.max(x, initial=0))


def _nan_max(v):
    v = np.asarray(v, float)
    return float("nan") if np.isnan(v).any() else float(v.max())


def _comp(mult, s):
    with np.errstate(invalid="ignore"):
        prod = np.where(np.isfinite(s), mult * s, np.where(mult == 0, 0.0, np.inf))
    return _mx(np.abs(prod))


def reference_kkt(p, t, P, P_M, gamma, mu_lo, mu_hi, nu=None):
    """The KKT residuals of :class:`edopt.optimum.kkt.KKT`, transcribed literally."""
    seg = p.segment_at(t)
    nu = nu or {}
    zm, zu = np.zeros(p.m), np.zeros(p.mu)
    n_lo, n_hi = nu.get("pm_min", zm), nu.get("pm_max", zm)
    e_lo, e_hi = nu.get("ug_min", zu), nu.get("ug_max", zu)
    c0 = seg.W @ seg.prices
    c = c0 - n_lo + n_hi + seg.W @ (e_hi - e_lo)
    D = np.bincount(p.dg_subgrid, weights=seg.loads, minlength=p.m)
    lam = 2 * p.alpha * P + p.beta
    g = gamma[p.dg_subgrid]
    stat = max(_mx(np.abs(lam - g - mu_lo + mu_hi)), _mx(np.abs(c - gamma)))
    bal = _mx(np.abs(np.bincount(p.dg_subgrid, weights=P, minlength=p.m) + P_M - D))
    PUG = seg.W.T @ P_M
    with np.errstate(invalid="ignore"):
        bounds = _nan_max([_mx(p.p_min - P), _mx(P - p.p_max),
                           _mx(np.maximum(p.pm_min - P_M, 0) + np.maximum(P_M - p.pm_max, 0)),
                           _mx(np.maximum(p.ug_min - PUG, 0) + np.maximum(PUG - p.ug_max, 0))])
        mults = (mu_lo, mu_hi, n_lo, n_hi, e_lo, e_hi)
        lows = [float(np.min(x, initial=0)) for x in mults]
        dual = float("nan") if any(np.isnan(lows)) else max(0.0, -min(lows))
        slacks = (P - p.p_min, p.p_max - P, P_M - p.pm_min, p.pm_max - P_M,
                  PUG - p.ug_min, p.ug_max - PUG)
        comp = 0.0  # NaN when a product is NaN (a fold with Python's max used to drop it)
        for mult, sl in zip(mults, slacks):
            comp = _nan_max([comp, _comp(mult, sl)])
        movable = p.p_min < p.p_max
        kap_m = np.bincount(p.dg_subgrid, weights=np.where(movable, 1 / (2 * p.alpha), 0.0),
                            minlength=p.m)
        kap_u = (seg.W ** 2).T @ kap_m
        natural = 0.0
        for mult, sl, kap in zip(mults[2:], slacks[2:], (kap_m, kap_m, kap_u, kap_u)):
            natural = max(natural, _mx(np.abs(np.minimum(sl, kap * mult))))
    proj = _mx(np.abs(P - np.clip((g - p.beta) / (2 * p.alpha), p.p_min, p.p_max)))
    ps = max(1.0, *(_mx(np.abs(x)) for x in (gamma, lam, c0)))
    ws = max(1.0, _mx(np.abs(D) + np.bincount(p.dg_subgrid, weights=np.abs(P), minlength=p.m)),
             _mx(np.abs(P_M)), _mx(np.abs(PUG)))
    if not (np.isfinite(ps) and np.isfinite(ws)):
        ps = ws = float("nan")
    return K.KKT(stat, bal, bounds, dual, comp, ps, ws, max(proj, natural))


FIELDS = ("stationarity", "balance", "bounds", "dual_feasibility", "complementarity",
          "projection", "price_scale", "power_scale")


def _same(a, b):
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert (np.isnan(x) and np.isnan(y)) or x == y, (f, x, y)


def _points(p, rng):
    """A dozen points on ``p``: its optimum, then perturbations that hit each branch."""
    a = analytic_optimum(p, ignore_coupled=True)
    base = (a.P, a.P_M, a.gamma, a.mu_lo, a.mu_hi)
    yield base + (None,)
    n, m = p.n, p.m
    P, P_M, gamma, mu_lo, mu_hi = (np.array(x) for x in base)
    yield P + rng.normal(0, 1e-3, n), P_M, gamma, mu_lo, mu_hi, None  # a solver's point
    Pl = np.clip(P + rng.normal(0, 30, n), p.p_min - 1, p.p_max + 1)  # at and past limits
    ml = np.where(rng.random(n) < 0.3, rng.random(n), 0.0)
    mh = np.where(rng.random(n) < 0.3, rng.random(n), -1e-3 * rng.random(n))
    yield Pl, P_M, gamma, ml, mh, None
    yield -np.abs(Pl), P_M + 5, gamma * 1.1, ml, mh, None  # negative outputs
    nu = {"pm_min": rng.random(m) * (rng.random(m) < 0.5), "pm_max": np.zeros(m),
          "ug_min": np.zeros(p.mu), "ug_max": rng.random(p.mu)}
    yield Pl, P_M, gamma, ml, mh, nu
    for arr in range(5):  # a NaN in each array
        pt = [x.copy() for x in (Pl, P_M, gamma, ml, mh)]
        pt[arr][rng.integers(len(pt[arr]))] = np.nan
        yield tuple(pt) + (None,)


@pytest.mark.parametrize("block", [7, 16384])
@pytest.mark.parametrize("case", ["limits", "absent-limits", "coupled", "one-dg"])
def test_fast_kkt_equals_the_plain_transcription(case, block, monkeypatch):
    monkeypatch.setattr(K, "KKT_BLOCK", block)
    rng = np.random.default_rng(11)
    if case == "one-dg":  # m = n: every subgrid one DG
        p = random_problem(13, dgs=1, seed=3, limits=True)
    else:
        p = random_problem(9, seed=5, limits=case != "absent-limits")
    if case == "coupled":
        p = replace(p, pm_max=np.full(p.m, 1e3), ug_min=np.zeros(p.mu), initial=None)
    if case == "absent-limits":  # p_min finite only for some DGs, p_max infinite
        p = replace(p, p_min=np.where(np.arange(p.n) % 2 == 0, 0.0, -np.inf), initial=None)
    assert p.n % 7 != 0 or block != 7  # blocks that do not divide n
    count = 0
    for P, P_M, gamma, mu_lo, mu_hi, nu in _points(p, rng):
        for t in (0.0,):
            _same(K.kkt_residuals(p, t, P, P_M, gamma, mu_lo, mu_hi, nu),
                  reference_kkt(p, t, P, P_M, gamma, mu_lo, mu_hi, nu))
            count += 1
    assert count == 10


def test_analytic_passes_its_own_lambda():
    """The analytic route hands λ and γ per DG to the check; the answer is the check's own."""
    p = random_problem(40, seed=2, limits=True)
    p = replace(p, prices=p.prices * 3, initial=None)  # DGs at p_max, with multipliers
    a = analytic_optimum(p)
    assert np.count_nonzero(a.mu_hi) > 0 and a.kkt.within()
    _same(a.kkt, reference_kkt(p, 0.0, a.P, a.P_M, a.gamma, a.mu_lo, a.mu_hi))
    np.testing.assert_array_equal(a.mu_hi, np.where(a.P >= p.p_max, np.maximum(a.gamma[p.dg_subgrid] - a.lam, 0), 0))


@pytest.mark.parametrize("case", ["limits", "fixed-dgs", "absent-limits", "coupled", "one-dg"])
def test_closed_form_check_equals_the_full_check(case):
    """The analytic route's check (kkt_closed_form: the residuals its construction makes
    exactly 0 not recomputed) gives the full check's and the plain transcription's fields
    bit for bit, with DGs at both limits (prices scaled down and up), fixed DGs
    (p_min = p_max), absent limits and coupled limits ignored."""
    hits = [0, 0]
    for seed in range(6):
        p = random_problem(13, dgs=1, seed=seed, limits=True) if case == "one-dg" else \
            random_problem(9, seed=seed, limits=case != "absent-limits")
        if case == "fixed-dgs":
            fix = np.arange(p.n) % 3 == 0
            p = replace(p, p_max=np.where(fix, p.p_min, p.p_max), initial=None)
        if case == "absent-limits":
            p = replace(p, p_min=np.where(np.arange(p.n) % 2 == 0, 0.0, -np.inf),
                        p_max=np.where(np.arange(p.n) % 3 == 0, np.inf, p.p_max), initial=None)
        if case == "coupled":
            p = replace(p, pm_max=np.full(p.m, 1.0), ug_min=np.zeros(p.mu), initial=None)
        for scale in (0.05, 1.0, 4.0):
            q = replace(p, prices=p.prices * scale, initial=None)
            a = analytic_optimum(q, ignore_coupled=True)
            hits[0] += np.count_nonzero(a.mu_lo) > 0
            hits[1] += np.count_nonzero(a.mu_hi) > 0
            full = K.kkt_residuals(q, 0.0, a.P, a.P_M, a.gamma, a.mu_lo, a.mu_hi)
            _same(a.kkt, full)
            _same(a.kkt, reference_kkt(q, 0.0, a.P, a.P_M, a.gamma, a.mu_lo, a.mu_hi))
    assert hits[0] > 0 and (hits[1] > 0 or case == "absent-limits")


def test_no_residual_is_a_negative_zero():
    """A violation −min(slack) of a slack at exactly 0 is −0.0; the residuals are +0 then
    (`edopt solve` printed "bounds -0.0e+00 kW" on the paper's Case 1, Clarabel + polish)."""
    import math
    from conftest import PAPER
    from edopt import load_problem, solve_centralized
    r = solve_centralized(load_problem(PAPER / "case1.toml"), solver="CLARABEL")
    assert r.kkt.bounds == 0.0
    for f in FIELDS[:6]:
        assert math.copysign(1.0, getattr(r.kkt, f)) == 1.0, f
