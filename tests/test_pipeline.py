"""edopt.pipeline chains the strict stages once; edopt.run.models is the one model registry."""
from pathlib import Path

import numpy as np
import pytest

from edopt import OptionError, load_problem, plan, simulate
from edopt.pipeline import MODELS, run, run_plan, verify_plan, verify_problem, verify_run
from edopt.verify import verify

CASE1 = Path(__file__).resolve().parents[1] / "problems" / "paper" / "case1.toml"


@pytest.fixture(scope="module")
def p():
    return load_problem(CASE1)


def test_models_registry_names_every_execution_model():
    assert set(MODELS) == {"continuous", "sampled", "agents"}


def test_unknown_model_and_option_are_named(p):
    pl = plan(p, ground_truth=False)
    with pytest.raises(OptionError, match="model: choose one of continuous, sampled, agents, found 'rk'"):
        run_plan(p, pl, model="rk")
    with pytest.raises(OptionError, match="model 'continuous' takes no option 'sample'"):
        run_plan(p, pl, options={"sample": 0.1})


def test_pipeline_equals_the_stages_chained_by_hand(p):
    pl = plan(p)
    by_hand = verify(pl, simulate(p, pl, dt=20.0))
    chained = verify_problem(p, options={"dt": 20.0})
    assert chained.passed == by_hand.passed
    for a, b in zip(chained.segments, by_hand.segments, strict=True):
        np.testing.assert_allclose([c.value for c in a.checks], [c.value for c in b.checks],
                                   rtol=1e-9, atol=1e-15)
    # the chained result carries each stage's result, built once
    assert chained.trajectory.plan is chained.plan


def test_run_without_ground_truth_then_verify_run_adds_it(p):
    tr = run(p, model="sampled", options={"sample": 0.1, "dt": 20.0})
    assert not tr.plan.has_ground_truth and tr.execution["sample"] == 0.1
    v = verify_run(tr.plan, tr)
    assert v.plan.has_ground_truth and v.passed


def test_verify_plan_runs_the_given_plan_with_the_model(p):
    pl = plan(p)
    v = verify_plan(pl, model="sampled", options={"sample": 0.1, "dt": 20.0})
    assert v.plan is pl and v.trajectory.plan is pl and v.trajectory.execution["sample"] == 0.1
    by_hand = verify(pl, run_plan(p, pl, model="sampled", options={"sample": 0.1, "dt": 20.0}))
    assert [c.value for c in v.segments[0].checks] == [c.value for c in by_hand.segments[0].checks]
