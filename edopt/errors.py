"""Exceptions raised by edopt, and the structured records they carry.

Infeasible or unbounded problems are *returned statuses*, never exceptions; a failed
verification check is a report entry.  Exceptions are for bad input and broken solvers.

:class:`ProblemError` and :class:`DesignError` carry ``records``: one :class:`Issue` per
finding, with a stable ``code`` from :data:`ISSUE_CODES`, so a caller tells the kinds apart
by code, never by matching message text.
"""
from __future__ import annotations

from dataclasses import dataclass

__all__ = ["EdoptError", "ProblemError", "OptionError", "SolverError", "DesignError",
           "SimulationError", "Issue", "ISSUE_CODES"]

#: Every code an :class:`Issue` may carry, with what it means.  A code is
#: ``<area>.<rule>``: the area is the part of the problem (or the design stage) the rule
#: is about, the rule a short name; both are stable across versions.  A test reads this
#: table and the sources, and fails on a code used but not listed here.
ISSUE_CODES: dict[str, str] = {
    # the file and its schema (edopt.model.read, edopt.model.schema)
    "file.read": "the file is missing, unreadable or not UTF-8",
    "file.syntax": "TOML syntax error",
    "schema.table": "a section is not a table",
    "schema.unknown": "a key the schema does not know (with a did-you-mean hint)",
    "schema.missing": "a required key is missing",
    "schema.type": "a value of the wrong type",
    "schema.finite": "a number that must be finite (or ±inf for a limit) is not",
    "schema.array": "an array of numbers with the wrong shape or non-finite entries",
    "schema.topology": "an intra-cluster graph given by neither or both of topology/edges, "
                       "or an unknown topology",
    "schema.pairs": "a [receiver, sender] pair that is not two names",
    # names and shapes (edopt.model.rules, Problem.build)
    "names.duplicate": "two DGs, subgrids or UGs share a name",
    "names.unknown": "a name that is not a DG, subgrid or UG of the problem",
    "shape": "an array without its expected shape",
    "value.finite": "a NaN or infinite value where a finite one is needed",
    "value.nan": "a NaN in a limit",
    # DGs, subgrids, utility grids, the VPP
    "dg.alpha": "a cost coefficient alpha <= 0",
    "limits.order": "a lower limit above its upper limit",
    "limits.infinite": "a lower limit of +inf or an upper limit of -inf (no feasible value)",
    "limits.shape": "a pair of limit vectors without the expected shape",
    "subgrid.none": "no subgrid",
    "subgrid.index": "a DG's subgrid index out of range",
    "subgrid.empty": "a subgrid without DGs",
    "subgrid.order": "DGs not grouped by subgrid in subgrid order",
    "subgrid.flexible": "a flexible agent that is not a DG of its own subgrid",
    "ug.none": "no utility grid",
    "W.negative": "a negative entry of W",
    "W.row_sum": "a row of W that does not sum to 1",
    "vpp.pinned": "no subgrid pinned by the VPP (B = 0)",
    "vpp.ug_pinned": "no UG pinned by the VPP (H = 0)",
    # graphs
    "edges.shape": "edges that are not (receiver, sender) pairs",
    "edges.range": "an edge index out of range",
    "edges.self_loop": "an edge from an agent to itself",
    "edges.duplicate": "an edge listed twice",
    "edges.cross": "an intra-cluster edge that joins two subgrids",
    "graph.strong": "a digraph that is not strongly connected (Assumption assu0)",
    "gains.value": "K1, K2 or the horizon not a finite number > 0",
    # events and their links
    "event.time": "an event time outside (0, horizon) or not increasing",
    "event.gap": "two events (or an event and t = 0 or the horizon) closer than EVENT_GAP_REL of the horizon",
    "value.range": "a nonzero magnitude outside the range edopt computes soundly (MAGNITUDE_RANGE)",
    "event.rule": "an unknown weight rule",
    "event.prices": "event prices of the wrong size or not finite",
    "event.loads": "event loads of the wrong size, not finite, or naming an unknown DG",
    "event.explicit": "weights = 'explicit' without omega/R, or omega/R with another rule",
    "link.form": "a link that is not a (graph, receiver, sender) triple, or an unknown graph",
    "link.range": "a link index out of range",
    "link.not_edge": "a link that is not an edge of the file's graph",
    "link.twice": "a link listed twice in one event",
    "link.already_down": "link_down of a link that is already down",
    "link.not_down": "link_up of a link that is not down",
    "link.both": "an event that takes a link down and brings it up at once",
    "time.range": "a time outside [0, horizon]",
    # plug and play: subgrid_leave / subgrid_join events (edopt.model.plug)
    "plug.form": "a subgrid_leave/subgrid_join that is not a name, a table or a list of them",
    "plug.unknown": "a subgrid_leave/subgrid_join naming an unknown subgrid",
    "plug.not_active": "a subgrid_leave of a subgrid that is not in the scheme",
    "plug.already_active": "a subgrid_join of a subgrid that is already in the scheme",
    "plug.both": "a subgrid that leaves and joins at one event",
    "plug.empty": "no subgrid left in the scheme",
    "plug.no_pinned": "a leave that removes the only pinned subgrid (B = 0)",
    "plug.disconnected": "a leave or join after which 𝒜 among the subgrids in the scheme is "
                         "not strongly connected",
    "plug.join": "a subgrid_join table without its W row, its links or its DGs",
    "plug.handover": "an unknown hand-over rule",
    # the [weights] table and explicit matrices
    "weights.objective": "an unknown design objective",
    "weights.f": "an lp cost vector missing or of the wrong size",
    "weights.lo": "a lower weight bound < 0 (or = 0 with 'fastest')",
    "weights.hi": "an upper weight bound below the lower one",
    "weights.sample": "a design sampling step that is not > 0, or missing for an objective that needs it",
    "weights.delay": "a design delay that is not a whole number of steps >= 0",
    "matrix.shape": "an explicit omega or R of the wrong shape",
    "matrix.entries": "an explicit omega or R with negative or non-finite entries",
    # the weight design (Problem.diagnose, edopt.design)
    "design.size": "the Lemma needs at least 2 agents (subgrids for Ω, UGs for R)",
    "design.price_target": "a target price W_j ρ <= 0: Ω cannot be designed",
    "design.ug_target": "a UG target Wᵀ P_M* <= 0: R cannot be designed",
    "design.graph": "the design graph has a self-loop, a non-positive target or is not "
                    "strongly connected",
    "design.shape": "an adjacency and a target that do not match",
    "design.bounds": "weight bounds that make a row of eq. (sle) infeasible",
    "design.orphan": "after a link event, an agent with no in-edge left",
    "design.strong": "after a link event, a graph in force that is not strongly connected",
    "design.balance": "an intra-cluster digraph that is not balanced (1ᵀL_j ≠ 0)",
    "design": "a design error without a more specific code",
    "input": "a message from a caller that gave no code",
}


@dataclass(frozen=True)
class Issue:
    """One finding about an input: a stable ``code`` (a key of :data:`ISSUE_CODES`), the
    ``field`` or place it concerns (``"vpp.W"``, ``"event[2].link_down"``,
    ``"subgrid 'S1'"``; empty when none) and the full ``message`` as printed."""

    code: str
    field: str
    message: str

    def __str__(self) -> str:
        return self.message


class EdoptError(Exception):
    """Base class of every error edopt raises on purpose."""


class ProblemError(EdoptError, ValueError):
    """Malformed problem input.

    Carries every issue found at once: ``issues`` holds the messages (each prefixed with
    the file, when there is one), ``records`` the :class:`Issue` records in the same order
    (their messages without the file).  Each names the field, the rule, and what was found.
    A plain string is recorded with the code ``"input"``.
    """

    def __init__(self, issues: list[str | Issue] | tuple | str | Issue,
                 source: str | None = None):
        if isinstance(issues, (str, Issue)):
            issues = [issues]
        self.records: tuple[Issue, ...] = tuple(
            i if isinstance(i, Issue) else Issue("input", "", str(i)) for i in issues)
        self.issues = [f"{source}: {r.message}" if source else r.message for r in self.records]
        self.source = source
        n = len(self.issues)
        head = f"{n} problem{'s' if n != 1 else ''} in input" if n != 1 else "invalid input"
        super().__init__(head + ":\n  - " + "\n  - ".join(self.issues))


class OptionError(EdoptError, ValueError):
    """An option is unknown or out of range (solver name, objective name, tolerance...)."""


class DesignError(EdoptError, ValueError):
    """The communication-weight design cannot be posed (bad graph, target or bounds).

    ``records`` holds the :class:`Issue` records: those given, or one with ``code`` and
    ``field`` and the message itself.  ``str(exc)`` is the message.
    """

    def __init__(self, message: str, *, code: str = "design", field: str = "",
                 records=None):
        super().__init__(message)
        self.records: tuple[Issue, ...] = (tuple(records) if records is not None
                                           else (Issue(code, field, str(message)),))


class SolverError(EdoptError, RuntimeError):
    """A solver is missing, unknown, or crashed."""


class SimulationError(EdoptError, RuntimeError):
    """A propagation route failed (a solve_ivp failure, switching that does not settle)."""
