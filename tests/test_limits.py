"""Generator limits and coupled constraints (the paper's future work), end to end."""
from dataclasses import replace

import numpy as np
import pytest

from edopt import OptionError, analytic_optimum, load_problem, solve_centralized
from edopt.cli import main
from edopt.run.continuous import simulate
import edopt
from edopt.pipeline import verify_problem

from conftest import ROOT, assert_generator_output_matches

LIM = ROOT / "problems" / "limits"


@pytest.mark.parametrize("stem, at_max, at_min", [("case1-pmax60", 16, 0), ("case1-pmin30", 0, 8)])
def test_constrained_optimum_is_the_analytic_clip(stem, at_max, at_min):
    p = load_problem(LIM / f"{stem}.toml")
    a = analytic_optimum(p)
    g = (p.W @ p.prices)[p.dg_subgrid]
    np.testing.assert_allclose(a.P, np.clip((g - p.beta) / (2 * p.alpha), p.p_min, p.p_max), atol=0)
    assert int((a.P == p.p_max).sum()) == at_max and int((a.P == p.p_min).sum()) == at_min
    for solver in ("CLARABEL", "OSQP"):
        r = solve_centralized(p, solver=solver)
        np.testing.assert_allclose(r.P, a.P, atol=1e-6)
        np.testing.assert_allclose(r.gamma, a.gamma, atol=1e-7)
        assert r.kkt.worst <= 1e-7


def _both_bounds():
    p = load_problem(LIM / "case1-pmax60.toml")
    return replace(p, p_min=np.full(p.n, 30.0), initial=None)


def test_simulated_steady_state_is_the_constrained_optimum_with_dgs_at_both_bounds():
    p = _both_bounds()
    a = analytic_optimum(p)
    assert (a.P == 30).sum() >= 8 and (a.P == 60).sum() >= 8
    tr = simulate(p, edopt.plan(p, ground_truth=False))
    assert tr.switches > 0 and tr.saturated >= 16
    np.testing.assert_allclose(tr.P[:, -1], a.P, atol=1e-6)
    np.testing.assert_allclose(tr.lam[:, -1], a.gamma[p.dg_subgrid], atol=1e-9)  # agents' MC → W_jρ
    np.testing.assert_allclose(tr.P_M[:, -1], a.P_M, atol=1e-6)
    np.testing.assert_allclose(tr.P_UG[:, -1], a.P_UG, atol=1e-6)
    np.testing.assert_allclose(tr.balance[:, -1], 0.0, atol=1e-6)


def test_balance_invariant_holds_through_saturation():
    p = _both_bounds()
    tr = simulate(p, edopt.plan(p, ground_truth=False))
    Qchi = np.stack([p.subgrid_sum(c) for c in tr.chi.T], axis=1)
    np.testing.assert_allclose(tr.balance + Qchi, 0.0, atol=1e-8)
    assert tr.invariant_drift <= 1e-8
    # the outputs really are clipped during the run
    assert tr.P.min() >= 30.0 and tr.P.max() <= 60.0


def test_switched_propagation_matches_solve_ivp_of_the_clipped_loop():
    p = _both_bounds()
    ex = simulate(p, edopt.plan(p, ground_truth=False), dt=5.0)
    iv = simulate(p, edopt.plan(p, ground_truth=False), dt=5.0, method="RK45")
    assert ex.switches > 0
    np.testing.assert_allclose(ex.P, iv.P, atol=1e-4)
    np.testing.assert_allclose(ex.P_M, iv.P_M, atol=1e-4)
    np.testing.assert_allclose(ex.P_UG, iv.P_UG, atol=1e-4)


def test_limit_problems_verify_against_the_constrained_optimum():
    for stem in ("case1-pmax60", "case1-pmin30"):
        v = verify_problem(load_problem(LIM / f"{stem}.toml"))
        assert v.passed, stem


def test_coupled_constraints_are_reported_unreachable_with_the_right_numbers():
    p = load_problem(LIM / "case1-coupled.toml")
    with pytest.raises(OptionError, match="no closed-form optimum"):
        analytic_optimum(p)
    r = solve_centralized(p)
    assert r.status == "optimal" and r.kkt.worst <= 1e-7
    # SG1 imports its 300 kW cap, so its DGs make D − 300 = 100 kW:
    # Σ_i (γ − β_i)/(2α_i) = 100  =>  γ = (100 + Σ β_i/2α_i) / Σ 1/2α_i
    inv = 1 / (2 * p.alpha[:4])
    gamma1 = (100 + (p.beta[:4] * inv).sum()) / inv.sum()
    np.testing.assert_allclose(r.gamma[0], gamma1, atol=1e-7)
    np.testing.assert_allclose([r.P_M[0], r.P_UG[0]], [300.0, 600.0], atol=1e-6)
    assert r.nu["pm_max"][0] > 0 and r.nu["ug_max"][0] > 0
    v = verify_problem(p)
    assert not v.passed
    s = v.segments[0]
    np.testing.assert_allclose(s.check("VF01").value, gamma1 - 0.195, atol=1e-6)
    assert s.check("VF01").where.startswith("SG1.")
    free = analytic_optimum(p, ignore_coupled=True)
    np.testing.assert_allclose(s.check("VF13").value, free.P_UG[0] - 600.0, atol=1e-6)  # 72.8 kW
    (u,) = v.unreachable
    assert u["gamma_gap_at"] == "SG1" and u["binding"] == ["P_M of 'SG1' at 300 kW",
                                                          "output of UG 'UG1' at 600 kW"]
    np.testing.assert_allclose(u["gamma_gap"], gamma1 - 0.195, atol=1e-6)
    assert u["cost_optimum"] > u["cost_scheme_target"]


def test_infeasible_limits_name_the_subgrid_or_ug(write, capsys):
    text = (LIM / "case1-limited.toml").read_text()  # the DG limits make P_M's range finite
    bad = text.replace('name = "SG2"\nflexible', 'name = "SG2"\npm_max = -200.0\nflexible', 1)
    p = load_problem(write(bad))
    r = solve_centralized(p)
    assert r.status == "infeasible" and "subgrid 'SG2'" in r.message and "[-80, 400]" in r.message
    assert main(["solve", str(write(bad)), "--json"]) == 1
    bad = text.replace('price = 0.1  # [$/kWh]', 'price = 0.1  # [$/kWh]\np_max = -500.0', 1)
    r = solve_centralized(load_problem(write(bad)))
    assert r.status == "infeasible" and "utility grid 'UG1'" in r.message
    assert main(["solve", str(write(bad))]) == 1
    assert "utility grid 'UG1'" in capsys.readouterr().out


def test_coupled_limit_bad_input(write):
    from edopt import ProblemError
    text = (ROOT / "problems" / "paper" / "case1.toml").read_text()
    bad = text.replace('name = "SG2"\nflexible', 'name = "SG2"\npm_min = 10.0\npm_max = 5.0\nflexible', 1)
    with pytest.raises(ProblemError, match="subgrid 'SG2': pm_min 10.0 > pm_max 5.0"):
        load_problem(write(bad))


def test_limit_files_match_generator(tmp_path, monkeypatch):
    assert_generator_output_matches(LIM / "generate.py", tmp_path, monkeypatch)


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=8, deadline=None)
@given(m=st.integers(2, 6), seed=st.integers(0, 10**6), pscale=st.floats(0.6, 2.0))
def test_random_limited_problems_reach_the_constrained_optimum(m, seed, pscale):
    from edopt.model.synth import random_problem
    from edopt.design.weights import design_weights
    p = random_problem(m, seed=seed, limits=True, n_pinned=m)
    p = replace(p, prices=p.prices * pscale, initial=None)
    from hypothesis import assume
    # the Lemma cannot design R when a UG's target Wᵀ P_M* is <= 0 (tested elsewhere)
    assume(np.all(analytic_optimum(p).P_UG > 0))
    d = design_weights(p)
    rate = min(d.omega.certificate.rate, d.R.certificate.rate, 0.5)
    p = replace(p, horizon=max(600.0, 40.0 / rate), initial=None)
    tr = simulate(p, edopt.plan(p, ground_truth=False), dt=p.horizon / 400)
    a = analytic_optimum(p)
    np.testing.assert_allclose(tr.P[:, -1], a.P, atol=1e-6)
    np.testing.assert_allclose(tr.P_M[:, -1], a.P_M, atol=1e-6)
    np.testing.assert_allclose(tr.P_UG[:, -1], a.P_UG, atol=1e-6 * m)
    np.testing.assert_allclose(tr.balance[:, -1], 0.0, atol=1e-6)
    assert tr.invariant_drift <= 1e-8


def test_random_problems_reach_the_optimum_m2_dgs2_mu3_seed662():
    """The example that made test_simulate's property test fail at random (issue 11,
    class 8): subgrid S1 exported and UG U2's target Wᵀ P_M* was −17.1 kW.  The generator
    now keeps its promise, so the Lemma designs R and the scheme reaches the optimum."""
    from edopt.model.synth import MIN_IMPORT, random_problem
    from edopt.design.weights import design_weights
    p = random_problem(2, dgs=2, mu=3, seed=662, n_pinned=2)
    a = analytic_optimum(p)
    # independent check of the promise: P_M* = D − Σ clip((W_jρ − β)/2α) per subgrid
    P = (p.W @ p.prices)[p.dg_subgrid]
    P = (P - p.beta) / (2 * p.alpha)
    P_M = p.subgrid_sum(p.load) - p.subgrid_sum(P)
    np.testing.assert_allclose(a.P_M, P_M, atol=1e-9)
    assert np.all(P_M >= MIN_IMPORT * 2 - 1e-9) and np.all(p.W.T @ P_M > 0)
    d = design_weights(p)
    rate = min(d.omega.certificate.rate, d.R.certificate.rate, 0.5)
    p = replace(p, horizon=max(600.0, 40.0 / rate), initial=None)
    tr = simulate(p, edopt.plan(p, ground_truth=False), dt=p.horizon / 10)
    np.testing.assert_allclose(tr.lam[:, -1], a.lam, atol=1e-9)
    np.testing.assert_allclose(tr.P_M[:, -1], a.P_M, atol=1e-6)
    np.testing.assert_allclose(tr.P_UG[:, -1], a.P_UG, atol=2e-6)
    np.testing.assert_allclose(tr.balance[:, -1], 0.0, atol=1e-6)
    assert tr.invariant_drift <= 1e-8
