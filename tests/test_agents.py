"""The scheme as mango agents (edopt.run.agents) against its specification, the sampled model.

:func:`edopt.run.sampled.simulate_sampled` (tested in tests/test_sampled.py against
x[k+1] = (I + hM)x[k] + hg and the delayed iteration) defines what the agents compute:
with the same sample, delay, loss and seed the agents' trajectory must equal it to 1e-9
(same columns, same labels), in mango's simulation world and over TCP.
"""
from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mango")

import edopt  # noqa: E402
from edopt.run.agents import links, loss_mask, make_schedule, run_agents  # noqa: E402
from edopt.errors import OptionError  # noqa: E402
from edopt.model.io import write_problem  # noqa: E402
from edopt.design.plan import plan  # noqa: E402
from edopt.run.kernel import Channels  # noqa: E402
from edopt.run.sampled import full_state, simulate_sampled  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "problems" / "paper"
CASE1 = PAPER / "case1.toml"
CASE1_LIMITED = ROOT / "problems" / "limits" / "case1-limited.toml"  # p_min = 0: saturates


def short(path, horizon, event_times=()):
    p = edopt.load_problem(path)
    evs = tuple(replace(e, time=t) for e, t in zip(p.events, event_times))
    return replace(p, horizon=horizon, events=evs)


def assert_close(A, B, tol=1e-9):
    assert A.shape == B.shape
    scale = np.maximum(1.0, np.abs(B))
    err = np.max(np.abs(A - B) / scale)
    assert err <= tol, f"relative error {err:.3g}"
    return err


def equal_runs(run, ref):
    """The agents' trajectory equals the sampled model's: same columns, states to 1e-9."""
    tr = run.trajectory
    assert np.array_equal(tr.time, ref.time)
    err = assert_close(full_state(tr), full_state(ref))
    # per segment: the state at its end and the invariant's drift (with the estimator
    # mass in flight under a delay) as the sampled model reports them
    assert len(tr.segments) == len(ref.segments)
    for a, b in zip(tr.segments, ref.segments):
        assert_close(a.state_end, b.state_end)
        assert abs(a.invariant_drift - b.invariant_drift) <= 1e-9 * max(1.0, b.invariant_drift)
    return err


# ----------------------------------------------------------------------------- sim
CASES = {  # short horizons; Case 3's load steps moved early (off the sample grid at 2.1)
    "case1": (CASE1, 10.0, (), 0.25),
    "case3": (PAPER / "case3.toml", 6.0, (2.1, 4.0), 0.5),
}


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("delay, loss", [(0, 0.0), (3, 0.0), (0, 0.3), (3, 0.3)])
def test_sim_equals_sampled(case, delay, loss):
    path, horizon, evt, h = CASES[case]
    p = short(path, horizon, evt)
    pl = plan(p, ground_truth=False)
    seed = 7
    run = run_agents(p, pl, sample=h, delay=delay, loss=loss, seed=seed, times=[1.1])
    ref = simulate_sampled(p, pl, sample=h, delay=delay, loss=loss, seed=seed, times=[1.1])
    equal_runs(run, ref)
    assert run.transport == "sim" and run.trajectory.execution["model"] == "agents"
    K = run.schedule.rounds
    assert K == ref.steps
    # the messages: per round one on every link (the VPP's relays included) for the
    # rounds whose messages are used, minus the lost ones; the hellos; the meter readings;
    # the event messages to every agent but the VPP
    nL = len(links(p))
    mask = loss_mask(nL, K, loss, seed)
    assert run.lost == int(mask[delay:].sum())
    events = len(run.schedule.event_rounds) * (p.n + p.mu)
    assert run.messages == nL * (K - delay) - run.lost + nL + p.m * K + events
    if loss:
        assert run.lost > 0
        # the comparison can fail: another seed or another delay is far off
        for kw in (dict(delay=delay, seed=seed + 1), dict(delay=delay + 1, seed=seed)):
            other = simulate_sampled(p, pl, sample=h, loss=loss, times=[1.1], **kw)
            assert np.max(np.abs(full_state(other) - full_state(run.trajectory))) > 1e-6
    if evt:  # the load steps happened: two columns at each event's sample (before, after)
        for k in run.schedule.event_rounds:
            c = np.flatnonzero(np.isclose(run.trajectory.time, k * h))
            assert len(c) == 2
            assert np.max(np.abs(np.diff(run.trajectory.chi[:, c], axis=1))) > 1e-3


@pytest.mark.parametrize("delay, loss", [(0, 0.0), (3, 0.3)])
def test_sim_equals_sampled_with_saturation(delay, loss):
    p = short(CASE1_LIMITED, 15.0)
    pl = plan(p, ground_truth=False)
    run = run_agents(p, pl, sample=0.25, delay=delay, loss=loss, seed=2)
    ref = simulate_sampled(p, pl, sample=0.25, delay=delay, loss=loss, seed=2)
    equal_runs(run, ref)
    # Case 1 with p_min = 0 saturates transiently: the clipped outputs must show it
    assert np.any(run.trajectory.P[:, 1:] == 0.0) and run.trajectory.saturated > 0


def test_sim_redesign_and_fresh_seed():
    """Case 4's W change (the UG agents' columns of W change under the relays) with a
    seed drawn by the run: the schedule records it, and the sampled model repeats it."""
    p = short(PAPER / "case4.toml", 6.0, (2.0, 4.0))
    pl = plan(p, ground_truth=False)
    run = run_agents(p, pl, sample=0.5, delay=1, loss=0.2)
    seed = run.schedule.seed
    assert isinstance(seed, int) and run.trajectory.execution["seed"] == seed
    equal_runs(run, simulate_sampled(p, pl, sample=0.5, delay=1, loss=0.2, seed=seed))


def test_links_and_draws_are_the_sampled_models():
    p = edopt.load_problem(CASE1)
    L = links(p)
    assert len(L) == Channels(p).n_links == len(set(L))
    pinned = int(p.ug_pinned.sum())
    assert sum(s.startswith("vpp/") for _, s in L) == pinned * p.m
    # lost where a raw 64-bit PCG64 draw, as a fraction of 2^64, is below p
    m = loss_mask(7, 50, 0.3, 11)
    bg = np.random.PCG64(np.random.SeedSequence(11))
    want = np.array([bg.random_raw(7) / 2.0 ** 64 < 0.3 for _ in range(50)])
    assert np.array_equal(m, want) and 0.15 < m.mean() < 0.45
    assert not loss_mask(7, 50, 0.0, 11).any()


def test_malformed_messages_dropped_in_sim():
    from mango import AgentAddress

    p = short(CASE1, 5.0)
    pl = plan(p, ground_truth=False)
    ug = "ug:" + p.ug_names[int(np.flatnonzero(p.ug_pinned)[0])]

    async def inject(world, k):
        if k == 3:
            to = AgentAddress(world.addr, "dg:" + p.dg_names[1])
            await world.send_message("not a dict", to, sender_id="intruder")
            await world.send_message({"type": "data", "k": 2, "v": {"lam": 9.9}}, to,
                                     sender_id="intruder")
            await world.send_message({"type": "data", "k": 2, "v": {"lam": "x", "chi": 0}}, to,
                                     sender_id="dg:" + p.dg_names[0])
            await world.send_message({"type": "warp", "k": 2}, to, sender_id="vpp")
            await world.send_message({"type": "data", "k": 2, "j": 99, "v": {"P_M": 1.0}},
                                     AgentAddress(world.addr, ug), sender_id="vpp")
    run = run_agents(p, pl, sample=0.5, inject=inject)
    assert run.dropped == 5
    equal_runs(run, simulate_sampled(p, pl, sample=0.5))


def test_bad_options():
    p = short(PAPER / "case3.toml", 6.0, (2.1, 2.3))  # both at the 5th sample of 0.5 s
    for kw, field in ((dict(sample=-1), "sample"), (dict(sample=0.5, delay=-1), "delay"),
                      (dict(sample=0.5, loss=1.0), "loss"), (dict(sample=0.5, seed=-2), "seed"),
                      (dict(sample=0.1, times=[7.0]), "output time"),
                      (dict(sample=0.5), "one sample step")):
        with pytest.raises(OptionError, match=field):
            make_schedule(p, **kw)


# ----------------------------------------------------------------------------- tcp
def _cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "edopt", "agents", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def test_tcp_two_processes_equals_sampled(tmp_path):
    p = short(PAPER / "case3.toml", 6.0, (2.0, 4.0))
    f = tmp_path / "case3-short.toml"
    write_problem(p, f)
    p = edopt.load_problem(f)
    pl = plan(p, ground_truth=False)
    h = 0.25
    r = _cli(f, "--sample", h, "--delay", 1, "--loss", 0.2, "--seed", 3, "--transport", "tcp",
             "--processes", 2, "--json", "--out", tmp_path / "out")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["transport"] == "tcp" and d["processes"] == 2 and d["messages"] > 0
    npz = np.load(tmp_path / "out" / "trajectory.npz")
    got = np.vstack([npz["lambda"], npz["chi"], npz["P_M"], npz["P_UG"]])
    ref = simulate_sampled(p, pl, sample=h, delay=1, loss=0.2, seed=3)
    assert np.array_equal(npz["time"], ref.time)
    assert_close(got, full_state(ref))
    fin = d["states"][0]
    assert_close(np.array(fin["P_UG"]), ref.P_UG[:, -1])
    sim = run_agents(p, pl, sample=h, delay=1, loss=0.2, seed=3)
    assert d["messages"] == sim.messages and d["lost"] == sim.lost


def _free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_serve_two_hosts_and_malformed_bytes(tmp_path):
    """Two separately started `--serve` processes on loopback; garbage sent to one of
    them is logged and dropped, and the run still equals the sampled model."""
    p = short(CASE1, 20.0)
    f = tmp_path / "p.toml"
    write_problem(p, f)
    p = edopt.load_problem(f)
    ports = [_free_port(), _free_port()]
    addr = tmp_path / "addresses.toml"
    addr.write_text(f'[hosts]\na = "127.0.0.1:{ports[0]}"\nb = "127.0.0.1:{ports[1]}"\n'
                    '[agents]\nvpp = "a"\n')
    cmd = [sys.executable, "-m", "edopt", "agents", str(f), "--sample", "0.1", "--serve",
           str(addr), "--json"]
    a = subprocess.Popen(cmd + ["--host", "a"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, cwd=ROOT)
    b = subprocess.Popen(cmd + ["--host", "b"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, cwd=ROOT)
    try:
        deadline = time.monotonic() + 30
        while True:  # b's container is up: send it a malformed frame and junk JSON
            try:
                s = socket.create_connection(("127.0.0.1", ports[1]), timeout=1)
                break
            except OSError:
                assert time.monotonic() < deadline, "host b never listened"
                time.sleep(0.1)
        s.sendall(len(b"{not json").to_bytes(4, "big") + b"{not json")
        s.sendall(len(b"[1, 2]").to_bytes(4, "big") + b"[1, 2]")
        s.close()
        out_a, err_a = a.communicate(timeout=60)
        out_b, err_b = b.communicate(timeout=60)
    finally:
        for pr in (a, b):
            if pr.poll() is None:
                pr.kill()
    assert a.returncode == 0, err_a
    assert b.returncode == 0, err_b
    assert "malformed" in err_b
    d = json.loads(out_a)
    pl = plan(p, ground_truth=False)
    ref = simulate_sampled(p, pl, sample=0.1)
    fin = d["states"][0]
    got = np.concatenate([fin["lambda"], fin["chi"], fin["P_M"], fin["P_UG"]])
    assert_close(got, full_state(ref)[:, -1])
    assert d["dropped"] >= 2


# a killed worker process (dead and blocked agents, agents.json): tests/test_faults.py
