"""The scheme run as message-passing agents (mango-agents), in one process or across many.

Every agent holds only its own state and the last values it received from its
in-neighbours, and updates by forward Euler of its own equation every sample h: the
*sampled* execution model of :mod:`edopt.sampled` (issue 13) run round by round, with real
messages.  :func:`edopt.sampled.simulate_sampled` is the specification: with the same
sample, delay, loss and seed, :func:`run_agents` computes the same numbers (the tests
compare them to 1e-9; in practice they agree bit for bit, as every agent's coefficients
are the sampled model's own, :class:`edopt.sampled._Segment`, and it sums its in-neighbours
in the same order).

Roles (one agent class each):

- :class:`DGAgent` (a follower): λ_i and χ_i (eqs. (MC0), (pm2)); its DG's output
  P_i = clip((λ_i − β_i)/2α_i, p_min, p_max).
- :class:`FlexibleAgent`: the flexible DG's λ_f (eqs. (MC), (ci1)), χ_f (constant: its row
  of L̃ is zero) and the subgrid's exchange power P_M,j (eq. (ER1)).
- :class:`UGAgent`: P_UG,k (eqs. (agg), (ci2)).
- :class:`VPPAgent`: relays the flexible agents' P_M,j to the pinned UG agents (the
  reference W_kᵀ P_M of eq. (ci2), which the UG agent forms with its column of W) and runs
  the event schedule: at an event it sends every agent its new local data (load, tariff
  W_jρ, its rows of the closed loop) from the plan.

**Rounds.**  Round k maps x[k] to x[k+1] (t_k = k·h).  Data messages (one per link per
round; :func:`links`): a DG agent sends (λ_i, χ_i) to its intra-cluster out-neighbours
(one packet carries both), a flexible agent also λ_f to the flexible agents that hear it
on 𝒜, a UG agent P_UG,k to its out-neighbours on G; the flexible agents meter P_M,j[k] to
the VPP (not delayed, not lost) and the VPP relays each P_M,j[k] to each pinned UG k as
its own message (link (k, j), delayed and lossy like any other).  The message sent at
round r is used from round r + d on (delay d ≥ 0 whole samples); an agent's own state is
always current.  Before round 0 every agent sends its initial values once (``hello``), so
a receiver's memory starts at x[0] (the sampled model's constant initial history).  The
tariff W_jρ of a pinned flexible agent is *not* a message: it is local data, delivered
with the events (as in :mod:`edopt.sampled`).  The VPP's event messages are control
messages (reliable, in force at their round).

**Loss rule** (the sampled model's, bit for bit): the links are those of
:func:`links`, in that order (intra-cluster edges in file order, 𝒜's edges, G's edges,
then (pinned UG k, subgrid j) for each pinned k and every j); at every step k = 0 … K − 1
one call ``random_raw(L)`` of ``numpy.random.PCG64(numpy.random.SeedSequence(seed))``
decides the messages *used* at step k (sent at round k − d): lost where the raw draw is
below p·2⁶⁴.  In ``sim`` the draws decide inside mango's communication simulation (the
receiver never knows); over TCP the rule is *emulated*: every process evaluates the same
draws, a sender does not send a lost message and its receiver does not wait for it (a
real deployment would wait up to a deadline).

**Limits.**  The estimator integrates its DG's actual output change per step,
ΔP_i = P_i[k+1] − P_i[k] of the clipped outputs (a saturated DG has ΔP_i = 0).

**Events** take effect at the first sample at or after the event time, the run ends at
the first sample at or after the horizon, and the output columns are those of
:func:`edopt.sampled.simulate_sampled` (the same times, the same labels).

Transports: ``sim`` runs every agent in one :func:`mango.create_world` simulation world
(external clock, one tick per round, no sockets, deterministic); ``tcp`` runs N OS
processes with one mango TCP container each on 127.0.0.1 (free ports), synchronous rounds
(an agent waits for the messages it needs, with a timeout); ``serve`` starts one host's
containers from an address file, for runs across machines.
"""
from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import OptionError, ProblemError, SimulationError
from ...model.problem import Problem

__all__ = ["Schedule", "AgentRun", "AgentFault", "links", "loss_mask", "make_schedule",
           "build_specs", "run_agents", "serve", "read_address_file", "VPP"]

logger = logging.getLogger("edopt.agents")

#: The VPP agent's id.
VPP = "vpp"
#: Default seconds an agent waits for a message before the run stops.
DEFAULT_TIMEOUT = 10.0
#: Seconds the first round may wait (other processes are still starting).
STARTUP_TIMEOUT = 60.0


def _import_mango():
    try:
        import mango
    except ImportError as exc:  # pragma: no cover - the extra is missing
        raise OptionError("edopt agents needs mango-agents: pip install 'edopt[agents]'") from exc
    return mango


# ----------------------------------------------------------------------------- structure
def dg_aid(p: Problem, i: int) -> str:
    return f"dg:{p.dg_names[i]}"


def ug_aid(p: Problem, k: int) -> str:
    return f"ug:{p.ug_names[k]}"


def relay_src(j: int) -> str:
    """The source name of the VPP's relay of P_M,j (a UG agent's memory key)."""
    return f"{VPP}/{int(j)}"


def agent_ids(p: Problem) -> list[str]:
    """Every agent id in agent-index order: DGs (file order), UGs, the VPP."""
    return [dg_aid(p, i) for i in range(p.n)] + [ug_aid(p, k) for k in range(p.mu)] + [VPP]


def links(p: Problem) -> list[tuple[str, str]]:
    """The lossy data links (receiver, source), in the order of the loss draws.

    The links of :mod:`edopt.sampled` (``_Channels``): the intra-cluster edges in file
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
    below ``loss``·2⁶⁴ (exactly the draws of :func:`edopt.sampled.simulate_sampled`).
    """
    if loss <= 0 or n_links == 0:
        return np.zeros((rounds, n_links), bool)
    bitgen = np.random.PCG64(np.random.SeedSequence(seed))
    lost_below = np.uint64(min(int(loss * 2.0 ** 64), 2 ** 64 - 1))
    out = np.empty((rounds, n_links), bool)
    for r in range(rounds):
        np.less(bitgen.random_raw(n_links), lost_below, out=out[r])
    return out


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
    :func:`edopt.sampled.simulate_sampled` does (OptionError naming the option).

    ``dt`` is the output grid step [s] (rounded to whole samples; default the horizon over
    ``max_columns``).  A ``seed`` of None draws fresh entropy, recorded in the schedule so
    every process (and a repeated run) uses the same draws.
    """
    from ..kernel import check_options, output_columns, sample_bounds, sample_index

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


# ----------------------------------------------------------------------------- the specs
def _segment_rows(p: Problem, ch, sp_, h: float) -> dict[str, dict]:
    """Each agent's part of one segment's step (:class:`edopt.sampled._Segment`, with h
    folded in exactly as :func:`~edopt.sampled.simulate_sampled` folds it), by agent id.

    Coefficients are lists of [source, coefficient] in the sampled model's summation order
    (sender state index), so an agent's sums round as the sparse products do.
    """
    from ..kernel import SegmentStep

    S = SegmentStep(p, ch, sp_)
    n = p.n
    lam_d, chi_d = h * S.lam_data, h * S.chi_data
    ug_d, ref_d = h * S.ug_data, h * S.ref_data
    h_lam, h_g = 1.0 + h * S.lam_loc, h * S.g_lam
    h_chi, h_pm, h_ug = 1.0 + h * S.chi_loc, h * S.pm_loc, 1.0 + h * S.ug_loc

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
    from ..kernel import Channels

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
    seg_rows = [_segment_rows(p, ch, sp_, h) for sp_ in plan.segments]
    specs: dict[str, dict] = {}
    common = {"schedule": sched.to_dict(), "event_rounds": list(sched.event_rounds)}
    inv2a = 1.0 / (2 * p.alpha)
    binv = p.beta * inv2a  # as the sampled model rounds them
    for i in range(p.n):
        a = dg_aid(p, i)
        s = {**common, "aid": a, "role": "dg", "inv2a": float(inv2a[i]),
             "binv": float(binv[i]), "p_min": float(p.p_min[i]), "p_max": float(p.p_max[i]),
             "lam": float(init.lam[i]), "chi": float(init.chi[i]), "load": float(p.load[i]),
             "rows": seg_rows[0][a], "in": in_links[a], "out": out_links[a]}
        if i in flex_of:
            j = flex_of[i]
            s.update(role="flex", subgrid=j, P_M=float(init.P_M[j]))
        specs[a] = s
    for k in range(p.mu):
        a = ug_aid(p, k)
        specs[a] = {**common, "aid": a, "role": "ug", "P_UG": float(init.P_UG[k]),
                    "rows": seg_rows[0][a], "in": in_links[a], "out": out_links[a]}
    events = []
    for s_idx in range(1, len(plan.segments)):
        seg = plan.segments[s_idx].segment
        per = {}
        for i in range(p.n):
            per[dg_aid(p, i)] = {"load": float(seg.loads[i]), "rows": seg_rows[s_idx][dg_aid(p, i)]}
        for k in range(p.mu):
            per[ug_aid(p, k)] = {"rows": seg_rows[s_idx][ug_aid(p, k)]}
        events.append({"round": sched.event_rounds[s_idx - 1], "agents": per})
    specs[VPP] = {**common, "aid": VPP, "role": "vpp",
                  "flexible": [dg_aid(p, int(f)) for f in p.flexible],
                  "events": events, "agents": [a for a in ids if a != VPP],
                  "in": [], "out": out_links[VPP]}
    return specs


# ----------------------------------------------------------------------------- faults
class AgentFault(SimulationError):
    """An agent waited longer than the timeout: who waited, at which round, for whom."""

    def __init__(self, aid: str, round_: int, missing: list[str], what: str = "data"):
        self.aid, self.round, self.missing, self.what = aid, round_, list(missing), what
        super().__init__(f"agent {aid} waited at round {round_} for {what} from "
                         + ", ".join(missing))

    def to_dict(self) -> dict:
        return {"agent": self.aid, "round": self.round, "missing": self.missing, "what": self.what}


class _Reject(Exception):
    """A received message that is malformed or unexpected (logged and dropped)."""


def _finite(v, key):
    """A number (a diverging run's inf or nan is still the sender's state: carried, so the
    verification can name the divergence instead of a timeout)."""
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        raise _Reject(f"value {key!r} is not a number: {v!r}")
    return float(v)


def _dot(pairs, mem, key) -> float:
    """Σ c·value over [source, c] in order, starting from 0.0 (as a CSR row product)."""
    acc = 0.0
    for s, c in pairs:
        acc += c * mem[s][key]
    return acc


# ----------------------------------------------------------------------------- agents
def _agent_base():
    mango = _import_mango()

    class SchemeAgent(mango.Agent):
        """What every role shares: memory of in-neighbours, the two drivers, checks."""

        def __init__(self, spec: dict, *, lossy: dict, mask: np.ndarray, mode: str,
                     addresses=None, timeout: float = DEFAULT_TIMEOUT):
            super().__init__()
            self.spec = spec
            sch = spec["schedule"]
            self.K, self.d, self.h = sch["rounds"], sch["delay"], sch["sample"]
            self.in_links, self.out_links = list(spec["in"]), list(spec["out"])
            self.lossy, self.mask = lossy, mask  # (receiver, source) -> column; (K, L) bool
            self.mode, self.addresses, self.timeout = mode, addresses or {}, timeout
            self.event_rounds = list(spec["event_rounds"])
            self.ev = 0  # index of the next event
            self.mem: dict[str, dict] = {}
            self.mem_round: dict[str, int] = {}
            self.buffer: dict[tuple[str, int], dict] = {}
            self.control: dict[int, dict] = {}
            self.history: list[list] = []
            self.record_at = {}
            self.sent = self.lost = self.dropped = 0
            self.k = 0
            self.fault: AgentFault | None = None
            self.host, self.codec = None, None  # tcp: this process's host name and codec
            self.finished = False
            self._arrived = None
            self.done = None

        # ---------------------------------------------------------- plumbing
        def addr_of(self, aid):
            if self.mode == "sim":
                from mango import AgentAddress
                return AgentAddress(self.context.addr, aid)
            return self.addresses[aid]

        def on_ready(self):
            self._arrived = asyncio.Event()
            self.done = asyncio.get_running_loop().create_future()
            if self.mode == "tcp":
                self.schedule_instant_task(self._drive_tcp())

        def lost_at(self, receiver, source, r) -> bool:
            """The seeded loss rule: the message of round r on link (receiver, source) is
            lost when the draw of step r + d says so (hellos are never lost)."""
            if r < 0 or r + self.d >= self.K:
                return False
            col = self.lossy.get((receiver, source))
            return bool(self.mask[r + self.d, col]) if col is not None else False

        async def _send(self, content, receiver, count=True):
            """Send; over TCP retry a refused connection until the startup deadline.
            ``count``: a message of the scheme (the final reports are not)."""
            if self.mode == "sim":
                await self.send_message(content, self.addr_of(receiver))
                self.sent += count
                return
            deadline = time.monotonic() + STARTUP_TIMEOUT
            while True:
                ok = await self.send_message(content, self.addr_of(receiver))
                if ok:
                    self.sent += count
                    return
                if time.monotonic() > deadline:
                    logger.warning("%s: could not reach %s; message dropped", self.aid, receiver)
                    return
                await asyncio.sleep(0.05)

        async def send_data(self, r: int):
            """The messages of round r (r = −1: hello) to every out-neighbour."""
            if r >= 0 and r + self.d > self.K - 1:
                return  # never used: it would arrive after the last round
            v = self.values()
            for receiver in self.out_links:
                if self.mode == "tcp" and self.lost_at(receiver, self.aid, r):
                    self.lost += 1  # emulated loss: not sent, not waited for
                    continue
                await self._send({"type": "data", "k": r, "v": v}, receiver)

        # ---------------------------------------------------------- receiving
        def handle_message(self, content, meta):
            try:
                self.accept(content, meta)
            except _Reject as exc:
                self.dropped += 1
                logger.warning("%s: dropped a message from %r: %s", self.aid,
                               meta.get("sender_id") if isinstance(meta, dict) else None, exc)
            if self._arrived is not None:
                self._arrived.set()

        def accept(self, content, meta):
            if not isinstance(content, dict):
                raise _Reject(f"content is not an object: {type(content).__name__}")
            kind = content.get("type")
            sender = meta.get("sender_id")
            k = content.get("k")
            if not isinstance(k, int) or isinstance(k, bool) or not -1 <= k <= self.K:
                raise _Reject(f"round {k!r} is not a round of this run")
            if kind == "data":
                src = sender
                if sender == VPP and "j" in content:  # the VPP's relay of P_M,j
                    j = content["j"]
                    if not isinstance(j, int) or isinstance(j, bool):
                        raise _Reject(f"relay index {j!r} is not a subgrid")
                    src = relay_src(j)
                if src not in self.in_links:
                    raise _Reject(f"{src!r} is not an in-neighbour")
                v = content.get("v")
                if not isinstance(v, dict):
                    raise _Reject("values missing")
                vals = {key: _finite(v.get(key), key) for key in self.expects(src)}
                if self.mode == "sim":
                    if k >= 0 and k != round(self.context.clock.time) - self.d:
                        raise _Reject(f"round {k} arrived at tick {self.context.clock.time:g}")
                    self.remember(src, k, vals)
                else:
                    self.buffer[(src, k)] = vals
            elif kind == "event":
                if sender != VPP:
                    raise _Reject(f"event from {sender!r}, not the VPP")
                if not isinstance(content.get("data"), dict):
                    raise _Reject("event without data")
                self.control[k] = content["data"]
            elif kind == "finish":
                if sender != VPP:
                    raise _Reject(f"finish from {sender!r}, not the VPP")
                self.finished = True
            else:
                self.accept_other(kind, sender, content)

        def accept_other(self, kind, sender, content):
            raise _Reject(f"unexpected message type {kind!r}")

        def remember(self, src, k, vals):
            if k > self.mem_round.get(src, -2):
                self.mem[src], self.mem_round[src] = vals, k

        def expects(self, src) -> tuple[str, ...]:
            raise NotImplementedError

        async def wait_for(self, ready, missing, what, round_, timeout):
            """Wait until ready() (TCP): AgentFault naming missing() after ``timeout``."""
            deadline = time.monotonic() + timeout
            while not ready():
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AgentFault(self.aid, round_, missing(), what)
                self._arrived.clear()
                try:
                    await asyncio.wait_for(self._arrived.wait(), left)
                except asyncio.TimeoutError:
                    pass

        async def wait_inputs(self, r, round_, timeout):
            """Every non-lost message of round r from the in-neighbours, into memory."""
            need = [s for s in self.in_links if not self.lost_at(self.aid, s, r)]
            await self.wait_for(lambda: all((s, r) in self.buffer for s in need),
                                lambda: [s for s in need if (s, r) not in self.buffer],
                                f"round-{r} data", round_, timeout)
            for s in need:
                self.remember(s, r, self.buffer.pop((s, r)))

        # ---------------------------------------------------------- recording
        def record(self, k, phase):
            self.history.append([k, phase, *self.state()])

        def record_round(self, k, event_here):
            """Record x[k] if the schedule asks; at an event: before, apply, after."""
            want = self.record_at.get(k, ())
            if event_here:
                if 0 in want:
                    self.record(k, 0)
                self.apply_event(self.control.pop(k))
                self.ev += 1
            if 1 in want:
                self.record(k, 1)

        def _event_due(self, k):
            return self.ev < len(self.event_rounds) and self.event_rounds[self.ev] == k

        # ---------------------------------------------------------- drivers
        async def tick(self):
            """sim: one tick per round; tick k computes x[k] (k >= 1), then sends round k."""
            k = self.k
            if k > self.K:
                return
            if k == 0:
                await self.send_data(-1)
            else:
                self.step()
            ev = self._event_due(k)
            if ev and k not in self.control:
                raise SimulationError(f"{self.aid}: the VPP's event for round {k} is missing")
            self.record_round(k, ev)
            if k < self.K:
                await self.after_state(k)
                await self.send_data(k)
            self.k = k + 1
            if self.k > self.K and not self.done.done():
                self.done.set_result(True)

        async def _drive_tcp(self):
            try:
                await self.send_data(-1)
                await self.wait_for(lambda: all((s, -1) in self.buffer for s in self.in_links),
                                    lambda: [s for s in self.in_links if (s, -1) not in self.buffer],
                                    "hello", -1, STARTUP_TIMEOUT + self.timeout)
                for s in self.in_links:
                    self.remember(s, -1, self.buffer.pop((s, -1)))
                for k in range(self.K + 1):
                    self.k = k
                    ev = self._event_due(k)
                    if ev:
                        await self.wait_for(lambda: k in self.control, lambda: [VPP],
                                            "event", k, self.timeout)
                    self.record_round(k, ev)
                    if k == self.K:
                        break
                    await self.after_state(k)
                    await self.send_data(k)
                    r = k - self.d
                    if r >= 0:
                        await self.wait_inputs(r, k, self.timeout)
                    self.step()
                self.k = self.K + 1
                await self.finish_tcp()
                if not self.done.done():
                    self.done.set_result(True)
            except AgentFault as exc:
                self.fault = exc
                if not self.done.done():
                    self.done.set_result(False)
            except Exception as exc:  # never leave the run hanging
                logger.exception("%s failed", self.aid)
                self.fault = AgentFault(self.aid, self.k, [], f"its own update ({exc})")
                if not self.done.done():
                    self.done.set_result(False)

        async def finish_tcp(self):
            await self._send({"type": "report", "k": self.K, "rows": self.history,
                              "sent": self.sent, "lost": self.lost, "dropped": self.dropped,
                              "host": self.host, "malformed": type(self.codec).malformed},
                             VPP, count=False)
            await self.wait_for(lambda: self.finished, lambda: [VPP], "finish", self.K,
                                self.timeout)

        async def after_state(self, k):
            """Hook after x[k] is final (flexible agents meter P_M,j[k] to the VPP)."""

        # role hooks
        def state(self) -> list[float]:
            raise NotImplementedError

        def values(self) -> dict:
            raise NotImplementedError

        def step(self):
            raise NotImplementedError

        def apply_event(self, data):
            raise NotImplementedError

    return SchemeAgent


_CLASSES: dict = {}


def _classes():
    if _CLASSES:
        return _CLASSES
    Base = _agent_base()

    class DGAgent(Base):
        """A follower DG agent: λ_i (eq. (MC0)) and χ_i (eq. (pm2)).

        One step (:func:`edopt.sampled.simulate_sampled`): λ⁺ = (1 − hK1 deg_i) λ_i
        + Σ hK1 λ_l; P⁺ = clip(λ⁺/2α − β/2α, p_min, p_max); χ⁺ = (1 − hK2 deg_i) χ_i
        + Σ hK2 χ_l − (P⁺ − P) (the estimator integrates the actual output change).
        """

        def __init__(self, spec, **kw):
            super().__init__(spec, **kw)
            s = spec
            self.inv2a, self.binv = s["inv2a"], s["binv"]
            self.lo, self.hi = s["p_min"], s["p_max"]
            self.lam, self.chi, self.load = s["lam"], s["chi"], s["load"]
            self.P = self.output(self.lam)
            self.set_rows(s["rows"])
            # χ_i of the last d rounds (in flight to its out-neighbours; before round 0 the
            # initial χ_i): recorded so the invariant can count the mass in flight
            self.flight = [self.chi] * self.d

        def set_rows(self, r):
            self.lam_self, self.lam_in, self.g = r["lam_self"], r["lam_in"], r["g"]
            self.chi_self, self.chi_in = r.get("chi_self", 1.0), r["chi_in"]

        def output(self, lam) -> float:
            P = lam * self.inv2a - self.binv
            return self.lo if P < self.lo else self.hi if P > self.hi else P

        def expects(self, src):
            return ("lam", "chi")

        def values(self):
            return {"lam": self.lam, "chi": self.chi}

        def state(self):
            return [self.lam, self.chi, self.in_flight()]

        def in_flight(self) -> float:
            return float(sum(self.flight)) if self.flight else 0.0

        def lam_step(self) -> float:
            """λ⁺ and, as a side effect, the output change ΔP (returned by dP)."""
            if self.flight:
                self.flight = self.flight[1:] + [self.chi]
            lam_n = self.lam_self * self.lam + _dot(self.lam_in, self.mem, "lam") + self.g
            P_n = self.output(lam_n)
            self.dP, self.P = P_n - self.P, P_n
            return lam_n

        def step(self):
            lam_n = self.lam_step()
            self.chi = self.chi_self * self.chi + _dot(self.chi_in, self.mem, "chi") - self.dP
            self.lam = lam_n

        def apply_event(self, data):
            dd = data["load"] - self.load
            self.load = data["load"]
            self.chi += dd  # a follower's local injection of its load step
            self.set_rows(data["rows"])

    class FlexibleAgent(DGAgent):
        """A subgrid's flexible agent: λ_f (eqs. (MC), (ci1)), χ_f, P_M,j (eq. (ER1)).

        λ⁺ = (1 − hK1(1 + b_j)) λ_f + Σ hK1 w_fl/ρ λ_l + hK1 b_j W_jρ (the tariff is local
        data, from the plan); χ_f stays (its row of L̃ is zero); P_M⁺ = P_M − hK2 deg_f χ_f
        + Σ hK2 χ_l − ΔP_f.
        """

        def __init__(self, spec, **kw):
            super().__init__(spec, **kw)
            self.P_M, self.j = spec["P_M"], spec["subgrid"]

        def set_rows(self, r):
            super().set_rows(r)
            self.pm_self = r["pm_self"]

        def state(self):
            return [self.lam, self.chi, self.P_M, self.in_flight()]

        def step(self):
            lam_n = self.lam_step()
            self.P_M = (self.P_M + self.chi * self.pm_self + _dot(self.chi_in, self.mem, "chi")
                        - self.dP)
            self.lam = lam_n

        def apply_event(self, data):
            dd = data["load"] - self.load
            self.load = data["load"]
            self.P_M += dd  # the flexible agent's local injection into P_M,j
            self.set_rows(data["rows"])

        async def after_state(self, k):
            await self._send({"type": "meter", "k": k, "P_M": self.P_M}, VPP)

    class UGAgent(Base):
        """A UG agent: P_UG,k (eqs. (agg), (ci2)).

        P⁺ = (1 − hK2(1 + h_k)) P_UG,k + Σ hK2 r_kl/ρ(G) P_UG,l + Σ_j hK2 h_k W_jk P_M,j,
        the last sum over the VPP's relays of P_M,j (its own column of W, from the plan).
        """

        def __init__(self, spec, **kw):
            super().__init__(spec, **kw)
            self.P = spec["P_UG"]
            self.set_rows(spec["rows"])

        def set_rows(self, r):
            self.ug_self, self.ug_in, self.ref_in = r["ug_self"], r["ug_in"], r["ref_in"]

        def expects(self, src):
            return ("P_M",) if src.startswith(VPP + "/") else ("P_UG",)

        def values(self):
            return {"P_UG": self.P}

        def state(self):
            return [self.P]

        def step(self):
            nb = _dot(self.ug_in, self.mem, "P_UG") + _dot(self.ref_in, self.mem, "P_M")
            self.P = self.ug_self * self.P + nb

        def apply_event(self, data):
            self.set_rows(data["rows"])

    class VPPAgent(Base):
        """The VPP: meters P_M, relays P_M,j to the pinned UGs, sends the events."""

        def __init__(self, spec, **kw):
            super().__init__(spec, **kw)
            self.flexible = list(spec["flexible"])
            self.events = list(spec["events"])
            self.meter: dict[int, dict[str, float]] = {}
            self.vround = 0  # the next round whose relays the VPP sends
            self.P_M = None
            self.reports: dict[str, dict] = {}
            self.others = list(spec["agents"])

        def expects(self, src):
            return ()

        def state(self):
            return []

        async def send_data(self, r: int):
            """Round r's relays: P_M,j[r] to each pinned UG k, one message per (k, j)."""
            if r >= 0 and r + self.d > self.K - 1:
                return
            for receiver, j in self.out_links:
                if self.mode == "tcp" and self.lost_at(receiver, relay_src(j), r):
                    self.lost += 1
                    continue
                await self._send({"type": "data", "k": r, "j": j,
                                  "v": {"P_M": float(self.P_M[j])}}, receiver)

        def accept_other(self, kind, sender, content):
            if kind == "meter":
                if sender not in self.flexible:
                    raise _Reject(f"meter reading from {sender!r}, not a flexible agent")
                self.meter.setdefault(content["k"], {})[sender] = _finite(content.get("P_M"), "P_M")
                if self.mode == "sim":
                    self.schedule_instant_task(self._advance_sim())
            elif kind == "report":
                if sender not in self.others:
                    raise _Reject(f"report from unknown agent {sender!r}")
                if not isinstance(content.get("rows"), list):
                    raise _Reject("report without rows")
                self.reports[sender] = content
            else:
                raise _Reject(f"unexpected message type {kind!r}")

        def _metered(self, k):
            got = self.meter.get(k, {})
            return len(got) == len(self.flexible)

        async def vpp_round(self, k):
            """Round k of the VPP: P_M[k] is metered; relay it and send the event messages
            for round k + 1."""
            got = self.meter.pop(k)
            self.P_M = np.array([got[a] for a in self.flexible])
            if k == 0:
                await self.send_data(-1)  # hello: P_M[0]
            await self.send_data(k)
            nxt = k + 1
            if self.ev < len(self.event_rounds) and self.event_rounds[self.ev] == nxt:
                ev = self.events[self.ev]
                for a in self.others:
                    await self._send({"type": "event", "k": nxt, "data": ev["agents"][a]}, a)
                self.ev += 1

        async def _advance_sim(self):
            while self.vround < self.K and self._metered(self.vround):
                k = self.vround
                self.vround += 1
                await self.vpp_round(k)
            if self.vround >= self.K and not self.done.done():
                self.done.set_result(True)

        async def tick(self):
            return  # the VPP acts on the meter readings, not on the clock

        async def _drive_tcp(self):
            try:
                for k in range(self.K):
                    self.k = k
                    await self.wait_for(lambda: self._metered(k),
                                        lambda: [a for a in self.flexible
                                                 if a not in self.meter.get(k, {})],
                                        "the meter reading", k,
                                        self.timeout + (STARTUP_TIMEOUT if k == 0 else 0))
                    await self.vpp_round(k)
                self.k = self.K
                await self.wait_for(lambda: len(self.reports) == len(self.others),
                                    lambda: [a for a in self.others if a not in self.reports],
                                    "the final report", self.K, self.timeout)
                for a in self.others:
                    await self._send({"type": "finish", "k": self.K}, a, count=False)
                if not self.done.done():
                    self.done.set_result(True)
            except AgentFault as exc:
                self.fault = exc
                if not self.done.done():
                    self.done.set_result(False)

    _CLASSES.update(dg=DGAgent, flex=FlexibleAgent, ug=UGAgent, vpp=VPPAgent)
    return _CLASSES


def _make_agents(specs: dict, aids, sched: Schedule, p: Problem, mode: str, addresses=None,
                 timeout: float = DEFAULT_TIMEOUT) -> dict:
    L = links(p)
    lossy = {lk: c for c, lk in enumerate(L)}
    mask = loss_mask(len(L), sched.rounds, sched.loss, sched.seed)
    cls = _classes()
    record_at: dict[int, set] = {}
    for k, ph in sched.rows():
        record_at.setdefault(k, set()).add(ph)
    out = {}
    for a in aids:
        ag = cls[specs[a]["role"]](specs[a], lossy=lossy, mask=mask, mode=mode,
                                   addresses=addresses, timeout=timeout)
        ag.record_at = record_at
        out[a] = ag
    return out


# ----------------------------------------------------------------------------- results
@dataclass(frozen=True, eq=False)
class AgentRun:
    """A run of the agents: the trajectory (None when the run failed), counts, the fault."""

    trajectory: object
    transport: str
    processes: int
    messages: int
    lost: int
    dropped: int
    wall_time: float
    schedule: Schedule
    fault: dict | None = None
    partial: dict = field(default_factory=dict)
    run_time: float = 0.0  # the rounds alone (tcp: the slowest process, without its start-up)

    @property
    def ok(self) -> bool:
        return self.fault is None

    def to_dict(self, times=()) -> dict:
        base = {"transport": self.transport, "processes": self.processes,
                "messages": self.messages, "lost": self.lost, "dropped": self.dropped,
                "rounds": self.schedule.rounds, "wall_time": self.wall_time,
                "run_time": self.run_time,
                "execution": self.execution}
        if self.trajectory is None:
            return {"status": "failed", "fault": self.fault, "partial": self.partial, **base}
        d = self.trajectory.to_dict(times)
        d.update(base)
        d["status"] = "ok"
        return d

    @property
    def execution(self) -> dict:
        return {"model": "agents", "transport": self.transport, "processes": self.processes,
                **{k: v for k, v in self.schedule.to_dict().items() if k != "rounds"}}


def _assemble(p: Problem, plan, sched: Schedule, histories: dict[str, list], transport: str,
              wall: float, processes: int):
    """The Trajectory from every agent's recorded rows (the schedule's columns, labelled
    as :func:`edopt.sampled.simulate_sampled` labels them)."""
    from ..dynamics import invariant
    from ..kernel import Channels
    from ..simulate import LIMIT_TOL, SegmentRun, Trajectory

    rows = sched.rows()
    where = {kp: c for c, kp in enumerate(rows)}
    pick = np.array([where[(k, sched.phase(k, s))] for k, _, s in sched.columns], int)
    T = len(sched.columns)
    lam, chi = np.empty((p.n, T)), np.empty((p.n, T))
    PM, PUG = np.empty((p.m, T)), np.empty((p.mu, T))
    flex_of = {int(f): j for j, f in enumerate(p.flexible)}

    def series(aid):
        got = histories[aid]
        if [(r[0], r[1]) for r in got] != rows:
            raise SimulationError(f"agent {aid} recorded other rounds than scheduled")
        return np.array([r[2:] for r in got], float)[pick]

    flight = np.empty((p.n, T))
    for i in range(p.n):
        arr = series(dg_aid(p, i))
        lam[i], chi[i], flight[i] = arr[:, 0], arr[:, 1], arr[:, -1]
        if i in flex_of:
            PM[flex_of[i]] = arr[:, 2]
    for k in range(p.mu):
        PUG[k] = series(ug_aid(p, k))[:, 0]
    time_ = np.array([t for _, t, _ in sched.columns])
    segcol = np.array([s for _, _, s in sched.columns])
    # the invariant with the estimator mass in flight, as edopt.sampled counts it:
    # h K2 Σ_{s=k−d}^{k−1} 𝒬ᵀ(o∘χ[s]) minus its value for the initial history
    o = Channels(p).out_deg
    d = sched.delay
    held = p.Q.T @ (o[:, None] * flight) - d * (p.Q.T @ (o * p.initial.chi))[:, None]
    held *= sched.sample * p.K2
    runs = []
    for sp_ in plan.segments:
        cols = np.flatnonzero(segcol == sp_.segment.index)
        inv = invariant(p, lam[:, cols], chi[:, cols], PM[:, cols], sp_.segment.loads[:, None])
        inv += held[:, cols]
        drift = float(np.max(np.abs(inv - inv[:, :1]), initial=0.0))
        c = cols[-1]
        runs.append(SegmentRun(sp_, drift, np.concatenate([lam[:, c], chi[:, c], PM[:, c], PUG[:, c]])))
    Ph = (lam - p.beta[:, None]) / (2 * p.alpha[:, None])
    sat = np.any((Ph > p.p_max[:, None] + LIMIT_TOL) | (Ph < p.p_min[:, None] - LIMIT_TOL), axis=1)
    ex = {"model": "agents", "transport": transport, "processes": processes,
          **{k: v for k, v in sched.to_dict().items() if k != "rounds"}}
    return Trajectory(p, time_, lam, chi, PM, PUG, tuple(runs), tuple(plan.warnings),
                      f"agents-{transport}", wall, int(sat.sum()), 0, plan, ex)


# ----------------------------------------------------------------------------- sim
def _make_comm(sched: Schedule, p: Problem):
    from mango import CommunicationSimulation, CommunicationSimulationResult, PackageResult

    L = links(p)
    lossy = {lk: c for c, lk in enumerate(L)}
    mask = loss_mask(len(L), sched.rounds, sched.loss, sched.seed)

    class RoundCommunication(CommunicationSimulation):
        """Data messages: delay d ticks, lost by :func:`loss_mask` (row = the step that
        would use them); others reliable, at once."""

        lost = 0

        def calculate_communication(self, current_time, messages):
            res = []
            for m in messages:
                content = m.content[0]
                if isinstance(content, dict) and content.get("type") == "data" \
                        and isinstance(content.get("k"), int) and content["k"] >= 0:
                    src = m.sender_id
                    if src == VPP and isinstance(content.get("j"), int):
                        src = relay_src(content["j"])
                    col = lossy.get((m.receiver_id, src))
                    use = content["k"] + sched.delay
                    gone = bool(mask[use, col]) if col is not None and use < sched.rounds \
                        else False
                    self.lost += gone
                    res.append(PackageResult(reached=not gone, delay_s=float(sched.delay)))
                else:
                    res.append(PackageResult(reached=True, delay_s=0.0))
            return CommunicationSimulationResult(res)

    return RoundCommunication()


async def _run_sim_async(p, plan, sched, specs, inject=None):
    from mango import create_world

    comm = _make_comm(sched, p)
    world = create_world(start_time=0.0, communication_sim=comm, record_messages=False)
    agents = _make_agents(specs, list(specs), sched, p, "sim")
    for aid, ag in agents.items():
        world.register(ag, suggested_aid=aid)
    for ag in agents.values():
        ag.schedule_periodic_task(ag.tick, delay=1.0)  # the clock counts rounds
    async with world:
        await world.step(0.0)  # deliver round 0 (and the hellos) at t = 0
        for k in range(1, sched.rounds + 1):
            if inject is not None:
                await inject(world, k)
            await world.step(1.0)
        histories = {a: ag.history for a, ag in agents.items()}
        sent = world.messages_delivered_count
        dropped = sum(ag.dropped for ag in agents.values())
        for ag in agents.values():
            if ag.k <= ag.K and ag.spec["role"] != "vpp":
                raise SimulationError(f"agent {ag.aid} stopped at round {ag.k}")
    return histories, sent, comm.lost, dropped


# ----------------------------------------------------------------------------- tcp
class _SafeJSONFactory:
    """mango's JSON codec, but undecodable bytes are logged and dropped, never raised."""

    @staticmethod
    def make():
        from mango import JSON
        from mango.messages.message import MangoMessage

        class SafeJSON(JSON):
            malformed = 0

            def decode(self, data):
                try:
                    msg = super().decode(data)
                    if not isinstance(msg, MangoMessage) or not isinstance(msg.meta, dict):
                        raise ValueError("not a mango message")
                    return msg
                except Exception as exc:
                    SafeJSON.malformed += 1
                    logger.warning("dropped a malformed message (%d bytes): %s", len(data), exc)
                    return MangoMessage(None, {"receiver_id": None, "sender_id": None})

        return SafeJSON()


def _free_ports(n: int) -> list[int]:
    socks, ports = [], []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


def read_address_file(path, p: Problem) -> tuple[dict[str, tuple[str, int]], dict[str, str]]:
    """(host name → (ip, port), agent id → host name) from an address file (TOML).

    ``[hosts]`` maps a host name to ``"ip:port"`` (one mango container each); the optional
    ``[agents]`` maps agent names to host names (``dg:NAME``, ``ug:NAME``, ``vpp``, or a
    bare DG/UG name when unambiguous); unlisted agents are spread over the hosts in
    contiguous blocks, in agent order (a subgrid's DGs stay together).
    """
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ProblemError("address file not found", str(path)) from None
    except tomllib.TOMLDecodeError as exc:
        raise ProblemError(f"address file is not TOML: {exc}", str(path)) from None
    hosts_raw = raw.get("hosts")
    if not isinstance(hosts_raw, dict) or not hosts_raw:
        raise ProblemError("[hosts]: at least one host = \"ip:port\" is required", str(path))
    hosts = {}
    for name, val in hosts_raw.items():
        try:
            ip, port = str(val).rsplit(":", 1)
            hosts[name] = (ip, int(port))
        except ValueError:
            raise ProblemError(f"[hosts] {name}: expected \"ip:port\", found {val!r}", str(path)) from None
    ids = agent_ids(p)
    bare = {}
    for a in ids:
        bare.setdefault(a.split(":", 1)[-1], []).append(a)
    placed: dict[str, str] = {}
    for key, host in (raw.get("agents") or {}).items():
        if host not in hosts:
            raise ProblemError(f"[agents] {key}: unknown host {host!r}", str(path))
        if key in ids:
            placed[key] = host
        elif key.lower() == "vpp":
            placed[VPP] = host
        elif len(bare.get(key, [])) == 1:
            placed[bare[key][0]] = host
        else:
            raise ProblemError(f"[agents] {key}: not an agent of problem {p.name!r} (or "
                               "ambiguous: write dg:NAME or ug:NAME)", str(path))
    rest = [a for a in ids if a not in placed]
    names = list(hosts)
    for c, chunk in enumerate(np.array_split(np.array(rest, dtype=object), len(names))):
        for a in chunk:
            placed[str(a)] = names[c]
    return hosts, placed


def write_address_file(path, hosts: dict[str, tuple[str, int]], placed: dict[str, str] | None = None):
    lines = ["[hosts]"] + [f'{n} = "{ip}:{port}"' for n, (ip, port) in hosts.items()]
    if placed:
        lines += ["", "[agents]"] + [f'"{a}" = "{h}"' for a, h in placed.items()]
    Path(path).write_text("\n".join(lines) + "\n")


def _atomic_json(path, obj):
    from ...model.io import dumps, write_atomic
    write_atomic(path, dumps(obj))


async def _serve_async(p, plan, sched, specs, hosts, placed, host, timeout):
    from mango import AgentAddress, activate, create_tcp_container

    if host not in hosts:
        raise OptionError(f"--host: {host!r} is not a host of the address file "
                          f"({', '.join(hosts)})")
    addresses = {a: AgentAddress(hosts[h], a) for a, h in placed.items()}
    mine = [a for a in agent_ids(p) if placed[a] == host]
    codec = _SafeJSONFactory.make()
    container = create_tcp_container(hosts[host], codec=codec)
    agents = _make_agents(specs, mine, sched, p, "tcp", addresses=addresses, timeout=timeout)
    for a in mine:
        agents[a].host, agents[a].codec = host, codec
        container.register(agents[a], suggested_aid=a)
    t0 = time.perf_counter()
    async with activate(container):
        pending = {ag.done for ag in agents.values()}
        while pending:
            done, pending = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
            if any(not f.result() for f in done):
                break
        faults = [ag.fault.to_dict() for ag in agents.values() if ag.fault is not None]
        if VPP in agents and not faults:
            await asyncio.sleep(0.2)  # let the finish messages leave before the sockets close
    wall = time.perf_counter() - t0
    result = {"host": host, "hosts": len(hosts), "agents": mine, "faults": faults, "wall_time": wall,
              "malformed": type(codec).malformed,
              "sent": sum(ag.sent for ag in agents.values()),
              "lost": sum(ag.lost for ag in agents.values()),
              "dropped": sum(ag.dropped for ag in agents.values()) + type(codec).malformed,
              "partial": {a: {"round": ag.k, "last": ag.history[-1] if ag.history else None}
                          for a, ag in agents.items()}}
    if VPP in agents and not faults:
        vpp = agents[VPP]
        result["histories"] = {a: r["rows"] for a, r in vpp.reports.items()}
        result["sent_total"] = vpp.sent + sum(r["sent"] for r in vpp.reports.values())
        result["lost_total"] = vpp.lost + sum(r["lost"] for r in vpp.reports.values())
        malformed = {r["host"]: r["malformed"] for r in vpp.reports.values()}
        malformed[host] = type(codec).malformed
        result["dropped_total"] = sum(ag.dropped for ag in agents.values()) + sum(
            r["dropped"] for r in vpp.reports.values()) + sum(malformed.values())
    return result


def serve(p: Problem, plan, sched: Schedule, address_file, host: str, *,
          timeout: float = DEFAULT_TIMEOUT) -> dict:
    """Run one host's containers of a multi-host run (see :func:`read_address_file`).

    Returns this host's result: its faults, message counts and, on the host of the VPP,
    every agent's recorded rows (the agents report to the VPP at the end).
    """
    _import_mango()
    if sched.loss > 0 and not sched.seed_given:
        raise OptionError("seed: a run across hosts with loss needs --seed S, the same on "
                          "every host (each host evaluates the same loss draws)")
    hosts, placed = read_address_file(address_file, p)
    specs = build_specs(p, plan, sched)
    return asyncio.run(_serve_async(p, plan, sched, specs, hosts, placed, host, timeout))


def _serve_command(problem_file, sched, address_file, host, out, timeout, objective) -> list[str]:
    cmd = [sys.executable, "-m", "edopt", "agents", str(problem_file), "--sample",
           repr(sched.sample), "--delay", str(sched.delay), "--loss", repr(sched.loss),
           "--serve", str(address_file), "--host", host, "--result", str(out),
           "--timeout", repr(timeout)]
    if sched.seed is not None:
        cmd += ["--seed", str(sched.seed)]
    if objective:
        cmd += ["--objective", objective]
    return cmd


def _run_tcp_local(p, plan, sched, processes, timeout, problem_file=None, on_start=None):
    from ...model.io import write_problem

    n_proc = int(processes)
    tmp = Path(tempfile.mkdtemp(prefix="edopt-agents-"))
    if problem_file is None:
        problem_file = tmp / "problem.toml"
        write_problem(p, problem_file)
    ports = _free_ports(n_proc)
    hosts = {f"p{i}": ("127.0.0.1", ports[i]) for i in range(n_proc)}
    addr = tmp / "addresses.toml"
    write_address_file(addr, hosts)
    procs = {}
    t0 = time.perf_counter()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    logs = {}
    for h in hosts:
        cmd = _serve_command(problem_file, sched, addr, h, tmp / f"{h}.json", timeout,
                             plan.objective)
        logs[h] = open(tmp / f"{h}.log", "w")
        procs[h] = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                    stderr=logs[h], env=env)
    if on_start is not None:  # once every container listens (or a process has ended)
        waiting = set(hosts)
        deadline = time.monotonic() + STARTUP_TIMEOUT
        while waiting and time.monotonic() < deadline \
                and all(pr.poll() is None for pr in procs.values()):
            for h in list(waiting):
                try:
                    socket.create_connection(hosts[h], timeout=0.2).close()
                    waiting.discard(h)
                except OSError:
                    pass
            time.sleep(0.05)
        on_start({h: pr.pid for h, pr in procs.items()}, hosts)
    first_bad = None
    try:
        while True:
            codes = {h: pr.poll() for h, pr in procs.items()}
            if all(c is not None for c in codes.values()):
                break
            bad = [h for h, c in codes.items() if c not in (None, 0)]
            if bad and first_bad is None:
                first_bad = time.monotonic()
            if first_bad is not None and time.monotonic() - first_bad > timeout + 5:
                break  # the survivors had their timeout to name the silent agents
            time.sleep(0.02)
    finally:
        for pr in procs.values():
            if pr.poll() is None:
                pr.send_signal(signal.SIGTERM)
        for pr in procs.values():
            try:
                pr.wait(5)
            except subprocess.TimeoutExpired:
                pr.kill()
                pr.wait()
        for f in logs.values():
            f.close()
    wall = time.perf_counter() - t0
    results, exits = {}, {}
    for h, pr in procs.items():
        exits[h] = pr.returncode
        f = tmp / f"{h}.json"
        if f.exists():
            results[h] = json.loads(f.read_text())
    return results, exits, hosts, wall, tmp


def _fault_summary(results: dict, exits: dict, placed: dict) -> dict:
    reports = [f for r in results.values() for f in r.get("faults", [])]
    dead = [h for h, c in exits.items() if c not in (0, 1)]
    silent = sorted({m for f in reports for m in f["missing"]}
                    | {a for a, h in placed.items() if h in dead and not reports})
    rounds = [f["round"] for f in reports]
    return {"silent_agents": silent, "round": min(rounds) if rounds else None,
            "reports": reports,
            "agents_of_dead_processes": sorted(a for a, h in placed.items() if h in dead),
            "processes": {h: ("exited 0" if c == 0 else "timed out (exit 1)" if c == 1 else
                              f"killed by signal {-c}" if c is not None and c < 0 else
                              f"exit status {c}") for h, c in exits.items()}}


# ----------------------------------------------------------------------------- entry
def run_agents(problem: Problem, plan, *, sample: float, delay: int = 0, loss: float = 0.0,
               seed=None, times=(), transport: str = "sim", processes: int = 1,
               timeout: float = DEFAULT_TIMEOUT, problem_file=None, on_start=None,
               inject=None, dt: float | None = None) -> AgentRun:
    """Run the plan's scheme as mango agents (module docstring) and collect a Trajectory.

    Parameters
    ----------
    problem, plan
        The problem and its :class:`~edopt.design.plan.Plan` (``ground_truth=False`` is
        enough to run); never built here.
    sample, delay, loss, seed
        The sampled execution model: h [s], d [whole samples], p, the loss draws' seed.
    times, dt
        Extra output times [s] and the output grid step [s], as
        :func:`edopt.sampled.simulate_sampled` (the same columns).
    transport : {"sim", "tcp"}
        ``sim``: mango's simulation world, one process, no sockets; ``tcp``: ``processes``
        OS processes on 127.0.0.1, one mango TCP container each.
    timeout
        Seconds an agent waits for a message (tcp) before the run stops with a fault.

    Returns
    -------
    AgentRun
        ``trajectory`` (None if the run failed), message counts, the fault (silent agents
        and the round) when an agent stopped answering.
    """
    t0 = time.perf_counter()
    p = problem
    from ..simulate import run_inputs

    run_inputs(p, plan, times=times, dt=dt)  # the same checks as the other models
    if transport not in ("sim", "tcp"):
        raise OptionError(f"transport: choose sim or tcp, found {transport!r}")
    if isinstance(processes, bool) or int(processes) != processes or processes < 1:
        raise OptionError(f"processes: must be a whole number >= 1, found {processes!r}")
    if not (timeout > 0):
        raise OptionError(f"timeout: must be > 0 s, found {timeout!r}")
    sched = make_schedule(p, sample=sample, delay=delay, loss=loss, seed=seed, times=times,
                          dt=dt)
    _import_mango()
    specs = build_specs(p, plan, sched)
    if transport == "sim":
        if processes != 1:
            raise OptionError("processes: the sim transport runs in one process")
        t1 = time.perf_counter()
        hist, sent, lost, dropped = asyncio.run(_run_sim_async(p, plan, sched, specs, inject))
        t2 = time.perf_counter()
        tr = _assemble(p, plan, sched, hist, "sim", t2 - t0, 1)
        return AgentRun(tr, "sim", 1, sent, lost, dropped, t2 - t0, sched, run_time=t2 - t1)
    n_proc = min(int(processes), len(specs))
    results, exits, hosts, wall, tmp = _run_tcp_local(p, plan, sched, n_proc, timeout,
                                                       problem_file, on_start)
    placed = read_address_file(tmp / "addresses.toml", p)[1]
    full = [r for r in results.values() if "histories" in r]
    run_time = max((r.get("wall_time", 0.0) for r in results.values()), default=0.0)
    if all(c == 0 for c in exits.values()) and full:
        r = full[0]
        tr = _assemble(p, plan, sched, r["histories"], "tcp", wall, n_proc)
        shutil.rmtree(tmp, ignore_errors=True)
        return AgentRun(tr, "tcp", n_proc, r["sent_total"], r["lost_total"], r["dropped_total"],
                        wall, sched, run_time=run_time)
    fault = _fault_summary(results, exits, placed)
    fault["logs"] = str(tmp)  # each process's log and result, kept for the post-mortem
    partial = {a: v for r in results.values() for a, v in r.get("partial", {}).items()}
    return AgentRun(None, "tcp", n_proc, sum(r.get("sent", 0) for r in results.values()),
                    sum(r.get("lost", 0) for r in results.values()),
                    sum(r.get("dropped", 0) for r in results.values()), wall, sched, fault,
                    partial, run_time)
