"""edopt bench: the structure of its output (never a time)."""

from edopt.studies.bench import Row, run_bench, write_markdown
from edopt.cli import main

TINY = {"pinv": [8], "design": [300], "objectives": [30], "centralized": [32], "simulate": [3],
        "paper": False}


def test_bench_rows_and_markdown(tmp_path):
    rows = run_bench(sizes=TINY, repeat=1, log=None)
    assert all(isinstance(r, Row) for r in rows)
    groups = {r.group.split(":")[0].split(" (")[0] for r in rows}
    assert {"weights", "centralized ED", "simulation over the horizon"} <= groups
    assert any(r.group.startswith("objective") for r in rows)
    methods = {r.method for r in rows}
    assert {"paper pinv (eq. Wm, dense)", "cvxpy + CLARABEL", "cvxpy + OSQP", "cvxpy + HIGHS",
            "edopt analytic (eq. MCc)"} <= methods
    assert any(m.startswith("solve_ivp RK45") for m in methods)
    assert all(r.ratio is None or r.ratio > 0 for r in rows)
    for r in rows:  # accuracy is reported beside every time
        assert r.accuracy
    # the sparse design equals the paper's pinv route
    acc = next(r.accuracy for r in rows if r.method == "edopt closed form (sparse)")
    assert float(acc.split()[-1]) < 1e-12
    out = tmp_path / "b.md"
    write_markdown(rows, out, quick=True, repeat=1)
    text = out.read_text()
    assert text.startswith("# edopt benchmarks") and "Machine: cpu" in text and "cores" in text
    assert text.count("\n| ") >= len(rows) and (tmp_path / "b.png").stat().st_size > 10_000


def test_bench_cli_rejects_bad_repeat(capsys):
    assert main(["bench", "--repeat", "0"]) == 2
    assert "--repeat: must be >= 1" in capsys.readouterr().err
