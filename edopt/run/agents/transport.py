"""How the agents talk: mango's simulation world, TCP containers across processes or hosts.

Transports: ``sim`` runs every agent in one :func:`mango.create_world` simulation world
(external clock, one tick per round, no sockets, deterministic); ``tcp`` runs N OS
processes with one mango TCP container each on 127.0.0.1 (free ports), synchronous rounds
(an agent waits for the messages it needs, with a timeout); ``serve`` starts one host's
containers from an address file, for runs across machines.

Here: the simulation world and its communication model of the rounds' delay and loss
(:func:`run_sim`), the JSON codec that drops malformed bytes, address files
(:func:`read_address_file`, :func:`write_address_file`), one host's containers
(:func:`serve`) and the local multi-process runner (:func:`run_tcp_local`).
"""
from __future__ import annotations

import asyncio
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

from ...errors import OptionError, ProblemError, SimulationError
from ...model.problem import Problem
from ...util.orphan import exit_with_parent
from .base import DEFAULT_TIMEOUT, STARTUP_TIMEOUT, import_mango
from .roles import make_agents
from .spec import VPP, Schedule, agent_ids, build_specs, loss_rule, place, relay_src

__all__ = ["run_sim", "read_address_file", "write_address_file", "serve", "run_totals",
           "run_tcp_local"]

logger = logging.getLogger("edopt.agents")


def _make_comm(sched: Schedule, p: Problem):
    """mango's communication simulation of the run's links: the rounds' delay and loss."""
    from mango import CommunicationSimulation, CommunicationSimulationResult, PackageResult

    lossy, mask = loss_rule(p, sched)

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
                        and not content.get("final") else False
                    self.lost += gone
                    res.append(PackageResult(reached=not gone, delay_s=float(sched.delay)))
                else:
                    res.append(PackageResult(reached=True, delay_s=0.0))
            return CommunicationSimulationResult(res)

    return RoundCommunication()


async def run_sim(p: Problem, plan, sched: Schedule, specs: dict, inject=None):
    """Run every agent in one mango simulation world (``sim``): one tick per round.

    ``inject(world, k)``, if given, is awaited before tick k (tests use it to send stray
    messages).  Returns ``(histories, delivered, lost, dropped, dropped_nan)``: each agent's
    recorded rows and the message counts (``dropped_nan``: the dropped NaN values).
    """
    from mango import create_world

    comm = _make_comm(sched, p)
    world = create_world(start_time=0.0, communication_sim=comm, record_messages=False)
    agents = make_agents(specs, list(specs), sched, p, "sim")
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
        dropped_nan = sum(ag.dropped_nan for ag in agents.values())
        for ag in agents.values():
            if ag.k <= ag.K and ag.spec["role"] != "vpp":
                raise SimulationError(f"agent {ag.aid} stopped at round {ag.k}")
    return histories, sent, comm.lost, dropped, dropped_nan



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
    """n free TCP ports on 127.0.0.1 (bound at once, so they differ)."""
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
    contiguous blocks, in agent order, a subgrid's leader and DGs always on one host
    (:func:`~edopt.run.agents.spec.place`).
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
    return hosts, place(p, list(hosts), placed)


def write_address_file(path, hosts: dict[str, tuple[str, int]], placed: dict[str, str] | None = None):
    """Write an address file (TOML) that :func:`read_address_file` reads back."""
    lines = ["[hosts]"] + [f'{n} = "{ip}:{port}"' for n, (ip, port) in hosts.items()]
    if placed:
        lines += ["", "[agents]"] + [f'"{a}" = "{h}"' for a, h in placed.items()]
    Path(path).write_text("\n".join(lines) + "\n")




async def _serve_async(p, plan, sched, specs, hosts, placed, host, timeout):
    """One host's TCP container with its agents, until they finish or one faults."""
    from mango import AgentAddress, activate, create_tcp_container

    if host not in hosts:
        raise OptionError(f"--host: {host!r} is not a host of the address file "
                          f"({', '.join(hosts)})")
    addresses = {a: AgentAddress(hosts[h], a) for a, h in placed.items()}
    mine = [a for a in agent_ids(p) if placed[a] == host]
    codec = _SafeJSONFactory.make()
    container = create_tcp_container(hosts[host], codec=codec)
    agents = make_agents(specs, mine, sched, p, "tcp", addresses=addresses, timeout=timeout)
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
              "dropped_nan": sum(ag.dropped_nan for ag in agents.values()),
              "partial": {a: {"round": ag.k, "last": ag.history[-1] if ag.history else None}
                          for a, ag in agents.items()}}
    if VPP in agents and not faults:
        vpp = agents[VPP]
        result["histories"] = {a: r["rows"] for a, r in vpp.reports.items()}
        own = {"sent": vpp.sent, "lost": vpp.lost, "dropped": vpp.dropped,
               "dropped_nan": vpp.dropped_nan}
        result.update(run_totals(own, vpp.reports, host, type(codec).malformed))
    return result


def run_totals(vpp: dict, reports: dict, host: str, malformed: int) -> dict:
    """A run's message counts, on the VPP's host: the VPP's own counts (``vpp``) plus each
    other agent's final report (``reports``, agent id → report), each agent counted once
    whatever its host (the VPP's host's other agents too: they report like the others),
    plus each host's malformed frames once (``malformed``: this host's codec count)."""
    mal = {r["host"]: r["malformed"] for r in reports.values()}
    mal[host] = malformed
    rs = list(reports.values())
    return {"sent_total": vpp["sent"] + sum(r["sent"] for r in rs),
            "lost_total": vpp["lost"] + sum(r["lost"] for r in rs),
            "dropped_total": vpp["dropped"] + sum(r["dropped"] for r in rs) + sum(mal.values()),
            "dropped_nan_total": vpp["dropped_nan"] + sum(r.get("dropped_nan", 0) for r in rs)}


def serve(p: Problem, plan, sched: Schedule, address_file, host: str, *,
          timeout: float = DEFAULT_TIMEOUT, parent: int | None = None) -> dict:
    """Run one host's containers of a multi-host run (see :func:`read_address_file`).

    ``parent``: the pid of the coordinator that started this process (:func:`run_tcp_local`);
    the process exits (status :data:`~edopt.util.orphan.ORPHAN_EXIT`) within a fraction of
    the timeout once that process is gone (killed by SIGKILL, say), never left running.
    Returns this host's result: its faults, message counts and, on the host of the VPP,
    every agent's recorded rows (the agents report to the VPP at the end).
    """
    if parent is not None:
        exit_with_parent(parent, interval=min(0.5, timeout / 4),
                         what=f"edopt agents --host {host}")
    import_mango()
    if sched.loss > 0 and not sched.seed_given:
        raise OptionError("seed: a run across hosts with loss needs --seed S, the same on "
                          "every host (each host evaluates the same loss draws)")
    hosts, placed = read_address_file(address_file, p)
    specs = build_specs(p, plan, sched)
    return asyncio.run(_serve_async(p, plan, sched, specs, hosts, placed, host, timeout))


def _serve_command(problem_file, sched, address_file, host, out, timeout, objective) -> list[str]:
    """The ``edopt agents --serve`` command line of one local process (``--parent``: this
    process, which the worker outlives by at most a fraction of the timeout)."""
    cmd = [sys.executable, "-m", "edopt", "agents", str(problem_file), "--sample",
           repr(sched.sample), "--delay", str(sched.delay), "--loss", repr(sched.loss),
           "--serve", str(address_file), "--host", host, "--result", str(out),
           "--timeout", repr(timeout), "--parent", str(os.getpid())]
    if sched.seed is not None:
        cmd += ["--seed", str(sched.seed)]
    if objective:
        cmd += ["--objective", objective]
    return cmd


def _wait_listening(hosts, procs):
    """Wait until every host's container accepts connections (or a process has ended, or
    the start-up deadline has passed)."""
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


def run_tcp_local(p: Problem, plan, sched: Schedule, processes: int, timeout: float,
                  problem_file=None, on_start=None):
    """Run the agents as ``processes`` OS processes on 127.0.0.1 (``tcp``), one mango TCP
    container each, every process an ``edopt agents --serve`` of one host of a generated
    address file.

    ``on_start(pids, hosts)``, if given, is called once every container listens.  Returns
    ``(results, exits, hosts, wall, tmp, stopped)``: each host's result (:func:`serve`), each
    process's exit status, the hosts, the wall time [s], the directory with the address
    file, each process's log and result, and the hosts this call had to stop (SIGTERM: still
    running after the survivors' grace once another process failed).
    """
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
        _wait_listening(hosts, procs)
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
        stopped = {h for h, pr in procs.items() if pr.poll() is None}
        for h in stopped:
            procs[h].send_signal(signal.SIGTERM)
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
    return results, exits, hosts, wall, tmp, stopped
