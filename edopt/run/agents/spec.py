"""What every agent is told: ids, links, the loss draws, the schedule and each agent's spec.

The structure of a run of :mod:`edopt.run.agents`, computed once from the problem and the
plan, before any agent exists (no mango here): the agents' ids (:func:`agent_ids`), the
lossy links in the order of the loss draws (:func:`links`), the draws themselves
(:func:`loss_mask`), the rounds, events and output columns (:class:`Schedule`,
:func:`make_schedule`), and every agent's JSON-safe local data (:func:`build_specs`): its
parameters, initial state, its rows of each segment's step (:func:`segment_rows`), who it
hears and who hears it.

**Loss rule** (the sampled model's, bit for bit): the links are those of
:func:`links`, in that order (intra-cluster edges in file order, 𝒜's edges, G's edges,
then (pinned UG k, subgrid j) for each pinned k and every j); at every step k = 0 … K − 1
one call ``random_raw(L)`` of ``numpy.random.PCG64(numpy.random.SeedSequence(seed))``
decides the messages *used* at step k (sent at round k − d): lost where the raw draw is
below p·2⁶⁴.  In ``sim`` the draws decide inside mango's communication simulation (the
receiver never knows); over TCP the rule is *emulated*: every process evaluates the same
draws, a sender does not send a lost message and its receiver does not wait for it (a
real deployment would wait up to a deadline).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...errors import OptionError
from ...model.problem import Problem
from ..kernel import (Channels, SegmentStep, check_options, loss_threshold, output_columns,
                      sample_bounds, sample_index)

__all__ = ["VPP", "dg_aid", "ug_aid", "relay_src", "source_agent", "agent_ids", "placement_units", "place",
           "links", "loss_mask", "loss_rule", "Schedule", "make_schedule", "segment_rows",
           "build_specs", "membership", "sends"]

#: The VPP agent's id.
VPP = "vpp"


def dg_aid(p: Problem, i: int) -> str:
    """The id of DG i's agent (a follower or its subgrid's flexible agent)."""
    return f"dg:{p.dg_names[i]}"


def ug_aid(p: Problem, k: int) -> str:
    """The id of UG k's agent."""
    return f"ug:{p.ug_names[k]}"


def relay_src(j: int) -> str:
    """The source name of the VPP's relay of P_M,j (a UG agent's memory key)."""
    return f"{VPP}/{int(j)}"


def source_agent(src: str) -> str:
    """The agent that sends on source ``src``: the VPP for its relays ``"vpp/j"``, else
    ``src`` itself."""
    return VPP if src.startswith(VPP + "/") else src


def agent_ids(p: Problem) -> list[str]:
    """Every agent id in agent-index order: DGs (file order), UGs, the VPP."""
    return [dg_aid(p, i) for i in range(p.n)] + [ug_aid(p, k) for k in range(p.mu)] + [VPP]


def placement_units(p: Problem) -> list[list[str]]:
    """The agents that a placement keeps in one process, in agent order: each subgrid's DGs
    (its flexible agent, the leader, with its followers; subgrids in the order of their
    first DG in the file), then each UG, then the VPP."""
    order: dict[int, list[str]] = {}
    for i in range(p.n):
        order.setdefault(int(p.dg_subgrid[i]), []).append(dg_aid(p, i))
    return list(order.values()) + [[ug_aid(p, k)] for k in range(p.mu)] + [[VPP]]


def place(p: Problem, hosts, fixed: dict[str, str] | None = None) -> dict[str, str]:
    """Agent id → host: ``fixed`` as given, every other agent in contiguous blocks of
    :func:`placement_units` over ``hosts`` (in order), balanced by agent count, a unit
    never split (a subgrid's leader and DGs share one process).

    An unplaced DG of a subgrid that ``fixed`` places in part joins its first placed
    member's host.  With more hosts than free units the last hosts get none.
    """
    hosts = list(hosts)
    out = dict(fixed or {})
    free = []
    for unit in placement_units(p):
        held = [out[a] for a in unit if a in out]
        if held:
            out.update({a: held[0] for a in unit if a not in out})
        else:
            free.append(unit)
    left = sum(len(u) for u in free)
    i = 0
    for c, h in enumerate(hosts):
        hosts_left = len(hosts) - c
        target = left / hosts_left
        acc = 0
        # take a unit while it brings the block nearer its share, leaving one unit for
        # every later host; the last host takes the rest
        while i < len(free) and (hosts_left == 1 or acc == 0
                                 or (acc + len(free[i]) / 2 <= target
                                     and len(free) - i > hosts_left - 1)):
            out.update({a: h for a in free[i]})
            acc += len(free[i])
            i += 1
        left -= acc
    return out


def links(p: Problem) -> list[tuple[str, str]]:
    """The lossy data links (receiver, source), in the order of the loss draws.

    The links of :class:`edopt.run.kernel.Channels`: the intra-cluster edges in file
    order (one packet carries λ_l and χ_l), 𝒜's edges between flexible agents, G's edges,
    and for each pinned UG k and every subgrid j the VPP's relay of P_M,j (source
    ``"vpp/j"``, :func:`relay_src`).
    """
    out = [(dg_aid(p, int(r)), dg_aid(p, int(s))) for r, s in p.intra_edges]
    out += [(dg_aid(p, int(p.flexible[r])), dg_aid(p, int(p.flexible[s])))
            for r, s in p.flex_edges]
    out += [(ug_aid(p, int(r)), ug_aid(p, int(s))) for r, s in p.ug_edges]
    out += [(ug_aid(p, int(k)), relay_src(j)) for k in np.flatnonzero(p.ug_pinned)
            for j in range(p.m)]
    return out


def loss_mask(n_links: int, rounds: int, loss: float, seed) -> np.ndarray:
    """(rounds, n_links) bool: True where the message used at that step on that link is lost.

    Row k decides the messages used at step k (sent at round k − d): ``random_raw(n_links)``
    per step, steps in order, of ``PCG64(SeedSequence(seed))``; lost where the raw draw is
    below ``loss``·2⁶⁴ (exactly the draws of :func:`edopt.run.sampled.simulate_sampled`).
    """
    if loss <= 0 or n_links == 0:
        return np.zeros((rounds, n_links), bool)
    bitgen = np.random.PCG64(np.random.SeedSequence(seed))
    lost_below = loss_threshold(loss)
    out = np.empty((rounds, n_links), bool)
    for r in range(rounds):
        np.less(bitgen.random_raw(n_links), lost_below, out=out[r])
    return out


def loss_rule(p: Problem, sched: Schedule) -> tuple[dict[tuple[str, str], int], np.ndarray]:
    """The run's loss rule: (receiver, source) → its column (the order of :func:`links`),
    and the (K, L) :func:`loss_mask` of the schedule's loss and seed."""
    L = links(p)
    lossy = {lk: c for c, lk in enumerate(L)}
    return lossy, loss_mask(len(L), sched.rounds, sched.loss, sched.seed)


@dataclass(frozen=True)
class Schedule:
    """When things happen, in rounds (t_k = k·h), and the output columns."""

    sample: float
    delay: int
    loss: float
    seed: int | None  # the seed used (drawn when none was given)
    rounds: int  # K: the run computes x[0..K]
    event_rounds: tuple[int, ...]  # k at which segment s >= 1 starts
    columns: tuple[tuple[int, float, int], ...]  # (round, label time, segment)
    seed_given: bool = True

    def segment_at_round(self, k: int) -> int:
        return int(np.searchsorted(np.asarray(self.event_rounds, int), k, side="right"))

    def phase(self, k: int, s: int) -> int:
        """0: the column shows segment s at the round its successor starts (just before the
        event); 1: the state in force after round k's events."""
        return 0 if s < len(self.event_rounds) and self.event_rounds[s] == k else 1

    def rows(self) -> list[tuple[int, int]]:
        """The distinct (round, phase) an agent records, in order."""
        out = []
        for k, _, s in self.columns:
            kp = (k, self.phase(k, s))
            if not out or out[-1] != kp:
                out.append(kp)
        return out

    def to_dict(self) -> dict:
        return {"sample": self.sample, "delay": self.delay, "loss": self.loss, "seed": self.seed,
                "rounds": self.rounds}


def make_schedule(p: Problem, *, sample: float, delay: int = 0, loss: float = 0.0, seed=None,
                  times=(), max_columns: int = 2400, dt: float | None = None) -> Schedule:
    """Check the execution options and lay out the rounds and the output columns as
    :func:`edopt.run.sampled.simulate_sampled` does (OptionError naming the option).

    ``dt`` is the output grid step [s] (rounded to whole samples; default the horizon over
    ``max_columns``).  A ``seed`` of None draws fresh entropy, recorded in the schedule so
    every process (and a repeated run) uses the same draws.
    """
    h = check_options(sample, delay, loss, seed)
    d, loss = int(delay), float(loss)
    seed_given = seed is not None
    seed = int(seed) if seed_given else int(np.random.SeedSequence().entropy)
    times = sorted(float(t) for t in times)
    for t in times:
        if not 0 <= t <= p.horizon:
            raise OptionError(f"output time t = {t!r} outside [0, horizon = {p.horizon!r}]")
    dt = p.horizon / max_columns if dt is None else float(dt)
    if not (math.isfinite(dt) and dt > 0):
        raise OptionError(f"dt must be a finite number > 0, found {dt!r}")
    K = sample_index(p.horizon, h)
    if K < 1:
        raise OptionError(f"sample: the horizon {p.horizon:g} s has no sample step")
    bounds = sample_bounds(p.segments, p.horizon, h)
    stride = max(int(round(dt / h)), 1)
    cols = tuple((int(k), float(t), int(s)) for k, t, s in output_columns(bounds, stride, times, h))
    return Schedule(h, d, loss, seed, K, tuple(bounds[1:-1]), cols, seed_given)



def segment_rows(p: Problem, ch: Channels, sp_, h: float) -> dict[str, dict]:
    """Each agent's part of one segment's step (:meth:`edopt.run.kernel.SegmentStep.folded`,
    the h-folded coefficients :func:`~edopt.run.sampled.simulate_sampled` steps with), by
    agent id.

    Coefficients are lists of [source, coefficient] in the sampled model's summation order
    (sender state index), so an agent's sums round as the sparse products do.
    """
    F = SegmentStep(p, ch, sp_).folded(h)
    n = p.n
    lam_d, chi_d = F.lam_in, F.chi_in
    ug_d, ref_d = F.ug_in, F.ref_in
    h_lam, h_g = F.lam_self, F.g
    h_chi, h_pm, h_ug = F.chi_self, F.pm_self, F.ug_self

    def row(pat, data, r, name):
        a, b = pat["indptr"][r], pat["indptr"][r + 1]
        return [[name(int(c)), float(v)] for c, v in zip(pat["indices"][a:b], data[a:b])]

    dgn = lambda i: dg_aid(p, i)  # noqa: E731
    out = {}
    flex_of = {int(f): j for j, f in enumerate(p.flexible)}
    for i in range(n):
        r = {"lam_self": float(h_lam[i]), "lam_in": row(ch.lam, lam_d, i, dgn),
             "g": float(h_g[i])}
        if i in flex_of:
            j = flex_of[i]
            r.update(pm_self=float(h_pm[j]), chi_in=row(ch.chi, chi_d, n + j, dgn))
        else:
            r.update(chi_self=float(h_chi[i]), chi_in=row(ch.chi, chi_d, i, dgn))
        out[dg_aid(p, i)] = r
    for k in range(p.mu):
        out[ug_aid(p, k)] = {"ug_self": float(h_ug[k]),
                             "ug_in": row(ch.ug, ug_d, k, lambda c: ug_aid(p, c)),
                             "ref_in": row(ch.ref, ref_d, k, relay_src)}
    return out


def build_specs(p: Problem, plan, sched: Schedule) -> dict[str, dict]:
    """Every agent's local data (JSON-safe), from the problem and the plan.

    An agent gets only what it needs: its own parameters and initial state, its rows of
    the step in force at t = 0, who it hears and who hears it.  The VPP gets every
    segment's rows, which it sends at the events.
    """
    ids = agent_ids(p)
    init = p.initial
    h = sched.sample
    ch = Channels(p)
    out_links: dict[str, list] = {a: [] for a in ids}
    in_links: dict[str, list[str]] = {a: [] for a in ids}
    for r, s in links(p):
        if s.startswith(VPP + "/"):
            out_links[VPP].append([r, int(s.split("/", 1)[1])])
        else:
            out_links[s].append(r)
        in_links[r].append(s)
    flex_of = {int(f): j for j, f in enumerate(p.flexible)}
    seg_rows = [segment_rows(p, ch, sp_, h) for sp_ in plan.segments]
    specs: dict[str, dict] = {}
    member = membership(plan)
    common = {"schedule": sched.to_dict(), "event_rounds": list(sched.event_rounds)}
    if member is not None:
        common["membership"] = member
    inv2a = 1.0 / (2 * p.alpha)
    binv = p.beta * inv2a  # as the sampled model rounds them
    for i in range(p.n):
        a = dg_aid(p, i)
        s = {**common, "aid": a, "role": "dg", "inv2a": float(inv2a[i]),
             "binv": float(binv[i]), "p_min": float(p.p_min[i]), "p_max": float(p.p_max[i]),
             "lam": float(init.lam[i]), "chi": float(init.chi[i]), "load": float(p.load[i]),
             "rows": seg_rows[0][a], "in": in_links[a], "out": out_links[a]}
        if member is not None:
            s.update(own_subgrid=int(p.dg_subgrid[i]), src_subgrid=_src_subgrids(p, in_links[a]))
        if i in flex_of:
            j = flex_of[i]
            s.update(role="flex", subgrid=j, P_M=float(init.P_M[j]))
        specs[a] = s
    for k in range(p.mu):
        a = ug_aid(p, k)
        specs[a] = {**common, "aid": a, "role": "ug", "P_UG": float(init.P_UG[k]),
                    "rows": seg_rows[0][a], "in": in_links[a], "out": out_links[a]}
        if member is not None:
            specs[a]["src_subgrid"] = _src_subgrids(p, in_links[a])
    events = []
    for s_idx in range(1, len(plan.segments)):
        seg = plan.segments[s_idx].segment
        per = {}
        for i in range(p.n):
            per[dg_aid(p, i)] = {"load": float(seg.loads[i]), "rows": seg_rows[s_idx][dg_aid(p, i)]}
        if member is not None:
            _membership_events(p, plan.segments[s_idx - 1].segment, seg, per)
        for k in range(p.mu):
            per[ug_aid(p, k)] = {"rows": seg_rows[s_idx][ug_aid(p, k)]}
        events.append({"round": sched.event_rounds[s_idx - 1], "agents": per})
    specs[VPP] = {**common, "aid": VPP, "role": "vpp",
                  "flexible": [dg_aid(p, int(f)) for f in p.flexible],
                  "events": events, "agents": [a for a in ids if a != VPP],
                  "in": [], "out": out_links[VPP]}
    return specs



# ----------------------------------------------------------------------------- plug and play
def membership(plan) -> list | None:
    """Per segment, which subgrids are in the scheme (a list of m booleans, or None for
    all): None when every subgrid is in every segment (no ``subgrid_join``/``leave``)."""
    segs = [sp_.segment for sp_ in plan.segments]
    if not any(s.partial for s in segs):
        return None
    return [None if s.active is None else [bool(a) for a in s.active] for s in segs]


def sends(member, event_rounds, j: int, r: int) -> bool:
    """Whether subgrid j's agents send the data of round r (and its flexible agent meters
    P_M,j[r], which the VPP relays).

    A subgrid sends while it is in the scheme, and once more at the first round of a
    segment it is out of (its leave round, or round 0 when it is absent at t = 0): the
    state it is frozen at, so that its out-neighbours hold that state when it rejoins, as
    the sampled model's receivers do (its frozen state is what they receive, with weight 0,
    while it is out).  Out of the scheme, it is silent.
    """
    if member is None or j is None:
        return True
    s = int(np.searchsorted(np.asarray(event_rounds, int), r, side="right"))
    act = member[s]
    if act is None or act[j]:
        return True
    start = 0 if s == 0 else event_rounds[s - 1]
    was_in = s == 0 or member[s - 1] is None or member[s - 1][j]
    return r == start and was_in


def _src_subgrids(p: Problem, sources) -> dict[str, int]:
    """In-source → its subgrid (DG agents and the VPP's relays ``vpp/j``; a UG is in every
    segment, so it is not listed)."""
    sub = {dg_aid(p, i): int(p.dg_subgrid[i]) for i in range(p.n)}
    out = {}
    for s in sources:
        if s.startswith(VPP + "/"):
            out[s] = int(s.split("/", 1)[1])
        elif s in sub:
            out[s] = sub[s]
    return out


def _membership_events(p: Problem, prev, seg, per: dict) -> None:
    """The membership part of each DG agent's event data (in ``per``, by agent id): whether
    it is in the scheme after the event, whether its load step is injected (only when its
    subgrid is in the scheme on both sides, :func:`edopt.run.loop.step_membership`), and at
    a join the hand-over rule (``conserve``: the followers send their terms to their
    flexible agent, which sets P_M,j; :class:`edopt.design.plug.Handover`)."""
    on_prev = np.ones(p.m, bool) if prev.active is None else np.asarray(prev.active, bool)
    on = np.ones(p.m, bool) if seg.active is None else np.asarray(seg.active, bool)
    joined = set(seg.joined)
    for i in range(p.n):
        j = int(p.dg_subgrid[i])
        d = per[dg_aid(p, i)]
        d.update(active=bool(on[j]), inject=bool(on[j] and on_prev[j]))
        if j in joined:
            d["join"] = seg.handover
            flex = int(p.flexible[j])
            if i == flex:
                d["terms_from"] = [dg_aid(p, int(q)) for q in np.flatnonzero(p.dg_subgrid == j)]
            else:
                d["flex"] = dg_aid(p, flex)
