"""The problem's timeline: :class:`Event` (a change of data at a time), :class:`Segment`
(the data in force between two events) and the functions that compute them for a
:class:`~edopt.model.problem.Problem`: its segments, the graphs in force after link
events, the segment at a time, and the UG target in force.

:class:`~edopt.model.problem.Problem`'s properties (``segments``, ``adjacency``,
``segment_at``, ``ug_target``) call these; nothing here imports the problem module.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Literal

import numpy as np
import scipy.sparse as sp

from .graphs import adjacency
from ..errors import Issue, ProblemError

__all__ = ["Event", "Segment", "WEIGHT_RULES", "LINK_GRAPHS", "readonly", "segments",
           "edges_in_force", "segment_adjacencies", "adjacency_in_force", "segment_at",
           "ug_target", "HANDOVER_RULES", "present_at_start"]

#: How communication weights follow an event.
WEIGHT_RULES = ("fixed", "redesign", "explicit", "renormalize", "local", "keep-omega", "warm")
#: The two graphs a link event may name: 𝒜 (``flexible_edges``, subgrid names) and G
#: (``ug_edges``, UG names).
LINK_GRAPHS = ("flexible", "ug")
#: How the estimator's states follow a subgrid joining (``[[event]] handover``; see
#: :mod:`edopt.design.plug`): ``conserve`` sets the joiner's P_M,j so that its term of the
#: invariant 𝒬ᵀ(χ − ΔP) + P_M is 0 (Theorem TH21's condition); ``naive`` restarts its
#: estimator from zero (P_M,j = 0, χ = 0), no correction.
HANDOVER_RULES = ("conserve", "naive")


def readonly(a, dtype=float) -> np.ndarray:
    """A read-only copy of ``a`` as an array of ``dtype`` (the problem's arrays are frozen)."""
    a = np.array(a, dtype=dtype, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Event:
    """A change of data at ``time`` [s], and how the weights follow it.

    ``prices`` (μ,), ``loads`` (n,) and ``W`` (m, μ) are the *new values in force*, or None
    when unchanged.  A file's ``load_scale``/``loads`` are already resolved here against the
    loads in force just before the event (the file's loads as changed by earlier events),
    so an event changes only what it names.
    ``weights`` is one of :data:`WEIGHT_RULES`; with ``"explicit"``, ``omega``/``R`` hold
    the matrices (a missing one is kept fixed).

    ``link_down`` and ``link_up`` are tuples of ``(graph, receiver, sender)`` triples:
    ``graph`` is ``"flexible"`` (an edge of 𝒜, subgrid indices) or ``"ug"`` (an edge of G,
    UG indices).  A link taken down must be an edge of the file's graph that is up just
    before the event; a link brought up must be down.  How the weights follow is the
    event's rule (``fixed``, ``renormalize``, ``local``, ``redesign``; see
    :mod:`edopt.plan`).
    """

    time: float
    prices: np.ndarray | None = None
    loads: np.ndarray | None = None
    W: np.ndarray | None = None
    weights: Literal["fixed", "redesign", "explicit", "renormalize", "local", "keep-omega", "warm"] = "fixed"
    omega: np.ndarray | None = None
    R: np.ndarray | None = None
    link_down: tuple[tuple[str, int, int], ...] = ()
    link_up: tuple[tuple[str, int, int], ...] = ()
    leave: tuple[int, ...] = ()  # subgrid indices leaving at ``time`` (plug and play)
    join: tuple[int, ...] = ()  # subgrid indices joining at ``time``
    handover: str = "conserve"  # one of HANDOVER_RULES


@dataclass(frozen=True)
class Segment:
    """The data in force on ``[t_start, t_end)`` (the last segment ends at the horizon).

    ``flex_edges`` and ``ug_edges`` are the edges *in force* ((receiver, sender) index
    pairs: the file's 𝒜 and G without the links that are down); None means the file's
    graphs.  :meth:`Problem.adjacency` gives the adjacencies in force.  ``link_down`` and
    ``link_up`` are the link changes at the segment's start (the event's triples).

    Plug and play (fixed maximal size, inactive subgrids masked): ``active`` (m,) bool is
    the set of subgrids in the scheme (None: all).  An inactive subgrid's row of ``W`` and
    its DGs' ``loads`` are 0 in force, every link of 𝒜 that touches it is out of
    ``flex_edges``, and its states are frozen by the execution models.  ``joined`` and
    ``left`` are the subgrids that joined or left at the segment's start, ``handover`` the
    event's hand-over rule.
    """

    index: int
    t_start: float
    t_end: float
    prices: np.ndarray
    loads: np.ndarray
    W: np.ndarray
    weights: str  # rule at the segment's start: "initial" for the first segment
    omega: np.ndarray | None = None
    R: np.ndarray | None = None
    flex_edges: np.ndarray | None = field(default=None, repr=False)
    ug_edges: np.ndarray | None = field(default=None, repr=False)
    link_down: tuple[tuple[str, int, int], ...] = ()
    link_up: tuple[tuple[str, int, int], ...] = ()
    active: np.ndarray | None = field(default=None, repr=False)
    joined: tuple[int, ...] = ()
    left: tuple[int, ...] = ()
    handover: str = "conserve"

    @cached_property
    def blended_prices(self) -> np.ndarray:
        """Wρ [$/kWh]: the price each subgrid pays (eq. (MCc)), computed once (read-only)."""
        c = self.W @ self.prices
        c.setflags(write=False)
        return c

    @property
    def membership_changed(self) -> bool:
        """Whether a subgrid joined or left at this segment's start."""
        return bool(self.joined or self.left)

    @property
    def partial(self) -> bool:
        """Whether some subgrid is out of the scheme in this segment."""
        return self.active is not None

    @property
    def links_changed(self) -> bool:
        """Whether links went down or came up at this segment's start."""
        return bool(self.link_down or self.link_up)

    @property
    def graph_in_force_differs(self) -> bool:
        """Whether some link is down (or was down earlier): the graphs in force are not the
        file's, so a ``redesign`` here must design on them."""
        return self.flex_edges is not None or self.ug_edges is not None or self.partial

    @property
    def target_prices(self) -> np.ndarray:
        """The subgrids' blended prices W ρ [$/kWh] (eq. (MCc))."""
        return self.W @ self.prices


def present_at_start(p) -> np.ndarray:
    """(m,) bool: the subgrids in the scheme at t = 0 (those not absent until a join)."""
    absent = getattr(p, "absent", None)
    return np.ones(p.m, bool) if absent is None else ~np.asarray(absent, bool)


def _masked(p, active, loads, W, A):
    """The data in force with the inactive subgrids masked: (loads, W, flex_edges, active)."""
    if active.all():
        return loads, W, A, None
    dg_on = active[p.dg_subgrid]
    edges = p.flex_edges if A is None else A
    keep = active[edges[:, 0]] & active[edges[:, 1]] if len(edges) else np.zeros(0, bool)
    return (readonly(np.where(dg_on, loads, 0.0)), readonly(W * active[:, None]),
            readonly(np.asarray(edges)[keep], np.int64), readonly(active, bool))


def segments(p) -> tuple[Segment, ...]:
    """The data in force between the events of problem ``p``, in time order."""
    segs = []
    prices, loads, W = p.prices, p.load, p.W
    rule, omega, R = "initial", p.weights.omega, p.weights.R
    t0 = 0.0
    A = G = None  # edges in force; None: the file's
    down: dict[str, set] = {"flexible": set(), "ug": set()}
    ld: tuple = ()
    lu: tuple = ()
    active = present_at_start(p)
    jn: tuple = ()
    lv: tuple = ()
    ho = "conserve"

    def seg(k, t1):
        ls, Ws, As, act = _masked(p, active, loads, W, A)
        return Segment(k, t0, t1, prices, ls, Ws, rule, omega, R, As, G, ld, lu, act, jn, lv, ho)
    for k, ev in enumerate(p.events):
        segs.append(seg(k, ev.time))
        prices = prices if ev.prices is None else readonly(ev.prices)
        loads = loads if ev.loads is None else readonly(ev.loads)
        W = W if ev.W is None else readonly(ev.W)
        rule = ev.weights
        omega, R = (ev.omega, ev.R) if ev.weights == "explicit" else (None, None)
        ld, lu = tuple(ev.link_down), tuple(ev.link_up)
        for g, r, s in ld:
            down[g].add((r, s))
        for g, r, s in lu:
            down[g].discard((r, s))
        if any(t[0] == "flexible" for t in ld + lu):
            A = edges_in_force(p.flex_edges, down["flexible"])
        if any(t[0] == "ug" for t in ld + lu):
            G = edges_in_force(p.ug_edges, down["ug"])
        jn, lv, ho = tuple(ev.join), tuple(ev.leave), ev.handover
        active = active.copy()
        active[list(lv)] = False
        active[list(jn)] = True
        t0 = ev.time
    segs.append(seg(len(p.events), p.horizon))
    return tuple(segs)


def edges_in_force(edges, down) -> np.ndarray | None:
    """``edges`` without the ``(receiver, sender)`` pairs of ``down``, or None when no
    edge is down (the file's graph is in force)."""
    keep = [k for k, (r, s) in enumerate(np.asarray(edges).tolist()) if (r, s) not in down]
    return None if len(keep) == len(edges) else readonly(np.asarray(edges)[keep], np.int64)


def _own_adjacency(p, seg: Segment) -> tuple[sp.csr_array, sp.csr_array]:
    return (p.A if seg.flex_edges is None else adjacency(seg.flex_edges, p.m),
            p.G if seg.ug_edges is None else adjacency(seg.ug_edges, p.mu))


def segment_adjacencies(p) -> tuple:
    """The adjacencies (𝒜, G) in force in each of ``p.segments`` (the file's objects
    :attr:`~Problem.A`/:attr:`~Problem.G` where no link of that graph is down)."""
    return tuple(_own_adjacency(p, s) for s in p.segments)


def adjacency_in_force(p, seg: Segment) -> tuple[sp.csr_array, sp.csr_array]:
    """The binary adjacencies (𝒜, G) of problem ``p`` in force in segment ``seg``: the
    cached ones of ``p``'s own segments, or those of a segment built elsewhere (its own
    edges, this problem's sizes)."""
    if seg.flex_edges is None and seg.ug_edges is None:
        return p.A, p.G
    segs = p.segments
    if 0 <= seg.index < len(segs) and segs[seg.index] is seg:
        return p.segment_adjacencies[seg.index]
    return _own_adjacency(p, seg)


def segment_at(p, t: float) -> Segment:
    """The segment of ``p`` whose data is in force at time t (an event at t is in force
    at t)."""
    if not (0 <= t <= p.horizon):
        raise ProblemError(Issue("time.range", "t", f"time t = {t!r} is outside "
                                 f"[0, horizon = {p.horizon!r}]"))
    seg = p.segments[0]
    for s in p.segments:
        if s.t_start <= t:
            seg = s
    return seg


def ug_target(p, seg: Segment) -> np.ndarray:
    """The UG agents' target Wᵀ P_M* [kW] for the data in force in ``seg`` (eq. (agg)).

    P_M* is the analytic optimum *without* coupled limits (the point the scheme can
    reach): γ_j = W_j ρ (eq. (MCc)), P_i = clip((γ_j − β_i)/(2α_i), p_min, p_max),
    P_M,j = D_j − Σ_{i∈j} P_i.
    """
    gamma = seg.target_prices[p.dg_subgrid]
    P = np.clip((gamma - p.beta) / (2 * p.alpha), p.p_min, p.p_max)
    return seg.W.T @ p.subgrid_sum(seg.loads - P)
