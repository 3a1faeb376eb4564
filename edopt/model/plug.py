"""Plug-and-play subgrids in the model: the rules a join or a leave must obey.

A problem holds every subgrid that is ever in the scheme (fixed maximal size): the file's
subgrids and, appended after them in event order, the subgrids a ``subgrid_join`` table
defines (:attr:`Problem.absent` marks those out of the scheme at t = 0).  Each
:class:`~edopt.model.timeline.Segment` masks the subgrids out of the scheme (``active``;
zero W row and loads, no link of 𝒜).  So the state vector, the segment machinery and the
trajectory layout stay those of a fixed problem; only the masks change at an event.

:func:`check_membership` is one rule of :data:`edopt.model.rules.RULES`: each event's leave
and join against the set in force just before, and the set after the event: not empty, at
least one pinned subgrid (B ≠ 0, Theorem TH1), and 𝒜 in force among the active subgrids
strongly connected (Assumption assu0).  Each finding names the event and the reason.
"""
from __future__ import annotations

import numpy as np

from .graphs import adjacency, strong_connectivity
from .timeline import HANDOVER_RULES, edges_in_force, present_at_start
from ..errors import Issue

__all__ = ["check_membership"]


def check_membership(p) -> list[Issue]:
    """Each ``subgrid_leave``/``subgrid_join`` against the subgrids in force (see the
    module docstring); codes ``plug.*``."""
    out: list[Issue] = []
    names = p.subgrid_names
    active = present_at_start(p)
    if p.absent is not None and np.shape(p.absent) != (p.m,):
        return [Issue("plug.form", "absent", f"absent: expected {p.m} booleans, found "
                      f"shape {np.shape(p.absent)}")]
    if not active.any():
        out.append(Issue("plug.empty", "subgrid", "no subgrid is in the scheme at t = 0"))
    down: set = set()
    for k, ev in enumerate(p.events):
        where, at = f"event[{k}] (t = {ev.time!r})", f"event[{k}]"
        for g, r, s in ev.link_down:
            if g == "flexible":
                down.add((r, s))
        for g, r, s in ev.link_up:
            if g == "flexible":
                down.discard((r, s))
        if ev.handover not in HANDOVER_RULES:
            out.append(Issue("plug.handover", f"{at}.handover", f"{where}: handover must be "
                             f"one of {HANDOVER_RULES}, found {ev.handover!r}"))
        if not (ev.leave or ev.join):
            continue
        bad = [j for j in ev.leave + ev.join if not 0 <= j < p.m]
        if bad:
            out.append(Issue("plug.form", at, f"{where}: subgrid index {bad[0]} out of range"))
            continue
        for j in set(ev.leave) & set(ev.join):
            out.append(Issue("plug.both", at, f"{where}: subgrid {names[j]!r} both leaves and "
                             "joins at one event"))
        for j in ev.leave:
            if not active[j]:
                out.append(Issue("plug.not_active", f"{at}.subgrid_leave", f"{where}: subgrid "
                                 f"{names[j]!r} cannot leave: it is not in the scheme"))
        for j in ev.join:
            if active[j]:
                out.append(Issue("plug.already_active", f"{at}.subgrid_join", f"{where}: "
                                 f"subgrid {names[j]!r} cannot join: it is already in the scheme"))
        active = active.copy()
        active[list(ev.leave)] = False
        active[list(ev.join)] = True
        out += _set_issues(p, active, down, where, at)
    return out


def _set_issues(p, active, down, where, at) -> list[Issue]:
    """The set in force after an event: non-empty, pinned, 𝒜 among it strongly connected."""
    names = p.subgrid_names
    if not active.any():
        return [Issue("plug.empty", at, f"{where}: no subgrid is left in the scheme")]
    out = []
    if not (p.pinned & active).any():
        out.append(Issue("plug.no_pinned", at, f"{where}: no subgrid left in the scheme is "
                         "pinned by the VPP (the leave removes the only pinned agent"
                         + (f" {names[int(np.flatnonzero(p.pinned)[0])]!r}" if p.pinned.any() else "")
                         + "; B = 0, so the MCs have no reference, Theorem TH1)"))
    edges = edges_in_force(p.flex_edges, down)
    edges = np.asarray(p.flex_edges if edges is None else edges).reshape(-1, 2)
    idx = np.flatnonzero(active)
    if len(idx) > 1:
        keep = active[edges[:, 0]] & active[edges[:, 1]]
        pos = -np.ones(p.m, np.int64)
        pos[idx] = np.arange(len(idx))
        A = adjacency(pos[edges[keep]], len(idx))
        msgs = strong_connectivity(A, [names[j] for j in idx], "digraph 𝒜 among the subgrids "
                                   "in the scheme")
        out += [Issue("plug.disconnected", at, f"{where}: {msg} (the event disconnects the "
                      "graph)") for msg in msgs]
    return out

