"""The centralized ground truth on hard valid problems (issue 11, classes 1 and 5; issue 19).

Known answers: the analytic optimum (no coupled limits), hand solutions (coupled limits),
and the three routes (Clarabel, OSQP, solver-free) against each other.
"""
import json
import warnings

import cvxpy as cp
import numpy as np
import pytest
from conftest import PAPER

from edopt import load_problem, solve_centralized
from edopt.optimum.analytic import analytic_optimum
from edopt.optimum.feasibility import infeasibility
from edopt.optimum.solvers import SOLVER_OPTIONS
from edopt.cli import main
from edopt.errors import SolverError
from edopt.optimum.kkt import kkt_residuals
from edopt.optimum.polish import polish
from edopt.model.problem import Problem


def _problem(seed, *, m=None, **coupled):
    """A random problem with what broke the old ground truth: 20–60 subgrids, 1–6 DGs
    each, α from 1e-4 to 1e-2, binding limits, fixed units (p_min == p_max), optima
    exactly at p_max, W rows with a single 1."""
    rng = np.random.default_rng(seed)
    m = int(rng.integers(20, 61)) if m is None else m
    dgs = rng.integers(1, 7, m)
    mu = int(rng.integers(1, 6))
    n = int(dgs.sum())
    sub = np.repeat(np.arange(m), dgs)
    alpha = 10 ** rng.uniform(-4, -2, n)
    beta = rng.uniform(0.05, 0.2, n)
    W = rng.uniform(0.0, 1.0, (m, mu)) * (rng.random((m, mu)) < 0.7)
    W[np.arange(m), rng.integers(0, mu, m)] += 0.1
    for j in np.flatnonzero(rng.random(m) < 0.2):
        W[j] = 0.0
        W[j, rng.integers(mu)] = 1.0
    W /= W.sum(1, keepdims=True)
    prices = rng.uniform(0.1, 0.8, mu)
    u = ((W @ prices)[sub] - beta) / (2 * alpha)  # each DG's unconstrained optimum
    p_min = np.where(rng.random(n) < 0.5, rng.uniform(0, 0.7, n) * np.maximum(u, 1), 0.0)
    p_max = np.where(rng.random(n) < 0.5, rng.uniform(0.3, 1.2, n) * np.maximum(u, 1), np.inf)
    p_max = np.maximum(p_max, p_min)
    fixed = rng.random(n) < 0.1
    p_max[fixed] = p_min[fixed]
    on_max = (rng.random(n) < 0.15) & (u > p_min) & ~fixed
    p_max[on_max] = u[on_max]  # the optimum sits exactly on p_max (μ_hi = 0)
    load = rng.uniform(0, 2, n) * np.maximum(u, 10)
    ring = np.stack([np.arange(m), np.roll(np.arange(m), 1)], 1) if m > 1 else np.zeros((0, 2))
    ug_ring = np.stack([np.arange(mu), np.roll(np.arange(mu), 1)], 1) if mu > 1 else np.zeros((0, 2))
    # complete intra-cluster digraphs (strongly connected, balanced: Assumption assu0)
    first = np.r_[0, np.cumsum(dgs)[:-1]]
    intra = np.array([(f + a, f + b) for f, k in zip(first, dgs) for a in range(k) for b in range(k)
                      if a != b], dtype=np.int64).reshape(-1, 2)
    return Problem(name=f"hard-{seed}", dg_names=tuple(f"D{i}" for i in range(n)),
                   dg_subgrid=sub, alpha=alpha, beta=beta, p_min=p_min, p_max=p_max, load=load,
                   subgrid_names=tuple(f"S{j}" for j in range(m)),
                   flexible=first, intra_edges=intra,
                   ug_names=tuple(f"U{k}" for k in range(mu)), prices=prices, W=W,
                   flex_edges=ring, pinned=np.arange(m) == 0, ug_edges=ug_ring,
                   ug_pinned=np.arange(mu) == 0, **coupled)


SEEDS = range(12)


@pytest.mark.parametrize("seed", SEEDS)
def test_three_routes_agree_on_hard_problems(seed):
    p = _problem(seed)
    a = analytic_optimum(p)
    assert np.any(p.p_min == p.p_max) and np.any(a.P == p.p_max) and np.any(a.P == p.p_min)
    for solver in ("CLARABEL", "OSQP"):
        r = solve_centralized(p, solver=solver, fallback=False)
        assert (r.status, r.route, r.solver) == ("optimal", f"{solver}+polish", solver)
        np.testing.assert_allclose(r.P, a.P, rtol=0, atol=1e-8)
        np.testing.assert_allclose(r.P_M, a.P_M, rtol=0, atol=1e-8)
        np.testing.assert_allclose(r.gamma, a.gamma, rtol=0, atol=1e-12)
        np.testing.assert_allclose(r.mu_hi, a.mu_hi, rtol=0, atol=1e-12)
        np.testing.assert_allclose(r.mu_lo, a.mu_lo, rtol=0, atol=1e-12)
        assert r.kkt.within() and r.kkt.worst <= 1e-9 and r.warnings == ()


def test_the_old_tight_settings_fail_on_these_problems():
    """The regression the routes fix: Clarabel at 1e-14 stops, crashes or errs here."""
    bad = 0
    for seed in SEEDS:
        p = _problem(seed)
        a = analytic_optimum(p)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                r = solve_centralized(p, options=SOLVER_OPTIONS["CLARABEL"], polish_point=False)
            except SolverError:
                bad += 1
                continue
        bad += (not r.ok) or np.max(np.abs(r.P - a.P)) > 1e-6
    assert bad >= 3


def test_raw_solver_points_cannot_hide_an_error():
    """Unpolished Clarabel points: edopt's status is `optimal` only where P is exact."""
    hidden = seen = 0
    for seed in SEEDS:
        p = _problem(seed)
        a = analytic_optimum(p)
        r = solve_centralized(p, polish_point=False)
        err = float(np.max(np.abs(r.P - a.P)))
        if err > 1e-7:
            seen += 1
            hidden += r.status == "optimal"
            assert r.kkt.projection >= 0.5 * err  # the residual sees the error in kW
    assert seen >= 3 and hidden == 0


def test_perturbed_optimum_is_rejected():
    """Class 5: a DG 3e-4 kW inside the p_max its optimum sits on, with α = 1e-4 and the
    multiplier that keeps stationarity exact (what Clarabel returned)."""
    p = load_problem(PAPER / "case1.toml")
    from dataclasses import replace
    alpha = np.array(p.alpha)
    alpha[0] = 1e-4
    p = replace(p, alpha=alpha, initial=None)
    g = (p.W @ p.prices)[p.dg_subgrid]
    p_max = np.full(p.n, np.inf)
    p_max[0] = (g[0] - p.beta[0]) / (2 * alpha[0])  # 475 kW: the optimum exactly at p_max
    p = replace(p, p_max=p_max, initial=None)
    a = analytic_optimum(p)
    assert a.P[0] == p.p_max[0] and a.kkt.within()
    P, P_M, mu_hi = a.P.copy(), a.P_M.copy(), a.mu_hi.copy()
    P[0] -= 3e-4
    P_M[0] += 3e-4  # balance kept
    mu_hi[0] = a.gamma[0] - (2 * alpha[0] * P[0] + p.beta[0])  # stationarity kept: 6e-8
    k = kkt_residuals(p, 0.0, P, P_M, a.gamma, a.mu_lo, mu_hi)
    assert k.stationarity <= 1e-15 and k.balance <= 1e-12 and k.bounds == 0
    # what a relative residual saw: complementarity 1.8e-11 $/h over scales ~1 and ~1e3
    assert k.complementarity / (k.price_scale * k.power_scale) < 1e-13
    np.testing.assert_allclose(k.projection, 3e-4, rtol=1e-6)
    assert not k.within() and k.worst_name == "projection"
    r = solve_centralized(p, solver="CLARABEL")
    assert r.P[0] == p.p_max[0] and r.kkt.within()


def _hand():
    """Two one-DG subgrids (α = 0.01, β = 0.1, load 100 kW), one UG at 0.3 $/kWh:
    free optimum γ = 0.3, P = 10 kW, P_M = 90 kW each."""
    return dict(name="hand", dg_names=("A", "B"), dg_subgrid=[0, 1], alpha=[0.01, 0.01],
                beta=[0.1, 0.1], p_min=[-np.inf] * 2, p_max=[np.inf] * 2, load=[100.0, 100.0],
                subgrid_names=("SA", "SB"), flexible=[0, 1], intra_edges=np.zeros((0, 2)),
                ug_names=("U",), prices=[0.3], W=[[1.0], [1.0]], flex_edges=[(0, 1), (1, 0)],
                pinned=[True, False], ug_edges=np.zeros((0, 2)), ug_pinned=[True])


def _all_routes(p):
    seg = p.segment_at(0)
    out = [solve_centralized(p, solver=s, fallback=False) for s in ("CLARABEL", "OSQP")]
    pol = polish(p, seg, seg.W @ seg.prices, one_at_a_time=True)
    assert pol.converged
    return out + [pol]


@pytest.mark.parametrize("limits, P, gamma, nu", [
    # P_M,A <= 60: P_A = 40, γ_A = 0.1 + 2·0.01·40 = 0.9, ν_hi = 0.9 − 0.3
    ({"pm_max": [60.0, np.inf]}, [40.0, 10.0], [0.9, 0.3], ("pm_max", [0.6, 0.0])),
    # P_UG <= 150 = P_M,A + P_M,B: P = 25 each, γ = 0.6, η_hi = 0.3
    ({"ug_max": [150.0]}, [25.0, 25.0], [0.6, 0.6], ("ug_max", [0.3])),
    # both, with P_M,A <= 60 and P_UG >= 190: P_A = 40, P_M,B = 130, P_B = −30,
    # γ_B = 0.1 − 0.6 = −0.5 = 0.3 − η_lo  =>  η_lo = 0.8
    ({"pm_max": [60.0, np.inf], "ug_min": [190.0]}, [40.0, -30.0], [0.9, -0.5],
     ("ug_min", [0.8])),
])
def test_coupled_limits_against_hand_solutions(limits, P, gamma, nu):
    p = Problem(**_hand(), **{k: np.asarray(v, float) for k, v in limits.items()})
    assert infeasibility(p) == []
    for r in _all_routes(p):
        np.testing.assert_allclose(r.P, P, rtol=0, atol=1e-9)
        np.testing.assert_allclose(r.gamma, gamma, rtol=0, atol=1e-12)
        np.testing.assert_allclose(r.nu[nu[0]], nu[1], rtol=0, atol=1e-12)
        k = kkt_residuals(p, 0.0, r.P, r.P_M, r.gamma, r.mu_lo, r.mu_hi, r.nu)
        assert k.within()


def test_coupled_routes_agree_on_random_problems():
    for seed in range(6):
        p = _problem(100 + seed, m=8)
        a = analytic_optimum(p)
        # cap the two largest importers at half their free import, and the UG total
        pm_max = np.full(p.m, np.inf)
        top = np.argsort(a.P_M)[-2:]
        pm_max[top] = 0.5 * a.P_M[top]
        ug_max = np.where(np.arange(p.mu) == 0, a.P_UG[0] - 0.2 * abs(a.P_UG[0]) - 1, np.inf)
        from dataclasses import replace
        q = replace(p, pm_max=pm_max, ug_max=ug_max, initial=None)
        if infeasibility(q):
            continue
        rs = _all_routes(q)
        assert all(r.status == "optimal" for r in rs[:2])
        assert rs[0].P_M[top].max() <= pm_max[top].max() + 1e-9
        for r in rs[1:]:
            np.testing.assert_allclose(r.P, rs[0].P, rtol=0, atol=1e-8)
            np.testing.assert_allclose(r.gamma, rs[0].gamma, rtol=0, atol=1e-10)


def test_infeasible_coupled_problems_are_named_and_certified():
    # SA's exchange must be <= 60 kW but its DG can make at most 30 kW of its 100 kW load
    p = Problem(**{**_hand(), "p_max": [30.0, np.inf]}, pm_max=np.array([60.0, np.inf]))
    r = solve_centralized(p)
    assert r.status == "infeasible" and "subgrid 'SA'" in r.message and "[70, inf]" in r.message
    # two UGs splitting every exchange equally: U1 = U2 always, so U1 <= 20 and U2 >= 30
    # cannot hold together although each alone can (the Farkas certificate, not a UG test)
    d = {**_hand(), "ug_names": ("U1", "U2"), "prices": [0.3, 0.3],
         "W": [[0.5, 0.5], [0.5, 0.5]], "ug_edges": [(0, 1), (1, 0)], "ug_pinned": [True, False]}
    q = Problem(**d, ug_max=np.array([20.0, np.inf]), ug_min=np.array([-np.inf, 30.0]))
    r = solve_centralized(q)
    assert r.status == "infeasible" and r.route == "infeasibility certificate"
    assert "utility grids 'U1', 'U2'" in r.message and "cannot be met together" in r.message
    assert r.attempts == ()  # no solver was asked
    ok = Problem(**d, ug_max=np.array([20.0, np.inf]), ug_min=np.array([-np.inf, 10.0]))
    assert infeasibility(ok) == [] and solve_centralized(ok).status == "optimal"


def test_a_failing_solver_falls_through_to_the_next_route(monkeypatch):
    import edopt.optimum.solve as C
    p = _problem(0)
    a = analytic_optimum(p)
    real = C._cvxpy_point

    def crash(problem, t, name, opts, verbose):
        if name == "CLARABEL":
            raise cp.error.SolverError("Solver 'CLARABEL' failed")
        if name == "OSQP":
            return C._Raw("infeasible")  # a false claim on a problem without coupled limits
        return real(problem, t, name, opts, verbose)
    monkeypatch.setattr(C, "_cvxpy_point", crash)
    r = solve_centralized(p, solver="CLARABEL")
    assert (r.status, r.route) == ("optimal", "analytic")
    np.testing.assert_allclose(r.P, a.P, rtol=0, atol=1e-12)
    assert r.warnings[0].startswith("CLARABEL+polish failed: solver crashed")
    assert "OSQP+polish failed: solver says infeasible, but edopt finds" in r.warnings[1]
    with pytest.raises(SolverError, match="CLARABEL\\+polish: solver crashed"):
        solve_centralized(p, fallback=False)
    # with coupled limits the solver-free route is the active-set method
    q = Problem(**_hand(), pm_max=np.array([60.0, np.inf]))
    r = solve_centralized(q)
    assert (r.status, r.route) == ("optimal", "active-set")
    np.testing.assert_allclose(r.P, [40.0, 10.0], rtol=0, atol=1e-9)


def test_solver_status_is_not_edopts_status():
    """OSQP stopped after 20 iterations says `user_limit` and warns; the polished point is
    the optimum, so edopt says `optimal` and re-raises no warning."""
    p = _problem(3)
    a = analytic_optimum(p)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = solve_centralized(p, solver="OSQP", options={"max_iter": 20, "polishing": False},
                              fallback=False)
    assert r.solver_status in ("user_limit", "optimal_inaccurate") and r.status == "optimal"
    assert r.attempts[0]["solver_said"] and r.warnings == ()
    np.testing.assert_allclose(r.P, a.P, rtol=0, atol=1e-8)


def test_solver_output_never_reaches_stdout(capfd):
    p = load_problem(PAPER / "case1.toml")
    r = solve_centralized(p, solver="HIGHS")
    assert r.status == "optimal" and r.route == "HIGHS+polish"
    np.testing.assert_allclose(r.gamma, p.W @ p.prices, rtol=0, atol=1e-12)
    out, _ = capfd.readouterr()
    assert out == ""
    assert main(["solve", str(PAPER / "case1.toml"), "--solver", "HIGHS", "--json"]) == 0
    out, _ = capfd.readouterr()
    assert json.loads(out)["route"] == "HIGHS+polish"


def test_a_nan_residual_is_never_within_tolerance():
    """Regression (review): Python's max dropped a NaN that was not first, so a point with
    NaN in P_M had worst_scaled 0 and was accepted."""
    from edopt import analytic_optimum, load_problem
    from edopt.optimum.kkt import KKT, kkt_residuals

    assert not KKT(0.0, 0.0, np.nan, 0.0, 0.0, 1.0, 1.0, 0.0).within()
    assert np.isnan(KKT(0.0, 0.0, np.nan, 0.0, 0.0, 1.0, 1.0, 0.0).worst)
    p = load_problem(PAPER / "case1.toml")
    a = analytic_optimum(p)
    P_M = a.P_M.copy()
    P_M[0] = np.nan
    k = kkt_residuals(p, 0.0, a.P, P_M, a.gamma, a.mu_lo, a.mu_hi)
    assert not k.within() and np.isnan(k.worst_scaled)
    assert analytic_optimum(p).kkt.within()  # the real optimum still passes


def test_the_default_route_asks_no_solver_when_the_closed_form_passes(monkeypatch):
    """Without coupled limits the default route is the closed form, accepted on edopt's
    residuals (the route and the attempt say so) and equal to Clarabel's polished point;
    with coupled limits, or a named solver, the solver's route comes first."""
    import edopt.optimum.solve as C
    p = _problem(5)
    ref = solve_centralized(p, solver="CLARABEL", fallback=False)
    asked = []
    real = C._cvxpy_point
    monkeypatch.setattr(C, "_cvxpy_point", lambda *a: asked.append(a[2]) or real(*a))
    r = solve_centralized(p)
    assert (r.status, r.route, r.solver) == ("optimal", "analytic", "analytic") and not asked
    assert [(a["route"], a["outcome"]) for a in r.attempts] == [("analytic", "accepted")]
    np.testing.assert_allclose(r.P, ref.P, rtol=0, atol=1e-8)
    np.testing.assert_allclose(r.gamma, ref.gamma, rtol=0, atol=1e-12)
    assert r.kkt.within() and r.warnings == ()
    assert solve_centralized(p, fallback=False).route == "CLARABEL+polish" and asked == ["CLARABEL"]
    q = Problem(**_hand(), pm_max=np.array([60.0, np.inf]))
    r = solve_centralized(q)
    assert (r.status, r.route) == ("optimal", "CLARABEL+polish")
    np.testing.assert_allclose(r.P, [40.0, 10.0], rtol=0, atol=1e-9)


def test_highs_is_stopped_at_its_time_limit_and_the_polish_makes_its_point_exact():
    """HiGHS's QP solver does not return on IEEE case14 (minutes at full CPU, cvxpy 1.9);
    the route gives it a time limit and polishes the iterate it hands back: the result is
    the Clarabel route's optimum (here with the limit at 1 s, to keep the test short)."""
    from edopt.optimum.solvers import HIGHS_TIME_LIMIT, ROUTE_OPTIONS

    assert ROUTE_OPTIONS["HIGHS"]["time_limit"] == HIGHS_TIME_LIMIT < 60
    p = load_problem(PAPER.parent / "ieee" / "case14.toml")
    h = solve_centralized(p, solver="HIGHS", options={"output_flag": False, "time_limit": 1.0})
    c = solve_centralized(p, solver="CLARABEL")
    assert h.ok and h.route.startswith(("HIGHS", "CLARABEL", "OSQP"))
    np.testing.assert_allclose(h.P, c.P, rtol=0, atol=1e-9 * max(1.0, np.abs(c.P).max()))
    np.testing.assert_allclose(h.gamma, c.gamma, rtol=1e-12)
