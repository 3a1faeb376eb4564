"""The clipped loop propagated exactly (edopt.run.clipped) against independent answers."""
from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.optimize import brentq

from edopt import OptionError
from edopt.run.clipped import SwitchLog, propagate_clipped
from edopt.run.ivp import integrate_ivp
from edopt.run.linear import propagate_linear
from edopt.run.loop import closed_loop
from edopt.run.taylor import sign_pieces
from edopt.model.synth import random_problem
from edopt.design.weights import design_weights

from reference.switched import propagate_switched


def power_loop(p):
    """Mp, gp, x0 of the first segment exactly as simulate() builds them."""
    seg = p.segments[0]
    d = design_weights(p, t=0.0, eig_check=p.m <= 300)
    M, g = closed_loop(p, seg, d.omega, d.R)
    N = 2 * p.n + p.m + p.mu
    scale = np.concatenate([1.0 / (2 * p.alpha), np.ones(N - p.n)])
    shift = np.concatenate([p.beta, np.zeros(N - p.n)])
    Mp = (sp.diags_array(scale) @ M @ sp.diags_array(1.0 / scale)).tocsr()
    gp = scale * (M @ shift + g)
    init = p.initial
    x = np.concatenate([init.lam, init.chi, init.P_M, init.P_UG])
    return Mp, gp, scale * (x - shift)


def old_exact(p, Mp, gp, x0, rel):
    """The previous exact route (mode switching on the output grid), as a reference."""
    n, N = p.n, Mp.shape[0]
    fol = (~p.is_flexible).astype(float)
    Qflx = (p.Q.T @ sp.diags_array(p.is_flexible.astype(float))).tocsr()
    top, gtop = Mp[:n], gp[:n]

    def mats(active):
        sat = (~active).astype(float)
        C = sp.vstack([sp.csr_array((n, N)), sp.diags_array(fol * sat) @ top,
                       Qflx @ sp.diags_array(sat) @ top, sp.csr_array((p.mu, N))])
        cg = np.concatenate([np.zeros(n), fol * sat * gtop, Qflx @ (sat * gtop), np.zeros(p.mu)])
        return (Mp + C).tocsr(), gp + cg
    return propagate_switched(p, mats, x0, rel, "dense")


def limited(m, seed, pmax, pmin=0.0, horizon=1200.0):
    p = random_problem(m, limits=True, seed=seed, horizon=horizon)
    return replace(p, p_min=np.full(p.n, pmin), p_max=np.full(p.n, pmax), initial=None)


@pytest.mark.parametrize("m, seed, pmax, pmin", [(3, 1, 20.0, 0.0), (4, 2, 40.0, 10.0),
                                                 (2, 5, 30.0, -np.inf)])
def test_matches_solve_ivp_and_the_mode_switching_route(m, seed, pmax, pmin):
    p = limited(m, seed, pmax, pmin)
    Mp, gp, x0 = power_loop(p)
    rel = np.linspace(0.0, 40.0, 81)
    X, log = propagate_clipped(p, Mp, gp, x0, rel)
    assert log.count > 0
    Y = integrate_ivp(Mp, gp, x0, rel, method="DOP853", rtol=1e-12, atol=1e-12, saturation=p)
    scale = np.abs(Y).max()
    assert np.abs(X - Y).max() <= 1e-9 * scale
    Z, nsw = old_exact(p, Mp, gp, x0, np.linspace(0.0, 40.0, 801))
    assert np.abs(X - Z[:, ::10]).max() <= 1e-10 * scale
    assert nsw == log.count
    # outputs clipped, P̂ unclipped
    n = p.n
    assert (X[:n] < p.p_min[:, None] - 1e-6).any() or (X[:n] > p.p_max[:, None] + 1e-6).any()


def test_without_limits_equals_the_linear_propagation():
    p = random_problem(3, seed=4)
    Mp, gp, x0 = power_loop(p)
    rel = np.array([0.0, 0.3, 1.0, 7.5, 20.0, 20.0, 60.0])
    X, log = propagate_clipped(p, Mp, gp, x0, rel)
    Z = propagate_linear(Mp, gp, x0, rel, "dense")
    assert log.count == 0
    assert np.abs(X - Z).max() <= 1e-10 * np.abs(Z).max()


def _excursion():
    """DG 5 of this problem dips below 27.85 kW between t ≈ 1.0 s and t ≈ 8.7 s."""
    p0 = random_problem(2, seed=0, horizon=24000.0)
    rng = np.random.default_rng(3)
    lam = p0.beta + 2 * p0.alpha * rng.uniform(0, 120, p0.n)
    p_min = np.full(p0.n, -np.inf)
    p_min[5] = 27.850554035460167
    return replace(p0, initial=p0.initial_from(lam), p_min=p_min)


def test_short_excursion_on_a_coarse_grid_is_found():
    p = _excursion()
    Mp, gp, x0 = power_loop(p)
    rel = np.linspace(0.0, p.horizon, 2401)  # the default grid: 10 s
    X, log = propagate_clipped(p, Mp, gp, x0, rel)
    # reference switch times: roots of the exact P̂_5(t) (dense expm of the MC block)
    n = p.n
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n] = Mp[:n, :n].toarray()
    aug[:n, n] = gp[:n]
    z0 = np.append(x0[:n], 1.0)

    def f(t):
        return (sla.expm(aug * t) @ z0)[5] - p.p_min[5]
    t1, t2 = brentq(f, 0.5, 2.0, xtol=1e-13), brentq(f, 8.0, 9.5, xtol=1e-13)
    assert 7.6 < t2 - t1 < 7.8
    np.testing.assert_allclose(log.of(5), [t1, t2], atol=1e-6)
    assert log.count == 2 and [e[2] for e in log.events()] == ["enter_min", "leave_min"]
    # the state at t = 10 s against a fine-stepped solve_ivp of the clipped loop
    from scipy.integrate import solve_ivp
    fol = (~p.is_flexible).astype(float)
    Qflx = (p.Q.T @ sp.diags_array(p.is_flexible.astype(float))).tocsr()

    def rhs(t, x):
        dx = Mp @ x + gp
        sat = x[:n] < p.p_min
        corr = np.where(sat, dx[:n], 0.0)
        dx[n:2 * n] += fol * corr
        dx[2 * n:2 * n + p.m] += Qflx @ corr
        return dx
    ref = solve_ivp(rhs, (0, 10.0), x0, method="DOP853", rtol=1e-12, atol=1e-12,
                    max_step=0.01).y[:, -1]
    assert np.abs(X[:, 1] - ref).max() <= 1e-7 * np.abs(ref).max()


def test_random_problem_250_with_limits_runs():
    p = random_problem(250, limits=True, horizon=200.0)
    Mp, gp, x0 = power_loop(p)
    rel = np.linspace(0.0, 200.0, 401)
    X, log = propagate_clipped(p, Mp, gp, x0, rel)
    assert log.count > 100 and np.all(np.isfinite(X))
    # a spot check of the first 2 s against solve_ivp of the clipped loop (DOP853 at 1e-11
    # over 5 s took 7-15 s of the suite)
    Y = integrate_ivp(Mp, gp, x0, rel[:5], method="DOP853", rtol=1e-11, atol=1e-11,
                      saturation=p)
    assert np.abs(X[:, :5] - Y).max() <= 1e-6 * np.abs(Y).max()


def test_sign_pieces_finds_every_sign_change_of_a_random_polynomial():
    rng = np.random.default_rng(0)
    k, R, h = 400, 8, 1.0
    roots = rng.uniform(0, 1, (k, 3))
    roots[:50, 1] = roots[:50, 0] + rng.uniform(1e-6, 1e-4, 50)  # close pairs (short dips)
    C = np.zeros((R + 1, k))
    for q in range(k):
        c = np.polynomial.polynomial.polyfromroots(roots[q])
        C[:len(c), q] = c
    it, s0, sg = sign_pieces(C, np.zeros(k), h, np.full(k, 1e-15))
    for q in range(k):
        sel = it == q
        order = np.argsort(s0[sel])
        starts, signs = s0[sel][order], sg[sel][order]
        change = starts[1:][signs[1:] != signs[:-1]]
        r = np.sort(roots[q])
        # located to the rounding band: |f| <= eta means |Δs| <= eta/|f'|
        slope = np.abs(np.polynomial.polynomial.polyval(r, np.polynomial.polynomial.polyder(C[:, q])))
        assert len(change) == 3
        assert np.all(np.abs(change - r) <= 10 * 1e-15 / slope + 1e-12)


def test_bad_input_is_named():
    p = limited(2, 0, 30.0)
    Mp, gp, x0 = power_loop(p)
    with pytest.raises(OptionError, match="method"):
        propagate_clipped(p, Mp, gp, x0, np.array([0.0, 1.0]), method="euler")
    with pytest.raises(OptionError, match="rel"):
        propagate_clipped(p, Mp, gp, x0, np.array([1.0, 0.5]))
    with pytest.raises(OptionError, match="not the all-active closed loop"):
        propagate_clipped(p, Mp, gp + 1.0, x0, np.array([0.0, 1.0]))
    assert isinstance(propagate_clipped(p, Mp, gp, x0, np.array([0.0]))[1], SwitchLog)


def _mc_path(p, Mp, gp, x0, dt, T):
    """P̂(t) on a grid of step dt from the dense expm of the MC block (the exact law)."""
    n = p.n
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n] = Mp[:n, :n].toarray()
    aug[:n, n] = gp[:n]
    step = sla.expm(aug * dt)
    z = np.append(x0[:n], 1.0)
    out = [z[:n]]
    for _ in range(int(round(T / dt))):
        z = step @ z
        out.append(z[:n])
    return np.array(out), aug


def test_a_late_crossing_is_found_after_a_quiet_stretch(monkeypatch):
    """DG 0 reaches a limit only at ~400 s on its slow approach (3.8 kW from its final value):
    the switch-free tail is certified only once no DG can reach a limit, so the switch is
    found exactly and the tail starts after it."""
    from edopt.run import clipped
    p0 = random_problem(20, seed=2)
    Mp, gp, x0 = power_loop(p0)
    Ph, aug = _mc_path(p0, Mp, gp, x0, 1.0, p0.horizon)
    k, tc = 0, 400
    # a limit crossed once, late, on the slow approach to the final value
    target = Ph[tc, k]
    assert np.all(np.diff(Ph[200:, k]) * np.sign(Ph[-1, k] - Ph[200, k]) > 0)
    side = 1 if Ph[-1, k] > target else -1
    p_min, p_max = np.full(p0.n, -np.inf), np.full(p0.n, np.inf)
    (p_max if side > 0 else p_min)[k] = target
    assert np.all(np.sign(Ph[:tc, k] - target) != side)  # never beyond it before ~400 s
    p = replace(p0, p_min=p_min, p_max=p_max)
    calls = []
    real_tail = clipped.ClippedLoop._tail

    def spy(self, x, active, ts, out, progress):
        calls.append((len(ts), bool(active[k])))
        return real_tail(self, x, active, ts, out, progress)
    monkeypatch.setattr(clipped.ClippedLoop, "_tail", spy)
    rel = np.linspace(0.0, p.horizon, 241)
    X, log = propagate_clipped(p, Mp, gp, x0, rel)
    z0 = np.append(x0[:p.n], 1.0)
    root = brentq(lambda t: (sla.expm(aug * t) @ z0)[k] - target, tc - 1.0, tc + 1.0, xtol=1e-12)
    assert log.count == 1 and log.dgs[0] == k
    np.testing.assert_allclose(log.times, [root], atol=1e-6)
    # the tail was used, and only after the switch (DG 3 saturated in it)
    assert len(calls) == 1 and calls[0][1] is False and calls[0][0] < 241 - tc / 5
    ref = integrate_ivp(Mp, gp, x0, rel, method="DOP853", rtol=1e-12, atol=1e-12, saturation=p)
    assert np.abs(X - ref).max() <= 1e-8 * np.abs(ref).max()


def test_shared_and_per_subgrid_propagators_agree(monkeypatch):
    """Identical subgrids share one propagator (GEMM, UG through μ templates); the
    per-subgrid stacks (einsum) must give the same states and switches."""
    from edopt.run import clipped, subgrids
    p = limited(12, 3, 40.0)
    Mp, gp, x0 = power_loop(p)
    rel = np.linspace(0.0, 60.0, 61)
    out = {}
    for share in (1, 10**9):
        monkeypatch.setattr(subgrids, "SHARE_MIN", share)
        loop = clipped.ClippedLoop(p, Mp, gp)
        assert all(b.shared == (share == 1) for b in loop.systems.batches)
        out[share] = propagate_clipped(p, Mp, gp, x0, rel)
    (X1, l1), (X2, l2) = out[1], out[10**9]
    assert l1.count == l2.count > 0
    np.testing.assert_allclose(l1.times, l2.times, atol=1e-9)
    assert np.abs(X1 - X2).max() <= 1e-11 * np.abs(X1).max()


def test_tail_krylov_from_a_nearly_stationary_state():
    """The tail's Krylov propagation from a state close to equilibrium (where an augmented
    start vector [x; 1] looks like an invariant subspace) against dense expm."""
    from edopt.run.krylov import krylov_windows
    p = random_problem(40, seed=1)
    Mp, gp, x0 = power_loop(p)
    x = propagate_linear(Mp, gp, x0, np.array([400.0]), "dense")[:, 0]
    assert np.abs(Mp @ x + gp).max() < 1e-4 * np.abs(x).max()
    ts = np.linspace(0.0, 800.0, 161)
    ref = propagate_linear(Mp, gp, x, ts, "dense")
    out = np.empty((len(ts), len(x)))
    seen = []
    assert krylov_windows(Mp, gp, x, ts, out, seen.append)
    assert np.abs(out.T - ref).max() <= 1e-10 * np.abs(ref).max()
    assert seen[-1] == 1.0


def test_progress_is_reported_every_two_percent():
    p = limited(30, 4, 40.0)
    Mp, gp, x0 = power_loop(p)
    rel = np.linspace(0.0, p.horizon, 241)
    seen = []
    X, log = propagate_clipped(p, Mp, gp, x0, rel, progress=seen.append)
    assert log.count > 0
    f = np.array(seen)
    assert f[-1] == 1.0 and np.all(np.diff(f) >= 0) and np.all((f >= 0) & (f <= 1))
    assert np.diff(np.r_[0.0, f]).max() <= 0.021


def test_long_steps_with_a_large_log_norm_do_not_overflow():
    """Regression (edopt selftest --count 1000 --seed 7, problem 306: 8 subgrids on a
    star, ring clusters, binding limits): the Taylor remainder bound e^{μh} overflowed
    (math range error) on a long output step; it now fails the bound and halves the step."""
    from edopt.design.plan import plan
    from edopt.studies.selftest import _Run, _steady_state, generate

    ss = np.random.SeedSequence(7).spawn(1000)[306]
    p = generate(np.random.default_rng(ss), 306)
    assert p.has_dg_limits
    run = _Run()
    _steady_state(p, plan(p), 306, run)  # simulate over 40 time constants, then verify
    assert run.failures == [] and run.runs.get("steady-state") == 1
    assert run.worst["steady-state"] < 1e-3  # VF01/03/06 far inside their tolerances


def test_taylor_shift_is_the_recentred_polynomial():
    """shift(C, s) holds the coefficients of q(σ) = p(s + σ): both evaluated at random σ
    (degree 0 to 25, scalar and per-column s), to rounding of the coefficients' scale."""
    from edopt.run.taylor import horner, shift
    rng = np.random.default_rng(4)
    for R in (0, 1, 3, 12, 25):
        C = rng.normal(size=(R + 1, 6)) * (0.6 ** np.arange(R + 1))[:, None]
        for s in (0.7, rng.uniform(0.0, 1.3, 6)):
            q = shift(C, s)
            for sig in rng.uniform(0.0, 0.5, 3):
                scale = horner(np.abs(C), 1.8)  # >= Σ|c_r||s + σ|^r
                np.testing.assert_allclose(horner(q, sig), horner(C, s + sig), rtol=0,
                                           atol=1e-14 * scale.max())
