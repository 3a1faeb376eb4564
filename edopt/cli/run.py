"""Commands that run a plan: ``simulate`` (the continuous or sampled loop), ``margins``
(the sampled loop's step and delay margins) and ``agents`` (the scheme as mango agents).
Each command parses, calls the API and prints."""
from __future__ import annotations

import argparse
import sys

from ..errors import OptionError
from . import common
from .options import (EXIT, LazyText, add_all, add_common, add_json, add_objective, add_out_dir,
                      add_quiet, add_sampled, add_times)
from .output import progress, say, sampled_lines, shown, table

__all__ = ["add_agents", "add_margins", "add_simulate", "run_agents", "run_margins", "run_simulate"]

SIMULATE = dict(help="simulate the closed-loop consensus scheme",
                description="Simulate the closed-loop distributed scheme over the problem's "
                "horizon (exact propagation between events).",
                epilog=EXIT.format(ok="simulated", fail="the propagation failed"))
MARGINS = dict(help="exact step and delay margins of the sampled scheme",
               description="For each segment's linear loop: the largest stable sampling step, "
               "the delay margin at a step, and the continuous-time delay margin (edopt.verify.margins).",
               epilog=EXIT.format(ok="computed", fail="(not used: margins are findings, not "
                                  "failures)"))
AGENTS = dict(help="run the scheme as message-passing agents (mango-agents)",
              description="Run the plan's scheme as mango agents, one per DG, UG and the VPP, in "
              "sampled rounds (forward Euler every --sample seconds, messages delayed by --delay "
              "samples, lost with probability --loss). Exit 0 when the run completes, 1 when an "
              "agent fell silent (the round, the dead agents of a process that died and the "
              "blocked ones waiting behind them are named), 2 for bad input.",
              epilog="exit status: 0 the run completed; 1 an agent fell silent (named, with the "
              "round); 2 bad input, usage or output location.")


def _methods() -> str:
    from ..run.propagate import METHODS
    return "one of " + ", ".join(METHODS)


# ---------------------------------------------------------------------------- simulate
def add_simulate(s) -> None:
    s.add_argument("file", help="problem file (TOML)")
    add_times(s, "report the state at these times [s] (an event time: just before it); "
              "repeatable: --at 400 --at 800 means both (default: the final state)")
    s.add_argument("--dt", type=float, default=None,
                   help="output grid step [s] (default: horizon/2400; horizon/240 above 10^5 states)")
    s.add_argument("--method", default="auto", metavar="NAME", help=LazyText(_methods))
    add_objective(s)
    add_out_dir(s, "trajectory.npz, trajectory.csv and final.json")
    add_all(s)
    add_common(s)
    add_sampled(s)


def _state_lines(args, p, st) -> list[str]:
    """The state at one time: the flexible agents' MCs and P_M per subgrid, the UG outputs."""
    lamF = st["lambda"][p.flexible]
    nu = shown(args, p.mu)
    return (["", f"state at t = {st['t']:g} s"]
            + table(["subgrid", "λ_flex [$/kWh]", "P_M [kW]"],
                    [[p.subgrid_names[j], f"{lamF[j]:.6f}", f"{st['P_M'][j]:.3f}"]
                     for j in range(shown(args, p.m))], total=p.m, what="subgrids")
            + ["UG outputs [kW]: " + ", ".join(f"{nm} {st['P_UG'][k]:.3f}"
                                               for k, nm in enumerate(p.ug_names[:nu]))
               + (f", ... {p.mu - nu} more" if p.mu > nu else "")])


def run_simulate(args) -> int:
    from ..model.io import dumps, load_problem
    from ..report.export import write_trajectory
    from ..util.console import solver_output_off
    from .output import out_dir

    p = load_problem(args.file)
    prog = progress(args, f"{args.file}: ")
    with out_dir(args.out) as tmp:  # the output location is checked before the run
        with solver_output_off():  # continuous, or sampled with --sample
            tr = common.run(p, args, times=args.at, dt=args.dt, method=args.method, progress=prog)
        if tmp is not None:
            prog(0, 0, "writing")
            write_trajectory(tr, tmp)
    prog.close()
    if args.json:
        print(dumps(tr.to_dict(args.at)))
        return 0
    lines = [f"{p.name}: simulated 0..{p.horizon:g} s ({len(tr.time)} output times, method "
             f"{tr.method}) in {tr.wall_time:.3f} s; invariant drift {tr.invariant_drift:.2e} kW"]
    lines += sampled_lines(tr)
    for r in tr.segments:
        s_ = r.segment
        lines.append(f"  [{s_.t_start:g}, {s_.t_end:g}) s: weights {s_.weights}; Ω certificate "
                     f"{'ok' if r.cert_omega.ok else 'FAILS'} (residual {r.cert_omega.residual:.1e}), "
                     f"R certificate {'ok' if r.cert_R.ok else 'FAILS'} (residual {r.cert_R.residual:.1e})")
    lines += [f"  warning: {w}" for w in tr.warnings]
    for st in (tr.at(t) for t in args.at) if args.at else [tr.final()]:
        lines += _state_lines(args, p, st)
    if args.out:
        lines.append(f"\nwrote {args.out}/trajectory.npz, trajectory.csv, final.json")
    say(args, *lines)
    return 0


# ----------------------------------------------------------------------------- margins
def add_margins(g) -> None:
    g.add_argument("file", help="problem file (TOML)")
    g.add_argument("--at", type=float, default=None, metavar="T",
                   help="only the segment in force at T [s] (default: every segment)")
    g.add_argument("--sample", type=float, default=None, metavar="H",
                   help="step H [s] for the convergence factor and the delay margin "
                   "(default: step margins only)")
    g.add_argument("--max-delay", type=int, default=None, metavar="D",
                   help="largest delay [steps] the margin scan tries (default: 64)")
    g.add_argument("--report", default=None, metavar="DIR",
                   help="also write the communication report (Markdown + PNG) into DIR (default: none)")
    add_common(g)


def _margin_lines(s) -> list[str]:
    """One segment's margins: the step margin, and at --sample the delay margin."""
    mu = s.limiting_mode
    lines = [f"  [{s.t_start:g}, {s.t_end:g}) s: max_step {s.max_step:.6g} s (mode "
             f"{mu.real:.6g}{mu.imag:+.6g}j in {s.limiting_block}); {s.marginal} "
             f"marginal of {s.n_modes} modes; every delay stable below h = "
             f"{s.positive_step:.6g} s; continuous-time delay margin "
             f"{s.continuous_delay_margin:g} s (max ρ(D⁻¹A) = {s.continuous_gain:.6g})"]
    if s.sample is None:
        return lines
    dm = s.delay_margin_steps
    if dm is None:
        txt = f"stable up to {s.max_delay} steps (unknown beyond)"
    elif dm == float("inf"):
        txt = f"inf ({s.delay_method}: stable for every delay)"
    elif dm < 0:
        txt = f"none: unstable without delay (h > max_step; ρ = {s.rho_past_margin:.12g})"
    else:
        txt = (f"{dm:g} steps = {s.delay_margin_s:.6g} s (ρ = {s.rho_at_margin:.12g} at "
               f"d = {dm:g}, {s.rho_past_margin:.12g} at d = {dm + 1:g}; {s.delay_block})")
    return lines + [f"    h = {s.sample:g} s: convergence factor {s.rate:.12g} per step; "
                    f"delay margin {txt}"]


def run_margins(args) -> int:
    from ..design.plan import plan
    from ..model.io import dumps, load_problem
    from ..util.console import solver_output_off
    from ..verify.margins import MAX_DELAY, margins

    p = load_problem(args.file)
    with solver_output_off():
        pl = plan(p, ground_truth=args.report is not None)
    mg = margins(p, pl, sample=args.sample, at=args.at,
                 max_delay=MAX_DELAY if args.max_delay is None else args.max_delay)
    if args.report:
        from ..studies.comm import write_comm_report

        with solver_output_off():
            write_comm_report(p, pl, args.report)
    if args.json:
        print(dumps(mg.to_dict()))
        return 0
    lines = [f"{p.name}: margins of the sampled loop (marginal modes excluded: they stay at "
             "modulus 1, the conserved χ_f and estimator invariant)"]
    for s in mg.segments:
        lines += _margin_lines(s)
    if args.report:
        lines.append(f"wrote {args.report}/communication.md and its figures")
    say(args, *lines)
    return 0


# ------------------------------------------------------------------------------ agents
def add_agents(a) -> None:
    a.add_argument("file")
    add_sampled(a, required=True)
    a.add_argument("--transport", choices=("sim", "tcp"), default="sim",
                   help="sim: mango's simulation world (default); tcp: OS processes on 127.0.0.1")
    a.add_argument("--processes", type=int, default=1, metavar="N",
                   help="tcp: number of OS processes (one mango container each)")
    add_times(a, "report the state at these times [s] (the last sample's; default: the final "
              "state)")
    a.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="tcp: seconds an agent waits for a message before the run stops "
                   "(default 10)")
    add_objective(a)
    a.add_argument("--serve", default=None, metavar="ADDRFILE",
                   help="start one host's containers of a multi-host run (with --host; default: off)")
    a.add_argument("--host", default=None, metavar="NAME",
                   help="with --serve: this host's name (default: none)")
    a.add_argument("--result", default=None, help=argparse.SUPPRESS)  # the tcp coordinator's
    a.add_argument("--parent", type=int, default=None, help=argparse.SUPPRESS)  # its pid
    a.add_argument("--out", default=None, metavar="DIR",
                   help="write trajectory.npz/.csv, final.json and agents.json into DIR (default: none)")
    add_json(a)
    add_quiet(a, "print nothing but errors (with --json: only the JSON); no worker lines")


def _agents_print(p, d, run) -> None:
    import numpy as np

    print(f"{p.name}: {run.schedule.rounds} rounds of h = {run.schedule.sample:g} s as agents "
          f"over {d['transport']} ({d['processes']} process{'es' if d['processes'] != 1 else ''}), "
          f"delay {run.schedule.delay}, loss {run.schedule.loss:g}: {d['messages']} messages "
          f"({d['lost']} lost, {d['dropped']} dropped as malformed or unexpected, "
          f"{d['dropped_nan']} of them NaN) in {d['wall_time']:.3f} s")
    for st in d.get("states", []):
        print(f"  t = {st['t']:g} s: MCs of the flexible agents "
              + ", ".join(f"{x:.6f}" for x in np.asarray(st["lambda"])[p.flexible][:8])
              + "; UG outputs " + ", ".join(f"{x:.3f}" for x in st["P_UG"]))


def _fault_message(fault) -> str:
    """The one stderr line of a failed run: the dead agents (their process died) apart from
    the blocked ones (alive, waiting behind them), and how each process ended."""
    procs = "; ".join(f"{h}: {v}" for h, v in fault.get("processes", {}).items())
    if fault.get("dead"):
        who = "dead agents " + ", ".join(fault["dead"]) + " (their process died)"
        if fault.get("blocked"):
            who += ("; blocked agents " + ", ".join(fault["blocked"])
                    + " (alive, waiting behind them)")
    else:
        who = "silent agents " + (", ".join(fault.get("silent_agents", [])) or "(none named)")
    return (f"edopt agents: run stopped at round {fault.get('round')}: {who}"
            + (f" ({procs})" if procs else ""))


def _emit(args, p, run, d) -> int:
    """Write --out, print the JSON or the summary; exit 1 (and say why) if the run failed."""
    from pathlib import Path

    from ..model.io import dumps, write_atomic
    from ..report.export import write_trajectory

    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        if run is not None and run.trajectory is not None:
            write_trajectory(run.trajectory, out)
        write_atomic(out / "agents.json", dumps(d))
    if args.json:
        print(dumps(d))
    elif run is not None and run.ok and not args.quiet:
        _agents_print(p, d, run)
    if d.get("status") == "failed":
        print(_fault_message(d["fault"]), file=sys.stderr)
        return 1
    return 0


def _serve(args, p, pl, timeout) -> int:
    """One host's containers of a multi-host run (--serve); the VPP's host assembles it."""
    from pathlib import Path

    from ..model.io import dumps, to_jsonable, write_atomic
    from ..run.agents import AgentRun, assemble_trajectory, make_schedule, serve

    if not args.host:
        raise OptionError("--serve needs --host NAME (this host's name in the address file)")
    sched = make_schedule(p, sample=args.sample, delay=args.delay, loss=args.loss,
                          seed=args.seed, times=args.at)
    res = serve(p, pl, sched, args.serve, args.host, timeout=timeout, parent=args.parent)
    if args.result:
        write_atomic(args.result, dumps(to_jsonable(res)))
    if res["faults"]:
        fault = {"silent_agents": sorted({m for f in res["faults"] for m in f["missing"]}),
                 "round": min(f["round"] for f in res["faults"]), "reports": res["faults"]}
        d = {"status": "failed", "host": args.host, "fault": fault, "partial": res["partial"],
             "messages": res["sent"], "lost": res["lost"], "dropped": res["dropped"],
             "dropped_nan": res["dropped_nan"], "wall_time": res["wall_time"]}
        if args.out:  # one host's part, beside the others'
            Path(args.out).mkdir(parents=True, exist_ok=True)
            write_atomic(Path(args.out) / f"agents-{args.host}.json", dumps(d))
        if args.json:
            print(dumps(d))
        print(_fault_message(fault), file=sys.stderr)
        return 1
    if "histories" not in res:
        if args.quiet:
            return 0
        print(f"{p.name}: host {args.host!r} ran {len(res['agents'])} agents to the end "
              f"({res['sent']} messages sent, {res['dropped']} dropped) in "
              f"{res['wall_time']:.3f} s; the VPP's host has the results")
        return 0
    tr = assemble_trajectory(p, pl, sched, res["histories"], "tcp", res["wall_time"], res["hosts"])
    run = AgentRun(tr, "tcp", res["hosts"], res["sent_total"], res["lost_total"],
                   res["dropped_total"], res["wall_time"], sched, run_time=res["wall_time"],
                   dropped_nan=res["dropped_nan_total"])
    d = run.to_dict(args.at)
    d["host"] = args.host
    return _emit(args, p, run, d)


def run_agents(args) -> int:
    from ..design.plan import plan
    from ..model.io import load_problem
    from ..run.agents import DEFAULT_TIMEOUT, run_agents as run_scheme

    p = load_problem(args.file)
    timeout = DEFAULT_TIMEOUT if args.timeout is None else args.timeout
    if not timeout > 0:
        raise OptionError(f"--timeout: must be > 0 s, found {timeout!r}")
    pl = plan(p, objective=args.objective, ground_truth=False)
    if args.serve:
        return _serve(args, p, pl, timeout)

    def started(pids, hosts):
        for h, pid in pids.items() if not args.quiet else ():
            ip, port = hosts[h]
            print(f"edopt agents: worker {h} pid {pid} on {ip}:{port}", file=sys.stderr,
                  flush=True)

    run = run_scheme(p, pl, sample=args.sample, delay=args.delay, loss=args.loss, seed=args.seed,
                     times=args.at, transport=args.transport, processes=args.processes,
                     timeout=timeout, problem_file=args.file, on_start=started)
    return _emit(args, p, run, run.to_dict(args.at))
