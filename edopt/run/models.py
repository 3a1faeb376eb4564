"""The execution-model registry: the one place that maps a model's name to the function
that runs a plan and returns a :class:`~edopt.run.trajectory.Trajectory`.

A new execution model is one entry here (plus its module and tests); the pipeline, the CLI
and the sweeps look models up by name.  Every model takes ``(problem, plan, **options)``
with keyword-only options and never builds the plan.
"""
from __future__ import annotations

import importlib
import inspect
from typing import NamedTuple

from ..errors import OptionError, SimulationError

__all__ = ["Model", "MODELS", "run_plan"]


class Model(NamedTuple):
    """An execution model: where its function lives and what it is."""

    module: str  # relative to edopt.run
    function: str
    summary: str


MODELS = {
    "continuous": Model("continuous", "simulate",
                        "the closed loop in continuous time, propagated exactly (eqs. (lam1), (ci), (pm1), (agg))"),
    "sampled": Model("sampled", "simulate_sampled",
                     "sampled agents with period h over delayed, lossy links"),
    "agents": Model("agents.run", "run_agents",
                    "mango agents exchanging messages (the sampled model's links and schedule)"),
}


def run_plan(problem, plan, *, model: str = "continuous", options: dict | None = None):
    """Run ``plan`` with the execution model ``model`` and return its Trajectory.

    Parameters
    ----------
    problem : Problem
    plan : Plan
    model : str
        A key of :data:`MODELS`.
    options : dict, optional
        The model's keyword options (``{"sample": 0.1, "delay": 2}`` for ``sampled``); an
        option the model does not take is an :class:`~edopt.errors.OptionError`.

    Raises
    ------
    OptionError
        Unknown model or option.
    SimulationError
        The agents' run stopped with a fault (its message names the silent agents).
    """
    try:
        entry = MODELS[model]
    except KeyError:
        raise OptionError(f"model: choose one of {', '.join(MODELS)}, found {model!r}") from None
    fn = getattr(importlib.import_module(f"{__package__}.{entry.module}"), entry.function)
    opts = dict(options or {})
    params = inspect.signature(fn).parameters
    unknown = sorted(k for k in opts if k not in params or k in ("problem", "plan"))
    if unknown and not any(q.kind is q.VAR_KEYWORD for q in params.values()):
        raise OptionError(f"model {model!r} takes no option {', '.join(map(repr, unknown))} "
                          f"(it takes {', '.join(k for k in params if k not in ('problem', 'plan'))})")
    out = fn(problem, plan, **opts)
    if model == "agents":
        if out.trajectory is None:
            raise SimulationError(f"agents: the run stopped with a fault: {out.fault}")
        return out.trajectory
    return out
