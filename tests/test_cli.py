"""The CLI through main(argv), and once through a subprocess."""
import json
import subprocess
import sys

import numpy as np
import pytest

from edopt.cli import main

from conftest import PAPER, ROOT

CASE1 = str(PAPER / "case1.toml")


def test_solve_json(capsys):
    assert main(["solve", CASE1, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "optimal" and out["solver"] == "CLARABEL"
    np.testing.assert_allclose([s["gamma"] for s in out["subgrids"]],
                               [0.195, 0.195, 0.585, 0.585, 0.78, 0.78, 0.39, 0.39], atol=1e-9)
    assert [s["name"] for s in out["subgrids"]] == [f"SG{j}" for j in range(1, 9)]
    assert len(out["dgs"]) == 32 and out["dgs"][5]["subgrid"] == "SG2"
    assert {"stationarity", "balance", "complementarity"} <= set(out["kkt"])
    assert [u["name"] for u in out["utility_grids"]] == ["UG1", "UG2", "UG3"]
    np.testing.assert_allclose(sum(u["P"] for u in out["utility_grids"]),
                               sum(s["P_M"] for s in out["subgrids"]), atol=1e-6)


def test_solve_at_time_and_solvers(capsys):
    assert main(["solve", str(PAPER / "case2.toml"), "--at", "500", "--solver", "osqp", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["solver"] == "OSQP"
    np.testing.assert_allclose(out["subgrids"][0]["gamma"], 0.262, atol=1e-8)
    assert main(["solve", CASE1, "--solver", "analytic"]) == 0
    text = capsys.readouterr().out
    assert "status optimal (analytic)" in text and "SG1.DG1" in text


def test_validate(capsys):
    assert main(["validate", str(PAPER / "case3.toml")]) == 0
    assert "valid problem 'paper-case3'" in capsys.readouterr().out


@pytest.mark.parametrize("argv, needle", [
    (["solve", "missing.toml"], "missing.toml: file not found"),
    (["solve", CASE1, "--solver", "nope"], "unknown or not installed solver 'nope'"),
    (["solve", CASE1, "--at", "5000"], "outside [0, horizon = 1200.0]"),
])
def test_bad_input_exits_2(capsys, argv, needle):
    assert main(argv) == 2
    assert needle in capsys.readouterr().err


def test_usage_error_exits_2(capsys):
    with pytest.raises(SystemExit) as info:
        main(["solve"])
    assert info.value.code == 2


def test_subprocess_version_and_help():
    r = subprocess.run([sys.executable, "-m", "edopt", "--version"], capture_output=True,
                       text=True, cwd=ROOT)
    assert r.returncode == 0 and r.stdout.startswith("edopt ")
    r = subprocess.run([sys.executable, "-m", "edopt", "solve", "--help"], capture_output=True,
                       text=True, cwd=ROOT)
    assert r.returncode == 0 and "--solver" in r.stdout


HEAVY = ("cvxpy", "matplotlib", "scipy.sparse.linalg", "dask", "mango")
LIGHT_HELP = ["--help", "validate --help", "margins --help", "sweep --help", "bench --help",
              "selftest --help"]


@pytest.mark.parametrize("argv", LIGHT_HELP)
def test_help_imports_no_numerical_stack(argv):
    """The parser (and a help page naming no installed solver) imports none of the numerical
    packages: the commands import the API when they run."""
    code = ("import sys\n"
            "from edopt.cli import main\n"
            "from edopt.cli.table import parser\n"
            "parser()\n"
            "try:\n"
            f"    main({argv.split()!r})\n"
            "except SystemExit as e:\n"
            "    assert e.code == 0, e.code\n"
            f"heavy = [m for m in {HEAVY!r} if m in sys.modules]\n"
            "assert not heavy, heavy\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert "usage: edopt" in r.stdout


@pytest.mark.parametrize("command", ["simulate", "agents"])
def test_help_of_a_run_command_imports_no_solver(command):
    """Help naming objectives and propagation methods reads them without cvxpy, matplotlib,
    dask or mango (the names come from the model and the run stage)."""
    code = ("import sys\n"
            "from edopt.cli import main\n"
            "try:\n"
            f"    main([{command!r}, '--help'])\n"
            "except SystemExit:\n"
            "    pass\n"
            "assert not {'cvxpy', 'matplotlib', 'dask', 'mango'} & set(sys.modules)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr


def test_weights_json(capsys):
    assert main(["weights", CASE1, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["objective"] == "min-norm"
    assert np.array(out["omega"]).shape == (8, 8) and np.array(out["R"]).shape == (3, 3)
    np.testing.assert_allclose(out["omega"][4][0], 5.5813, atol=5e-5)
    np.testing.assert_allclose(out["spectral_radius"], 1.39533699, atol=1e-8)
    c = out["certificate"]
    assert {"min_weight", "residual", "irreducible", "hurwitz", "rate"} <= set(c)
    assert c["irreducible"] and c["hurwitz"] and c["residual"] < 1e-12


def test_weights_compare_table(capsys):
    assert main(["weights", CASE1, "--compare"]) == 0
    out = capsys.readouterr().out
    for obj in ("min-norm", "min-total", "min-max", "prior", "max-min"):
        assert obj in out
    line = next(ln for ln in out.splitlines() if ln.startswith("min-total"))
    assert "8/12" in line and "FAILS" in line  # the LP drops 4 edges: not irreducible


def test_weights_failing_certificate_exits_1_and_bad_objective_exits_2(capsys):
    assert main(["weights", CASE1, "--objective", "min-total", "--json"]) == 1
    capsys.readouterr()
    assert main(["weights", CASE1, "--objective", "nope"]) == 2
    assert "unknown objective 'nope'" in capsys.readouterr().err
    assert main(["weights", CASE1, "--hi", "2"]) == 2
    assert "row 'SG5' infeasible" in capsys.readouterr().err


def test_simulate_json_states_at_requested_times(capsys):
    assert main(["simulate", str(PAPER / "case3.toml"), "--at", "400", "1200", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [s["t"] for s in out["states"]] == [400.0, 1200.0]
    s0 = out["states"][0]
    assert len(s0["lambda"]) == len(s0["P"]) == len(s0["chi"]) == 32
    assert len(s0["P_M"]) == 8 and len(s0["P_UG"]) == 3
    # t = 400 is an event time: the state just before the load step (Case 1's optimum)
    np.testing.assert_allclose(s0["P_M"][0], 356.25, atol=1e-6)
    np.testing.assert_allclose(out["states"][1]["P_M"][0], 1.2 * 0 + 0.9 * 400 - 43.75, atol=1e-6)
    assert [seg["weights"] for seg in out["segments"]] == ["initial", "fixed", "fixed"]


def test_simulate_out_writes_documented_files(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", CASE1, "--out", str(out), "--dt", "10"]) == 0
    data = np.load(out / "trajectory.npz")
    assert data["lambda"].shape == (32, 121) and data["P_UG"].shape == (3, 121)
    header = (out / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "t" and header[1] == "lambda[SG1.DG1]" and header[-1] == "P_UG[UG3]"
    final = json.loads((out / "final.json").read_text())
    np.testing.assert_allclose(final["subgrids"][0]["P_M"], 356.25, atol=1e-6)
    assert not list(out.glob(".*"))  # no temporary files left behind

