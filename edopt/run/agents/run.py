"""The scheme run as message-passing agents (mango-agents), in one process or across many.

Every agent holds only its own state and the last values it received from its
in-neighbours, and updates by forward Euler of its own equation every sample h: the
*sampled* execution model of :mod:`edopt.run.sampled` (issue 13) run round by round, with real
messages.  :func:`edopt.run.sampled.simulate_sampled` is the specification: with the same
sample, delay, loss and seed, :func:`run_agents` computes the same numbers (the tests
compare them to 1e-9; in practice they agree bit for bit, as every agent's coefficients
are the sampled model's own, :class:`edopt.run.kernel.SegmentStep`, and it sums its
in-neighbours in the same order).

Roles: :mod:`edopt.run.agents.roles` (DG, flexible, UG and VPP agents, on the shared
:mod:`edopt.run.agents.base`); what each agent is told: :mod:`edopt.run.agents.spec`;
how they talk: :mod:`edopt.run.agents.transport`.  This module runs them and assembles
their recorded rows into the Trajectory.

**Rounds.**  Round k maps x[k] to x[k+1] (t_k = k·h).  Data messages (one per link per
round; :func:`~edopt.run.agents.spec.links`): a DG agent sends (λ_i, χ_i) to its intra-cluster out-neighbours
(one packet carries both), a flexible agent also λ_f to the flexible agents that hear it
on 𝒜, a UG agent P_UG,k to its out-neighbours on G; the flexible agents meter P_M,j[k] to
the VPP (not delayed, not lost) and the VPP relays each P_M,j[k] to each pinned UG k as
its own message (link (k, j), delayed and lossy like any other).  The message sent at
round r is used from round r + d on (delay d ≥ 0 whole samples); an agent's own state is
always current.  Before round 0 every agent sends its initial values once (``hello``), so
a receiver's memory starts at x[0] (the sampled model's constant initial history).  The
tariff W_jρ of a pinned flexible agent is *not* a message: it is local data, delivered
with the events (as in :mod:`edopt.run.sampled`).  The VPP's event messages are control
messages (reliable, in force at their round).

**Loss rule**: the sampled model's, bit for bit (:mod:`edopt.run.agents.spec`).

**Limits.**  The estimator integrates its DG's actual output change per step,
ΔP_i = P_i[k+1] − P_i[k] of the clipped outputs (a saturated DG has ΔP_i = 0).

**Events** take effect at the first sample at or after the event time, the run ends at
the first sample at or after the horizon, and the output columns are those of
:func:`edopt.run.sampled.simulate_sampled` (the same times, the same labels).

**Plug and play** (``subgrid_leave``/``subgrid_join``, :mod:`edopt.design.plug`).  A
subgrid out of the scheme in a segment is *silent*: its agents hold their state (the
sampled model's identity rows), send no data, and nobody waits for them; its flexible
agent does not meter P_M,j and the VPP does not relay it.  At its leave round (round 0
for a subgrid absent at t = 0) it sends its state once more, reliably (the state it is
frozen at, which its out-neighbours hold until it rejoins: the value the sampled model's
receivers hold, with weight 0, while it is out); it keeps its inbox, so on rejoining its
memory of its in-neighbours is current.  At a join its load step is not injected, and the
plan's hand-over is applied: ``naive`` locally (χ_i = 0, P_M,j = 0), ``conserve`` by
messages, each follower sending (d_i, P_i, χ_i) to its flexible agent in the join round
(a control message, reliable), which sets P_M,j := Σ(d_i − P_i) − Σχ_i before it meters
P_M,j[k] (:class:`edopt.design.plug.Handover`; over TCP it waits up to the timeout, a
missing follower is a fault naming it).  The invariant's drift is that of the subgrids
in the scheme, as in the sampled model.

Transports (:mod:`edopt.run.agents.transport`): ``sim`` runs every agent in one mango
simulation world; ``tcp`` runs N OS processes with one mango TCP container each on
127.0.0.1; ``serve`` starts one host's containers from an address file.
"""
from __future__ import annotations

import asyncio
import shutil
import time
from dataclasses import dataclass, field

import numpy as np

from ...errors import OptionError, SimulationError
from ...model.problem import Problem
from ..kernel import Channels
from .base import DEFAULT_TIMEOUT, import_mango
from .spec import (Schedule, build_specs, dg_aid, make_schedule, placement_units, source_agent,
                   ug_aid)
from .transport import read_address_file, run_sim, run_tcp_local

__all__ = ["AgentRun", "assemble_trajectory", "fault_summary", "run_agents"]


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
    dropped_nan: int = 0  # of ``dropped``: NaN values (a finite run's injected or corrupt data)

    @property
    def ok(self) -> bool:
        return self.fault is None

    def to_dict(self, times=()) -> dict:
        base = {"transport": self.transport, "processes": self.processes,
                "messages": self.messages, "lost": self.lost, "dropped": self.dropped,
                "dropped_nan": self.dropped_nan,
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



def assemble_trajectory(p: Problem, plan, sched: Schedule, histories: dict[str, list],
                        transport: str, wall: float, processes: int):
    """The Trajectory from every agent's recorded rows (the schedule's columns, labelled
    as :func:`edopt.run.sampled.simulate_sampled` labels them).

    Parameters
    ----------
    p, plan, sched
        The problem, its plan and the run's :class:`~edopt.run.agents.spec.Schedule`.
    histories : dict
        Agent id → its recorded rows ``[round, phase, *state]`` (:meth:`Schedule.rows`).
    transport : str
        ``"sim"`` or ``"tcp"`` (the trajectory's method is ``agents-<transport>``).
    wall : float
        Wall time of the run [s].
    processes : int
        OS processes (hosts) of the run.

    Raises
    ------
    SimulationError
        An agent recorded other rounds than the schedule's.
    """
    from ..loop import invariant
    from ..trajectory import LIMIT_TOL, SegmentRun, Trajectory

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
    # the invariant with the estimator mass in flight, as edopt.run.sampled counts it:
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
        if sp_.segment.partial:  # the subgrids in the scheme only, as the sampled model
            inv = inv * np.asarray(sp_.segment.active, float)[:, None]
        drift = float(np.max(np.abs(inv - inv[:, :1]), initial=0.0))
        c = cols[-1]
        runs.append(SegmentRun(sp_, drift, np.concatenate([lam[:, c], chi[:, c], PM[:, c], PUG[:, c]])))
    Ph = (lam - p.beta[:, None]) / (2 * p.alpha[:, None])
    sat = np.any((Ph > p.p_max[:, None] + LIMIT_TOL) | (Ph < p.p_min[:, None] - LIMIT_TOL), axis=1)
    ex = {"model": "agents", "transport": transport, "processes": processes,
          **{k: v for k, v in sched.to_dict().items() if k != "rounds"}}
    return Trajectory(p, time_, lam, chi, PM, PUG, tuple(runs), tuple(plan.warnings),
                      f"agents-{transport}", wall, int(sat.sum()), 0, plan, ex)



def fault_summary(results: dict, exits: dict, placed: dict, stopped=()) -> dict:
    """A failed tcp run's fault: who is to blame, who only waited, and how each process ended.

    ``results`` (host → its result, :func:`~edopt.run.agents.transport.serve`), ``exits``
    (host → exit status), ``placed`` (agent → host), ``stopped`` (the hosts the coordinator
    had to stop after the survivors' grace).  A process is *dead* when it ended on its own
    with a status other than 0 or 1 (killed by a signal, a crash); 1 is an agent's timeout.

    - ``dead``: the agents of the dead processes (they fell silent with their process);
    - ``blocked``: the other agents a survivor's timeout names (the VPP for its relays
      ``vpp/j``): alive, but silent because they were waiting behind a dead one (or behind
      each other);
    - ``silent_agents``: ``dead`` when a process died, else every agent named (no process
      died: the silent ones are those the timeouts name);
    - ``round``: the first round waited at; ``reports``: every agent's timeout.
    """
    reports = [f for r in results.values() for f in r.get("faults", [])]
    dead_hosts = {h for h, c in exits.items() if c not in (0, 1) and h not in stopped}
    dead = sorted(a for a, h in placed.items() if h in dead_hosts)
    named = {source_agent(m) for f in reports for m in f["missing"]}  # a relay: the VPP
    blocked = sorted(named - set(dead))
    rounds = [f["round"] for f in reports]

    def ended(h, c):
        if h in stopped:
            return "stopped by the coordinator (SIGTERM after the survivors' grace)"
        return ("exited 0" if c == 0 else "timed out (exit 1)" if c == 1 else
                f"killed by signal {-c}" if c is not None and c < 0 else f"exit status {c}")
    return {"silent_agents": dead if dead else sorted(named), "dead": dead, "blocked": blocked,
            "round": min(rounds) if rounds else None, "reports": reports,
            "processes": {h: ended(h, c) for h, c in exits.items()}}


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
        :func:`edopt.run.sampled.simulate_sampled` (the same columns).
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
    from ..continuous import run_inputs

    h = float(sample) if isinstance(sample, (int, float)) and sample > 0 else 0.0  # checked below
    run_inputs(p, plan, times=times, dt=dt, step=h)  # the same checks as the sampled model
    if transport not in ("sim", "tcp"):
        raise OptionError(f"transport: choose sim or tcp, found {transport!r}")
    if isinstance(processes, bool) or int(processes) != processes or processes < 1:
        raise OptionError(f"processes: must be a whole number >= 1, found {processes!r}")
    if not (timeout > 0):
        raise OptionError(f"timeout: must be > 0 s, found {timeout!r}")
    sched = make_schedule(p, sample=sample, delay=delay, loss=loss, seed=seed, times=times,
                          dt=dt)
    import_mango()
    specs = build_specs(p, plan, sched)
    if transport == "sim":
        if processes != 1:
            raise OptionError("processes: the sim transport runs in one process")
        t1 = time.perf_counter()
        hist, sent, lost, dropped, nan = asyncio.run(run_sim(p, plan, sched, specs, inject))
        t2 = time.perf_counter()
        tr = assemble_trajectory(p, plan, sched, hist, "sim", t2 - t0, 1)
        return AgentRun(tr, "sim", 1, sent, lost, dropped, t2 - t0, sched, run_time=t2 - t1,
                        dropped_nan=nan)
    # at most one process per placement unit (a subgrid, a UG, the VPP)
    return _run_tcp(p, plan, sched, min(int(processes), len(placement_units(p))), timeout,
                    problem_file, on_start)


def _run_tcp(p, plan, sched, n_proc, timeout, problem_file, on_start) -> AgentRun:
    """The ``tcp`` transport of :func:`run_agents`: n_proc local processes, then the
    Trajectory from the VPP host's collected rows, or the fault."""
    results, exits, hosts, wall, tmp, stopped = run_tcp_local(p, plan, sched, n_proc, timeout,
                                                               problem_file, on_start)
    placed = read_address_file(tmp / "addresses.toml", p)[1]
    full = [r for r in results.values() if "histories" in r]
    run_time = max((r.get("wall_time", 0.0) for r in results.values()), default=0.0)
    if all(c == 0 for c in exits.values()) and full:
        r = full[0]
        tr = assemble_trajectory(p, plan, sched, r["histories"], "tcp", wall, n_proc)
        shutil.rmtree(tmp, ignore_errors=True)
        return AgentRun(tr, "tcp", n_proc, r["sent_total"], r["lost_total"], r["dropped_total"],
                        wall, sched, run_time=run_time, dropped_nan=r["dropped_nan_total"])
    fault = fault_summary(results, exits, placed, stopped)
    fault["logs"] = str(tmp)  # each process's log and result, kept for the post-mortem
    partial = {a: v for r in results.values() for a, v in r.get("partial", {}).items()}
    return AgentRun(None, "tcp", n_proc, sum(r.get("sent", 0) for r in results.values()),
                    sum(r.get("lost", 0) for r in results.values()),
                    sum(r.get("dropped", 0) for r in results.values()), wall, sched, fault,
                    partial, run_time, sum(r.get("dropped_nan", 0) for r in results.values()))
