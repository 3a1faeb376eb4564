"""edopt bench: the structure of its output (never a time)."""

import pytest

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


def test_goals_are_judged_on_the_rows_of_one_run():
    """Each goal's figure is formed from the rows it names (a time, a ratio of two
    routes, a time in mat-vecs' worth), compared with its limit; a missing row is
    'not run', never met."""
    from edopt.studies.benchgoals import GOALS, goals_markdown, judge

    rho = "weights: ρ(𝒜) (power iteration, CW bracket)"
    cent = "centralized ED"
    rows = [Row(rho, 1_000_000, "one sparse mat-vec", 0.01, 10),
            Row(rho, 1_000_000, "edopt", 0.55, 3),  # 55 mat-vecs' worth: met (≤ 60)
            Row(rho, 100_000, "one sparse mat-vec", 0.001, 10),
            Row(rho, 100_000, "edopt", 0.07, 3),  # 70: not met
            Row(cent, 100_000, "plain cvxpy + CLARABEL (default settings)", 2.0, 5),
            Row(cent, 100_000, "edopt solve_centralized() default route", 0.05, 5),  # 40×: met
            Row(cent, 100_000, "bare numpy closed form (eq. MCc, no residuals)", 0.002, 5),
            Row(cent, 100_000, "edopt analytic (eq. MCc)", 0.02, 5),  # 10×: not met (≤ 2×)
            Row("fastest (selective greedy)", 100_000, "edopt fastest + certificate", float("nan"), 0)]
    v = {x.goal.what: x for x in judge(rows)}
    assert len(v) == len(GOALS)
    by = {g.what: g for g in GOALS}
    got = {w: (x.state, x.value) for w, x in v.items() if x.state != "not run"}
    assert got[next(w for w in by if "10^6 in" in w)] == ("met", pytest.approx(55.0))
    assert got[next(w for w in by if "10^5 in" in w)] == ("not met", pytest.approx(70.0))
    assert got[next(w for w in by if "default route" in w)] == ("met", pytest.approx(40.0))
    assert got[next(w for w in by if "analytic" in w)] == ("not met", pytest.approx(10.0))
    assert len(got) == 4  # every other goal lacks a row (a NaN time is not a measurement)
    text = "\n".join(goals_markdown(rows))
    assert text.count("| not run |") == len(GOALS) - 4 and "| 55 mat-vecs | met |" in text


def test_a_per_rule_goal_is_judged_on_its_slowest_rule():
    from edopt.studies.benchgoals import judge

    day = "a day of 96 intervals"
    rows = [Row(day, 75, f"edopt piecewise exact, rule {r} (dt 5 s, cost)", t, 5, "paper-day; x")
            for r, t in (("fixed", 0.4), ("redesign", 1.2), ("local", 0.3))]
    v = next(x for x in judge(rows) if "paper's day" in x.goal.what)
    assert (v.state, v.value) == ("not met", 1.2)
    v = next(x for x in judge(rows[:1] + rows[2:]) if "paper's day" in x.goal.what)
    assert (v.state, v.value) == ("met", 0.4)


def test_goals_on_several_runs_take_the_median_of_each_runs_own_figure(tmp_path):
    """judge_runs: each run forms its own figure (here the analytic ratio 3, 1.5, 2.5 and
    the default route's 40×, absent, 10×); the verdict is on the median of those figures;
    the report lists every run's.  rows_from_markdown reads back what write_markdown wrote."""
    from edopt.studies.bench import write_markdown
    from edopt.studies.benchgoals import goals_markdown, judge_runs, rows_from_markdown

    cent = "centralized ED"

    def run(analytic, default):
        rows = [Row(cent, 100_000, "bare numpy closed form (eq. MCc, no residuals)", 0.002, 5,
                    "max|P − P*| 0.0e+00 kW", note="baseline"),
                Row(cent, 100_000, "edopt analytic (eq. MCc)", 0.002 * analytic, 5, "x |Δ| y")]
        if default is not None:
            rows += [Row(cent, 100_000, "plain cvxpy + CLARABEL (default settings)", 1.0, 5),
                     Row(cent, 100_000, "edopt solve_centralized() default route", 1.0 / default, 5,
                         ratio=default)]
        return rows
    runs = [run(3.0, 40.0), run(1.5, None), run(2.5, 10.0)]
    got = {v.goal.what: (v.state, v.value, vals) for v, vals in judge_runs(runs)}
    state, med, vals = next(x for w, x in got.items() if "analytic" in w)
    assert state == "not met" and med == pytest.approx(2.5) and vals == pytest.approx([3.0, 1.5, 2.5])
    state, med, vals = next(x for w, x in got.items() if "default route" in w)
    assert state == "met" and med == pytest.approx(25.0) and vals[1] is None  # mean of the two
    text = "\n".join(goals_markdown(runs[-1], runs[:-1]))
    assert "| 2.5× | 3× / 1.5× / 2.5× | not met |" in text and "median of 3 full runs" in text
    out = tmp_path / "b.md"
    write_markdown(runs[0], out, quick=True, repeat=5)
    back = rows_from_markdown(out.read_text())
    assert [(r.group, r.size, r.method, r.runs, r.note) for r in back] == \
        [(r.group, r.size, r.method, r.runs, r.note) for r in runs[0]]
    assert [r.seconds for r in back] == pytest.approx([r.seconds for r in runs[0]], rel=1e-3)
    assert back[1].accuracy == "x |Δ| y" and back[3].ratio == pytest.approx(40.0)
