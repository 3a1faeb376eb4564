"""Centralized ground truth: cvxpy (two solvers) against the analytic KKT optimum."""
from dataclasses import replace

import cvxpy as cp
import numpy as np
import pytest
from conftest import ALL_PROBLEMS, PAPER
from hypothesis import given, settings
from hypothesis import strategies as st

from edopt import OptionError, analytic_optimum, build_model, load_problem, solve_centralized
from edopt.model.synth import random_problem

WRHO = [0.195, 0.195, 0.585, 0.585, 0.78, 0.78, 0.39, 0.39]


def test_case1_hand_solution():
    """γ = Wρ; P_i = (γ − β_i)/2α_i by hand for SG1 (γ = 0.195)."""
    p = load_problem(PAPER / "case1.toml")
    r = solve_centralized(p, solver="CLARABEL")
    assert r.status == "optimal" and r.solver == "CLARABEL"
    np.testing.assert_allclose(r.gamma, WRHO, atol=1e-9)
    np.testing.assert_allclose(r.P[:4], [14.375, 12.5, 5.0, 11.875], atol=1e-6)
    np.testing.assert_allclose(r.P_M[0], 400 - 43.75, atol=1e-6)
    # SG5: γ = 0.78 -> 87.5, 110, 88.5714..., 85
    np.testing.assert_allclose(r.P[16:20], [87.5, 110.0, 0.62 / 0.007, 85.0], atol=1e-6)
    np.testing.assert_allclose(r.lam.reshape(8, 4), np.repeat(np.array(WRHO)[:, None], 4, 1), atol=1e-9)
    np.testing.assert_allclose(r.P_UG, p.W.T @ r.P_M, atol=1e-9)
    assert r.kkt.worst <= 1e-7


def test_dual_sign_convention():
    """cvxpy's dual of ``D − 𝒬ᵀP − P_M == 0`` is +γ; the flipped constraint gives −γ."""
    p = load_problem(PAPER / "case1.toml")
    model = build_model(p)
    assert model.cvx.is_dcp() and model.cvx.is_qp()
    model.cvx.solve(solver="CLARABEL")
    np.testing.assert_allclose(model.balance.dual_value, WRHO, atol=1e-8)
    P, PM = cp.Variable(p.n), cp.Variable(p.m)
    cost = cp.sum_squares(cp.multiply(np.sqrt(p.alpha), P)) + p.beta @ P + (p.W @ p.prices) @ PM
    flipped = p.Q.T @ P + PM == p.subgrid_sum(p.load)
    cp.Problem(cp.Minimize(cost), [flipped]).solve(solver="CLARABEL")
    np.testing.assert_allclose(flipped.dual_value, -np.array(WRHO), atol=1e-8)


@pytest.mark.parametrize("path", ALL_PROBLEMS, ids=lambda p: p.stem)
@pytest.mark.parametrize("solver", ["CLARABEL", "OSQP"])
def test_shipped_problems_cvxpy_equals_analytic(path, solver):
    p = load_problem(path)
    for seg in p.segments:
        r = solve_centralized(p, t=seg.t_start, solver=solver)
        # with coupled limits there is no closed form: the other solver is the cross-check
        a = (solve_centralized(p, t=seg.t_start, solver="OSQP" if solver == "CLARABEL" else "CLARABEL")
             if p.has_coupled_limits else analytic_optimum(p, t=seg.t_start))
        assert r.status == "optimal"
        np.testing.assert_allclose(r.P, a.P, atol=1e-6)
        np.testing.assert_allclose(r.P_M, a.P_M, atol=1e-6)
        np.testing.assert_allclose(r.gamma, a.gamma, atol=1e-6)
        np.testing.assert_allclose(r.objective, a.objective, rtol=1e-8, atol=1e-6)
        # absolute residuals, each within 1e-12 of its data scale (IEEE 300: loads of 5e6 kW)
        assert r.kkt.within() and a.kkt.within()


@settings(max_examples=25, deadline=None)
@given(m=st.integers(1, 12), dgs=st.integers(1, 5), mu=st.integers(1, 4),
       seed=st.integers(0, 10**6), limits=st.booleans(), pscale=st.floats(0.5, 3.0))
def test_random_problems_cvxpy_equals_analytic(m, dgs, mu, seed, limits, pscale):
    p = random_problem(m, dgs=dgs, mu=mu, seed=seed, limits=limits)
    p = replace(p, prices=p.prices * pscale, initial=None)  # drive DGs onto their limits
    r = solve_centralized(p, solver="CLARABEL")
    a = analytic_optimum(p)
    assert r.status == "optimal"
    np.testing.assert_allclose(r.P, a.P, atol=1e-6)
    np.testing.assert_allclose(r.gamma, a.gamma, atol=1e-6)
    # interior point leaves μ ~ tol/slack on a DG just inside a bound: 1e-5 $/kWh
    np.testing.assert_allclose(r.mu_lo, a.mu_lo, atol=1e-5)
    np.testing.assert_allclose(r.mu_hi, a.mu_hi, atol=1e-5)
    assert r.kkt.worst <= 1e-7


def test_bound_multipliers_and_clip():
    """With p_max = 60 kW the high-price DGs saturate: P = clip(...), μ_hi = γ − λ."""
    p = load_problem(PAPER / "case1.toml")
    p = replace(p, p_max=np.full(p.n, 60.0), initial=None)
    a = analytic_optimum(p)
    r = solve_centralized(p, solver="CLARABEL")
    g = a.gamma[p.dg_subgrid]
    np.testing.assert_allclose(a.P, np.clip((g - p.beta) / (2 * p.alpha), 0, 60), atol=0)
    at_max = a.P == 60.0
    assert at_max.sum() >= 8
    np.testing.assert_allclose(r.mu_hi[at_max], (g - a.lam)[at_max], atol=1e-7)
    np.testing.assert_allclose(r.P, a.P, atol=1e-6)
    assert r.kkt.worst <= 1e-7


def test_kkt_residuals_detect_a_wrong_point():
    p = load_problem(PAPER / "case1.toml")
    a = analytic_optimum(p)
    from edopt import kkt_residuals
    bad = kkt_residuals(p, 0.0, a.P + 1.0, a.P_M, a.gamma, a.mu_lo, a.mu_hi)
    assert bad.stationarity == pytest.approx(2 * 0.004 * 1.0, rel=1e-9)  # largest α·2·ΔP [$/kWh]
    assert bad.balance == pytest.approx(4.0, rel=1e-9)  # 4 DGs each 1 kW over [kW]
    assert bad.projection == pytest.approx(1.0, rel=1e-9)  # every DG 1 kW off its clip [kW]
    assert not bad.within() and a.kkt.within()


def test_large_problem_accuracy():
    """10^4 DGs: both solvers within 1e-7 relative KKT (tightened tolerances)."""
    p = random_problem(2500, seed=3)
    a = analytic_optimum(p)
    for solver in ("CLARABEL", "OSQP"):
        r = solve_centralized(p, solver=solver)
        assert r.kkt.worst <= 1e-7, solver
        np.testing.assert_allclose(r.P, a.P, atol=1e-5)


def test_unknown_solver_is_an_option_error():
    p = load_problem(PAPER / "case1.toml")
    with pytest.raises(OptionError, match="unknown or not installed solver 'nope'"):
        solve_centralized(p, solver="nope")
