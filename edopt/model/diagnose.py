"""Design-time diagnostics: what the weight design will meet for the data in force.

Construction checks only the structure (:mod:`edopt.model.rules`); these functions judge
the data in force at each design point (t = 0 and every ``redesign`` event) and the graphs
in force after link events, and return :class:`Diagnostic` findings (errors and warnings)
rather than raising.  ``Problem.diagnose()`` and ``Problem.diagnose_links(seg)`` call them;
``edopt validate`` prints them and :func:`edopt.design.plan.plan` raises on the errors.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from .graphs import listed, strong_connectivity
from .timeline import Segment, ug_target
from ..errors import Issue

__all__ = ["Diagnostic", "diagnose", "diagnose_links", "diagnose_omega", "diagnose_R",
           "diagnose_balance"]


@dataclass(frozen=True)
class Diagnostic:
    """One finding of :meth:`Problem.diagnose`: what a later stage would meet.

    ``severity`` is ``"error"`` (a design that edopt would be asked for cannot be made, so
    ``edopt validate`` rejects the problem) or ``"warning"`` (edopt carries on with a stated
    fallback).  ``where`` names the field or the event, ``message`` the rule and the numbers,
    ``code`` the rule's stable code (:data:`edopt.errors.ISSUE_CODES`).
    """

    severity: Literal["error", "warning"]
    where: str
    message: str
    code: str = "design"

    def __str__(self) -> str:
        return f"{self.where}: {self.message}"

    @property
    def issue(self) -> Issue:
        """The finding as an :class:`~edopt.errors.Issue` (code, where, the full text)."""
        return Issue(self.code, self.where, str(self))


# what follows a link event's finding when the rule is not 'redesign'
_THEN = {"design.orphan": "the scheme cannot reach the optimum until a link into it is "
                          "repaired",
         "design.strong": "the Lemma's Perron certificate (irreducible support) fails; the "
                          "MCs reach W_jρ only where (sle) holds and every agent still hears a "
                          "pinned one (VF01)"}


def diagnose(p) -> tuple[Diagnostic, ...]:
    """What the weight design will meet, for the data in force (validate-time checks).

    Construction checks only the structure (:meth:`Problem.check`); these depend on the
    data in force at each design point, t = 0 and every ``redesign`` event (R only at a
    ``keep-omega`` event), where the Lemma
    (lemwt) needs at least 2 agents and positive targets (eq. (sle)):

    * Ω: every target price W_j ρ > 0 (eq. (MCc)).  An error: the design fails.
    * R: every UG target Wᵀ P_M* > 0 (:meth:`Problem.ug_target`).  An error at t = 0; a
      warning at a ``redesign`` event, where edopt keeps the R in force.
    * A cluster whose digraph is not balanced (1ᵀL_j ≠ 0): a warning, the estimator's
      invariant (Theorem TH21) does not hold there.

    Explicit ``omega``/``R`` at t = 0 are certified, not designed: no check for them.

    Returns
    -------
    tuple of Diagnostic
        Errors and warnings in time order (empty: nothing to report).
    """
    out: list[Diagnostic] = []
    for seg in p.segments:
        if seg.index == 0:
            where, when = "", "at t = 0"
            design_om, design_R = p.weights.omega is None, p.weights.R is None
        elif seg.weights == "redesign":
            where = f"event[{seg.index - 1}] (t = {seg.t_start:g} s): "
            when = f"from t = {seg.t_start:g} s (weights = 'redesign')"
            design_om = design_R = True
        elif seg.weights == "keep-omega":  # Ω kept, R designed anew
            where = f"event[{seg.index - 1}] (t = {seg.t_start:g} s): "
            when = f"from t = {seg.t_start:g} s (weights = 'keep-omega')"
            design_om, design_R = False, True
        else:
            continue
        if design_om:
            out += diagnose_omega(p, seg, where, when)
        if design_R:
            out += diagnose_R(p, seg, where, when, "error" if seg.index == 0 else "warning")
    for seg in p.segments:
        # a link event, or a later redesign on a graph that still has links down
        if seg.links_changed or (seg.weights in ("redesign", "keep-omega")
                                 and seg.graph_in_force_differs):
            out += diagnose_links(p, seg)
    return tuple(out + diagnose_balance(p))


def diagnose_balance(p) -> list[Diagnostic]:
    """A warning for each (of the first ten) clusters whose digraph is not balanced."""
    return [Diagnostic("warning", f"subgrid {p.subgrid_names[j]!r}", "intra-cluster digraph "
                       "is not balanced (1ᵀL_j ≠ 0): the estimator's invariant (Theorem TH21) "
                       "does not hold", "design.balance")
            for j in np.flatnonzero(~p.cluster_balanced)[:10]]


def diagnose_links(p, seg: Segment) -> list[Diagnostic]:
    """The graphs in force after a link event: what the event's weight rule meets.

    A receiver with no in-edge left cannot satisfy its row of eq. (sle) (its left side
    is 0, its right side c·v_j > 0), and a graph that is not strongly connected has no
    positive Perron vector for the Lemma: with ``redesign`` the design is impossible
    (an error); with ``fixed``, ``renormalize``, ``local`` or ``explicit`` the plan keeps
    running with weights whose certificate fails (a warning; verification reports the
    segment unreachable).
    """
    out: list[Diagnostic] = []
    where = f"event[{seg.index - 1}] (t = {seg.t_start:g} s)"
    A, G = p.adjacency(seg)
    for adj, names, label, sym, kind in (
            (A, p.subgrid_names, "flexible_edges", "𝒜", "subgrid"),
            (G, p.ug_names, "ug_edges", "G", "UG")):
        if adj is (p.A if sym == "𝒜" else p.G):
            continue
        if sym == "𝒜" and seg.partial:  # among the subgrids in the scheme (edopt.model.plug)
            idx = np.flatnonzero(seg.active)
            adj, names = adj[idx][:, idx].tocsr(), [names[j] for j in idx]
        orphan = np.flatnonzero(np.diff(adj.indptr) == 0)
        found = []  # Issue records; their field is the graph in force
        if len(orphan):
            found.append(Issue("design.orphan", f"{label} in force", f"{kind} "
                               f"{listed(names, orphan)} has no in-edge left in {sym}: its row "
                               "of eq. (sle) cannot hold (no in-neighbour's target to weigh)"))
        found += [Issue("design.strong", f"{label} in force", m_)
                  for m_ in strong_connectivity(adj, names, f"digraph {sym}",
                                                field=f"{label} in force")]
        for issue in found:
            if seg.weights == "redesign" or (seg.weights == "keep-omega" and sym == "G"):
                out.append(Diagnostic("error", where, f"{issue.message}; weights = "
                                      f"{seg.weights!r} cannot design on this graph (the Lemma needs it strongly "
                                      "connected)", issue.code))
            else:
                out.append(Diagnostic("warning", where, f"{issue.message}; with weights = "
                                      f"{seg.weights!r} the certificate of the weights in "
                                      f"force fails (VF09/VF10) and {_THEN[issue.code]}",
                                      issue.code))
    return out


def diagnose_omega(p, seg: Segment, where: str, when: str) -> list[Diagnostic]:
    """Ω at a design point: at least 2 subgrids, every target price W_j ρ > 0."""
    fix = "give [weights] omega" if seg.index == 0 else "give explicit omega"
    if p.m < 2:
        return [Diagnostic("error", where + "subgrid", f"Ω: the Lemma needs at least 2 "
                           f"subgrids (one agent has ρ(𝒜) = 0); {fix}", "design.size")]
    v = seg.target_prices
    bad = np.flatnonzero(~(v > 0) & (True if seg.active is None else seg.active))  # in the scheme
    if not len(bad):
        return []
    j = int(bad[0])
    return [Diagnostic("error", where + f"subgrid {p.subgrid_names[j]!r}",
                       f"target price W_j ρ is {v[j]:.6g} $/kWh {when} ({len(bad)} "
                       f"subgrid(s) <= 0; from vpp.W and the utility_grid prices): the "
                       f"Lemma needs every W_j ρ > 0 to design Ω; {fix}", "design.price_target")]


def diagnose_R(p, seg: Segment, where: str, when: str, severity) -> list[Diagnostic]:
    """R at a design point: at least 2 UGs, every UG target Wᵀ P_M* > 0."""
    after = ("give [weights] R" if seg.index == 0 else
             "edopt keeps the R in force (its certificate will fail)")
    if p.mu < 2:
        return [Diagnostic(severity, where + "utility_grid", f"R: the Lemma needs at "
                           f"least 2 utility grids (one agent has ρ(G) = 0); {after}",
                           "design.size")]
    target = ug_target(p, seg)
    bad = np.flatnonzero(~(target > 0))
    if not len(bad):
        return []
    k = int(bad[0])
    return [Diagnostic(severity, where + f"utility_grid {p.ug_names[k]!r}",
                       f"UG target Wᵀ P_M* is {target[k]:.6g} kW {when} ({len(bad)} UG(s) "
                       f"<= 0: subgrids export at the optimum; from the bus loads, the "
                       f"prices, vpp.W and the DG data): the Lemma needs every target > 0 "
                       f"to design R; {after}", "design.ug_target")]
