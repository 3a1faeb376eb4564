"""Faults of the real execution models (issue 26, item 6), each injected: a worker of an
agents run killed (dead vs blocked agents), the tcp placement of subgrids, NaN data frames,
the dropped count with one process, the coordinator killed (no orphan workers), a sweep
killed (no pool workers or resource tracker left) and one pool worker killed (its tasks
rerun, or retryable rows that ``--resume`` reruns).

Waits are bounded and generous (a loaded 2-core machine); every process a test starts is
killed in ``finally``.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import edopt
from edopt.model.io import write_problem

ROOT = Path(__file__).resolve().parents[1]
CASE1 = ROOT / "problems" / "paper" / "case1.toml"
TINY = ROOT / "problems" / "sweeps" / "tiny.toml"
ENV = dict(os.environ, PYTHONPATH=str(ROOT))
LINUX = Path("/proc/self/stat").exists()


# ------------------------------------------------------------------ processes, psutil-free
def _state(pid: int) -> str | None:
    """The process state letter (``Z`` a zombie), None when there is no such process."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        return "?"
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return "?" if not LINUX else None


def _gone(pid: int) -> bool:
    return _state(pid) in (None, "Z")  # a zombie has ended (its reaper may be slow)


def _wait_gone(pids, bound: float) -> list[int]:
    """Poll until every pid has ended or ``bound`` seconds passed; the ones still alive."""
    end = time.monotonic() + bound
    alive = [p for p in pids if not _gone(p)]
    while alive and time.monotonic() < end:
        time.sleep(0.1)
        alive = [p for p in alive if not _gone(p)]
    return alive


def _children(pid: int) -> dict[int, str]:
    """The live children of ``pid`` (Linux /proc): pid → command line."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == pid and fields[0] != "Z":
                out[int(d.name)] = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, IndexError, ValueError):
            continue
    return out


def _kill_all(pids) -> None:
    for p in pids:
        try:
            os.kill(p, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


def _wait_for(pred, bound: float, what: str):
    end = time.monotonic() + bound
    while time.monotonic() < end:
        got = pred()
        if got:
            return got
        time.sleep(0.05)
    pytest.fail(f"not within {bound:g} s: {what}")


# ------------------------------------------------------------------ agents: helpers
def _problem(tmp_path, horizon):
    p = edopt.load_problem(CASE1)
    p = replace(p, horizon=horizon)
    f = tmp_path / "p.toml"
    write_problem(p, f)
    return edopt.load_problem(f), f


def _start_agents(f, *args):
    """``edopt agents FILE --transport tcp ...`` and its workers as announced on stderr:
    (process, {host: (pid, ip, port)})."""
    pytest.importorskip("mango")
    proc = subprocess.Popen([sys.executable, "-m", "edopt", "agents", str(f), "--transport", "tcp",
                             *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=ROOT, env=ENV)
    n = int(args[list(args).index("--processes") + 1])
    workers, end = {}, time.monotonic() + 120
    while len(workers) < n and time.monotonic() < end:
        line = proc.stderr.readline()
        if not line:
            break
        if line.startswith("edopt agents: worker "):  # "... worker p0 pid 123 on 127.0.0.1:4500"
            w = line.split()
            ip, port = w[-1].rsplit(":", 1)
            workers[w[3]] = (int(w[5]), ip, int(port))
    return proc, workers


def _frame(receiver: str, sender: str, content: dict) -> bytes:
    """One mango TCP frame (4-byte length, then the JSON codec's message)."""
    from mango import JSON
    from mango.messages.message import MangoMessage

    data = JSON().encode(MangoMessage(content, {"receiver_id": receiver, "sender_id": sender}))
    return len(data).to_bytes(4, "big") + data


def _send_frames(addr, frames) -> None:
    with socket.create_connection(addr, timeout=10) as s:
        s.sendall(b"".join(frames))


# ------------------------------------------------------------------ (a) dead vs blocked
def test_fault_summary_names_dead_and_blocked_agents():
    from edopt.run.agents.run import fault_summary
    placed = {"dg:a": "p0", "dg:b": "p0", "dg:c": "p1", "dg:d": "p1", "ug:u": "p2", "vpp": "p2"}
    # p1 was killed
    # dg:a (p0) timed out waiting for dg:b (p0, alive but blocked behind dg:c) and dg:c;
    # ug:u (p2) for dg:d and the VPP's relay of P_M,0 (the VPP waited for a meter reading)
    results = {"p0": {"faults": [{"agent": "dg:a", "round": 7, "missing": ["dg:b", "dg:c"],
                                  "what": "round-6 data"}]},
               "p2": {"faults": [{"agent": "ug:u", "round": 8, "missing": ["dg:d", "vpp/0"],
                                  "what": "round-7 data"}]}}
    f = fault_summary(results, {"p0": 1, "p1": -9, "p2": 1}, placed)
    assert f["dead"] == ["dg:c", "dg:d"] and f["blocked"] == ["dg:b", "vpp"]
    assert f["silent_agents"] == ["dg:c", "dg:d"] and f["round"] == 7
    assert f["processes"] == {"p0": "timed out (exit 1)", "p1": "killed by signal 9",
                              "p2": "timed out (exit 1)"}
    # a survivor the coordinator had to stop (SIGTERM) is not dead
    f = fault_summary(results, {"p0": -15, "p1": -9, "p2": 1}, placed, stopped={"p0"})
    assert f["dead"] == ["dg:c", "dg:d"] and f["blocked"] == ["dg:b", "vpp"]
    assert f["processes"]["p0"].startswith("stopped by the coordinator")
    # no process died (a timeout alone): the agents named are the silent ones
    f = fault_summary(results, {"p0": 1, "p1": 1, "p2": 1}, placed)
    assert f["dead"] == [] and f["silent_agents"] == ["dg:b", "dg:c", "dg:d", "vpp"]
    assert f["blocked"] == f["silent_agents"]


def test_a_killed_worker_names_its_agents_dead_and_the_others_blocked(tmp_path):
    from edopt.run.agents.spec import place
    p, f = _problem(tmp_path, 1200.0)
    out = tmp_path / "out"
    proc, workers = _start_agents(f, "--sample", 0.01, "--processes", 3, "--timeout", 2,
                                  "--out", out, "--json")
    pids = [w[0] for w in workers.values()]
    try:
        assert set(workers) == {"p0", "p1", "p2"}, workers
        time.sleep(1.0)  # pacing, not an assertion: past the hellos (a longer start-up wait)
        os.kill(workers["p1"][0], signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        _kill_all(pids + [proc.pid])
        proc.communicate()
    assert proc.returncode == 1, stderr
    fault = json.loads(stdout)["fault"]
    shutil.rmtree(fault["logs"], ignore_errors=True)  # the post-mortem folder a fault keeps
    placed = place(p, ["p0", "p1", "p2"])
    on_p1 = sorted(a for a, h in placed.items() if h == "p1")
    assert fault["dead"] == on_p1 == fault["silent_agents"]
    assert not set(fault["blocked"]) & set(on_p1)
    assert all(placed[a] != "p1" for a in fault["blocked"])
    named = {"vpp" if m.startswith("vpp/") else m for r in fault["reports"] for m in r["missing"]}
    assert set(fault["blocked"]) == named - set(on_p1)
    assert fault["processes"]["p1"] == "killed by signal 9"
    assert json.loads((out / "agents.json").read_text())["fault"] == fault
    assert "dead agents " + ", ".join(on_p1) + " (their process died)" in stderr
    if fault["blocked"]:
        assert "blocked agents " + ", ".join(fault["blocked"]) in stderr
    assert "Traceback" not in stderr


# ------------------------------------------------------------------ (b) placement
def _fake_problem(sizes, order_seed, mu):
    """A stand-in with what placement reads: subgrid j has sizes[j] DGs, the DGs in a
    shuffled file order (a subgrid's DGs need not be adjacent in the file)."""
    rng = np.random.default_rng(order_seed)
    sg = rng.permutation(np.repeat(np.arange(len(sizes)), sizes))
    return SimpleNamespace(n=len(sg), dg_subgrid=sg, mu=mu,
                           dg_names=tuple(f"D{i}" for i in range(len(sg))),
                           ug_names=tuple(f"U{k}" for k in range(mu)))


@pytest.mark.parametrize("sizes, mu, hosts", [
    ((4,) * 8, 3, 3),            # Case 1's shape with 3 processes
    ((4,) * 8, 3, 5),
    ((1, 7, 2, 5), 2, 3),
    ((3, 3, 3), 1, 2),
    ((2, 6), 2, 5),              # more processes than subgrids
    ((5, 1, 1, 1), 1, 4),
    ((4, 4), 1, 9),              # more processes than placement units
    ((1,) * 10, 4, 16),
])
def test_placement_keeps_every_subgrid_in_one_process(sizes, mu, hosts):
    from edopt.run.agents.spec import agent_ids, place, placement_units
    p = _fake_problem(sizes, 7 + len(sizes), mu)
    names = [f"h{c}" for c in range(hosts)]
    placed = place(p, names)
    assert sorted(placed) == sorted(agent_ids(p))  # every agent once
    for j in range(len(sizes)):
        members = {placed[f"dg:D{i}"] for i in np.flatnonzero(p.dg_subgrid == j)}
        assert len(members) == 1, (j, members)  # the leader with its DGs
    units = placement_units(p)
    assert sum(len(u) for u in units) == p.n + mu + 1
    host_of = [names.index(placed[u[0]]) for u in units]
    assert host_of == sorted(host_of)  # contiguous blocks in agent order
    used = len(set(host_of))
    assert used == min(hosts, len(units))  # no process left empty while units remain
    load = np.bincount(host_of, weights=[len(u) for u in units])
    assert load.max() <= (p.n + mu + 1) / used + max(sizes)


def test_case1_over_three_processes_and_an_address_file_keep_subgrids_whole(tmp_path):
    from edopt.run.agents.spec import place
    from edopt.run.agents.transport import read_address_file
    p = edopt.load_problem(CASE1)
    placed = place(p, ["p0", "p1", "p2"])
    for j in range(p.m):
        assert len({placed[f"dg:{p.dg_names[i]}"] for i in np.flatnonzero(p.dg_subgrid == j)}) == 1
    # an address file placing one DG of a subgrid: its other DGs follow it
    i0 = int(np.flatnonzero(p.dg_subgrid == 2)[1])
    f = tmp_path / "a.toml"
    f.write_text(f'[hosts]\na = "127.0.0.1:1"\nb = "127.0.0.1:2"\nc = "127.0.0.1:3"\n'
                 f'[agents]\n"dg:{p.dg_names[i0]}" = "c"\nvpp = "a"\n')
    _, got = read_address_file(f, p)
    assert {got[f"dg:{p.dg_names[i]}"] for i in np.flatnonzero(p.dg_subgrid == 2)} == {"c"}
    assert got["vpp"] == "a"
    for j in range(p.m):
        assert len({got[f"dg:{p.dg_names[i]}"] for i in np.flatnonzero(p.dg_subgrid == j)}) == 1


# ------------------------------------------------------------------ (c) NaN frames
def test_nan_frames_are_dropped_and_counted_in_sim():
    from mango import AgentAddress

    from edopt.design.plan import plan
    from edopt.run.agents import run_agents
    from edopt.run.sampled import full_state, simulate_sampled
    pytest.importorskip("mango")
    p = replace(edopt.load_problem(CASE1), horizon=5.0)
    pl = plan(p, ground_truth=False)
    r, s = (int(x) for x in p.intra_edges[0])
    to, src = f"dg:{p.dg_names[r]}", f"dg:{p.dg_names[s]}"
    flex = f"dg:{p.dg_names[int(p.flexible[0])]}"

    async def inject(world, k):  # NaN under a real in-neighbour's id, in the right round
        if k in (3, 6):
            await world.send_message({"type": "data", "k": k - 1, "v": {"lam": math.nan, "chi": 0.0}},
                                     AgentAddress(world.addr, to), sender_id=src)
            await world.send_message({"type": "meter", "k": k - 1, "P_M": math.nan},
                                     AgentAddress(world.addr, "vpp"), sender_id=flex)
    run = run_agents(p, pl, sample=0.5, inject=inject)
    assert run.dropped == 4 and run.dropped_nan == 4
    assert run.to_dict()["dropped_nan"] == 4
    ref = simulate_sampled(p, pl, sample=0.5)
    got = full_state(run.trajectory)
    assert np.isfinite(got).all() and np.array_equal(got, full_state(ref))


def test_a_nan_value_is_carried_once_the_run_has_diverged():
    from edopt.run.agents.base import NotANumber, Rejected, as_number
    assert as_number(math.inf, "lam") == math.inf  # an overflow is the sender's state
    with pytest.raises(NotANumber):
        as_number(math.nan, "lam")
    assert math.isnan(as_number(math.nan, "lam", nan_ok=True))
    for bad in ("1", None, True):
        with pytest.raises(Rejected) as info:
            as_number(bad, "lam")
        assert not isinstance(info.value, NotANumber)


# ------------------------------------------------------------------ (c)+(d) over tcp
def test_tcp_one_process_counts_each_rejected_message_once_and_drops_nan(tmp_path):
    """--processes 1: injected frames (unknown sender, NaN under a real neighbour's id, a
    NaN meter reading) are each counted once in ``dropped``; the NaN ones in
    ``dropped_nan``; the states equal the sampled model's, all finite."""
    from edopt.design.plan import plan
    from edopt.run.sampled import full_state, simulate_sampled
    p, f = _problem(tmp_path, 20.0)
    h = 0.1
    K = int(round(p.horizon / h))
    r, s = (int(x) for x in p.intra_edges[0])
    to, src = f"dg:{p.dg_names[r]}", f"dg:{p.dg_names[s]}"
    flex = f"dg:{p.dg_names[int(p.flexible[0])]}"
    stray = [_frame(to, "intruder", {"type": "data", "k": 1, "v": {"lam": 1.0, "chi": 0.0}})
             for _ in range(5)]
    nan_data = [_frame(to, src, {"type": "data", "k": k, "v": {"lam": math.nan, "chi": math.nan}})
                for k in range(0, K - 1, 4)]
    nan_meter = [_frame("vpp", flex, {"type": "meter", "k": k, "P_M": math.nan})
                 for k in range(0, K - 1, 8)]
    out = tmp_path / "out"
    proc, workers = _start_agents(f, "--sample", h, "--processes", 1, "--out", out, "--json")
    try:
        assert set(workers) == {"p0"}, workers
        addr = workers["p0"][1:]
        _send_frames(addr, stray + nan_data[: len(nan_data) // 2] + nan_meter)
        _send_frames(addr, nan_data[len(nan_data) // 2:])  # a second connection, later
        stdout, stderr = proc.communicate(timeout=180)
    finally:
        _kill_all([w[0] for w in workers.values()] + [proc.pid])
        proc.communicate()
    assert proc.returncode == 0, stderr[-2000:]
    d = json.loads(stdout)
    n_nan = len(nan_data) + len(nan_meter)
    assert d["dropped_nan"] == n_nan and d["dropped"] == len(stray) + n_nan
    assert json.loads((out / "agents.json").read_text())["dropped"] == d["dropped"]
    npz = np.load(out / "trajectory.npz")
    got = np.vstack([npz["lambda"], npz["chi"], npz["P_M"], npz["P_UG"]])
    ref = simulate_sampled(p, plan(p, ground_truth=False), sample=h)
    assert np.isfinite(got).all() and np.array_equal(got, full_state(ref))


def test_run_totals_count_each_agent_once():
    from edopt.run.agents.transport import run_totals
    vpp = {"sent": 10, "lost": 1, "dropped": 2, "dropped_nan": 1}
    reports = {"dg:a": {"host": "p0", "malformed": 4, "sent": 5, "lost": 0, "dropped": 3,
                        "dropped_nan": 3},
               "dg:b": {"host": "p0", "malformed": 4, "sent": 6, "lost": 2, "dropped": 0,
                        "dropped_nan": 0}}
    t = run_totals(vpp, reports, "p0", 4)  # one process: every agent on the VPP's host
    assert t == {"sent_total": 21, "lost_total": 3, "dropped_total": 2 + 3 + 0 + 4,
                 "dropped_nan_total": 4}


# ------------------------------------------------------------------ (e) coordinator killed
@pytest.mark.skipif(not hasattr(os, "getppid") or sys.platform == "win32", reason="POSIX")
def test_workers_exit_when_the_coordinator_is_killed(tmp_path):
    _, f = _problem(tmp_path, 1200.0)
    proc, workers = _start_agents(f, "--sample", 0.01, "--processes", 2, "--timeout", 2)
    pids = [w[0] for w in workers.values()]
    tmp = None
    try:
        assert len(pids) == 2, workers
        if LINUX:  # the killed coordinator's folder (address file, logs): removed below
            cmd = Path(f"/proc/{pids[0]}/cmdline").read_bytes().split(b"\0")
            tmp = Path(cmd[cmd.index(b"--serve") + 1].decode()).parent
        assert not any(_gone(q) for q in pids)  # the rounds are running
        proc.kill()
        proc.wait(30)
        alive = _wait_gone(pids, 60)  # they notice within a fraction of the timeout
        assert alive == [], f"workers {alive} outlived their coordinator"
    finally:
        _kill_all(pids + [proc.pid])
        proc.communicate()
        if tmp is not None and tmp.name.startswith("edopt-agents-"):
            shutil.rmtree(tmp, ignore_errors=True)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="POSIX")
def test_exit_with_parent_ends_a_child_whose_parent_died():
    code = ("import os, time\n"
            "from edopt.util.orphan import exit_with_parent\n"
            "if os.fork() == 0:\n"
            "    exit_with_parent(os.getppid(), interval=0.05)\n"
            "    print(os.getpid(), flush=True)\n"
            "time.sleep(120)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                              env=ENV)
    child = None
    try:
        child = int(parent.stdout.readline())
        assert not _gone(child)
        parent.kill()
        parent.wait(30)
        assert _wait_gone([child], 60) == []
    finally:
        _kill_all([parent.pid] + ([child] if child else []))
        parent.communicate()


# ------------------------------------------------------------------ sweeps
def _many(tmp_path, samples=8, dt=20.0):
    """TINY with more scenarios (3·samples)."""
    spec = tmp_path / "many.toml"
    spec.write_text(TINY.read_text().replace("samples = 2", f"samples = {samples}")
                    .replace("dt = 20.0", f"dt = {dt}").replace("../paper/case1.toml", str(CASE1)))
    return spec


def _journal_rows(out) -> int:
    j = out / "journal.jsonl"
    return max(len(j.read_text().splitlines()) - 1, 0) if j.exists() else 0


def _pool_workers(pid) -> list[int]:
    return [q for q, cmd in _children(pid).items()
            if "multiprocessing" in cmd and "resource_tracker" not in cmd]


@pytest.mark.skipif(not LINUX, reason="reads /proc for the pool's processes")
def test_a_killed_sweep_leaves_no_worker_or_resource_tracker(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "edopt", "sweep", str(_many(tmp_path, 30)),
                             "--out", str(out), "--executor", "process", "--workers", "2",
                             "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=ENV)
    kids: dict = {}
    try:
        _wait_for(lambda: _journal_rows(out) >= 2 or proc.poll() is not None, 180, "first rows")
        assert proc.poll() is None, "the sweep ended before it could be killed"
        kids = _children(proc.pid)
        assert len(_pool_workers(proc.pid)) == 2, kids
        assert any("resource_tracker" in c for c in kids.values()), kids
        proc.kill()
        proc.wait(30)
        alive = _wait_gone(list(kids), 60)
        assert alive == [], {q: kids[q] for q in alive}
    finally:
        _kill_all(list(kids) + [proc.pid])
        proc.wait()


def _kill_one_worker_when(out, pid, rows, done):
    """A thread: once the journal holds ``rows`` rows, kill -9 one pool worker of ``pid``."""
    def run():
        end = time.monotonic() + 180
        while time.monotonic() < end and not done.is_set():
            workers = _pool_workers(pid)
            if workers and _journal_rows(out) >= rows:
                os.kill(workers[0], signal.SIGKILL)
                killed.append(workers[0])
                return
            time.sleep(0.02)
    killed: list[int] = []
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, killed


def _rows(out):
    lines = (out / "journal.jsonl").read_text().splitlines()[1:]
    return [json.loads(ln) for ln in lines]


@pytest.mark.skipif(not LINUX, reason="reads /proc for the pool's processes")
def test_a_killed_pool_worker_has_its_tasks_rerun(tmp_path, capsys):
    from edopt.studies.sweep import load_spec, run_sweep
    spec = load_spec(_many(tmp_path))
    out, done = tmp_path / "out", threading.Event()
    t, killed = _kill_one_worker_when(out, os.getpid(), 2, done)
    try:
        s = run_sweep(spec, out, executor="process", workers=2, report=False)
    finally:
        done.set()
        t.join(10)
        _kill_all(_pool_workers(os.getpid()))
    assert killed, "no worker was killed"
    err = capsys.readouterr().err
    assert "a worker died (BrokenProcessPool)" in err and "rerun on a new pool (rebuild 1 of" in err
    assert "pool rebuilt 1x" in s["executor"]
    rows = _rows(out)
    assert not any("worker failed" in r["row"]["error"] for r in rows)
    final = {r["key"]: r["row"] for r in rows}
    assert len(final) == len(spec) + 1 and s["rows"] == len(spec) == 24
    # the scenarios' own verdicts: the K1 = -1 third are error rows, the rest ran
    bad = [k for k, r in final.items() if r["error"]]
    assert len(bad) == 8 and all("K1" in final[k]["error"] for k in bad)


@pytest.mark.skipif(not LINUX, reason="reads /proc for the pool's processes")
def test_tasks_lost_beyond_the_rebuilds_are_retryable_and_resume_reruns_them(tmp_path,
                                                                               monkeypatch):
    import edopt.studies.sweep.executors as ex
    import edopt.studies.sweep.run as runmod
    from edopt.studies.sweep import load_spec, run_sweep
    from edopt.studies.sweep.executors import Executor
    monkeypatch.setattr(ex, "MAX_REBUILDS", 0)
    spec = load_spec(_many(tmp_path))
    out, done = tmp_path / "out", threading.Event()
    t, killed = _kill_one_worker_when(out, os.getpid(), 2, done)
    try:
        s = run_sweep(spec, out, executor="process", workers=2, report=False)
    finally:
        done.set()
        t.join(10)
        _kill_all(_pool_workers(os.getpid()))
    assert killed
    first = {r["key"]: r["row"] for r in _rows(out)}
    lost = sorted(k for k, r in first.items() if r.get("retryable"))
    assert lost and all(first[k]["error"].startswith("worker failed (retryable") for k in lost)
    # the summary counts the scenarios' rows; a lost base row ("b0") is in base.csv only
    assert sum(d["error"] for d in s["problems"].values()) >= len([k for k in lost if k[0] != "b"])
    # --resume runs exactly the retryable rows (and nothing that has a result)
    seen = []
    real = ex.EXECUTORS["serial"].run

    def recording(spec_, keys, on_row, workers, scheduler):
        seen.extend(keys)
        return real(spec_, keys, on_row, workers, scheduler)
    monkeypatch.setitem(runmod.EXECUTORS, "serial", Executor("serial", recording, "test",
                                                             parallel=False))
    s2 = run_sweep(spec, out, executor="serial", resume=True, report=False)
    from edopt.studies.sweep.task import key_id
    assert sorted(key_id(k) for k in seen) == lost
    assert s2["timing"]["tasks_run"] == len(lost)
    final = {r["key"]: r["row"] for r in _rows(out)}
    assert not any(r.get("retryable") for r in final.values())
    assert len(final) == len(spec) + 1
    assert sum(bool(r["error"]) for r in final.values()) == 8  # the K1 = -1 scenarios only
