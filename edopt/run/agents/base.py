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
from .spec import VPP, relay_src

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
