"""Runs that would exhaust the machine or mislead (issue 25, items 4, 5, 6, 8, 9): refused
up front with the number and the limit, interrupted cleanly, reported with finite numbers;
nothing half-written, nothing left behind."""
import time
from pathlib import Path

import pytest

from edopt import OptionError, load_problem, plan
from edopt.cli import main
from edopt.run.continuous import MAX_OUTPUT_BYTES, output_bytes, run_inputs, simulate
from edopt.run.sampled import simulate_sampled
from edopt.studies.sweep import MAX_SCENARIOS

ROOT = Path(__file__).resolve().parents[1]
CASE1 = ROOT / "problems" / "paper" / "case1.toml"
TINY = ROOT / "problems" / "sweeps" / "tiny.toml"


@pytest.fixture(scope="module")
def case1():
    p = load_problem(CASE1)
    return p, plan(p, ground_truth=False)


# ------------------------------------------------------------------ item 4: output size
def test_an_output_over_the_limit_is_refused_before_any_work(case1):
    p, pl = case1
    cols, nbytes = output_bytes(p, (), 1e-6)
    assert cols > 1.2e9 and nbytes > MAX_OUTPUT_BYTES == 4 * 2**30
    for run in (lambda: simulate(p, pl, dt=1e-6),
                lambda: simulate_sampled(p, pl, sample=1e-6, dt=1e-6)):
        t0 = time.perf_counter()
        with pytest.raises(OptionError) as info:
            run()
        assert time.perf_counter() - t0 < 5
        msg = str(info.value)
        assert f"{cols:,} output columns" in msg and "over the limit of 4 GiB" in msg
        assert "--dt, at least" in msg
    # the sampled model's columns are at least one sample apart: a fine dt alone is fine
    assert run_inputs(p, pl, times=(), dt=1e-6, step=0.1)[2] == 1e-6


def test_simulate_dt_too_fine_is_exit_2_with_the_number(capsys):
    assert main(["simulate", str(CASE1), "--dt", "1e-6"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("edopt: error: output too large: ") and err.count("\n") == 1
    assert "GiB, over the limit of 4 GiB" in err and "Traceback" not in err


def test_a_sweep_of_too_many_scenarios_is_refused_at_load_and_leaves_no_folder(tmp_path, capsys):
    spec = tmp_path / "big.toml"
    spec.write_text(TINY.read_text().replace("samples = 2", "samples = 1000000000")
                    .replace("../paper/case1.toml", str(CASE1)))
    out = tmp_path / "out" / "deeper"
    assert main(["sweep", str(spec), "--out", str(out), "--executor", "serial"]) == 2
    err = capsys.readouterr().err
    assert f"over the maximum of {MAX_SCENARIOS:,}" in err and "3,000,000,000 scenarios" in err
    assert sorted(q.name for q in tmp_path.iterdir()) == ["big.toml"]


def test_a_sweep_refused_after_its_folder_was_made_removes_it(tmp_path, capsys, monkeypatch):
    out = tmp_path / "a" / "b"
    # a journal of another spec: refused at resume, the folder the user made stays
    (tmp_path / "kept").mkdir()
    (tmp_path / "kept" / "journal.jsonl").write_text('{"spec": "other"}\n')
    assert main(["sweep", str(TINY), "--out", str(tmp_path / "kept"), "--resume",
                 "--executor", "serial", "--quiet"]) == 2
    assert "written for another spec" in capsys.readouterr().err
    assert (tmp_path / "kept" / "journal.jsonl").read_text() == '{"spec": "other"}\n'
    # a refusal inside the run, after the folder and the journal were created: undone
    import edopt.studies.sweep.run as runmod

    def refuse(*a):
        raise OptionError("--workers: refused for the test")
    monkeypatch.setattr(runmod, "worker_count", refuse)
    with pytest.raises(OptionError, match="refused for the test"):
        runmod.run_sweep(_spec(), out)
    assert sorted(q.name for q in tmp_path.iterdir()) == ["kept"]


def _spec():
    from edopt.studies.sweep import load_spec
    return load_spec(TINY)


# ------------------------------------------------------------------ item 9: outputs, progress
def test_the_journal_is_strict_json_and_resume_reads_the_markers_back(tmp_path, monkeypatch):
    import json

    import edopt.studies.sweep.run as runmod
    from edopt.studies.sweep import load_spec, run_sweep
    from edopt.studies.sweep.executors import Executor
    from edopt.studies.sweep.task import lost_row

    def diverged(spec, keys, on_row, workers, scheduler):  # rows whose checks overflowed
        for key in keys:
            row = lost_row(spec, key, RuntimeError("x"))
            del row["retryable"]  # a result, not a lost worker
            row.update(error="", passed=False, worst_code="VF01", worst_value=float("-inf"),
                       VF01=float("inf"), VF02=float("nan"))
            on_row(key, row)
        return "fake"
    monkeypatch.setitem(runmod.EXECUTORS, "serial", Executor("serial", diverged, "test", parallel=False))
    spec, out = load_spec(TINY), tmp_path / "out"
    run_sweep(spec, out, executor="serial", limit=2, report=False)
    csv1 = (out / "results.csv").read_text()
    lines = (out / "journal.jsonl").read_text().splitlines()

    def strict(name):
        raise ValueError(f"not JSON: {name}")
    rows = [json.loads(ln, parse_constant=strict) for ln in lines[1:]]
    assert len(rows) == 3 and all(r["row"]["VF01"] == {"nonfinite": "inf"} for r in rows)
    assert all(r["row"]["VF02"] == {"nonfinite": "nan"} for r in rows)
    assert all(r["row"]["worst_value"] == {"nonfinite": "-inf"} for r in rows)
    monkeypatch.setitem(runmod.EXECUTORS, "serial", Executor(
        "serial", lambda *a: pytest.fail("resume re-ran a row"), "test", parallel=False))
    s = run_sweep(spec, out, executor="serial", limit=2, resume=True, report=False)
    assert s["timing"]["tasks_from_journal"] == len(lines) - 1
    assert (out / "results.csv").read_text() == csv1 and ",-inf," in csv1 and ",inf,nan," in csv1


def test_a_stage_that_began_within_the_delay_is_shown_when_it_lasts(monkeypatch, capsys):
    import io

    from edopt.util.progress import Progress
    buf = io.StringIO()
    pr = Progress(buf, delay=0.1, hold=True)
    pr(0, 0, "planning")
    time.sleep(0.4)
    assert buf.getvalue() == "edopt: planning (0 s)\n"
    quick = io.StringIO()
    pr = Progress(quick, delay=0.2, hold=True)
    pr(0, 0, "planning")
    pr.close()  # ended within the delay: nothing, and no late line
    time.sleep(0.4)
    assert quick.getvalue() == ""
    # the command: off a terminal (capsys), one newline-terminated line per stage shown
    import edopt.cli.common as common
    real = common.verification

    def slow(p, args, prog):
        prog(0, 0, "planning (weights, optimum per segment)")
        time.sleep(0.5)
        return real(p, args, None)
    monkeypatch.setattr(Progress, "DELAY", 0.2)
    monkeypatch.setattr(common, "verification", slow)
    assert main(["verify", str(CASE1)]) == 0
    err = capsys.readouterr().err
    assert err == f"edopt: {CASE1}: planning (weights, optimum per segment) (0 s)\n"


def test_sweep_progress_off_a_terminal_is_prefixed_lines(tmp_path, capsys, monkeypatch):
    import io

    from edopt.util.progress import Progress
    buf = io.StringIO()
    now = [0.0]
    pr = Progress(buf, delay=0, interval=0.5, clock=lambda: now[0], rewrite=True,
                  line=lambda d, t, w, e: f"sweep: {d}/{t} tasks, {w}")
    for k in range(1, 5):
        now[0] = 0.3 * k
        pr(k, 4, "0 error(s)")
    pr.close()
    assert buf.getvalue() == ("edopt: sweep: 1/4 tasks, 0 error(s)\n"
                              "edopt: sweep: 3/4 tasks, 0 error(s)\n"
                              "edopt: sweep: 4/4 tasks, 0 error(s)\n")

    class Tty(io.StringIO):
        def isatty(self):
            return True
    t = Tty()
    pr = Progress(t, delay=0, interval=0.5, clock=lambda: 1.0, rewrite=True,
                  line=lambda d, tot, w, e: f"sweep: {d}/{tot}")
    pr(1, 2, "")
    pr(2, 2, "")
    pr.close()
    assert t.getvalue() == "\rsweep: 1/2\rsweep: 2/2\n"  # the terminal's line, unchanged
    assert main(["sweep", str(TINY), "--out", str(tmp_path / "o"), "--executor", "serial",
                 "--limit", "2"]) in (0, 1)
    err = capsys.readouterr().err
    assert "\r" not in err and err.endswith("\n")
    assert all(ln.startswith("edopt: sweep: ") for ln in err.splitlines())


# ------------------------------------------------------------------ item 6: divergence
@pytest.mark.parametrize("h", [10.0, 100.0])
def test_a_run_diverging_before_its_second_check_reports_a_finite_growth(case1, h):
    import math

    from edopt.design.plan import with_ground_truth
    from edopt.verify import verify
    p, pl = case1
    pl = with_ground_truth(pl)
    tr = simulate_sampled(p, pl, sample=h)
    assert tr.diverged_at is not None and math.isfinite(tr.growth) and 1 < tr.growth < 1e6
    assert tr.to_dict()["divergence"]["growth_is_lower_bound"] is False
    text = tr.warnings[-1]
    assert "inf" not in text and "1.79769e+308" not in text and f"×{tr.growth:.6g} per step" in text
    vf15 = [c for s in verify(pl, tr).segments for c in s.checks if c.code == "VF15" and not c.passed]
    assert vf15 and all(c.value == tr.growth for c in vf15)


def test_growth_estimates_never_overflow():
    import math

    from edopt.run.sampled import GROWTH_MAX, _growth
    # two finite increments: their ratio per step
    assert _growth([(8, 1.0), (16, 256.0)], 16, (16, 1e9), 1.0) == (2.0, False)
    # one finite check (blew up before the second): max|x| per step since t = 0
    g, lower = _growth([(8, 1e10)], 8, (8, 1e16), 1.0)
    assert not lower and g == pytest.approx(100.0)
    # overflowed to inf: a finite lower bound
    g, lower = _growth([(8, math.inf), (16, math.nan)], 16, (15, math.inf), 10.0)
    assert lower and math.isfinite(g) and g == pytest.approx((1.7976931348623157e308 / 10) ** (1 / 16))
    g, lower = _growth([(1, math.inf)], 1, (0, math.inf), 1.0)
    assert lower and g == pytest.approx(GROWTH_MAX) and math.isfinite(g)


# ------------------------------------------------------------------ item 5: Ctrl-C
def test_ctrl_c_on_report_claims_no_file_and_leaves_nothing(tmp_path, capsys, monkeypatch):
    import edopt.cli.verify as cv
    real, calls = cv._report_one, []

    def interrupted(args, f, name, tmp, prog):
        calls.append(f)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(args, f, name, tmp, prog)
    monkeypatch.setattr(cv, "_report_one", interrupted)
    out = tmp_path / "r"
    assert main(["report", str(CASE1), str(CASE1.with_name("case2.toml")), "--out", str(out)]) == 130
    got = capsys.readouterr()
    assert len(calls) == 2 and "PASSED" not in got.out and "->" not in got.out
    assert got.err.endswith("edopt: interrupted\n") and "Traceback" not in got.err
    assert list(tmp_path.iterdir()) == []  # no report, no temporary folder


def test_ctrl_c_on_sweep_exits_at_once_and_keeps_the_journal(tmp_path):
    import json
    import os
    import signal
    import subprocess
    import sys

    spec = tmp_path / "many.toml"
    spec.write_text(TINY.read_text().replace("samples = 2", "samples = 100").replace("dt = 20.0", "dt = 0.5")
                    .replace("../paper/case1.toml", str(CASE1)))
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "edopt", "sweep", str(spec), "--out", str(out),
                             "--executor", "process", "--workers", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        journal, t_end = out / "journal.jsonl", time.monotonic() + 120
        while time.monotonic() < t_end and proc.poll() is None:  # the first rows are in
            if journal.exists() and len(journal.read_text().splitlines()) >= 3:
                break
            time.sleep(0.2)
        assert proc.poll() is None, "the sweep ended before it could be interrupted"
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        out_text, err = proc.communicate(timeout=60)
        waited = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130 and waited < 5, (proc.returncode, waited, err[-500:])
    assert "edopt: interrupted" in err and "Traceback" not in err
    assert not (out / "results.csv").exists() and not (out / "summary.json").exists()
    lines = journal.read_text().splitlines()
    assert len(lines) >= 3 and all(json.loads(ln) for ln in lines)  # rows kept for --resume


# ------------------------------------------------------------------ item 8: conditioning
@pytest.mark.parametrize("old,new,kt", [("K1 = 1.0", "K1 = 1e9", "1.2e+12"),
                                        ("horizon = 1200.0", "horizon = 1e12", "1e+12")])
def test_a_stiff_loop_warns_that_vf11_may_fail_from_rounding(tmp_path, capsys, old, new, kt):
    from edopt.design.plan import conditioning_warning
    text = CASE1.read_text()
    assert old in text
    f = tmp_path / "stiff.toml"
    f.write_text(text.replace(old, new, 1))
    p = load_problem(f)
    w = conditioning_warning(p)
    assert w is not None and "conditioning: max(K1, K2)·T = " in w and f"= {kt} in the segment" in w
    assert "against VF11's default tolerance 1e-06 kW" in w and "lower K1/K2" in w
    assert w in plan(p, ground_truth=False).warnings
    assert main(["verify", str(f), "--quiet"]) in (0, 1)  # the verdict is unchanged
    main(["verify", str(f)])
    assert f"  warning: {w}" in capsys.readouterr().out


def test_no_committed_problem_is_ill_conditioned():
    from edopt.design.plan import conditioning_warning
    files = [f for f in (ROOT / "problems").rglob("*.toml") if f.parent.name != "sweeps"]
    assert len(files) > 20
    assert [f.name for f in files if conditioning_warning(load_problem(f))] == []
