"""The four agent roles of the scheme and their message handling, and the agents built from them.

Roles (one agent class each, made from its role mixin):

- ``DGAgent`` (:class:`DGRole`, a follower): λ_i and χ_i (eqs. (MC0), (pm2)); its DG's
  output P_i = clip((λ_i − β_i)/2α_i, p_min, p_max).
- ``FlexibleAgent`` (:class:`FlexibleRole`): the flexible DG's λ_f (eqs. (MC), (ci1)), χ_f
  (constant: its row of L̃ is zero) and the subgrid's exchange power P_M,j (eq. (ER1)).
- ``UGAgent`` (:class:`UGRole`): P_UG,k (eqs. (agg), (ci2)).
- ``VPPAgent`` (:class:`VPPRole`): relays the flexible agents' P_M,j to the pinned UG
  agents (the reference W_kᵀ P_M of eq. (ci2), which the UG agent forms with its column of
  W) and runs the event schedule: at an event it sends every agent its new local data
  (load, tariff W_jρ, its rows of the closed loop) from the plan.

Each role is a mixin of :class:`~edopt.run.agents.base.SchemeRole`; :func:`agent_classes`
makes them mango agents on first use, so mango is imported only when a run builds its
agents, and :func:`make_agents` builds one per spec.
"""
from __future__ import annotations

import numpy as np

from .base import (DEFAULT_TIMEOUT, STARTUP_TIMEOUT, AgentFault, Rejected, SchemeRole,
                   import_mango)
from .spec import VPP, Schedule, loss_rule, relay_src

__all__ = ["DGRole", "FlexibleRole", "UGRole", "VPPRole", "ROLES", "agent_classes",
           "make_agents"]


def _dot(pairs, mem, key) -> float:
    """Σ c·value over [source, c] in order, starting from 0.0 (as a CSR row product)."""
    acc = 0.0
    for s, c in pairs:
        acc += c * mem[s][key]
    return acc


class DGRole(SchemeRole):
    """A follower DG agent: λ_i (eq. (MC0)) and χ_i (eq. (pm2)).

    One step (:func:`edopt.run.sampled.simulate_sampled`): λ⁺ = (1 − hK1 deg_i) λ_i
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

    def idle(self):
        if self.flight:  # its χ, held, is what it would have in flight
            self.flight = self.flight[1:] + [self.chi]

    def apply_event(self, data):
        dd = data["load"] - self.load
        self.load = data["load"]
        if data.get("inject", True):
            self.chi += dd  # a follower's local injection of its load step
        if data.get("join") == "naive":
            self.chi = 0.0  # a restarted estimator (edopt.design.plug)
        self.join_to = data.get("flex") if data.get("join") == "conserve" else None
        self.set_rows(data["rows"])

    async def after_event(self, k):
        """A follower of a joining subgrid (``conserve``): its hand-over terms d_i, P_i, χ_i
        to its flexible agent, a control message (reliable, at once)."""
        to = getattr(self, "join_to", None)
        if to is not None:
            self.join_to = None
            await self._send({"type": "handover", "k": k,
                              "v": {"d": self.load, "P": self.P, "chi": self.chi}}, to)

class FlexibleRole(DGRole):
    """A subgrid's flexible agent: λ_f (eqs. (MC), (ci1)), χ_f, P_M,j (eq. (ER1)).

    λ⁺ = (1 − hK1(1 + b_j)) λ_f + Σ hK1 w_fl/ρ λ_l + hK1 b_j W_jρ (the tariff is local
    data, from the plan); χ_f stays (its row of L̃ is zero); P_M⁺ = P_M − hK2 deg_f χ_f
    + Σ hK2 χ_l − ΔP_f.
    """

    def __init__(self, spec, **kw):
        super().__init__(spec, **kw)
        self.P_M, self.j = spec["P_M"], spec["subgrid"]
        self.terms: dict[int, dict[str, tuple]] = {}  # round → follower → (d, P, χ)
        self.awaiting: tuple[int, list[str]] | None = None  # a conserve join's round, DGs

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
        if data.get("inject", True):
            self.P_M += dd  # the flexible agent's local injection into P_M,j
        if data.get("join") == "naive":  # a restarted estimator (edopt.design.plug)
            self.chi, self.P_M = 0.0, 0.0
        elif data.get("join") == "conserve":
            self.awaiting = (self.ev_round(), list(data["terms_from"]))
        self.set_rows(data["rows"])

    def ev_round(self) -> int:
        return self.event_rounds[self.ev]

    def accept_other(self, kind, sender, content):
        if kind != "handover":
            raise Rejected(f"unexpected message type {kind!r}")
        v = content.get("v")
        if not isinstance(v, dict):
            raise Rejected("hand-over terms missing")
        k = content["k"]
        if self.awaiting is not None and (k != self.awaiting[0]
                                          or sender not in self.awaiting[1]):
            raise Rejected(f"hand-over terms from {sender!r} at round {k}: not awaited")
        self.terms.setdefault(k, {})[sender] = tuple(self.number(v.get(key), key)
                                                     for key in ("d", "P", "chi"))
        if self.mode == "sim" and self.paused and self.event_complete(self.k):
            self.schedule_instant_task(self.end_round(self.k))

    def missing_terms(self) -> list[str]:
        if self.awaiting is None:
            return []
        k, dgs = self.awaiting
        got = self.terms.get(k, {})
        return [a for a in dgs if a != self.aid and a not in got]

    def event_complete(self, k) -> bool:
        """The ``conserve`` hand-over (:class:`edopt.design.plug.Handover`): once every
        follower's terms of round k are in, P_M,j := Σ(d_i − P_i) − Σ χ_i over the
        subgrid's DGs (in file order), so its invariant term c_j is 0."""
        if self.awaiting is None:
            return True
        if self.missing_terms():
            return False
        k0, dgs = self.awaiting
        got = self.terms.pop(k0, {})
        got[self.aid] = (self.load, self.P, self.chi)
        d, P, chi = (np.array([got[a][c] for a in dgs]) for c in range(3))
        self.P_M = float(np.sum(d - P) - np.sum(chi))
        self.awaiting = None
        return True

    async def after_state(self, k):
        await self._send({"type": "meter", "k": k, "P_M": self.P_M}, VPP)

class UGRole(SchemeRole):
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

class VPPRole(SchemeRole):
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
            if r >= 0 and not self.sends_at(j, r):
                continue  # subgrid j is out of the scheme: nothing to relay
            if self.mode == "tcp" and self.lost_at(receiver, relay_src(j), r):
                self.lost += 1
                continue
            msg = {"type": "data", "k": r, "j": j, "v": {"P_M": float(self.P_M[j])}}
            if self.final(j, r):
                msg["final"] = True  # subgrid j's last relay before it is out: reliable
            await self._send(msg, receiver)

    def accept_other(self, kind, sender, content):
        if kind == "meter":
            if sender not in self.flexible:
                raise Rejected(f"meter reading from {sender!r}, not a flexible agent")
            self.meter.setdefault(content["k"], {})[sender] = self.number(content.get("P_M"),
                                                                          "P_M")
            if self.mode == "sim":
                self.schedule_instant_task(self._advance_sim())
        elif kind == "report":
            if sender not in self.others:
                raise Rejected(f"report from unknown agent {sender!r}")
            if not isinstance(content.get("rows"), list):
                raise Rejected("report without rows")
            self.reports[sender] = content
        else:
            raise Rejected(f"unexpected message type {kind!r}")

    def meters(self, k) -> list[str]:
        """The flexible agents that meter round k (a subgrid out of the scheme is silent)."""
        return [a for j, a in enumerate(self.flexible) if self.sends_at(j, k)]

    def _metered(self, k):
        got = self.meter.get(k, {})
        return all(a in got for a in self.meters(k))

    async def vpp_round(self, k):
        """Round k of the VPP: P_M[k] is metered; relay it and send the event messages
        for round k + 1."""
        got = self.meter.pop(k, {})
        if self.P_M is None:
            self.P_M = np.zeros(len(self.flexible))
        for j, a in enumerate(self.flexible):
            if a in got:
                self.P_M[j] = got[a]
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
        if self.vround >= self.K:
            self.settle(True)

    async def tick(self):
        return  # the VPP acts on the meter readings, not on the clock

    async def _drive_tcp(self):
        try:
            for k in range(self.K):
                self.k = k
                await self.wait_for(lambda: self._metered(k),
                                    lambda: [a for a in self.meters(k)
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
            self.settle(True)
        except AgentFault as exc:
            self.fault = exc
            self.settle(False)


#: Spec role → its role class.
ROLES = {"dg": DGRole, "flex": FlexibleRole, "ug": UGRole, "vpp": VPPRole}
_CLASSES: dict = {}


def agent_classes() -> dict:
    """Spec role → the mango agent class of that role (made once, on first use)."""
    if not _CLASSES:
        mango = import_mango()
        for role, mixin in ROLES.items():
            name = mixin.__name__.replace("Role", "Agent")
            _CLASSES[role] = type(name, (mixin, mango.Agent), {"__doc__": mixin.__doc__,
                                                                "__module__": __name__})
    return _CLASSES


def make_agents(specs: dict, aids, sched: Schedule, p, mode: str, addresses=None,
                timeout: float = DEFAULT_TIMEOUT) -> dict:
    """The agents ``aids`` (agent id → agent) of one run, from their specs.

    ``mode`` is ``"sim"`` or ``"tcp"``; ``addresses`` maps agent ids to mango addresses
    (tcp).  Every agent gets the same loss rule (:func:`~edopt.run.agents.spec.loss_rule`)
    and the rows the schedule records.
    """
    lossy, mask = loss_rule(p, sched)
    cls = agent_classes()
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
