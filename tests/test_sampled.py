"""The sampled execution model against independent answers: the matrix iteration of the
closed loop, the continuous optimum, the predicted growth of an unstable step, and the
invariant's bookkeeping under delay and loss."""
from dataclasses import replace

import numpy as np
import pytest

from edopt import OptionError, analytic_optimum, load_problem
from edopt.run.loop import closed_loop
from edopt.verify.margins import margins
from edopt.design.plan import plan
from edopt.run.sampled import full_state, owners, simulate_sampled, split_loop
from edopt.verify.verification import verify

from conftest import PAPER

ATOL_MC = 1e-9  # $/kWh
ATOL_P = 1e-6  # kW


def _unlimited(p):
    """The same problem without DG limits (the linear loop)."""
    return replace(p, p_min=np.full(p.n, -np.inf), p_max=np.full(p.n, np.inf), initial=None)


def _x0(p):
    i = p.initial
    return np.concatenate([i.lam, i.chi, i.P_M, i.P_UG])


def _reference(p, pl, h, steps_by_segment, delay=0):
    """x[k+1] = x[k] + h(M_loc x[k] + M_nb x[k−d] + g), dense, with simulate.py's load
    injection at each event step: an independent route through dense matrices."""
    xs = [_x0(p)]
    n = p.n
    for sp_, steps in zip(pl.segments, steps_by_segment):
        seg = sp_.segment
        if seg.index > 0 and seg.loads is not p.segments[seg.index - 1].loads:
            dd = seg.loads - p.segments[seg.index - 1].loads
            x = xs[-1].copy()
            x[n:2 * n] += np.where(p.is_flexible, 0.0, dd)
            x[2 * n:2 * n + p.m] += p.subgrid_sum(np.where(p.is_flexible, dd, 0.0))
            xs[-1] = x
        Ml, Mn, g = split_loop(p, seg, sp_.omega, sp_.R)
        Ml, Mn = Ml.toarray(), Mn.toarray()
        for _ in range(steps):
            k = len(xs) - 1
            x = xs[-1]
            xs.append(x + h * (Ml @ x + Mn @ xs[max(k - delay, 0)] + g))
    return np.array(xs).T


def test_split_is_the_closed_loop_and_local_means_same_agent():
    p = load_problem(PAPER / "case1.toml")
    pl = plan(p, ground_truth=False)
    s = pl.segments[0]
    Ml, Mn, g = split_loop(p, s.segment, s.omega, s.R)
    M, g2 = closed_loop(p, s.segment, s.omega, s.R)
    np.testing.assert_array_equal((Ml + Mn).toarray(), M.toarray())
    np.testing.assert_array_equal(g, g2)
    own = owners(p)
    r, c = Ml.nonzero()
    assert np.all(own[r] == own[c])
    r, c = Mn.nonzero()
    assert np.all(own[r] != own[c])
    n, m = p.n, p.m
    j = 2  # subgrid SG3: its P_M row's χ_f entry is the flexible agent's own (local)
    f = int(p.flexible[j])
    assert Ml[2 * n + j, n + f] == -p.K2 * 3  # −K2 deg_f χ_f, deg 3 in a complete 4-graph
    assert Mn[2 * n + j, n + f + 1] == p.K2  # a follower's χ: a message
    k = 0  # UG1 is pinned: its reference W_1ᵀ P_M is a message from every subgrid
    np.testing.assert_allclose(Mn[2 * n + m + k, 2 * n:2 * n + m].toarray().ravel(),
                               p.K2 * p.W[:, k], atol=0)


def test_undelayed_lossless_run_is_the_euler_iteration_of_the_closed_loop():
    """x[k+1] = (I + hM)x[k] + hg exactly (1e-12 relative), across events with load steps
    and redesigned weights."""
    p = _unlimited(load_problem(PAPER / "case3-redesign.toml"))
    pl = plan(p, ground_truth=False)
    h = 0.25
    tr = simulate_sampled(p, pl, sample=h, dt=h)
    X = _reference(p, pl, h, [1600, 1600, 1600])
    Y = full_state(tr)
    # trajectory columns: step k at time k h, event steps twice (before, after injection)
    steps = np.round(tr.time / h).astype(int)
    post = np.r_[False, tr.time[1:] == tr.time[:-1]]
    keep = ~np.r_[tr.time[1:] == tr.time[:-1], False]  # the after-event column of a pair
    assert post.sum() == 2
    np.testing.assert_allclose(Y[:, keep], X[:, steps[keep]], rtol=0,
                               atol=1e-12 * np.max(np.abs(X)))
    # and the run reaches each segment's optimum
    for run in tr.segments:
        a = analytic_optimum(p, t=run.segment.t_start)
        x = run.state_end
        np.testing.assert_allclose(x[:p.n], a.lam, atol=ATOL_MC)
        np.testing.assert_allclose(x[2 * p.n:2 * p.n + p.m], a.P_M, atol=ATOL_P)


def test_delayed_run_is_the_delayed_iteration_and_keeps_the_invariant_in_flight():
    p = _unlimited(load_problem(PAPER / "case1.toml"))
    pl = plan(p, ground_truth=False)
    h, d = 0.2, 3
    tr = simulate_sampled(p, pl, sample=h, delay=d, dt=h)
    X = _reference(p, pl, h, [6000], delay=d)
    np.testing.assert_allclose(full_state(tr), X, rtol=0, atol=1e-12 * np.max(np.abs(X)))
    # the plain invariant moves while χ is in flight; with the in-flight mass it is conserved
    inv = p.Q.T @ (tr.chi - (tr.loads - tr.P)) + tr.P_M
    assert np.max(np.abs(inv - inv[:, :1])) > 1.0  # kW: the plain one is not conserved
    assert tr.invariant_drift <= 1e-9
    a = analytic_optimum(p)
    np.testing.assert_allclose(tr.P_M[:, -1], a.P_M, atol=ATOL_P)


def test_dg_limits_clip_per_step_and_conserve_the_invariant_exactly():
    """With saturating DGs the estimator integrates the clipped output change: the
    invariant is conserved per step (to rounding) and the run reaches the continuous
    (clipped) loop's optimum."""
    p = load_problem(PAPER.parent / "limits" / "case1-pmax60.toml")
    pl = plan(p, ground_truth=True)
    h = 0.1
    tr = simulate_sampled(p, pl, sample=h, dt=h)
    assert tr.saturated > 0
    inv = p.Q.T @ (tr.chi - (tr.loads - tr.P)) + tr.P_M
    np.testing.assert_allclose(inv, inv[:, :1] + 0 * inv, rtol=0, atol=1e-9)
    at_max = tr.P == p.p_max[:, None]  # clipped: exactly at the limit
    steady = at_max[:, 1:] & at_max[:, :-1]
    assert steady.any()
    np.testing.assert_array_equal(np.diff(tr.P, axis=1)[steady], 0.0)  # ΔP_i = 0 exactly
    ver = verify(pl, tr)
    assert ver.passed, [(c.code, c.value) for _, c in ver.failures]


def test_loss_zero_is_the_lossless_run_bit_for_bit_and_seeds_repeat():
    p = load_problem(PAPER / "case2-redesign.toml")
    pl = plan(p, ground_truth=False)
    base = simulate_sampled(p, pl, sample=0.2, delay=2)
    # the lossy code path with a loss no draw can hit: the same arithmetic, bit for bit
    same = simulate_sampled(p, pl, sample=0.2, delay=2, loss=1e-300, seed=3)
    for a, b in zip(full_state(base), full_state(same)):
        np.testing.assert_array_equal(a, b)
    r1 = simulate_sampled(p, pl, sample=0.2, delay=2, loss=0.2, seed=11)
    r2 = simulate_sampled(p, pl, sample=0.2, delay=2, loss=0.2, seed=11)
    r3 = simulate_sampled(p, pl, sample=0.2, delay=2, loss=0.2, seed=12)
    np.testing.assert_array_equal(full_state(r1), full_state(r2))
    assert not np.array_equal(full_state(r1), full_state(r3))
    assert r1.execution == {"model": "sampled", "sample": 0.2, "delay": 2, "loss": 0.2,
                            "seed": 11}
    fresh = simulate_sampled(p, pl, sample=0.2, loss=0.2)
    again = simulate_sampled(p, pl, sample=0.2, loss=0.2, seed=fresh.execution["seed"])
    np.testing.assert_array_equal(full_state(fresh), full_state(again))


def test_loss_shifts_the_exchange_power_by_exactly_the_invariant_drift():
    """Under loss a stale χ is used twice and the invariant drifts; the MCs still reach
    Wρ (their loop has a unique equilibrium) and, once χ → 0, every P_M,j is off the
    deficit by exactly its subgrid's drift."""
    p = _unlimited(load_problem(PAPER / "case1.toml"))
    pl = plan(p, ground_truth=True)
    tr = simulate_sampled(p, pl, sample=0.1, loss=0.3, seed=5)
    a = analytic_optimum(p)
    np.testing.assert_allclose(tr.lam[:, -1], a.lam, atol=ATOL_MC)
    inv = p.Q.T @ (tr.chi - (tr.loads - tr.P)) + tr.P_M
    drift = inv[:, -1] - inv[:, 0]
    assert np.max(np.abs(drift)) > 0.1  # kW: a real error, not rounding
    np.testing.assert_allclose(tr.P_M[:, -1] - a.P_M, drift, atol=1e-6)
    ver = verify(pl, tr)
    bad = {c.code for _, c in ver.failures}
    assert {"VF03", "VF04", "VF11"} <= bad and "VF01" not in bad


def test_step_below_and_above_max_step():
    """0.9·max_step converges to the optimum; 1.1·max_step diverges with the predicted
    growth |1 + hμ*| per step, stopped and reported with finite numbers (VF15).  K2 = 0.5
    keeps the MC and estimator modes apart: with K1 = K2 the cascade makes μ* a Jordan
    block and the error grows like k·|1 + hμ*|^k."""
    p = replace(_unlimited(load_problem(PAPER / "case1.toml")), horizon=600.0, K2=0.5)
    pl = plan(p, ground_truth=True)
    mg = margins(p, pl).segments[0]
    assert mg.max_step == pytest.approx(0.5, rel=1e-12)  # follower block −3 + {2, −1, −1}
    ok = simulate_sampled(p, pl, sample=0.9 * mg.max_step)
    assert ok.diverged_at is None
    assert verify(pl, ok).passed
    h = 1.1 * mg.max_step
    bad = simulate_sampled(p, pl, sample=h, dt=h)
    mu = mg.limiting_mode
    assert bad.diverged_at is not None
    np.testing.assert_allclose(bad.growth, abs(1 + h * mu), rtol=1e-6)
    inc = np.max(np.abs(np.diff(full_state(bad), axis=1)), axis=0)
    measured = (inc[-1] / inc[-21]) ** (1 / 20)
    np.testing.assert_allclose(measured, abs(1 + h * mu), rtol=1e-6)
    assert np.all(np.isfinite(full_state(bad)))
    ver = verify(pl, bad)
    vf15 = ver.segments[0].check("VF15")
    assert not vf15.passed and vf15.value == pytest.approx(abs(1 + h * mu), rel=1e-6)
    assert all(np.isfinite(c.value) or c.code == "VF08" for s in ver.segments for c in s.checks)
    assert bad.to_dict()["divergence"]["growth_per_step"] == bad.growth


def test_delay_at_the_margin_and_one_past_it():
    """Case 1 at h = 0.45 s: the margin is 0 steps (one step of delay is unstable); the run
    with d = 0 converges, with d = 1 it grows by the predicted ρ of the companion."""
    p = replace(_unlimited(load_problem(PAPER / "case1.toml")), horizon=600.0, K2=0.5)
    pl = plan(p, ground_truth=True)
    h = 0.45
    mg = margins(p, pl, sample=h).segments[0]
    assert mg.delay_margin_steps == 0
    at = simulate_sampled(p, pl, sample=h, delay=0)
    assert at.diverged_at is None and verify(pl, at).passed
    past = simulate_sampled(p, pl, sample=h, delay=1)
    assert past.diverged_at is not None
    np.testing.assert_allclose(past.growth, mg.rho_past_margin, rtol=1e-6)
    # below 0.4 s the certificate says every delay is stable: d = 25 (9.5 s) converges
    p_long = replace(p, horizon=4000.0)
    pl_long = plan(p_long, ground_truth=True)
    far = simulate_sampled(p_long, pl_long, sample=0.38, delay=25)
    assert margins(p_long, pl_long, sample=0.38).segments[0].delay_margin_steps == np.inf
    assert far.diverged_at is None and verify(pl_long, far).passed


def test_event_between_samples_takes_effect_at_the_next_sample():
    p = load_problem(PAPER / "case3-redesign.toml")
    pl = plan(p, ground_truth=False)
    h = 0.3  # 400 / 0.3 is not whole: the event acts at the sample 1334·0.3 = 400.2 s
    tr = simulate_sampled(p, pl, sample=h, times=[400.0, 401.0])
    k = np.flatnonzero(np.isclose(tr.time, 1334 * h, atol=1e-9, rtol=0))
    assert len(k) == 2
    fol = ~p.is_flexible
    np.testing.assert_allclose(tr.chi[fol, k[1]] - tr.chi[fol, k[0]], 0.2 * p.load[fol], atol=1e-12)
    s400 = tr.at(400.0)  # the last sample before 400 s (1333·0.3 = 399.9 s)
    np.testing.assert_allclose(s400["chi"], tr.chi[:, k[0] - 1], atol=0)
    assert tr.segment_of_column()[k[0]] == 0 and tr.segment_of_column()[k[1]] == 1


@pytest.mark.parametrize("kw, msg", [
    ({"sample": 0.0}, "sample: must be a finite number > 0"),
    ({"sample": float("nan")}, "sample: must be a finite number > 0"),
    ({"sample": 0.1, "delay": -1}, "delay: must be a whole number of steps >= 0"),
    ({"sample": 0.1, "delay": 1.5}, "delay: must be a whole number of steps >= 0"),
    ({"sample": 0.1, "loss": 1.0}, "loss: must be a probability in [0, 1)"),
    ({"sample": 0.1, "loss": 0.1, "seed": -2}, "seed: must be a whole number >= 0"),
    ({"sample": 1000.0}, "fall in one sample step"),
    ({"sample": 0.1, "times": [2000.0]}, "outside [0, horizon"),
])
def test_bad_options_name_the_option(kw, msg):
    p = load_problem(PAPER / "case2.toml")
    with pytest.raises(OptionError, match=msg.replace("[", r"\[").replace("(", r"\(")
                       .replace(")", r"\)")):
        simulate_sampled(p, plan(p, ground_truth=False), **kw)
