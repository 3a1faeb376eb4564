"""Commands that run studies: ``sweep`` (a scenario sweep and its report), ``bench``
(timings against baselines) and ``selftest`` (the random-problem campaign).  Each command
parses, calls the API and prints."""
from __future__ import annotations

from ..errors import OptionError
from .common import execution_model
from .options import EXIT, add_common, add_json, add_quiet, add_sampled
from .output import say

__all__ = ["add_bench", "add_day", "add_selftest", "add_sweep", "run_bench", "run_day", "run_selftest",
           "run_sweep"]

SWEEP = dict(help="run a scenario sweep (grid or random axes) and report it",
             description="Run every scenario of a sweep spec (problems/sweeps/README.md) through "
             "plan → simulate → verify and write DIR/results.csv, base.csv, summary.json, "
             "report.md and report.html. Exit 0 when every scenario ran (whatever the verdicts), "
             "1 when some scenario ended with an error, 2 for a bad spec or option.",
             epilog="exit status: 0 every scenario ran (whatever the verdicts); 1 some scenario "
             "ended with an error row; 2 bad spec, option or output location.")
BENCH = dict(help="benchmarks against baselines, printed (--out: Markdown)",
             description="Time edopt's routes against baselines in one process; print the table "
             "(and write Markdown with a plot only with --out).",
             epilog="exit status: 0 done; 2 bad usage or output location (checked before any "
             "timing). Errors go to stderr as one line 'edopt: error: ...'.")
SELFTEST = dict(help="random-problem campaign: every route against an independent answer (exit "
                "1 on any failure)",
                epilog=EXIT.format(ok="no failure", fail="a route disagreed with its independent "
                                   "answer (one line per failure)"))
DAY = dict(help="a day of 15-minute intervals: tracking error and cost of distribution per "
           "weight rule", description="Run FILE (events = intervals, e.g. problems/profiles/"
           "paper-day.toml) once per weight rule (fixed, redesign, local, warm) with the exact "
           "continuous model and compare every interval with its centralized optimum; print the "
           "cost of distribution per rule, and with --report DIR write the day report "
           "(docs/how-to/day.md).",
           epilog="exit status: 0 done; 2 bad input or option.")


# ------------------------------------------------------------------------------- day
def add_day(d) -> None:
    d.add_argument("file", metavar="FILE", help="problem file (TOML) with the intervals as events")
    d.add_argument("--report", default=None, metavar="DIR",
                   help="write report.md, day.json, intervals.csv and the figures into DIR (default: print only)")
    d.add_argument("--dt", type=float, default=5.0, metavar="S",
                   help="output step of the trajectory [s] (default 5; the cost integral's grid)")
    d.add_argument("--rules", default="fixed,redesign,local,warm", metavar="LIST",
                   help="comma-separated weight rules (default fixed,redesign,local,warm)")
    add_sampled(d)
    add_common(d, json_help="print the day's totals per rule as one JSON document")


def run_day(args) -> int:
    from ..model.read import load_problem
    from ..report.day import render_day_report
    from ..studies.day import DAY_RULES, day_study

    rules = tuple(r.strip() for r in args.rules.split(",") if r.strip())
    bad = [r for r in rules if r not in DAY_RULES]
    if bad or not rules:
        raise OptionError(f"--rules: choose among {', '.join(DAY_RULES)}, found {args.rules!r}")
    if not args.dt > 0:
        raise OptionError(f"--dt: must be > 0, found {args.dt!r}")
    model, options = execution_model(args)  # --delay etc. without --sample: an error
    st = day_study(load_problem(args.file), rules=rules, dt=args.dt, model=model,
                   options=options)
    central = st.runs[0].central_cost.sum()
    if args.report:
        render_day_report(st, args.report)
    if args.json:
        from ..model.io import dumps
        from ..report.numbers import round_json
        print(dumps(round_json({
            "problem": st.problem_name, "intervals": len(st.t_start),
            "centralized_cost": float(central), "report": args.report,
            "model": {"name": st.model, **st.model_options},
            "rules": [{"rule": r.rule, "cost_of_distribution": float(r.cost_gap.sum()),
                       "imbalance_kwh": float(r.imbalance_kwh.sum()),
                       "settled": int(r.settled.sum()), "messages": int(r.messages.sum())}
                      for r in st.runs]})))
        return 0
    say(args, f"{st.problem_name}: {len(st.t_start)} intervals; {st.model_words}; "
        f"centralized cost {central:.6g} $")
    for r in st.runs:
        say(args, f"{r.rule:<9} cost of distribution {r.cost_gap.sum():.3g} $ "
            f"({r.cost_gap.sum() / central:.3g} of the centralized), imbalance "
            f"{r.imbalance_kwh.sum():.3g} kWh, {int(r.settled.sum())} of {len(st.t_start)} "
            f"intervals settled, {int(r.messages.sum())} design messages; simulation "
            f"{r.sim_time:.3g} s, plan {r.plan_time:.3g} s"
            + ("" if r.diverged_at is None else
               f"; DIVERGED at t = {r.diverged_at:.6g} s (later intervals: no numbers)"))
    if args.report:
        say(args, f"wrote {args.report}/report.md")
    return 0


# ------------------------------------------------------------------------------- sweep
def add_sweep(w) -> None:
    from ..studies.sweep import DEFAULT_EXECUTOR, EXECUTORS, executor_help

    w.add_argument("spec", metavar="SPEC", help="sweep spec (TOML)")
    w.add_argument("--out", required=True, metavar="DIR",
                   help="output folder (required): results.csv, summary.json, the report")
    w.add_argument("--executor", choices=tuple(EXECUTORS), default=DEFAULT_EXECUTOR,
                   help=executor_help())
    w.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes (default: the CPU count)")
    w.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="tcp://host:port of a running Dask scheduler (with --executor dask; default: a "
                   "LocalCluster)")
    w.add_argument("--limit", type=int, default=None, metavar="N",
                   help="run only the first N scenarios (default: all)")
    w.add_argument("--resume", action="store_true",
                   help="keep the rows of DIR/journal.jsonl and run only the missing ones and those "
                   "whose worker failed (default: off)")
    add_quiet(w, "print nothing but errors: no progress line, no summary (default: off)")
    add_json(w, "print summary.json on stdout (nothing else)")


def run_sweep(args) -> int:
    from ..studies.sweep import load_spec, run_sweep as sweep

    spec = load_spec(args.spec)
    s = sweep(spec, args.out, executor=args.executor, workers=args.workers,
              scheduler=args.scheduler, limit=args.limit, resume=args.resume,
              quiet=args.quiet or args.json)
    errors = sum(d["error"] for d in s["problems"].values())
    if args.json:
        from ..model.io import dumps
        print(dumps(s))
    if args.json or args.quiet:
        return 1 if errors else 0
    for name, d in s["problems"].items():
        print(f"{name}: base {d['base']}; {d['passed']} passed, {d['failed']} failed, "
              f"{d['error']} error(s); {d['flipped']} flip(s)")
    part = "" if s["complete"] else f" (partial: {s['rows']} of {s['scenarios']})"
    print(f"{s['rows']} scenarios{part} in {s['timing']['wall_s']:.1f} s on {s['executor']}; "
          f"wrote {args.out}/results.csv, summary.json, report.md, report.html")
    return 1 if errors else 0


# ------------------------------------------------------------------------------- bench
def add_bench(b) -> None:
    b.add_argument("--quick", action="store_true", help="small sizes: well under a minute")
    b.add_argument("--repeat", type=int, default=5, help="timed runs per figure (median)")
    b.add_argument("--out", default=None, metavar="FILE",
                   help="also write Markdown to FILE and a PNG plot beside it (default: print "
                   "only; the committed reports/benchmarks.md comes from a full run)")
    b.add_argument("--also", nargs="+", default=[], metavar="RUN.md",
                   help="with --out: earlier runs' reports (written by --out) whose figures "
                   "join the Goals table, judged on the median of every run's own figures "
                   "(default: this run alone)")
    add_common(b, json_help="print the rows and the machine as one JSON document")


def run_bench(args) -> int:
    from dataclasses import asdict
    from pathlib import Path

    from ..model.io import dumps
    from ..report.export import check_out_file
    from ..studies.bench import machine, run_bench as bench, write_markdown

    if args.repeat < 1:
        raise OptionError(f"--repeat: must be >= 1, found {args.repeat}")
    if args.also and not args.out:
        raise OptionError("--also: needs --out FILE (the report whose Goals table it joins)")
    from ..studies.benchgoals import rows_from_markdown

    others = []
    for f in args.also:  # read before any timing: a bad file fails at once
        try:
            rows_f = rows_from_markdown(Path(f).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as e:
            raise OptionError(f"--also {f}: cannot read a benchmark report ({e})") from None
        if not rows_f:
            raise OptionError(f"--also {f}: no benchmark row in it (a file written by edopt bench --out)")
        others.append(rows_f)
    if args.out:
        check_out_file(args.out)
        check_out_file(Path(args.out).with_suffix(".png"))
    quiet = args.quiet or args.json
    if not quiet:
        print(f"{'group':<42} {'size':>9} {'method':<38} {'median':>12} (runs) speed-up  accuracy",
              flush=True)
    rows = bench(quick=args.quick, repeat=args.repeat,
                 log=None if quiet else (lambda s: print(s, flush=True)))
    if args.out:
        note = "" if not others else (
            f"The Goals table takes the median of this run's and {len(others)} earlier run(s)' "
            "own figures (--also) and lists each.")
        write_markdown(rows, args.out, quick=args.quick, repeat=args.repeat, note=note,
                       other_runs=others)
        say(args, f"wrote {args.out}")
    if args.json:
        print(dumps({"quick": args.quick, "repeat": args.repeat, "machine": machine(),
                     "rows": [asdict(r) for r in rows]}))
    return 0


# ---------------------------------------------------------------------------- selftest
def add_selftest(t) -> None:
    t.add_argument("--count", type=int, default=100, help="number of problems (default 100)")
    t.add_argument("--seed", type=int, default=0, help="campaign seed (default 0)")
    add_json(t, "print one JSON document: passed, count, seed, the failures and the summary")
    add_quiet(t, "print only the failure lines (no summary)")


def run_selftest(args) -> int:
    from ..studies.selftest import campaign

    if args.count < 1:
        raise OptionError(f"--count: must be >= 1, found {args.count}")
    c = campaign(args.count, args.seed)
    if args.json:
        from ..model.io import dumps
        print(dumps({"passed": c.passed, "count": c.count, "seed": c.seed,
                     "failures": [str(f) for f in c.failures], "summary": c.summary()}))
        return 0 if c.passed else 1
    for f in c.failures:
        print(f)
    if not args.quiet:
        print(c.summary())
    return 0 if c.passed else 1
