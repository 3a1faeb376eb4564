"""The closed-loop simulator: optimum at steady state, exactness, invariant, events."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from edopt import DesignError, analytic_optimum, load_problem, parse_problem
from edopt.run.continuous import simulate
from edopt.run.loop import closed_loop
from edopt.model.synth import random_problem
import edopt

from conftest import PAPER

ATOL_MC = 1e-9  # $/kWh
ATOL_P = 1e-6  # kW


def _end_state(run, p):
    x = run.state_end
    n, m = p.n, p.m
    return x[:n], x[n:2 * n], x[2 * n:2 * n + m], x[2 * n + m:]


def test_case1_steady_state_is_the_optimum():
    p = load_problem(PAPER / "case1.toml")
    tr = simulate(p, edopt.plan(p, ground_truth=False))
    a = analytic_optimum(p)
    np.testing.assert_allclose(tr.lam[:, -1], a.lam, atol=ATOL_MC)
    np.testing.assert_allclose(tr.P[:, -1], a.P, atol=ATOL_P)
    np.testing.assert_allclose(tr.P_M[:, -1], a.P_M, atol=ATOL_P)
    np.testing.assert_allclose(tr.P_UG[:, -1], a.P_UG, atol=ATOL_P)
    np.testing.assert_allclose(tr.chi[:, -1], 0.0, atol=ATOL_P)
    np.testing.assert_allclose(tr.balance[:, -1], 0.0, atol=ATOL_P)
    # during the transient the imbalance is exactly −𝒬ᵀχ (Theorem TH21's invariant)
    Qchi = np.stack([p.subgrid_sum(c) for c in tr.chi.T], axis=1)
    np.testing.assert_allclose(tr.balance + Qchi, 0.0, atol=1e-8)
    assert np.abs(tr.balance).max() > 10  # ... which is not small: the estimator lags
    assert tr.invariant_drift <= 1e-8
    assert tr.time[0] == 0 and tr.time[-1] == 1200 and tr.lam.shape == (32, len(tr.time))


def test_closed_form_trajectory():
    """Flexible agents start at their targets, so they stay; the follower obeys
    λ₂ = c + δe^{−K1 t}, χ₂ = K1δ/(2α)(e^{−K1 t} − e^{−K2 t})/(K2 − K1),
    P_M = P_M(0) + K2∫χ₂ (the flexible agent hears its follower: B̃χ = −χ₂)."""
    K1, K2, alpha, beta, c = 1.0, 0.5, 0.005, 0.1, 0.3
    text = f"""
[problem]
name = "closed-form"
horizon = 20.0
K1 = {K1}
K2 = {K2}
[[utility_grid]]
name = "U1"
price = {c}
[[utility_grid]]
name = "U2"
price = {c}
""" + "".join(f"""
[[subgrid]]
name = "S{j}"
flexible = "S{j}.F"
edges = [["S{j}.G", "S{j}.F"], ["S{j}.F", "S{j}.G"]]
[[subgrid.dg]]
name = "S{j}.F"
alpha = {alpha}
beta = {beta}
load = 50.0
[[subgrid.dg]]
name = "S{j}.G"
alpha = {alpha}
beta = {beta}
load = 50.0
""" for j in (1, 2)) + f"""
[vpp]
W = [[0.5, 0.5], [0.5, 0.5]]
pinned = ["S1"]
ug_pinned = ["U1"]
[communication]
flexible_edges = [["S1", "S2"], ["S2", "S1"]]
ug_edges = [["U1", "U2"], ["U2", "U1"]]
[initial]
lambda = [{c}, {beta}, {c}, {beta}]
"""
    p = parse_problem(__import__("tomllib").loads(text))
    ts = np.linspace(0, 20, 41)
    tr = simulate(p, edopt.plan(p, ground_truth=False), times=ts, dt=0.5)
    delta = beta - c
    lam2 = c + delta * np.exp(-K1 * ts)
    chi2 = K1 * delta / (2 * alpha) * (np.exp(-K1 * ts) - np.exp(-K2 * ts)) / (K2 - K1)
    # P_M(0) = D − P(0) = 100 − (c − β)/2α;  K2∫χ₂ = K1δ/(2α)(K2(1 − e^{−K1t})/K1 − (1 − e^{−K2t}))/(K2 − K1)
    PM0 = 100 - (c - beta) / (2 * alpha)
    PM = PM0 + K1 * delta / (2 * alpha) * (K2 * (1 - np.exp(-K1 * ts)) / K1
                                           - (1 - np.exp(-K2 * ts))) / (K2 - K1)
    cols = [int(np.flatnonzero(np.isclose(tr.time, t))[0]) for t in ts]
    np.testing.assert_allclose(tr.lam[0, cols], c, atol=1e-12)
    np.testing.assert_allclose(tr.lam[1, cols], lam2, atol=1e-12)
    np.testing.assert_allclose(tr.chi[1, cols], chi2, atol=1e-9)
    np.testing.assert_allclose(tr.P_M[0, cols], PM, atol=1e-9)


@pytest.mark.parametrize("case", ["case1", "case3", "case4"])
def test_exact_equals_solve_ivp(case):
    p = load_problem(PAPER / f"{case}.toml")
    ex = simulate(p, edopt.plan(p, ground_truth=False), dt=10.0)
    iv = simulate(p, edopt.plan(p, ground_truth=False), dt=10.0, method="RK45")
    scale = np.abs(ex.P_UG).max()
    for a, b in ((ex.lam, iv.lam), (ex.chi, iv.chi), (ex.P_M, iv.P_M), (ex.P_UG, iv.P_UG)):
        np.testing.assert_allclose(a, b, atol=1e-6 * scale)


def test_krylov_sparse_dense_agree():
    p = random_problem(150, seed=4, n_pinned=15, horizon=300.0)
    d = simulate(p, edopt.plan(p, ground_truth=False), dt=10.0, method="dense")
    k = simulate(p, edopt.plan(p, ground_truth=False), dt=10.0, method="krylov")
    s = simulate(p, edopt.plan(p, ground_truth=False), dt=10.0, method="sparse")
    scale = np.abs(d.P_UG).max()
    for other in (k, s):
        np.testing.assert_allclose(other.lam, d.lam, atol=1e-10)
        np.testing.assert_allclose(other.P_M, d.P_M, atol=1e-9 * scale)
        np.testing.assert_allclose(other.P_UG, d.P_UG, atol=1e-9 * scale)


def test_closed_loop_is_solvable_by_hand_structure():
    """M's λ block is K1(E S Eᵀ − L̃): flexible rows hold S, follower rows hold −L̃."""
    p = load_problem(PAPER / "case1.toml")
    from edopt.design.weights import design_weights
    d = design_weights(p)
    M, g = closed_loop(p, p.segments[0], d.omega, d.R)
    Md = M.toarray()
    S = p.A.toarray() * d.omega.weights.toarray() / d.omega.rho - np.eye(8) - np.diag(p.pinned)
    np.testing.assert_allclose(Md[np.ix_(p.flexible, p.flexible)], S, atol=1e-15)
    np.testing.assert_allclose(Md[1, :4], [1, -3, 1, 1], atol=0)  # follower row of −L̃
    np.testing.assert_allclose(g[0], 0.195, atol=1e-15)  # K1·b·Wρ at SG1's flexible agent


@settings(max_examples=12, deadline=None)
@given(m=st.integers(2, 10), dgs=st.integers(1, 4), mu=st.integers(2, 4), seed=st.integers(0, 10**6))
def test_random_problems_reach_the_optimum(m, dgs, mu, seed):
    p = random_problem(m, dgs=dgs, mu=mu, seed=seed, n_pinned=m)
    from dataclasses import replace
    from edopt.design.weights import design_weights
    d = design_weights(p)
    rate = min(d.omega.certificate.rate, d.R.certificate.rate, 0.5)  # slowest certified mode
    p = replace(p, horizon=max(600.0, 40.0 / rate), initial=None)  # e^{-40}: converged
    tr = simulate(p, edopt.plan(p, ground_truth=False), dt=p.horizon / 10)
    a = analytic_optimum(p)
    np.testing.assert_allclose(tr.lam[:, -1], a.lam, atol=ATOL_MC)
    np.testing.assert_allclose(tr.P_M[:, -1], a.P_M, atol=ATOL_P)
    np.testing.assert_allclose(tr.P_UG[:, -1], a.P_UG, atol=ATOL_P * m)
    np.testing.assert_allclose(tr.balance[:, -1], 0.0, atol=ATOL_P)
    assert tr.invariant_drift <= 1e-8


def test_events_take_effect_at_their_times():
    p = load_problem(PAPER / "case3-redesign.toml")
    tr = simulate(p, edopt.plan(p, ground_truth=False), times=[400.0, 800.0])
    k = np.flatnonzero(tr.time == 400.0)
    assert len(k) == 2  # pre- and post-event columns
    pre, post = k
    np.testing.assert_allclose(tr.lam[:, pre], tr.lam[:, post], atol=0)  # λ continuous
    dd = 0.2 * p.load
    fol = ~p.is_flexible
    np.testing.assert_allclose(tr.chi[fol, post] - tr.chi[fol, pre], dd[fol], atol=1e-12)
    np.testing.assert_allclose(tr.P_M[:, post] - tr.P_M[:, pre], dd[p.flexible], atol=1e-12)
    st_ = tr.at(400.0)  # just before the event: segment 0's optimum
    np.testing.assert_allclose(st_["P_M"], analytic_optimum(p, t=0).P_M, atol=ATOL_P)
    for run in tr.segments:
        a = analytic_optimum(p, t=run.segment.t_start)
        lam, chi, PM, PUG = _end_state(run, p)
        np.testing.assert_allclose(PM, a.P_M, atol=ATOL_P)
        np.testing.assert_allclose(PUG, a.P_UG, atol=ATOL_P)


@pytest.mark.parametrize("bus", ["SG3.DG1", "SG5.DG3"])  # a flexible agent's bus, a follower's
def test_load_step_returns_every_subgrid_to_balance(write, bus):
    text = (PAPER / "case1.toml").read_text() + f"""
[[event]]
time = 300.0
loads = {{ "{bus}" = 95.0 }}
weights = "redesign"
"""
    p = load_problem(write(text))
    tr = simulate(p, edopt.plan(p, ground_truth=False), times=[300.0])
    Qchi = np.stack([p.subgrid_sum(c) for c in tr.chi.T], axis=1)
    np.testing.assert_allclose(tr.balance + Qchi, 0.0, atol=1e-8)  # invariant through the step
    np.testing.assert_allclose(tr.balance[:, -1], 0.0, atol=ATOL_P)  # back to balance
    a = analytic_optimum(p, t=1200.0)
    np.testing.assert_allclose(tr.P_M[:, -1], a.P_M, atol=ATOL_P)
    j, i = p.index_of("subgrid", bus.split(".")[0]), p.index_of("dg", bus)
    np.testing.assert_allclose(a.P_M[j] - analytic_optimum(p).P_M[j], 95.0 - p.load[i], atol=1e-9)
    np.testing.assert_allclose(tr.P_UG[:, -1], a.P_UG, atol=ATOL_P)
    np.testing.assert_allclose(tr.chi[:, -1], 0.0, atol=ATOL_P)


def test_fixed_weights_after_price_change_miss_the_optimum():
    """Case 2 as the paper states it (Case 1's weights kept): λ_F converges to the old
    Perron direction scaled by the pinned target, not to the new Wρ."""
    p = load_problem(PAPER.parent / "limits" / "case2-limited.toml")  # with DG limits 0-120 kW
    tr = simulate(p, edopt.plan(p, ground_truth=False))
    run = tr.segments[1]
    lam, *_ = _end_state(run, p)
    v_old = p.W @ p.prices
    new = p.W @ np.array([0.2, 0.4, 0.6])
    np.testing.assert_allclose(lam[p.flexible], v_old * new[0] / v_old[0], atol=1e-8)
    assert np.abs(lam[p.flexible] - new).max() > 0.45
    assert not run.cert_omega.perron and run.cert_omega.residual > 0.5
    # λ = 1.048 in SG5/SG6 drives DGs past p_max: their outputs are clipped at 120 kW
    P = p.output(lam)
    i = p.index_of("dg", "SG5.DG2")
    assert (lam[i] - p.beta[i]) / (2 * p.alpha[i]) > 150 and P[i] == 120.0
    assert tr.saturated >= 8


def test_unbalanced_cluster_is_flagged_and_breaks_the_estimator(write, case1_text):
    # SG1: drop the edge DG1 <- DG2 so 1ᵀL_1 != 0
    text = case1_text.replace('name = "SG1"\nflexible = "SG1.DG1"\ntopology = "complete"',
                              'name = "SG1"\nflexible = "SG1.DG1"\nedges = ' + str([
                                  [f"SG1.DG{a}", f"SG1.DG{b}"] for a in range(1, 5)
                                  for b in range(1, 5) if a != b and (a, b) != (1, 2)]).replace("'", '"'))
    p = load_problem(write(text))
    assert not p.cluster_balanced[0] and p.cluster_balanced[1:].all()
    tr = simulate(p, edopt.plan(p, ground_truth=False))
    assert any("not balanced" in w and "'SG1'" in w for w in tr.warnings)
    assert tr.invariant_drift > 1.0  # kW
    assert abs(tr.balance[0, -1]) > 1.0 and np.abs(tr.balance[1:, -1]).max() < 1e-6


def test_single_subgrid_cannot_be_designed():
    p = random_problem(1, mu=2, seed=0)
    with pytest.raises(DesignError, match="the Lemma needs at least 2 subgrids"):
        simulate(p, edopt.plan(p, ground_truth=False))


def test_mode_matrices_equal_closed_loop_with_active_set():
    """The switched route's cheap per-mode update equals closed_loop(..., active) transformed."""
    import scipy.sparse as sp
    from edopt.run.loop import mode_matrices, power_coordinates
    from edopt.design.weights import design_weights
    p = load_problem(PAPER / "case1.toml")
    d = design_weights(p)
    seg = p.segments[0]
    scale, shift = power_coordinates(p)
    D, Di = sp.diags_array(scale), sp.diags_array(1 / scale)
    active = np.ones(p.n, bool)
    active[[1, 6, 17, 30]] = False
    Ma, ga = closed_loop(p, seg, d.omega, d.R, active=active)
    M0, g0 = closed_loop(p, seg, d.omega, d.R)
    Mp, gp = (D @ M0 @ Di).tocsr(), scale * (M0 @ shift + g0)
    Mm, gm = mode_matrices(p, Mp, gp)(active)
    np.testing.assert_allclose(Mm.toarray(), (D @ Ma @ Di).toarray(), atol=1e-12)
    np.testing.assert_allclose(gm, scale * (Ma @ shift + ga), atol=1e-12)


def test_redesign_with_a_nonpositive_ug_target_keeps_R_and_says_so(write):
    """Prices so high that every subgrid exports: Wᵀ P_M* < 0, the Lemma cannot give R."""
    text = (PAPER / "case1.toml").read_text() + """
[[event]]
time = 600.0
prices = [1.5, 1.6, 1.7]
weights = "redesign"
"""
    p = load_problem(write(text))
    assert np.all(analytic_optimum(p, t=700).P_UG < 0)
    tr = simulate(p, edopt.plan(p, ground_truth=False), dt=10.0)
    assert any("t = 600 s: R: desired output of UG" in w and "R is kept" in w for w in tr.warnings)
    run = tr.segments[1]
    assert not run.cert_R.perron and run.cert_omega.ok
    from edopt.pipeline import verify_run
    v = verify_run(tr.plan, tr)
    s = v.segments[1]
    assert s.check("VF01").passed and not s.check("VF10").passed


def test_krylov_from_a_large_nearly_stationary_state_does_not_freeze():
    """Regression: Arnoldi breakdown was judged against ‖x‖ instead of ‖M‖; from a state at
    the optimum with 1e5-kW exchanges and the UG outputs 0.05 kW off, the Krylov route
    declared an invariant subspace at once and froze the UG modes (5 kW off at the end)."""
    from dataclasses import replace

    from edopt.design.plan import plan
    p = random_problem(400, seed=1, horizon=300.0)  # N = 3603 > DENSE_MAX: Krylov
    p = replace(p, load=p.load * 1e4)
    a = analytic_optimum(p)
    init = p.initial_from(a.gamma[p.dg_subgrid].copy(), chi=np.zeros(p.n), P_M=a.P_M.copy(),
                          P_UG=a.P_UG + 0.05)
    q = replace(p, initial=init)
    pl = plan(q, ground_truth=False)
    k = simulate(q, pl, dt=50.0, method="krylov")
    s = simulate(q, pl, dt=50.0, method="sparse")
    assert k.method == "krylov"
    np.testing.assert_allclose(k.P_UG, s.P_UG, rtol=0, atol=1e-3)  # relative 1e-11 of 1e8 kW
    np.testing.assert_allclose(k.P_UG[:, -1], a.P_UG, rtol=0, atol=1e-3)


@pytest.mark.parametrize("shape", ["1d", "n1", "nT"])
def test_invariant_affine_route_equals_the_clipped_form(shape):
    """Without DG limits the invariant takes the affine route 𝒬ᵀP = Sλ − c; it equals the
    defining form 𝒬ᵀ(χ − (d − P(λ))) + P_M for every documented shape of the loads, (n,),
    (n, 1) broadcast and (n, T) (the last once raised a broadcasting error)."""
    from edopt.run.loop import invariant

    p = load_problem(PAPER / "case1.toml")
    assert not p.has_dg_limits
    rng = np.random.default_rng(3)
    T = 5
    lam, chi = 0.1 + 0.2 * rng.random((p.n, T)), rng.random((p.n, T))
    PM, loads = rng.random((p.m, T)), 100 * rng.random((p.n, T))
    if shape == "1d":
        lam, chi, PM, loads = lam[:, 0], chi[:, 0], PM[:, 0], loads[:, 0]
    elif shape == "n1":
        loads = loads[:, :1]
    P = (lam - p.beta.reshape((-1,) + (1,) * (lam.ndim - 1))) / (2 * p.alpha.reshape((-1,) + (1,) * (lam.ndim - 1)))
    ref = p.Q.T @ (chi - (loads - P)) + PM
    got = invariant(p, lam, chi, PM, loads)
    assert got.shape == ref.shape
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-9)
