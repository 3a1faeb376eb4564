"""The mango agents honour subgrid_leave/subgrid_join (issue 28) and equal the sampled model.

The specification is :func:`edopt.run.sampled.simulate_sampled` (tests/test_plug.py checks
it against the continuous model and the closed forms): with the same sample, delay, loss
and seed the agents' trajectory must equal it to 1e-9 (in practice bit for bit) on a run
where SG8 leaves and rejoins (``conserve``, ``naive``) and where a new SG9 joins.  Known
answers besides: a leaver's states are frozen while it is out; after a ``conserve`` join
the joiner's invariant term c_j is 0 (its flexible agent summed its followers' messages),
after a ``naive`` one P_M,j = 0 and χ_j = 0; a subgrid out of the scheme sends nothing
(the message count, from the problem's edges); ``edopt margins`` counts the frozen modes.

Times are shortened to keep the runs to a fraction of a second: the events at 3 s (and
6 s), the horizon 8 s, h = 0.5 s (16 rounds, the leave at round 6, the rejoin at 12).
"""
from __future__ import annotations

from dataclasses import replace
from functools import lru_cache

import numpy as np
import pytest

pytest.importorskip("mango")

from conftest import ROOT  # noqa: E402
from edopt import load_problem  # noqa: E402
from edopt.design.plan import plan  # noqa: E402
from edopt.design.plug import conserved  # noqa: E402
from edopt.run.agents import links, run_agents  # noqa: E402
from edopt.run.loop import closed_loop  # noqa: E402
from edopt.run.models import run_plan  # noqa: E402
from edopt.run.sampled import full_state, simulate_sampled  # noqa: E402
from edopt.verify.margins import margins  # noqa: E402

PLUG = ROOT / "problems" / "plug"
H, HORIZON = 0.5, 8.0
TIMES = {"case1-sg8-redesign": (3.0, 6.0), "case1-sg8-naive": (3.0, 6.0),
         "case1-sg9-local": (3.0,), "case1-sg9-naive": (3.0,)}


@lru_cache(maxsize=None)
def short(name):
    p = load_problem(PLUG / f"{name}.toml")
    evs = tuple(replace(e, time=t) for e, t in zip(p.events, TIMES[name]))
    p = replace(p, horizon=HORIZON, events=evs)
    return p, plan(p, ground_truth=False)


def rel_err(A, B) -> float:
    assert A.shape == B.shape
    return float(np.max(np.abs(A - B) / np.maximum(1.0, np.abs(B))))


def cols_at(tr, t):
    return np.flatnonzero(np.isclose(tr.time, t))


@pytest.mark.parametrize("name, delay, loss", [
    ("case1-sg8-redesign", 2, 0.0), ("case1-sg8-redesign", 2, 0.3), ("case1-sg8-naive", 1, 0.3),
    ("case1-sg9-local", 2, 0.3), ("case1-sg9-naive", 2, 0.0)])
def test_agents_equal_sampled_across_join_and_leave(name, delay, loss):
    p, pl = short(name)
    opts = dict(sample=H, delay=delay, loss=loss, seed=5)
    tr = run_plan(p, pl, model="agents", options=opts)  # no longer refused
    ref = simulate_sampled(p, pl, **opts)
    assert np.array_equal(tr.time, ref.time)
    assert rel_err(full_state(tr), full_state(ref)) <= 1e-9
    assert len(tr.segments) == len(ref.segments) == len(TIMES[name]) + 1
    for a, b in zip(tr.segments, ref.segments):
        assert rel_err(a.state_end, b.state_end) <= 1e-9
        assert abs(a.invariant_drift - b.invariant_drift) <= 1e-9 * max(1.0, b.invariant_drift)



@pytest.mark.parametrize("name, times, delay", [("case1-sg8-redesign", (3.0, 4.0), 0),
                                                ("case1-sg8-naive", (3.0, 3.5), 1),
                                                ("case1-sg9-naive", (1.0,), 2)])
def test_agents_equal_sampled_when_every_message_of_the_out_period_could_be_lost(name, times, delay):
    """A short out period at loss 0.9: the leaver's last data is reliable and then it is
    silent (the agents), so its out-neighbours hold its frozen state at the rejoin; the
    sampled model loses none of a silent subgrid's messages either (it once drew them
    lossy, and after SG8's rejoin at 4 s the two differed by up to 9.6 relative)."""
    p = load_problem(PLUG / f"{name}.toml")
    p = replace(p, horizon=HORIZON, events=tuple(replace(e, time=t) for e, t in zip(p.events, times)))
    pl = plan(p, ground_truth=False)
    opts = dict(sample=H, delay=delay, loss=0.9, seed=0)
    tr = run_plan(p, pl, model="agents", options=opts)
    ref = simulate_sampled(p, pl, **opts)
    assert np.array_equal(tr.time, ref.time)
    assert rel_err(full_state(tr), full_state(ref)) <= 1e-9

def _subgrid_states(p, j):
    """Rows of subgrid j's λ, χ (its DGs) and P_M,j in the stacked state."""
    dgs = np.flatnonzero(p.dg_subgrid == j)
    return np.concatenate([dgs, p.n + dgs, [2 * p.n + j]])


@pytest.mark.parametrize("name, j, rule", [("case1-sg8-redesign", 7, "conserve"),
                                           ("case1-sg8-naive", 7, "naive"),
                                           ("case1-sg9-local", 8, "conserve"),
                                           ("case1-sg9-naive", 8, "naive")])
def test_leaver_frozen_and_joiner_handed_over(name, j, rule):
    p, pl = short(name)
    run = run_agents(p, pl, sample=H, seed=1)
    tr = run.trajectory
    X = full_state(tr)
    assert rel_err(X, full_state(simulate_sampled(p, pl, sample=H, seed=1))) <= 1e-9
    rows = _subgrid_states(p, j)
    t_join = TIMES[name][-1]
    t_out = TIMES[name][0] if len(TIMES[name]) == 2 else 0.0
    # out of the scheme: every state of j is held exactly, from the leave to the join
    out = np.flatnonzero((tr.time >= t_out) & (tr.time <= t_join))[:-1]  # before the join
    assert np.array_equal(X[np.ix_(rows, out)], np.repeat(X[np.ix_(rows, out[:1])], len(out), axis=1))
    # and it moves once it is in again
    after = np.flatnonzero(tr.time > t_join)
    assert np.max(np.abs(X[rows, after[-1]] - X[rows, out[-1]])) > 1e-3
    c_before, c_after = cols_at(tr, t_join)  # the join's column twice: before and after
    loads = pl.segments[-1].segment.loads
    c = conserved(p, X[:, c_after], loads)
    dgs = p.dg_subgrid == j
    if rule == "conserve":
        assert abs(c[j]) <= 1e-9 * max(1.0, abs(X[2 * p.n + j, c_before]))
        # the state was frozen with c_j = 0 (SG8 left with it; SG9 at the practical
        # initial conditions, P_M,9 = D_9): the hand-over leaves P_M,j as it is
        assert X[2 * p.n + j, c_after] == pytest.approx(X[2 * p.n + j, c_before], abs=1e-9)
    else:  # a restarted estimator: P_M,j = 0, χ_j = 0, so c_j = −Σ_j (d − P)
        assert X[2 * p.n + j, c_after] == 0.0 and np.all(tr.chi[dgs, c_after] == 0.0)
        P = p.output(tr.lam[:, c_after])
        assert c[j] == pytest.approx(-float(np.sum(loads[dgs] - P[dgs])), abs=1e-9)


@pytest.mark.parametrize("delay", [0, 2])
def test_conserve_join_sets_the_joiners_exchange_power_by_messages(delay):
    """SG9's flexible agent comes up with P_M,9 = 0 (not its deficit): c_9 = −D_9 = −400 kW
    before the join.  ``conserve`` sets P_M,9 := Σ(d − P) − Σχ from its followers'
    messages: λ = β (P = 0) and χ = 0, so P_M,9 = D_9 = 400 kW and c_9 = 0; the sampled
    model's plan-side hand-over (edopt.design.plug.Handover) gives the same numbers."""
    p, _ = short("case1-sg9-local")
    pm = p.initial.P_M.copy()
    pm[8] = 0.0
    p = replace(p, initial=replace(p.initial, P_M=pm))
    pl = plan(p, ground_truth=False)
    tr = run_agents(p, pl, sample=H, delay=delay, seed=1).trajectory
    ref = simulate_sampled(p, pl, sample=H, delay=delay, seed=1)
    assert rel_err(full_state(tr), full_state(ref)) <= 1e-9
    c_before, c_after = cols_at(tr, 3.0)
    assert tr.P_M[8, c_before] == 0.0
    assert tr.P_M[8, c_after] == pytest.approx(400.0, abs=1e-9)
    c = conserved(p, full_state(tr)[:, c_after], pl.segments[-1].segment.loads)
    assert abs(c[8]) <= 1e-9


def test_a_subgrid_out_of_the_scheme_sends_nothing():
    """The message count, from the problem's edges: the run without events minus what SG8
    (j = 7) would send while out (rounds 7 … 11: it sends its frozen state once at the
    leave round 6), plus its followers' three hand-over messages at the rejoin."""
    p, pl = short("case1-sg8-redesign")
    for delay in (0, 2):
        run = run_agents(p, pl, sample=H, delay=delay, seed=1)
        K = run.schedule.rounds
        assert (K, run.schedule.event_rounds) == (16, (6, 12))
        nL = len(links(p))
        full = nL * (K - delay) + nL + p.m * K + 2 * (p.n + p.mu)  # data, hellos, meters, events
        j = 7
        sg = p.dg_subgrid == j
        n_src = int(np.sum(sg[p.intra_edges[:, 1]]))  # intra edges out of SG8's DGs
        n_src += int(np.sum(p.flex_edges[:, 1] == j))  # 𝒜 edges out of SG8's flexible agent
        n_src += int(np.sum(p.ug_pinned))  # the VPP's relays of P_M,8
        silent = 12 - 6 - 1
        followers = int(np.sum(sg)) - 1
        assert run.messages == full - silent * (n_src + 1) + followers


def test_margins_count_the_frozen_modes_on_a_leave_segment():
    """SG8 out (7 subgrids in, SG8's 4 DGs frozen): 2·7 + (2·4 + 1) = 23 marginal modes,
    against the count of zero eigenvalues of the segment's dense closed loop; the rate and
    the largest step against its non-zero eigenvalues."""
    p = load_problem(PLUG / "case1-sg8-redesign.toml")
    pl = plan(p, ground_truth=False)
    h = 0.05
    mg = margins(p, pl, sample=h)
    assert [s.marginal for s in mg.segments] == [16, 23, 16]
    for s, sp_ in zip(mg.segments, pl.segments):
        M, _ = closed_loop(p, sp_.segment, sp_.omega, sp_.R)
        mu = np.linalg.eigvals(M.toarray())
        zero = np.abs(mu) < 1e-9
        assert s.n_modes == len(mu) == 2 * p.n + p.m + p.mu
        assert int(zero.sum()) == s.marginal
        nz = mu[~zero]
        assert s.rate == pytest.approx(float(np.max(np.abs(1 + h * nz))), rel=1e-9)
        assert s.max_step == pytest.approx(float(np.min(2 * np.abs(nz.real) / np.abs(nz) ** 2)),
                                           rel=1e-6)
    p9 = load_problem(PLUG / "case1-sg9-naive.toml")  # SG9 absent at t = 0: 2·8 + 9 = 25
    assert [s.marginal for s in margins(p9, plan(p9, ground_truth=False)).segments] == [25, 18]
