"""The one place where the stages are chained: problem → plan → run → verify.

Every stage takes the previous stage's result and never builds it (``simulate(problem,
plan)``, ``verify(plan, trajectory)``); callers that start from a problem (the CLI, the
sweeps, the self-test, the studies) come here instead of chaining the stages by hand.
"""
from __future__ import annotations

from .design import plan as planning  # the module: looked up at call time
from .run.models import MODELS, run_plan
from .verify.verification import verify

__all__ = ["MODELS", "run", "run_plan", "verify_plan", "verify_problem", "verify_run"]


def run(problem, *, objective: str | None = None, solver: str | None = None,
        ground_truth: bool = False, model: str = "continuous", options: dict | None = None):
    """Plan ``problem`` and run the plan with ``model``: the Trajectory (``.plan`` is the plan).

    ``ground_truth=False`` (the default) skips the cvxpy optimum, which only verification
    needs.  ``options`` are the model's keyword options (:func:`edopt.run.models.run_plan`).
    """
    pl = planning.plan(problem, objective=objective, solver=solver, ground_truth=ground_truth)
    return run_plan(problem, pl, model=model, options=options)


def verify_run(plan, trajectory, *, tolerances: dict | None = None, ignore=()):
    """:func:`edopt.verify.verify` of a run, adding the ground truth to a plan built
    without it (the same weights: the trajectory still matches the plan)."""
    pl = plan if plan.has_ground_truth else planning.with_ground_truth(plan)
    return verify(pl, trajectory, tolerances=tolerances, ignore=ignore)


def verify_plan(plan, *, model: str = "continuous", options: dict | None = None,
                tolerances: dict | None = None, ignore=()):
    """run → verify of a plan that has its ground truth: the Verification of ``plan`` run
    with ``model`` (``.trajectory`` is the run)."""
    tr = run_plan(plan.problem, plan, model=model, options=options)
    return verify(plan, tr, tolerances=tolerances, ignore=ignore)


def verify_problem(problem, *, objective: str | None = None, solver: str | None = None,
                   model: str = "continuous", options: dict | None = None,
                   tolerances: dict | None = None, ignore=(), progress=None):
    """plan (with ground truth) → run → verify, each stage once: the Verification
    (``.plan`` and ``.trajectory`` carry the earlier results).

    ``progress(done, total, what)`` is told when each stage starts.
    """
    say = progress or (lambda done, total, what: None)
    say(0, 0, "planning (weights, optimum per segment)")
    pl = planning.plan(problem, objective=objective, solver=solver)
    if model == "continuous" and progress is not None:
        options = {"progress": progress, **(options or {})}
    elif model != "continuous":
        say(0, 0, "sampled agents" if model == "sampled" else f"{model} run")
    tr = run_plan(problem, pl, model=model, options=options)
    say(0, 0, "verifying")
    return verify(pl, tr, tolerances=tolerances, ignore=ignore)
