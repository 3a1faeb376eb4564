"""Scenario sweeps (edopt.studies.sweep): the spec, the scenarios' draws and changes, the executors
(serial, process, Dask LocalCluster, Dask scheduler + worker as separate OS processes give
byte-identical results.csv), error rows and --resume."""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from edopt.verify.checks import CHECKS
from edopt.cli import main
from edopt.errors import OptionError, ProblemError
from edopt.model.io import load_problem
from edopt.design.plan import plan
from edopt.run.continuous import simulate
from edopt.studies.sweep import (AXES, format_csv, load_spec, parse_spec, result_columns,
                                run_sweep, run_task, scenario, scenario_problem, scenario_seed)
from edopt.verify.verification import verify

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "problems" / "sweeps" / "tiny.toml"
PAPER = ROOT / "problems" / "paper"


def _spec(axes: dict, problems=("case1.toml",), **sweep):
    raw = {"sweep": {"seed": 7, "problems": list(problems), **sweep}, "axes": axes}
    return parse_spec(raw, base=PAPER, source="test")


# ------------------------------------------------------------------ spec
def test_tiny_spec_shape():
    s = load_spec(TINY)
    assert len(s) == 6 and s.samples == 2
    assert s.axes == ("ug_pinned", "K1", "alpha_noise", "initial")
    assert result_columns(s)[:8] == ["scenario", "problem", "ug_pinned", "K1", "alpha_noise",
                                     "initial", "passed", "worst_code"]
    assert result_columns(s)[9:-1] == list(CHECKS)


def test_spec_errors_name_the_field():
    with pytest.raises(ProblemError) as e:
        parse_spec({"sweep": {"problems": ["case1.toml"], "sed": 1},
                    "axes": {"K1": [1, "x"], "alpha_noise": [1.5], "objective": ["best"],
                             "delay": [0.1], "pinned": {"distribution": "normal"},
                             "K2": {"distribution": "uniform", "low": 2, "high": 1}}},
                   base=PAPER, source="s.toml")
    msg = "\n".join(e.value.issues)
    assert "sweep.sed: unknown field" in msg
    assert "sweep.seed: required" in msg
    assert "axes.K1[1]: expected a finite number, found 'x'" in msg
    assert "axes.alpha_noise[0]: noise amplitude a must lie in [0, 1)" in msg
    assert "axes.objective[0]: must be one of file, min-norm" in msg
    assert "axes.delay: not an axis of sweeps" in msg
    assert "axes.pinned.distribution: must be one of uniform, loguniform, choice" in msg
    assert "axes.K2: needs numbers low <= high" in msg
    assert "sweep.samples: an integer >= 1 (required with random axes)" not in msg  # no random
    with pytest.raises(ProblemError, match=r"sweep.problems\[0\]: file not found"):
        _spec({}, problems=("nope.toml",))
    with pytest.raises(ProblemError, match="required with random axes"):
        _spec({"K1": {"distribution": "uniform", "low": 1, "high": 2}})


# ------------------------------------------------------------- scenarios
def test_seeds_are_the_spawned_children():
    s = load_spec(TINY)
    kids = np.random.SeedSequence(s.seed).spawn(len(s))
    for i in range(len(s)):
        np.testing.assert_array_equal(scenario_seed(s, i).generate_state(4),
                                      kids[i].generate_state(4))


def test_grid_order_and_stream_independence():
    a = _spec({"K1": [1.0, 2.0], "K2": [3.0, 4.0, 5.0],
               "beta_noise": {"distribution": "uniform", "low": 0.0, "high": 0.5}}, samples=2)
    assert len(a) == 12
    got = [(scenario(a, i).values["K1"], scenario(a, i).values["K2"]) for i in range(12)]
    want = [(k1, k2) for k1 in (1.0, 2.0) for k2 in (3.0, 4.0, 5.0) for _ in range(2)]
    assert got == want
    # one more random axis changes no draw of the others (one stream per axis)
    b = _spec({"K1": [1.0, 2.0], "K2": [3.0, 4.0, 5.0],
               "beta_noise": {"distribution": "uniform", "low": 0.0, "high": 0.5},
               "alpha_noise": {"distribution": "uniform", "low": 0.0, "high": 0.5}}, samples=2)
    for i in range(12):
        sa, sb = scenario(a, i), scenario(b, i)
        assert sa.values["beta_noise"] == sb.values["beta_noise"]
        np.testing.assert_array_equal(sa.beta_eps, sb.beta_eps)
        assert np.all(np.abs(sa.beta_eps) < sa.values["beta_noise"])
    assert len({scenario(a, i).values["beta_noise"] for i in range(12)}) == 12


def test_changes_against_hand_computed_data():
    s = _spec({"alpha_noise": [0.2], "load_scale": [[0.9, 1.0, 1.1, 1.2, 0.8, 1.0, 1.0, 1.3]],
               "load_step": [0.5], "K2": [3.0], "ug_pinned": [["UG2", "UG3"]],
               "weights": ["redesign"]}, problems=("case3.toml",))
    p, sc, obj = scenario_problem(s, 0)
    base = load_problem(PAPER / "case3.toml")
    eps = sc.alpha_eps
    np.testing.assert_allclose(p.alpha, base.alpha * (1 + eps), rtol=0, atol=0)
    assert np.all(np.abs(eps) < 0.2) and np.ptp(eps) > 0
    np.testing.assert_array_equal(p.beta, base.beta)
    c = np.array([0.9, 1.0, 1.1, 1.2, 0.8, 1.0, 1.0, 1.3])[base.dg_subgrid]
    # Case 3: loads x1.2 at 400 s, x0.9 of the original from 800 s; steps halved (s = 0.5)
    L0 = base.load * c
    L1 = L0 + 0.5 * (1.2 - 1.0) * L0
    L2 = L1 + 0.5 * (0.9 - 1.2) * L0
    np.testing.assert_allclose(p.load, L0, rtol=1e-15, atol=0)
    np.testing.assert_allclose(p.events[0].loads, L1, rtol=1e-14, atol=0)
    np.testing.assert_allclose(p.events[1].loads, L2, rtol=1e-14, atol=0)
    assert p.K2 == 3.0 and p.K1 == base.K1
    assert list(np.array(p.ug_names)[p.ug_pinned]) == ["UG2", "UG3"]
    assert [e.weights for e in p.events] == ["redesign", "redesign"] and obj is None
    # the default initial state is recomputed on the scenario's data: λ(0) = β, P_M = D − ΣP(0)
    np.testing.assert_array_equal(p.initial.lam, p.beta)
    np.testing.assert_allclose(p.initial.P_M, p.subgrid_sum(p.load - p.output(p.beta)), atol=1e-12)


def test_initial_optimum_starts_at_rest():
    """λ(0) = W_jρ: Case 1's loop starts at its equilibrium, so it settles at once (VF08 = 0)
    and the MCs never move (independent of the simulation: the hand optimum)."""
    s = _spec({"initial": ["optimum", "default"]}, dt=20.0)
    p, _, _ = scenario_problem(s, 0)
    np.testing.assert_allclose(p.initial.lam, (p.W @ p.prices)[p.dg_subgrid], atol=0)
    tr = simulate(p, plan(p, ground_truth=False), dt=20.0)
    # at rest up to rounding (limit-free paper data: 1/2α ~ 150 kW per $/kWh, 1200 s)
    assert np.max(np.abs(tr.lam - tr.lam[:, :1])) < 1e-10
    assert float(run_task(s, 0)["VF08"]) == 0.0
    assert float(run_task(s, 1)["VF08"]) > 10.0  # from λ = β it takes time


def test_row_equals_a_direct_verification():
    """The task's row is the verification of the scenario's problem, run directly."""
    s = _spec({"K1": [2.0], "ug_pinned": [["UG3"]]}, dt=20.0)
    row = run_task(s, 0)
    p = replace(load_problem(PAPER / "case1.toml"), K1=2.0,
                ug_pinned=np.array([False, False, True]), initial=None)
    pl = plan(p)
    v = verify(pl, simulate(p, pl, dt=20.0))
    from edopt.report.numbers import is_noise_check, noise_floor
    floored = 0
    for code in CHECKS:
        cs = [seg.check(code) for seg in v.segments]
        vals = [(noise_floor(c.tolerance), True) if is_noise_check(c) else (c.value, False) for c in cs]
        top, is_floor = max(vals, key=lambda t: (t[0], not t[1]))
        if is_floor:  # below the noise floor: written as the floor, marked (the reports' rule)
            floored += 1
            assert row[code] == f"<{top:.6g}"
        else:
            assert row[code] == top
    assert floored >= 3  # case1 at steady state: VF12-VF14 are exact zeros, i.e. noise
    assert row["passed"] is v.passed and row["worst_code"] == v.worst()[1].code


def test_weights_axis_equals_the_redesign_file():
    """Case 2 with `weights = "redesign"` is paper/case2-redesign.toml (the files differ only
    in the events' rule and the name): the same numbers, the passing verdict."""
    s = _spec({"weights": ["redesign", "fixed"]}, problems=("case2.toml", "case2-redesign.toml"),
              dt=20.0)
    rows = [run_task(s, i) for i in range(4)]
    assert [r["weights"] for r in rows] == ["redesign", "fixed", "redesign", "fixed"]
    for code in CHECKS:
        assert rows[0][code] == rows[2][code] and rows[1][code] == rows[3][code]
    assert rows[0]["passed"] is True and rows[1]["passed"] is False
    assert rows[1]["VF01"] == pytest.approx(0.4588, abs=1e-4)  # the README's Case 2 finding


def test_error_row_and_unknown_name():
    s = _spec({"ug_pinned": [["UG9"]]})
    row = run_task(s, 0)
    assert row["passed"] is None and row["worst_code"] == ""
    assert "unknown name 'UG9'" in row["error"] and row["ug_pinned"] == ("UG9",)


# ------------------------------------------------------------- executors
@pytest.fixture(scope="module")
def serial_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    summary = run_sweep(load_spec(TINY), out, executor="serial", report=True)
    return out, summary


def test_serial_run_files(serial_run):
    out, summary = serial_run
    text = (out / "results.csv").read_text()
    lines = text.splitlines()
    assert len(lines) == 7
    assert summary["problems"]["case1"] == {"passed": 4, "failed": 0, "error": 2, "flipped": 0,
                                           "base": "passed"}
    for line in lines[5:7]:  # K1 = -1: a row with its error, never a lost sweep
        assert "K1: must be a finite number > 0, found -1.0" in line and ",-1," in line
    assert "time" not in lines[0] and "wall" not in lines[0]
    # every number printed with 6 significant digits at most
    import csv
    rows = list(csv.DictReader(text.splitlines()))
    assert rows[0]["VF08"] in {"0", "20", "40", "60", "80", "100"}
    for r in rows[:4]:
        assert r["passed"] == "true"
        for code in CHECKS:
            assert len(r[code].replace("-", "").split("e")[0].replace(".", "")) <= 6
    for f in ("summary.json", "report.md", "report.html", "base.csv", "fig_verdicts.png",
              "fig_axis_K1.png", "fig_flips.png"):
        assert (out / f).stat().st_size > 0
    assert json.loads((out / "summary.json").read_text())["complete"] is True


def test_process_executor_identical(serial_run, tmp_path):
    run_sweep(load_spec(TINY), tmp_path, executor="process", workers=2, report=False)
    for f in ("results.csv", "base.csv"):
        assert (tmp_path / f).read_bytes() == (serial_run[0] / f).read_bytes()


def test_dask_localcluster_identical(serial_run, tmp_path):
    pytest.importorskip("dask.distributed")  # in the test extra: never skipped in CI
    s = run_sweep(load_spec(TINY), tmp_path, executor="dask", workers=2, report=False)
    assert "LocalCluster, 2 workers" in s["executor"]
    assert (tmp_path / "results.csv").read_bytes() == (serial_run[0] / "results.csv").read_bytes()


def _free_port() -> int:
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        return sk.getsockname()[1]


def _stop(proc):
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def test_dask_external_scheduler_identical(serial_run, tmp_path):
    pytest.importorskip("dask.distributed")
    dask_cli = shutil.which("dask", path=str(Path(sys.executable).parent)) or shutil.which("dask")
    assert dask_cli, "the dask command (dask[distributed]) is not installed"
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    log = open(tmp_path / "dask.log", "w")
    sched = subprocess.Popen([dask_cli, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                              "--no-dashboard"], stdout=log, stderr=log, env=env)
    worker = None
    try:
        worker = subprocess.Popen([dask_cli, "worker", addr, "--nworkers", "1", "--nthreads",
                                   "1", "--no-dashboard"], stdout=log, stderr=log, env=env)
        from dask.distributed import Client
        deadline = time.monotonic() + 60
        while True:  # wait (bounded) until the worker has joined
            try:
                with Client(addr, timeout="5s") as c:
                    if c.scheduler_info()["workers"]:
                        break
            except OSError:
                pass
            assert time.monotonic() < deadline, "dask scheduler/worker did not start"
            time.sleep(0.5)
        s = run_sweep(load_spec(TINY), tmp_path / "out", executor="dask", scheduler=addr,
                      report=False)
        assert addr in s["executor"]
        assert (tmp_path / "out" / "results.csv").read_bytes() == \
            (serial_run[0] / "results.csv").read_bytes()
    finally:
        for proc in (worker, sched):
            if proc is not None:
                _stop(proc)
        log.close()


def test_resume_after_interruption(serial_run, tmp_path, monkeypatch):
    # serial in this process (the fixture ran the spawned route): faster, and it checks that
    # the in-process rows equal the spawned ones byte for byte too
    import edopt.studies.sweep.executors as ex
    monkeypatch.setattr(ex, "_env_is_single_threaded", lambda: True)
    spec = load_spec(TINY)
    s = run_sweep(spec, tmp_path, executor="serial", limit=3, report=False)
    assert s["rows"] == 3 and s["complete"] is False
    assert len((tmp_path / "results.csv").read_text().splitlines()) == 4
    with open(tmp_path / "journal.jsonl", "a") as fh:  # a run killed mid-line
        fh.write('{"key": "3", "row": {"scenario": 3, "pro')
    s = run_sweep(spec, tmp_path, executor="serial", resume=True, report=False)
    assert s["timing"]["tasks_from_journal"] == 4 and s["timing"]["tasks_run"] == 3
    assert s["complete"] is True
    assert (tmp_path / "results.csv").read_bytes() == (serial_run[0] / "results.csv").read_bytes()
    # a journal is tied to its spec
    other = replace(spec, seed=spec.seed + 1)
    with pytest.raises(OptionError, match="written for another spec"):
        run_sweep(other, tmp_path, executor="serial", resume=True, report=False)


def test_progress_line_on_stderr(tmp_path, monkeypatch, capsys):
    # off a terminal (here): newline-terminated "edopt:" lines, throttled (issue 25, item 9)
    import re

    import edopt.studies.sweep.executors as ex
    monkeypatch.setattr(ex, "_env_is_single_threaded", lambda: True)
    run_sweep(load_spec(TINY), tmp_path, executor="serial", limit=1, report=False, quiet=False)
    err = capsys.readouterr().err
    assert re.fullmatch(r"(edopt: sweep: [12]/2 tasks, 0 error\(s\), \d+\.\d s \(\d+\.\d\d/s\)\n)+", err)
    assert err.count("edopt: sweep: 2/2 tasks") == 1  # the last task is always shown
    run_sweep(load_spec(TINY), tmp_path, executor="serial", limit=1, report=False, resume=True,
              quiet=False)
    assert capsys.readouterr().err == ""  # nothing to run: no line


def test_cli_exit_status_and_bad_spec(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[sweep]\nseed = 1\nproblems = ["x.toml"]\n[axes]\nloss = [0.1]\n')
    assert main(["sweep", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "axes.loss: not an axis of sweeps" in err and "x.toml" in err
    assert main(["sweep", str(TINY), "--out", str(tmp_path / "o"), "--executor", "serial",
                 "--scheduler", "tcp://127.0.0.1:1"]) == 2
    assert "--scheduler needs --executor dask" in capsys.readouterr().err


def test_specs_are_not_problems(capsys):
    from edopt.studies.sweep import is_sweep_spec
    assert is_sweep_spec(TINY) and not is_sweep_spec(PAPER / "case1.toml")
    assert main(["validate", str(ROOT / "problems" / "sweeps"), "--quiet"]) == 2
    assert "no problem files" in capsys.readouterr().out


def test_format_csv_rounding():
    text = format_csv([{"a": 1 / 3, "b": float("inf"), "c": ("UG1", "UG2"), "d": (1.0, 0.5),
                        "e": True, "f": None}], list("abcdef"))
    assert text.splitlines()[1] == "0.333333,inf,UG1+UG2,1;0.5,true,"
    assert set(AXES) >= {"ug_pinned", "pinned", "K1", "K2", "alpha_noise", "beta_noise",
                         "load_scale", "load_step", "initial", "weights", "objective"}


def test_floored_cells_keep_their_mark_in_the_sweep_report():
    from edopt.report.sweep import _g, _num, _stats
    assert _num("<1e-09") == 1e-09 and _g("<1e-09") == "< 1e-09" and _g(0.000123456) == "0.000123"
    # min, lower median and max are actual cells: a floored one keeps "< floor"
    assert _stats(["<1e-09", 3e-08, "<1e-09", 2e-07]) == ["< 1e-09", "< 1e-09", "2e-07"]
    assert _stats([5.0, 1.0, 3.0]) == ["1", "3", "5"] and _stats([]) == ["–"] * 3
