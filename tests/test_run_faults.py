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
