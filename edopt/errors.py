"""Exceptions raised by edopt.

Infeasible or unbounded problems are *returned statuses*, never exceptions; a failed
verification check is a report entry.  Exceptions are for bad input and broken solvers.
"""
from __future__ import annotations

__all__ = ["EdoptError", "ProblemError", "OptionError", "SolverError", "DesignError",
           "SimulationError"]


class EdoptError(Exception):
    """Base class of every error edopt raises on purpose."""


class ProblemError(EdoptError, ValueError):
    """Malformed problem input.

    Carries every issue found at once in ``issues``; each names the file (when there is
    one), the field, the rule, and what was found.
    """

    def __init__(self, issues: list[str] | str, source: str | None = None):
        if isinstance(issues, str):
            issues = [issues]
        self.issues = [f"{source}: {m}" if source else m for m in issues]
        self.source = source
        n = len(self.issues)
        head = f"{n} problem{'s' if n != 1 else ''} in input" if n != 1 else "invalid input"
        super().__init__(head + ":\n  - " + "\n  - ".join(self.issues))


class OptionError(EdoptError, ValueError):
    """An option is unknown or out of range (solver name, objective name, tolerance...)."""


class DesignError(EdoptError, ValueError):
    """The communication-weight design cannot be posed (bad graph, target or bounds)."""


class SolverError(EdoptError, RuntimeError):
    """A solver is missing, unknown, or crashed."""


class SimulationError(EdoptError, RuntimeError):
    """A propagation route failed (a solve_ivp failure, switching that does not settle)."""
