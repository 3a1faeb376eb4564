"""What every agent role shares: memory, messages and their checks, recording, the drivers.

:class:`SchemeRole` is the common part of the four roles of :mod:`edopt.run.agents.roles`:
it sends a round's data to its out-neighbours (not sending a lost one over TCP: the
emulated loss rule of :mod:`edopt.run.agents.spec`), accepts or rejects what it receives
(:class:`Rejected`: logged and dropped, never raised into mango), keeps the last value of
each in-neighbour, records the schedule's rows, and drives the rounds: one tick per round in
mango's simulation world (:meth:`SchemeRole.tick`), or synchronous rounds over TCP, waiting
for the messages it needs up to a timeout (:meth:`SchemeRole.wait_for`, which raises
:class:`AgentFault` naming the silent in-neighbours).
"""
from __future__ import annotations

import asyncio
import logging
import math
import time

import numpy as np

from ...errors import OptionError, SimulationError
from .spec import VPP, relay_src, sends

__all__ = ["SchemeRole", "AgentFault", "Rejected", "NotANumber", "as_number", "import_mango",
           "DEFAULT_TIMEOUT", "STARTUP_TIMEOUT"]

logger = logging.getLogger("edopt.agents")

#: Default seconds an agent waits for a message before the run stops.
DEFAULT_TIMEOUT = 10.0
#: Seconds the first round may wait (other processes are still starting).
STARTUP_TIMEOUT = 60.0


def import_mango():
    """The mango package, or OptionError naming the missing extra (mango stays a lazy
    import: ``import edopt`` works without it)."""
    try:
        import mango
    except ImportError as exc:  # pragma: no cover - the extra is missing
        raise OptionError("edopt agents needs mango-agents: pip install 'edopt[agents]'") from exc
    return mango


class AgentFault(SimulationError):
    """An agent waited longer than the timeout: who waited, at which round, for whom."""

    def __init__(self, aid: str, round_: int, missing: list[str], what: str = "data"):
        self.aid, self.round, self.missing, self.what = aid, round_, list(missing), what
        super().__init__(f"agent {aid} waited at round {round_} for {what} from "
                         + ", ".join(missing))

    def to_dict(self) -> dict:
        return {"agent": self.aid, "round": self.round, "missing": self.missing, "what": self.what}


class Rejected(Exception):
    """A received message that is malformed or unexpected (logged and dropped)."""


class NotANumber(Rejected):
    """A received value that is NaN (dropped and counted in ``dropped_nan``)."""


def as_number(v, key, nan_ok: bool = False) -> float:
    """A number: not a number (a string, None, NaN) is :class:`Rejected`.  ±inf is carried (a
    diverging run's overflow is still the sender's state, so the verification names the
    divergence instead of a timeout); NaN only when ``nan_ok`` (the receiver has seen the
    run diverge: a diverged sender's inf − inf), else :class:`NotANumber`: in a finite run
    a NaN can only be an injected or corrupted value."""
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        raise Rejected(f"value {key!r} is not a number: {v!r}")
    x = float(v)
    if x != x and not nan_ok:
        raise NotANumber(f"value {key!r} is NaN in a run that has not diverged")
    return x


class SchemeRole:
    """What every role shares: memory of in-neighbours, the two drivers, checks.

    A mixin of :class:`mango.Agent` (:func:`edopt.run.agents.roles.agent_classes` makes
    each role an agent class, so mango is imported only when agents are built).  Its
    state: the spec, the schedule (K rounds, delay d, sample h), the in- and out-links, the
    loss rule (``lossy``: (receiver, source) → column of ``mask``, the (K, L) loss draws),
    the memory of the last values received from each in-neighbour, and the recorded rows.
    """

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
        self.sent = self.lost = self.dropped = self.dropped_nan = 0
        self.diverged = False  # a non-finite value seen: NaN is then the senders' state
        self.k = 0
        self.fault: AgentFault | None = None
        self.host, self.codec = None, None  # tcp: this process's host name and codec
        self.finished = False
        self._arrived = None
        self.done = None
        # plug and play (edopt.design.plug): the subgrids in the scheme per segment (None:
        # all, always), this agent's subgrid and its in-sources' subgrids
        self.member = spec.get("membership")
        self.own_sub = spec.get("own_subgrid")
        self.src_sub = spec.get("src_subgrid", {})
        self.on = self.in_scheme(0)
        self.paused = False  # sim: a round waiting for its hand-over messages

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

    def in_scheme(self, s: int) -> bool:
        """Whether this agent's subgrid is in the scheme in segment s (UGs, the VPP: always)."""
        if self.member is None or self.own_sub is None or self.member[s] is None:
            return True
        return bool(self.member[s][self.own_sub])

    def sends_at(self, j, r: int) -> bool:
        """Whether subgrid j's agents send round r (:func:`~edopt.run.agents.spec.sends`)."""
        return sends(self.member, self.event_rounds, j, r)

    def hears(self, src, r: int) -> bool:
        """Whether in-source ``src`` sends round r (a subgrid out of the scheme is silent)."""
        return self.member is None or self.sends_at(self.src_sub.get(src), r)

    def subgrid_of(self, source):
        """The subgrid of a source (this agent, an in-source, a relay ``vpp/j``), or None."""
        if source == self.aid:
            return self.own_sub
        if source.startswith(VPP + "/"):
            return int(source.split("/", 1)[1])
        return self.src_sub.get(source)

    def final(self, j, r: int) -> bool:
        """Whether round r is subgrid j's last data before it is out of the scheme (its
        leave round): that message is reliable, like the hellos (the state it is frozen at,
        which its out-neighbours hold until it rejoins)."""
        if self.member is None or j is None or r < 0:
            return False
        s = int(np.searchsorted(np.asarray(self.event_rounds, int), r, side="right"))
        return self.member[s] is not None and not self.member[s][j] and self.sends_at(j, r)

    def lost_at(self, receiver, source, r) -> bool:
        """The seeded loss rule: the message of round r on link (receiver, source) is
        lost when the draw of step r + d says so (hellos and a leaver's last data are
        never lost)."""
        if r < 0 or r + self.d >= self.K:
            return False
        if self.member is not None and self.final(self.subgrid_of(source), r):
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
        if r >= 0 and not self.sends_at(self.own_sub, r):
            return  # out of the scheme: silent
        v = self.values()
        msg = {"type": "data", "k": r, "v": v}
        if self.final(self.own_sub, r):
            msg["final"] = True  # reliable (sim: the communication model reads the flag)
        for receiver in self.out_links:
            if self.mode == "tcp" and self.lost_at(receiver, self.aid, r):
                self.lost += 1  # emulated loss: not sent, not waited for
                continue
            await self._send(msg, receiver)

    # ---------------------------------------------------------- receiving
    def handle_message(self, content, meta):
        try:
            self.accept(content, meta)
        except Rejected as exc:
            self.dropped += 1
            self.dropped_nan += isinstance(exc, NotANumber)
            logger.warning("%s: dropped a message from %r: %s", self.aid,
                           meta.get("sender_id") if isinstance(meta, dict) else None, exc)
        if self._arrived is not None:
            self._arrived.set()

    def accept(self, content, meta):
        if not isinstance(content, dict):
            raise Rejected(f"content is not an object: {type(content).__name__}")
        kind = content.get("type")
        sender = meta.get("sender_id")
        k = content.get("k")
        if not isinstance(k, int) or isinstance(k, bool) or not -1 <= k <= self.K:
            raise Rejected(f"round {k!r} is not a round of this run")
        if kind == "data":
            src = sender
            if sender == VPP and "j" in content:  # the VPP's relay of P_M,j
                j = content["j"]
                if not isinstance(j, int) or isinstance(j, bool):
                    raise Rejected(f"relay index {j!r} is not a subgrid")
                src = relay_src(j)
            if src not in self.in_links:
                raise Rejected(f"{src!r} is not an in-neighbour")
            v = content.get("v")
            if not isinstance(v, dict):
                raise Rejected("values missing")
            vals = {key: self.number(v.get(key), key) for key in self.expects(src)}
            if self.mode == "sim":
                if k >= 0 and k != round(self.context.clock.time) - self.d:
                    raise Rejected(f"round {k} arrived at tick {self.context.clock.time:g}")
                self.remember(src, k, vals)
            else:
                self.buffer[(src, k)] = vals
        elif kind == "event":
            if sender != VPP:
                raise Rejected(f"event from {sender!r}, not the VPP")
            if not isinstance(content.get("data"), dict):
                raise Rejected("event without data")
            self.control[k] = content["data"]
        elif kind == "finish":
            if sender != VPP:
                raise Rejected(f"finish from {sender!r}, not the VPP")
            self.finished = True
        else:
            self.accept_other(kind, sender, content)

    def number(self, v, key) -> float:
        """A received value (:func:`as_number`); a non-finite one marks the run diverged
        here, after which NaN is accepted too (also when this agent's own state is)."""
        try:
            x = as_number(v, key, self.diverged)
        except NotANumber:
            if all(math.isfinite(y) for y in self.state()):
                raise
            self.diverged, x = True, math.nan  # this agent has diverged itself
        if not math.isfinite(x):
            self.diverged = True
        return x

    def accept_other(self, kind, sender, content):
        raise Rejected(f"unexpected message type {kind!r}")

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
        need = [s for s in self.in_links if not self.lost_at(self.aid, s, r) and self.hears(s, r)]
        await self.wait_for(lambda: all((s, r) in self.buffer for s in need),
                            lambda: [s for s in need if (s, r) not in self.buffer],
                            f"round-{r} data", round_, timeout)
        for s in need:
            self.remember(s, r, self.buffer.pop((s, r)))

    # ---------------------------------------------------------- recording
    def record(self, k, phase):
        self.history.append([k, phase, *self.state()])

    def begin_round(self, k, event_here):
        """Record x[k] before the event if the schedule asks, and apply the event (its
        membership too: ``active`` after it)."""
        if event_here:
            if 0 in self.record_at.get(k, ()):
                self.record(k, 0)
            data = self.control.pop(k)
            self.apply_event(data)
            self.on = bool(data.get("active", True))
            self.ev += 1

    def end_record(self, k):
        """Record x[k] (after the round's events) if the schedule asks."""
        if 1 in self.record_at.get(k, ()):
            self.record(k, 1)

    async def after_event(self, k):
        """Hook after round k's event is applied (a joining follower sends its hand-over
        terms to its flexible agent)."""

    def event_complete(self, k) -> bool:
        """Whether round k's event is complete (a joining flexible agent: its hand-over
        terms have arrived and P_M,j is set)."""
        return True

    def missing_terms(self) -> list[str]:
        return []

    def idle(self):
        """A round out of the scheme: the state is held (the sampled model's identity rows)."""

    def _event_due(self, k):
        return self.ev < len(self.event_rounds) and self.event_rounds[self.ev] == k

    # ---------------------------------------------------------- drivers
    async def tick(self):
        """sim: one tick per round; tick k computes x[k] (k >= 1), then sends round k."""
        k = self.k
        if k > self.K:
            return
        if self.paused:
            raise SimulationError(f"{self.aid}: round {k - 1}'s hand-over did not complete "
                                  f"(missing {', '.join(self.missing_terms())})")
        if k == 0:
            await self.send_data(-1)
        elif self.on:
            self.step()
        else:
            self.idle()
        ev = self._event_due(k)
        if ev and k not in self.control:
            raise SimulationError(f"{self.aid}: the VPP's event for round {k} is missing")
        self.begin_round(k, ev)
        await self.after_event(k)
        if not self.event_complete(k):
            self.paused = True  # resumed by the last hand-over message (end_round)
            return
        await self.end_round(k)

    async def end_round(self, k):
        """sim: the rest of round k once its event is complete: record, meter, send."""
        self.paused = False
        self.end_record(k)
        if k < self.K:
            if self.sends_at(self.own_sub, k):
                await self.after_state(k)
            await self.send_data(k)
        self.k = k + 1
        if self.k > self.K:
            self.settle(True)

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
                self.begin_round(k, ev)
                await self.after_event(k)
                await self.wait_for(lambda: self.event_complete(k), self.missing_terms,
                                    "the hand-over terms", k, self.timeout)
                self.end_record(k)
                if k == self.K:
                    break
                if self.sends_at(self.own_sub, k):
                    await self.after_state(k)
                await self.send_data(k)
                r = k - self.d
                if r >= 0:
                    await self.wait_inputs(r, k, self.timeout)
                if self.on:
                    self.step()
                else:
                    self.idle()
            self.k = self.K + 1
            await self.finish_tcp()
            self.settle(True)
        except AgentFault as exc:
            self.fault = exc
            self.settle(False)
        except Exception as exc:  # never leave the run hanging
            logger.exception("%s failed", self.aid)
            self.fault = AgentFault(self.aid, self.k, [], f"its own update ({exc})")
            self.settle(False)

    def settle(self, ok: bool) -> None:
        """Resolve the run's ``done`` future once: True when the agent finished its rounds,
        False on a fault (a later call is a no-op)."""
        if not self.done.done():
            self.done.set_result(ok)

    async def finish_tcp(self):
        await self._send({"type": "report", "k": self.K, "rows": self.history,
                          "sent": self.sent, "lost": self.lost, "dropped": self.dropped,
                          "dropped_nan": self.dropped_nan,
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
