"""The day of operation (issue 27): the shipped day files, the rules at new targets, the
piecewise exact route, the per-interval centralized costs and the cost integral."""
from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import quad, solve_ivp

from edopt.design.plan import plan
from edopt.model.read import load_problem
from edopt.run.continuous import simulate
from edopt.run.loop import closed_loop
from edopt.run.piecewise import simulate_piecewise
from edopt.studies.day import cost_rate, day_study, interval_columns

from conftest import assert_generator_output_matches

ROOT = Path(__file__).resolve().parents[1]
PROFILES = ROOT / "problems" / "profiles"


def _short(p, k: int):
    """The first k intervals of a day problem (horizon k·900 s)."""
    return dataclasses.replace(p, horizon=900.0 * k, events=p.events[:k - 1])


def _with_rule(p, rule):
    return dataclasses.replace(p, events=tuple(dataclasses.replace(e, weights=rule) for e in p.events))


@pytest.fixture(scope="module")
def paper_day():
    return load_problem(PROFILES / "paper-day.toml")


def test_generator_output_matches_shipped_files(tmp_path, monkeypatch):
    pytest.importorskip("simbench")
    assert_generator_output_matches(PROFILES / "generate.py", tmp_path, monkeypatch)


@pytest.mark.parametrize("name,m", [("paper-day.toml", 8), ("synth100-day.toml", 100)])
def test_shipped_day_structure(name, m):
    p = load_problem(PROFILES / name)
    assert p.m == m and p.horizon == 86400.0 and len(p.segments) == 96
    np.testing.assert_allclose([s.t_start for s in p.segments], 900.0 * np.arange(96), atol=0)
    # the tariff: three tiers, a price change exactly at 07, 17, 20 and 22 h
    changes = [e.time / 3600 for e in p.events if e.prices is not None]
    assert changes == [7.0, 17.0, 20.0, 22.0]
    assert all(np.all(p.ug_target(s.t_start) > 0) for s in p.segments)


def test_paper_day_keeps_case1_structure(paper_day):
    base = load_problem(ROOT / "problems" / "paper" / "case1.toml")
    np.testing.assert_array_equal(paper_day.W, base.W)
    np.testing.assert_array_equal(paper_day.alpha, base.alpha)
    np.testing.assert_array_equal(paper_day.flex_edges, base.flex_edges)
    # the day's mean bus load (before renewables) is 1.25 x the base file's: renewables only lower it
    mean = np.mean([s.loads for s in paper_day.segments], axis=0)
    assert np.all(mean <= 1.25 * base.load + 1e-3)


def test_centralized_costs_equal_mc_closed_form(paper_day):
    """Every interval's centralized cost C* against the equal-MC closed form written out here
    from the raw data: γ_j = Σ_k W_jk ρ_k, P_i = (γ_j − β_i)/(2α_i), UG energy Wᵀ(D_j − ΣP)."""
    p = paper_day
    st = day_study(_short(p, 3), rules=("redesign",), dt=10.0)
    for k, seg in enumerate(p.segments[:3]):
        gam = np.array([sum(seg.W[j, u] * seg.prices[u] for u in range(p.mu)) for j in range(p.m)])
        cost = 0.0
        pm = np.zeros(p.m)
        for i in range(p.n):
            j = p.dg_subgrid[i]
            P = (gam[j] - p.beta[i]) / (2 * p.alpha[i])
            cost += p.alpha[i] * P * P + p.beta[i] * P
            pm[j] += seg.loads[i] - P
        cost += float(seg.prices @ (seg.W.T @ pm))
        np.testing.assert_allclose(st.central_rate[k], cost, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(st.runs[0].central_cost[k], cost * 0.25, rtol=1e-12, atol=1e-9)


@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")
def test_cost_integral_against_quadrature_of_an_ivp_trajectory(paper_day):
    """∫ (C − C*) dt of interval 1 (a load step), exact by the piecewise route's Gramians,
    against scipy quad on solve_ivp's dense output of the same segment's loop (an
    independent route)."""
    p = _with_rule(_short(paper_day, 2), "redesign")
    st = day_study(p, rules=("redesign",), dt=5.0)  # the report's step
    pl = plan(p, ground_truth=False)
    tr = simulate(p, pl, dt=1.0, method="dense")
    sp_ = pl.segments[1]
    seg = sp_.segment
    M, g = closed_loop(p, seg, sp_.omega, sp_.R)
    cols = interval_columns(tr.time, seg.t_start, seg.t_end)
    x0 = np.concatenate([tr.lam[:, cols][:, 0], tr.chi[:, cols][:, 0], tr.P_M[:, cols][:, 0],
                         tr.P_UG[:, cols][:, 0]])
    sol = solve_ivp(lambda t, x: M @ x + g, (0.0, 900.0), x0, method="DOP853", rtol=1e-11,
                    atol=1e-9, dense_output=True)
    n, m = p.n, p.m

    def gap(t):
        x = sol.sol(t)
        return float(cost_rate(p, x[:n, None], x[2 * n + m:, None], seg.prices)[0]) - st.central_rate[1]
    pts = [0.05, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 300]
    ref = sum(quad(gap, a, b, limit=500, epsabs=1e-10)[0] for a, b in zip([0] + pts, pts + [900.0])) / 3600
    np.testing.assert_allclose(st.runs[0].cost_gap[1], ref, rtol=1e-6, atol=1e-8)


def _assert_piecewise_equals_dense(p, dt):
    """The piecewise route's trajectory is the dense exact route's, column for column."""
    pl = plan(p, ground_truth=False)
    a = simulate_piecewise(p, pl, dt=dt)
    b = simulate(p, pl, dt=dt, method="dense")
    np.testing.assert_array_equal(a.time, b.time)
    for f in ("lam", "chi", "P_M", "P_UG"):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=0, atol=1e-7)


def test_piecewise_route_equals_dense(paper_day):
    _assert_piecewise_equals_dense(_with_rule(_short(paper_day, 4), "redesign"), 5.0)


@pytest.mark.parametrize("name", ["case1-sg8-naive", "case1-sg9-naive"])
def test_piecewise_route_runs_the_naive_hand_over(name):
    """A join with the ``naive`` hand-over (χ_j = 0 and P_M,j = 0 locally at the join) is
    the plan's state change: the piecewise route applies it as the dense route does (it
    once dropped it: P_M off by 400 kW after SG9's join, 247 kW after SG8's rejoin)."""
    _assert_piecewise_equals_dense(load_problem(ROOT / "problems" / "plug" / f"{name}.toml"), 20.0)


def test_local_and_warm_reach_the_new_targets(paper_day):
    """After a tariff change ``fixed`` misses the new MC targets; ``redesign``, ``local`` and
    ``warm`` all satisfy eq. (sle) on them (``local`` gives the min-norm redesign's rows)."""
    from edopt.model.problem import Event
    k = next(i for i, e in enumerate(paper_day.events) if e.prices is not None)  # 07:00
    before, after = paper_day.segments[k], paper_day.segments[k + 1]
    p = dataclasses.replace(paper_day, load=before.loads, prices=before.prices, horizon=1800.0,
                            events=(Event(900.0, prices=after.prices, loads=after.loads),))
    plans = {r: plan(_with_rule(p, r), ground_truth=False) for r in ("fixed", "redesign", "local", "warm")}
    last = {r: pl.segments[-1] for r, pl in plans.items()}
    assert not last["fixed"].cert_omega.ok
    for r in ("redesign", "local", "warm"):
        assert last[r].cert_omega.ok and last[r].cert_R.ok, r
    np.testing.assert_allclose(last["local"].omega.weights.toarray(),
                               last["redesign"].omega.weights.toarray(), rtol=1e-9, atol=1e-12)


def test_day_cli_prints_rules(tmp_path, paper_day, capsys):
    from edopt.cli import main
    f = tmp_path / "d.toml"
    from edopt.model.write import write_problem
    write_problem(_short(paper_day, 3), f)
    assert main(["day", str(f), "--rules", "fixed,warm", "--report", str(tmp_path / "r")]) == 0
    out = capsys.readouterr().out
    assert "fixed" in out and "warm" in out and "cost of distribution" in out
    assert (tmp_path / "r" / "report.md").exists() and (tmp_path / "r" / "intervals.csv").exists()
    assert main(["day", str(f), "--rules", "nope"]) == 2
    assert "--rules: choose among fixed, redesign, local, warm" in capsys.readouterr().err


def test_generator_module_loads_without_simbench():
    spec = importlib.util.spec_from_file_location("gen_profiles_doc", PROFILES / "generate.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    assert gen.INTERVALS == 96 and set(gen.TIERS) == set(gen.TARIFF)


def test_bench_day_rows_per_rule(tmp_path, monkeypatch, paper_day):
    """``bench_day`` times each rule's simulation beyond set-up beside RK45 on the same rule's
    piecewise system; the two agree at the interval ends and the row says the goal."""
    import re

    from edopt.model.write import write_problem
    from edopt.studies import bench_more

    (tmp_path / "profiles").mkdir()
    write_problem(_short(paper_day, 3), tmp_path / "profiles" / "paper-day.toml")
    monkeypatch.setattr(bench_more, "PROBLEMS_DIR", tmp_path)
    rows = []
    bench_more.bench_day({"day": ("paper-day",), "day_rules": ("fixed", "redesign")}, 1, rows,
                         lambda r: None)
    assert [re.search(r"rule (\w+)", r.method).group(1) for r in rows] == \
        ["fixed", "fixed", "redesign", "redesign"]
    for base, ours in (rows[:2], rows[2:]):
        assert base.note == "baseline" and "RK45" in base.method
        assert ours.group == base.group == "a day of 96 intervals" and ours.method.startswith("edopt")
        assert ours.ratio == pytest.approx(base.seconds / ours.seconds)
        assert "goal (issue 27) < 1 s" in ours.note and "set-up (plan)" in ours.accuracy
        err = float(re.search(r"vs piecewise ([0-9.e+-]+) kW", base.accuracy).group(1))
        assert err < 1e-3


def test_spectrum_by_components_equals_dense_eigvals(paper_day):
    """The loop's spectrum from its strongly connected components' diagonal blocks equals
    numpy's eigenvalues of the whole matrix (matched by a sort on the rounded values)."""
    from edopt.run.piecewise import spectrum
    sp_ = plan(paper_day, ground_truth=False).segments[0]
    M, _ = closed_loop(paper_day, sp_.segment, sp_.omega, sp_.R)
    a, b = spectrum(M), np.linalg.eigvals(M.toarray())
    assert len(a) == len(b) == M.shape[0]
    key = lambda z: (round(z.real, 6), round(z.imag, 6))  # noqa: E731
    np.testing.assert_allclose(sorted(a, key=key), sorted(b, key=key), atol=1e-8)
