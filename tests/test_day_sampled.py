"""A day under the sampled model (``edopt day --sample H``): the exact held-sample cost
integral, first-order convergence to the exact continuous day, divergence, the CLI."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from edopt.design.plan import plan
from edopt.model.read import load_problem
from edopt.run.sampled import simulate_sampled
from edopt.studies.day import cost_rate, day_study

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def short_day():
    """The paper day cut to two intervals of 300 s (one load/tariff event at 300 s)."""
    p = load_problem(ROOT / "problems" / "profiles" / "paper-day.toml")
    ev = dataclasses.replace(p.events[0], time=300.0)
    return dataclasses.replace(p, horizon=600.0, events=(ev,))


def test_cost_integral_is_the_sum_over_held_samples(short_day):
    """Recorded at every step (dt = h), Σ_k h·C(x[k]) of each segment from the trajectory's
    own columns (edopt.studies.day.cost_rate) equals the run's cost integral."""
    q = dataclasses.replace(short_day, horizon=60.0,
                            events=(dataclasses.replace(short_day.events[0], time=30.0),))
    h = 0.1
    pl = plan(q, ground_truth=False)
    tr = simulate_sampled(q, pl, sample=h, dt=h, cost=True, delay=1)
    got = tr.execution["cost_integral_usd"]
    assert tr.execution["cost_span_s"] == [(0.0, 30.0), (30.0, 60.0)]
    for k, (a, b) in enumerate(tr.execution["cost_span_s"]):
        seg = q.segments[k]
        steps = np.round(np.arange(a, b - h / 2, h) / h).astype(int)
        # the column of step s holds x[s]; at the event instant the later column is x after it
        cols = [int(np.searchsorted(np.round(tr.time / h), s, side="right")) - 1 for s in steps]
        rate = cost_rate(q, tr.lam[:, cols], tr.P_UG[:, cols], seg.prices)
        assert got[k] == pytest.approx(float(np.sum(rate)) * h / 3600.0, rel=1e-12)


def test_sampled_day_converges_to_the_continuous_day_at_first_order(short_day):
    """Forward Euler with held samples: the cost of distribution's error against the exact
    continuous day halves when h halves (the first interval's transient from the initial
    state is what differs)."""
    exact = day_study(short_day, rules=("redesign",)).runs[0].cost_gap
    errs = []
    for h in (0.2, 0.1):
        st = day_study(short_day, rules=("redesign",), model="sampled",
                       options={"sample": h, "seed": 1})
        assert st.model == "sampled" and st.to_dict()["model"]["sample"] == h
        errs.append(abs(st.runs[0].cost_gap[0] - exact[0]))
        assert st.runs[0].diverged_at is None and st.runs[0].settled.all()
    assert errs[1] / errs[0] == pytest.approx(0.5, abs=0.05)


def test_a_diverging_day_says_so(short_day, tmp_path):
    """h above the loop's largest stable step: the run stops, its intervals are NaN (not 0),
    the report and the JSON say when."""
    from edopt.report.day import render_day_report
    st = day_study(short_day, rules=("fixed",), model="sampled", options={"sample": 0.6, "seed": 0})
    r = st.runs[0]
    assert r.diverged_at is not None and 0 < r.diverged_at < 300.0
    assert np.isnan(r.cost_gap).all() and not r.settled.any()
    assert st.to_dict()["rules"][0]["diverged_at_s"] == r.diverged_at
    assert np.isnan(r.gap_series[-1]) and r.gap_series.shape == st.time.shape
    render_day_report(st, tmp_path)
    assert "fixed: the sampled run diverged at t =" in (tmp_path / "report.md").read_text()


def test_day_cli_sampled(tmp_path, short_day, capsys):
    from edopt.cli import main
    from edopt.model.write import write_problem
    f = tmp_path / "d.toml"
    write_problem(short_day, f)
    assert main(["day", str(f), "--rules", "fixed", "--sample", "0.6", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["model"]["name"] == "sampled" and doc["model"]["sample"] == 0.6
    assert isinstance(doc["model"]["seed"], int)  # drawn once, reported, the same for every rule
    assert main(["day", str(f), "--rules", "fixed", "--sample", "0.6"]) == 0
    assert "DIVERGED at t =" in capsys.readouterr().out
    assert main(["day", str(f), "--delay", "1"]) == 2
    assert "need --sample H" in capsys.readouterr().err
