"""A newcomer's day with the CLI: every Quickstart command, and each error a user meets.

Every command goes through ``edopt.cli.main`` into ``tmp_path``; each test checks the exit
status as documented (README "Output, errors and exit statuses"), the message, that no
traceback reaches stderr, and that ``--json`` stdout is exactly one JSON document.  Runs
that only need *a* verification reuse one (module fixture) through monkeypatch, so the
module stays fast; the Quickstart runs everything for real.
"""
import argparse
import csv
import errno
import io
import json
import os
import re
import shlex
import shutil
import subprocess
import warnings

import numpy as np
import pytest

import edopt.cli.common as cli_common
import edopt.cli.output as cli_output
from edopt import load_problem
from edopt.verify.checks import parse_tolerances
from edopt.cli import main
from edopt.cli.table import parser
from edopt.report.export import DISPATCH_CSV_COLUMNS, WEIGHTS_CSV_COLUMNS, atomic_dir
from edopt.errors import OptionError
from edopt.design.plan import plan
from edopt.util.progress import Progress
from edopt.run.continuous import simulate
from edopt.verify.verification import verify

from conftest import PAPER, ROOT

CASE1 = str(PAPER / "case1.toml")
TINY_BENCH = {"pinv": [8], "design": [300], "objectives": [30], "centralized": [32],
              "simulate": [3], "paper": False}


def run(capfd, argv):
    """(exit status, stdout, stderr) of ``edopt argv``; never a traceback."""
    rc = main(argv)
    out, err = capfd.readouterr()
    assert "Traceback" not in err and "Traceback" not in out
    return rc, out, err


@pytest.fixture(scope="module")
def case1():
    """Case 1 planned, simulated and verified once: (plan, trajectory, passing, failing)."""
    p = load_problem(CASE1)
    pl = plan(p)
    tr = simulate(p, pl)
    good = verify(pl, tr)
    bad = verify(pl, tr, tolerances=parse_tolerances(["VF01=0"]))  # λ error 1e-13 > 0
    assert good.passed and not bad.passed
    return pl, tr, good, bad


REPORT_FILES = [f"fig_{k}.png" for k in ("a_mc", "b_power", "c_chi", "d_pm", "e_balance", "f_ug",
                                            "g_error")] + ["verification.json", "report.md", "report.html"]


def _light_report(ver, out, **_):
    """write_report's files, in its order, each through write_atomic, without rendering."""
    from pathlib import Path

    from edopt.model.io import write_atomic
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for name in REPORT_FILES:
        write_atomic(out / name, f"{name} of {ver.problem.name}, passed {ver.passed}")
    return out


@pytest.fixture
def cached(monkeypatch, case1):
    """The CLI's compute replaced by the cached Case 1 run, and the report's rendering by
    :func:`_light_report` (the CLI paths stay real; the Quickstart renders for real)."""
    pl, tr, good, bad = case1
    state = {"ver": good}
    monkeypatch.setattr("edopt.report.verification.write_report", _light_report)
    monkeypatch.setattr(cli_common, "verification", lambda p, args, progress=None: state["ver"])
    monkeypatch.setattr("edopt.run.continuous.simulate", lambda *a, **k: tr)
    monkeypatch.setattr("edopt.design.plan.plan", lambda *a, **k: pl)
    return state


@pytest.fixture
def no_compute(monkeypatch):
    """Fail the test if a command starts computing (output checks come first)."""
    def boom(*a, **k):
        raise AssertionError("computed before checking the output location / options")
    for target in ("edopt.design.plan.plan", "edopt.run.continuous.simulate",
                   "edopt.optimum.solve.solve_centralized"):
        monkeypatch.setattr(target, boom)
    monkeypatch.setattr(cli_common, "verification", boom)


# ---------------------------------------------------------------- the Quickstart
def _quickstart():
    text = (ROOT / "README.md").read_text()
    block = text.split("## Quickstart", 1)[1].split("```bash", 1)[1].split("```", 1)[0]
    cmds = []
    for line in block.strip().splitlines():
        cmd, _, comment = line.partition("#")
        m = re.search(r"exit (\d)", comment)
        cmds.append((shlex.split(cmd), int(m.group(1)) if m else 0))
    return cmds


def test_quickstart_as_a_newcomer(tmp_path, monkeypatch, capfd, figures_drawn_once):
    cmds = _quickstart()
    assert len(cmds) >= 9 and all(c[0] == "edopt" for c, _ in cmds)
    (tmp_path / "problems").symlink_to(ROOT / "problems")
    monkeypatch.chdir(tmp_path)
    import edopt.studies.bench
    monkeypatch.setitem(edopt.studies.bench.SIZES, "quick", TINY_BENCH)  # structure, not timings
    for argv, expected in cmds:
        rc, out, err = run(capfd, argv[1:])
        assert rc == expected, (argv, rc, err)
        if "--json" in argv:
            json.loads(out)
        if "--quiet" in argv:
            assert out == "" and err == ""
    # every output went under out/ (ignored by git), nothing else was written
    assert sorted(x.name for x in tmp_path.iterdir()) == ["out", "problems"]
    out = tmp_path / "out"
    assert (out / "case3" / "trajectory.npz").is_file() and (out / "case2" / "report.html").is_file()
    assert (out / "report" / "index.html").is_file() and (out / "report" / "case3" / "report.md").is_file()
    assert (out / "case1-dispatch.csv").is_file() and (out / "case1-weights.csv").is_file()
    assert not list(out.rglob("*edopt-tmp*"))


def test_quickstart_outputs_are_ignored_and_no_tracked_file_is():
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    ignored = subprocess.run(["git", "ls-files", "-ci", "--exclude-standard"], cwd=ROOT,
                             capture_output=True, text=True, check=True).stdout
    assert ignored == ""
    r = subprocess.run(["git", "check-ignore", "-q", "out/case3/trajectory.npz"], cwd=ROOT)
    assert r.returncode == 0


def test_readme_cites_the_paper_not_a_path_outside_the_repo():
    text = (ROOT / "README.md").read_text()
    assert "shared/paper" not in text
    assert "A Distributed Cluster Economic Dispatch\nScheme for Cross-regional Microgrids" in text
    assert "Yalin Zhang" in text and "Zengqiang Chen" in text


# ---------------------------------------------------------------- output locations
@pytest.mark.parametrize("argv", [["simulate", CASE1], ["verify", CASE1], ["report", CASE1]])
def test_out_naming_a_file_fails_before_any_work(tmp_path, capfd, no_compute, argv):
    f = tmp_path / "afile"
    f.write_text("mine")
    rc, out, err = run(capfd, argv + ["--out", str(f)])
    assert rc == 2
    assert err == f"edopt: error: cannot write {f}: exists and is not a directory\n"
    assert f.read_text() == "mine"
    rc, out, err = run(capfd, argv + ["--out", str(f / "sub")])
    assert rc == 2 and err == f"edopt: error: cannot write {f / 'sub'}: not a directory: '{f}'\n"


def test_out_unwritable_place(capfd, no_compute):
    rc, out, err = run(capfd, ["verify", CASE1, "--out", "/proc/edopt-out"])
    assert rc == 2 and err.startswith("edopt: error: cannot write /proc/edopt-out: ")
    assert not os.path.exists("/proc/edopt-out")


def _fail_on_call(monkeypatch, k, code=errno.ENOSPC):
    """os.replace fails from its k-th call on (a disk that fills up while writing)."""
    real = os.replace
    calls = {"n": 0}

    def replace(a, b):
        calls["n"] += 1
        if calls["n"] >= k:
            raise OSError(code, os.strerror(code))
        return real(a, b)
    monkeypatch.setattr(os, "replace", replace)
    return calls


def test_full_disk_while_writing_verify_leaves_nothing(tmp_path, monkeypatch, capfd, cached):
    target = tmp_path / "new" / "deep" / "case1"
    calls = _fail_on_call(monkeypatch, 4)  # after 3 of the 7 figures
    rc, out, err = run(capfd, ["verify", CASE1, "--out", str(target)])
    assert calls["n"] == 4
    assert rc == 2 and err == f"edopt: error: cannot write {target}: No space left on device\n"
    assert out == ""
    assert list(tmp_path.iterdir()) == []  # no half report, no temporary, no created parents


def test_failure_keeps_the_previous_output_whole(tmp_path, monkeypatch, capfd, cached):
    target = tmp_path / "case1"
    assert run(capfd, ["verify", CASE1, "--out", str(target)])[0] == 0
    before = {f.name: f.read_bytes() for f in target.iterdir()}
    assert len(before) == 10
    _fail_on_call(monkeypatch, 6)
    assert run(capfd, ["verify", CASE1, "--out", str(target)])[0] == 2
    assert {f.name: f.read_bytes() for f in target.iterdir()} == before
    assert [x.name for x in tmp_path.iterdir()] == ["case1"]


def test_existing_out_folder_is_updated_and_other_files_kept(tmp_path, capfd, cached):
    target = tmp_path / "run"
    target.mkdir()
    (target / "notes.txt").write_text("my notes")
    (target / "final.json").write_text("stale")
    rc, out, err = run(capfd, ["simulate", CASE1, "--out", str(target)])
    assert rc == 0 and err == ""
    assert (target / "notes.txt").read_text() == "my notes"
    final = json.loads((target / "final.json").read_text())
    np.testing.assert_allclose(final["subgrids"][0]["P_M"], 356.25, atol=1e-6)
    assert sorted(x.name for x in target.iterdir()) == ["final.json", "notes.txt", "trajectory.csv",
                                                        "trajectory.npz"]


def test_report_replaces_a_problem_folder_whole(tmp_path, capfd, cached):
    out = tmp_path / "rep"
    (out / "case1").mkdir(parents=True)
    (out / "case1" / "fig_z_old.png").write_text("from an older edopt")
    assert run(capfd, ["report", CASE1, "--out", str(out)])[0] == 0
    assert not (out / "case1" / "fig_z_old.png").exists()  # the folder is edopt's: replaced
    assert (out / "case1" / "report.html").is_file() and (out / "index.md").is_file()
    assert not list(out.rglob("*edopt-tmp*"))


def test_atomic_dir_on_error_inside_the_block(tmp_path):
    target = tmp_path / "a" / "b"
    with pytest.raises(ZeroDivisionError):
        with atomic_dir(target) as tmp:
            (tmp / "x").write_text("half")
            1 / 0
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(OptionError, match=r"cannot write .*: Permission denied"):
        with atomic_dir(target) as tmp:
            raise PermissionError(errno.EACCES, "Permission denied")
    assert list(tmp_path.iterdir()) == []


def test_csv_to_a_folder_or_under_a_file(tmp_path, capfd, no_compute):
    rc, out, err = run(capfd, ["solve", CASE1, "--csv", str(tmp_path)])
    assert rc == 2 and err == f"edopt: error: cannot write {tmp_path}: is a directory\n"
    (tmp_path / "f").write_text("")
    rc, out, err = run(capfd, ["weights", CASE1, "--csv", str(tmp_path / "f" / "w.csv")])
    assert rc == 2 and f"cannot write {tmp_path / 'f' / 'w.csv'}: not a directory" in err


# ---------------------------------------------------------------- solvers and methods
def test_qp_solvers_are_the_ones_that_solve_a_qp():
    """solvers_for('QP') against cvxpy itself: each installed solver on a 2-variable QP."""
    import cvxpy as cp

    from edopt.optimum.solvers import solvers_for

    x = cp.Variable(2)
    qp = cp.Problem(cp.Minimize(cp.sum_squares(x - np.array([1.0, -2.0]))), [x >= 0])
    listed = set(solvers_for("QP"))
    for name in cp.installed_solvers():
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                qp.solve(solver=name)
            solved = np.allclose(x.value, [1.0, 0.0], atol=1e-3)
        except cp.error.SolverError:
            solved = False
        assert solved == (name in listed), name
    assert set(solvers_for("LP")) >= listed


def test_solver_that_cannot_solve_a_qp(capfd, no_compute):
    from edopt.optimum.solvers import solvers_for
    qp = ", ".join(solvers_for("QP"))
    if "SCIPY" in solvers_for("QP") or "SCIPY" not in solvers_for("LP"):
        pytest.skip("needs cvxpy's SCIPY interface (LP only)")
    msg = f"edopt: error: --solver: solver 'SCIPY' cannot solve quadratic programs; QP solvers installed here: {qp}\n"
    for argv in (["solve", CASE1, "--solver", "scipy"], ["verify", CASE1, "--solver", "SCIPY"],
                 ["report", CASE1, "--out", "x", "--solver", "SCIPY"],
                 ["weights", CASE1, "--method", "cvxpy", "--solver", "SCIPY"]):
        rc, out, err = run(capfd, argv)
        assert (rc, out, err) == (2, "", msg), argv
    rc, out, err = run(capfd, ["solve", CASE1, "--solver", "NOSUCH"])
    assert rc == 2 and err == ("edopt: error: --solver: unknown or not installed solver 'NOSUCH'; "
                               f"QP solvers installed here: {qp}\n")
    help_text = parser()._subparsers._group_actions[0].choices["solve"].format_help()
    assert qp in " ".join(help_text.split()) and "SCIPY" not in help_text


def test_lp_objective_may_use_an_lp_solver(capfd):
    rc, out, err = run(capfd, ["weights", CASE1, "--method", "cvxpy", "--solver", "SCIPY",
                               "--objective", "min-total", "--json"])
    assert rc == 1 and err == ""  # the LP solves; min-total's certificate fails (a finding)
    d = json.loads(out)
    assert d["method"] == "SCIPY" and d["certificate"]["edges_used"] == 8


def test_simulate_unknown_method(capfd):
    rc, out, err = run(capfd, ["simulate", CASE1, "--method", "nosuch"])
    assert rc == 2 and err.startswith("edopt: error: method: unknown propagation method 'nosuch'; "
                                      "choose one of auto, dense, krylov, sparse, RK45")


# ---------------------------------------------------------------- report on folders
def _bad_folder(tmp_path, case1_text):
    d = tmp_path / "problems"
    d.mkdir()
    (d / "case1.toml").write_text(case1_text)
    (d / "broken.toml").write_text("garbage = [\n")
    (d / "neg.toml").write_text(case1_text.replace("alpha = 0.004", "alpha = -1.0"))
    return d


def test_report_continues_past_bad_files(tmp_path, capfd, cached, case1_text):
    d = _bad_folder(tmp_path, case1_text)
    out = tmp_path / "rep"
    rc, text, err = run(capfd, ["report", str(d), str(tmp_path / "missing.toml"), "--out", str(out)])
    assert rc == 2 and err == ""
    lines = text.splitlines()
    assert lines[0] == f"{tmp_path / 'missing.toml'}: INVALID: {tmp_path / 'missing.toml'}: file not found"
    assert lines[1].startswith(f"{d / 'broken.toml'}: INVALID: TOML syntax error")
    assert lines[2] == f"{d / 'case1.toml'}: PASSED -> {out}/case1/report.html"
    assert lines[3].startswith(f"{d / 'neg.toml'}: INVALID: dg 'SG1.DG1': alpha must be > 0")
    assert lines[3].endswith("; ... 13 more (edopt validate lists them)")
    assert lines[4] == (f"4 file(s): 1 passed, 0 failed, 3 invalid, 0 solver/simulation error(s); "
                        f"wrote {out}/index.html and index.md")
    index = (out / "index.md").read_text()
    assert index.count("**INVALID**") == 3 and "| paper-case1 |" in index
    assert "3 file(s) could not be verified" in index
    assert (out / "case1" / "report.html").is_file()
    html = (out / "index.html").read_text()
    assert "href='case1/report.html'" in html and html.count(">INVALID<") == 3


def test_report_exit_1_when_a_check_fails_and_0_when_all_pass(tmp_path, capfd, cached, case1):
    cached["ver"] = case1[3]
    rc, out, err = run(capfd, ["report", CASE1, "--out", str(tmp_path / "a"), "--json"])
    assert rc == 1
    d = json.loads(out)
    assert d["exit_status"] == 1 and (d["passed"], d["failed"], d["invalid"]) == (0, 1, 0)
    assert d["files"] == [{"file": CASE1, "verdict": "FAILED", "report": "case1/report.html", "error": None}]
    cached["ver"] = case1[2]
    rc, out, err = run(capfd, ["report", CASE1, "--out", str(tmp_path / "b"), "-q"])
    assert (rc, out, err) == (0, "", "")


def test_report_solver_crash_is_an_error_row(tmp_path, capfd, monkeypatch):
    from edopt.errors import SolverError

    def crash(p, args, progress=None):
        raise SolverError("solver CLARABEL failed: numerical trouble")
    monkeypatch.setattr(cli_common, "verification", crash)
    rc, out, err = run(capfd, ["report", CASE1, "--out", str(tmp_path / "r")])
    assert rc == 1 and "case1.toml: ERROR: solver CLARABEL failed: numerical trouble" in out
    assert "0 passed, 0 failed, 0 invalid, 1 solver/simulation error(s)" in out


# ---------------------------------------------------------------- one JSON document
@pytest.mark.parametrize("argv", [
    ["solve", CASE1, "--solver", "HIGHS", "--json"],
    ["weights", CASE1, "--method", "cvxpy", "--solver", "HIGHS", "--json"],
    ["weights", CASE1, "--method", "cvxpy", "--solver", "HIGHS", "--compare", "--json"],
])
def test_json_is_one_document_despite_solver_banners(capfd, argv):
    rc, out, err = run(capfd, argv)
    assert rc in (0, 1)
    json.loads(out)  # raises on a banner before or after the document
    assert "HiGHS" not in out


def test_verify_json_with_highs_ground_truth(capfd):
    rc, out, err = run(capfd, ["verify", CASE1, "--solver", "HIGHS", "--json"])
    d = json.loads(out)
    assert d["solver"] == "HIGHS" and err == ""
    # HiGHS's default QP tolerances leave KKT residuals ~4e-5 (VF12 fails: exit 1)
    assert rc == (0 if d["passed"] else 1)


@pytest.mark.parametrize("argv", [["simulate", CASE1, "--json"], ["verify", CASE1, "--json"],
                                  ["report", CASE1, "--out", "OUT", "--json"]])
def test_json_pipeline_commands(tmp_path, capfd, cached, argv):
    argv = [str(tmp_path / "o") if a == "OUT" else a for a in argv]
    rc, out, err = run(capfd, argv)
    assert rc == 0 and err == ""
    json.loads(out)


def test_bench_prints_and_writes_only_when_asked(tmp_path, monkeypatch, capfd):
    import edopt.studies.bench
    monkeypatch.setitem(edopt.studies.bench.SIZES, "quick", TINY_BENCH)
    monkeypatch.chdir(tmp_path)
    committed = (ROOT / "reports" / "benchmarks.md").read_bytes()
    rc, out, err = run(capfd, ["bench", "--quick", "--repeat", "1", "--json"])
    assert rc == 0
    d = json.loads(out)
    assert any(r["method"] == "cvxpy + HIGHS" for r in d["rows"]) and "HiGHS" not in out
    rc, out, err = run(capfd, ["bench", "--quick", "--repeat", "1"])
    assert rc == 0 and out.splitlines()[0].startswith("group") and "cvxpy + HIGHS" in out
    assert list(tmp_path.iterdir()) == []  # nothing written by default
    assert (ROOT / "reports" / "benchmarks.md").read_bytes() == committed
    rc, out, err = run(capfd, ["bench", "--quick", "--repeat", "1", "-q", "--out", "b/bench.md"])
    assert (rc, out, err) == (0, "", "")
    assert (tmp_path / "b" / "bench.md").read_text().startswith("# edopt benchmarks")
    assert (tmp_path / "b" / "bench.png").stat().st_size > 10_000


# ---------------------------------------------------------------- tables, --quiet, CSV
def test_solve_table_columns_from_the_data(write, capfd, case1_text):
    f = write(case1_text.replace("load = 40.0", "load = 10000000.0", 1))
    rc, out, err = run(capfd, ["solve", str(f)])
    assert rc == 0
    rc, js, _ = run(capfd, ["solve", str(f), "--json"])
    ref = json.loads(js)
    lines = out.splitlines()
    i = lines.index(next(ln for ln in lines if ln.startswith("subgrid")))
    head, rows = lines[i], lines[i + 1:i + 9]
    assert all(len(r) == len(head) for r in rows)  # right-aligned to the header's end
    for r, sg in zip(rows, ref["subgrids"]):
        name, gamma, D, PM = r.split()  # never run together
        assert name == sg["name"]
        np.testing.assert_allclose([float(gamma), float(D), float(PM)],
                                   [sg["gamma"], sg["D"], sg["P_M"]], atol=5e-4)
    np.testing.assert_allclose(ref["subgrids"][0]["D"], 1e7 + 360.0, atol=1e-6)


def test_long_tables_are_truncated_with_a_count(capfd, monkeypatch):
    monkeypatch.setattr(cli_output, "TABLE_ROWS", 5)
    rc, out, err = run(capfd, ["solve", CASE1])
    assert rc == 0
    assert "... 3 more subgrids (--all prints every row; --json or --csv holds them all)" in out
    assert "... 27 more DGs" in out and "SG2.DG2" not in out and "UG3" in out
    rc, out, err = run(capfd, ["solve", CASE1, "--all"])
    assert "more" not in out and "SG8.DG4" in out


@pytest.mark.parametrize("argv, status", [
    (["solve", CASE1], 0), (["weights", CASE1], 0), (["weights", CASE1, "--compare"], 0),
    (["weights", CASE1, "--objective", "min-total"], 1), (["simulate", CASE1], 0),
    (["verify", CASE1], 0),
])  # validate: rewritten on another branch
def test_quiet_prints_nothing(capfd, cached, argv, status):
    assert run(capfd, argv + ["--quiet"]) == (status, "", "")
    rc, out, err = run(capfd, argv + ["-q", "--json"])
    assert rc == status and err == ""
    json.loads(out)


def test_solve_csv(tmp_path, capfd):
    f = tmp_path / "out" / "d.csv"
    assert run(capfd, ["solve", CASE1, "--csv", str(f), "-q"]) == (0, "", "")
    with open(f, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == DISPATCH_CSV_COLUMNS
    sg = [r for r in rows if r["kind"] == "subgrid"]
    dg = [r for r in rows if r["kind"] == "dg"]
    ug = [r for r in rows if r["kind"] == "utility_grid"]
    assert (len(sg), len(dg), len(ug)) == (8, 32, 3)
    np.testing.assert_allclose([float(r["gamma"]) for r in sg],
                               [0.195, 0.195, 0.585, 0.585, 0.78, 0.78, 0.39, 0.39], atol=1e-9)
    np.testing.assert_allclose(float(sg[0]["P_M"]), 356.25, atol=1e-6)
    for s in sg:  # each subgrid balances: Σ P_i + P_M = D
        P = sum(float(r["P"]) for r in dg if r["subgrid"] == s["name"])
        np.testing.assert_allclose(P + float(s["P_M"]), float(s["D"]), atol=1e-6)
    for r in dg:  # MC consensus: every DG's λ equals its subgrid's γ (no limit binds in case 1)
        np.testing.assert_allclose(float(r["marginal_cost"]), float(r["gamma"]), atol=1e-7)
    np.testing.assert_allclose(sum(float(r["P"]) for r in ug), sum(float(r["P_M"]) for r in sg), atol=1e-6)
    assert all(r["P_M"] == "" and r["D"] == "" for r in dg)


def test_weights_csv_matches_the_json_matrices(tmp_path, capfd):
    f = tmp_path / "w.csv"
    rc, out, err = run(capfd, ["weights", CASE1, "--csv", str(f), "--json"])
    assert rc == 0
    d = json.loads(out)
    with open(f, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == WEIGHTS_CSV_COLUMNS
    p = load_problem(CASE1)
    for graph, names, M, ne in (("omega", d["subgrids"], np.array(d["omega"]), len(p.flex_edges)),
                                ("R", d["utility_grids"], np.array(d["R"]), len(p.ug_edges))):
        got = np.zeros_like(M)
        sel = [r for r in rows if r["graph"] == graph]
        assert len(sel) == ne and {r["objective"] for r in sel} == {"min-norm"}
        for r in sel:
            got[names.index(r["receiver"]), names.index(r["sender"])] = float(r["weight"])
        np.testing.assert_allclose(got, M, atol=1e-12)  # every nonzero weight is on an edge
    np.testing.assert_allclose(float(next(r["weight"] for r in rows if r["receiver"] == "SG5"
                                          and r["sender"] == "SG1")), 5.5813, atol=5e-5)
    rc, out, err = run(capfd, ["weights", CASE1, "--compare", "--csv", str(f), "-q"])
    with open(f, newline="") as fh:
        rows = list(csv.DictReader(fh))
    objs = {r["objective"] for r in rows}
    # no [weights] f (lp) and no [weights] sample (robust-delay, fastest-sampled) in case1
    assert objs == {"min-norm", "min-total", "min-max", "prior", "max-min", "fastest",
                    "robust-step"}
    # min-total drops 4 of 𝒜's 12 edges: zero rows are kept, so the drop is visible
    mt = [r for r in rows if r["objective"] == "min-total" and r["graph"] == "omega"]
    assert len(mt) == 12 and sum(float(r["weight"]) == 0 for r in mt) == 4


# ---------------------------------------------------------------- help, progress, warnings
def _subparsers():
    p = parser()
    return p, p._subparsers._group_actions[0].choices


def test_help_lists_defaults_and_exit_statuses(capfd):
    p, subs = _subparsers()
    assert "exit status: 0" in p.format_help()
    for name, sp_ in subs.items():
        if name == "validate":
            continue  # rewritten on another branch
        text = sp_.format_help()
        assert "exit status: 0" in " ".join(text.split()), name
        for a in sp_._actions:
            if a.option_strings and a.dest != "help" and a.help != argparse.SUPPRESS:
                h = sp_._get_formatter()._get_help_string(a)
                assert "default" in h or (a.required and "required" in h), (name, a.dest)
        for label in ("lemwt", "Lemma", "(sle)", "eq. ("):
            assert label not in text, (name, label)
    solve_help = " ".join(subs["solve"].format_help().split())
    assert "(default: CLARABEL)" in solve_help and "(default: 0.0)" in solve_help
    assert "(default: off)" in solve_help
    with pytest.raises(SystemExit) as info:
        main(["bench", "--help"])
    assert info.value.code == 0
    assert "default: print only" in " ".join(capfd.readouterr().out.split())


def test_progress_reporter_delay_interval_and_terminal():
    now = [0.0]
    buf = io.StringIO()
    pr = Progress(buf, delay=2.0, interval=1.0, clock=lambda: now[0])
    pr(0, 3, "simulate: segments")
    assert buf.getvalue() == ""  # a short run prints nothing
    now[0] = 2.5
    pr(1, 3, "simulate: segments")
    now[0] = 3.0
    pr(2, 3, "simulate: segments")  # within the interval: skipped
    now[0] = 3.1
    pr(3, 3, "simulate: segments")  # the last unit: always shown
    assert buf.getvalue() == ("edopt: simulate: segments 1/3 (2 s)\n"
                              "edopt: simulate: segments 3/3 (3 s)\n")
    off = io.StringIO()
    Progress(off, enabled=False, delay=0)(1, 1, "x")
    assert off.getvalue() == ""

    class Tty(io.StringIO):
        def isatty(self):
            return True
    t = Tty()
    pr = Progress(t, delay=0, clock=lambda: 5.0)
    pr.prefix = "[1/2] a.toml: "
    pr(0, 0, "planning")
    pr(1, 2, "simulate: segments")
    pr.close()
    second = "edopt: [1/2] a.toml: simulate: segments 1/2 (0 s)"
    assert t.getvalue() == ("\redopt: [1/2] a.toml: planning (0 s)\r" + second
                            + "\r" + " " * len(second) + "\r")


def test_simulate_reports_progress_per_segment():
    p = load_problem(PAPER / "case3.toml")
    calls = []
    pl = plan(p, ground_truth=False)
    from edopt.run.continuous import simulate as real_simulate
    real_simulate(p, pl, dt=100.0, method="RK45", progress=lambda *a: calls.append(a))
    assert calls == [(k, 3, "simulate: segments") for k in range(4)]


def test_cli_progress_on_stderr_off_with_quiet_and_json(capfd, cached, monkeypatch):
    monkeypatch.setattr(Progress, "DELAY", 0.0)
    monkeypatch.setattr(Progress, "INTERVAL", 0.0)
    rc, out, err = run(capfd, ["simulate", CASE1])
    assert rc == 0 and err == f"edopt: {CASE1}: planning the weights (0 s)\n"
    for flag in ("-q", "--json"):
        rc, out, err = run(capfd, ["simulate", CASE1, flag])
        assert rc == 0 and err == ""


def test_library_warnings_are_one_edopt_line(capfd, monkeypatch):
    import edopt.optimum.solve as cen
    real = cen.solve_centralized

    def noisy(*a, **k):
        warnings.warn("Solution may be inaccurate. Try another solver.", UserWarning)
        return real(*a, **k)
    monkeypatch.setattr(cen, "solve_centralized", noisy)
    rc, out, err = run(capfd, ["solve", CASE1, "--json"])
    assert rc == 0 and err == "edopt: warning: Solution may be inaccurate. Try another solver.\n"
    json.loads(out)
    assert run(capfd, ["solve", CASE1, "--json", "-q"])[2] == ""


def test_bench_also_joins_earlier_runs_to_the_goals_table(tmp_path, monkeypatch, capfd):
    """--also RUN.md: the earlier reports' rows are read before any timing (a bad file is
    exit 2 at once) and the Goals table takes the median of every run's own figure."""
    import edopt.studies.bench as B
    from edopt.studies.benchcore import Row
    from edopt.studies.bench import write_markdown

    cent = "centralized ED"

    def rows(ratio):
        return [Row(cent, 100_000, "bare numpy closed form (eq. MCc, no residuals)", 0.002, 5, note="baseline"),
                Row(cent, 100_000, "edopt analytic (eq. MCc)", 0.002 * ratio, 5)]
    for k, r in enumerate((1.5, 4.0)):
        write_markdown(rows(r), tmp_path / f"run{k}.md", quick=True, repeat=5)
    calls = []
    monkeypatch.setattr(B, "run_bench", lambda **kw: calls.append(1) or rows(1.8))
    out = tmp_path / "b.md"
    rc, _, err = run(capfd, ["bench", "--out", str(out), "--also", str(tmp_path / "nope.md"), "-q"])
    assert rc == 2 and "--also" in err and "nope.md" in err and not calls
    rc, _, err = run(capfd, ["bench", "--also", str(tmp_path / "run0.md"), "-q"])
    assert rc == 2 and "needs --out" in err
    rc, _, err = run(capfd, ["bench", "--out", str(out), "--also", str(tmp_path / "run0.md"),
                             str(tmp_path / "run1.md"), "-q"])
    assert rc == 0 and calls == [1]
    text = out.read_text()
    assert "| 1.8× | 1.5× / 4× / 1.8× | met |" in text and "2 earlier run(s)" in text
