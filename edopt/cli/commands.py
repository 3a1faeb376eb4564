"""The ``edopt`` command line: parse, call the API, print.  No mathematics here.

Exit status of every command: 0 all good, 1 a check or solve failed, 2 bad input or
usage (a bad problem file, option or output location).  ``report`` over many files:
2 if any file was invalid, else 1 if any failed, else 0.

Standard output carries results only: with ``--json`` exactly one JSON document (solver
chatter is kept off it at the file-descriptor level, :mod:`edopt.console`); errors,
warnings and the progress line go to stderr; ``--quiet`` leaves only errors.
"""
from __future__ import annotations

import argparse
import contextlib
import sys
import warnings

from .. import __version__
from ..util.console import solver_output_off
from ..errors import (DesignError, EdoptError, OptionError, ProblemError, SimulationError,
                     SolverError)
from ..model.io import dumps, load_problem
from ..studies.sweep import is_sweep_spec

__all__ = ["main", "TABLE_ROWS"]

#: Rows shown per table unless ``--all`` (the rest are counted; ``--json``/``--csv`` hold all).
TABLE_ROWS = 40

_EXIT = ("exit status: 0 {ok}; 1 {fail}; 2 bad input or usage (a bad problem file, option "
         "or output location). Errors go to stderr as one line 'edopt: error: ...'.")


class _Formatter(argparse.HelpFormatter):
    """Every option's default in its help: ``(default: X)``, ``(default: off)`` for a
    flag; an option whose default is None says what None means in its own help."""

    def _get_help_string(self, action):
        h = action.help or ""
        if (not action.option_strings or "default" in h or action.required
                or action.default is argparse.SUPPRESS
                or isinstance(action, (argparse._HelpAction, argparse._VersionAction))):
            return h
        if isinstance(action, argparse._StoreTrueAction):
            return h + " (default: off)"
        if action.default is None or action.default == []:
            return h
        return h + " (default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _Formatter)
        super().__init__(*args, **kwargs)

    def error(self, message):  # usage errors exit 2, as argparse does, with our prefix
        self.print_usage(sys.stderr)
        self.exit(2, f"edopt: error: {message}\n")


def _qp_solvers() -> str:
    from ..optimum.centralized import solvers_for
    return ", ".join(solvers_for("QP"))


def _common(parser, *, json_help="print one JSON document on stdout (nothing else)"):
    parser.add_argument("--json", action="store_true", help=json_help)
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="print nothing but errors (with --json: only the JSON); "
                        "no progress line, no warnings")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="edopt", description="Design and verify distributed cluster economic "
                "dispatch schemes for VPP-aggregated microgrids.",
                epilog=_EXIT.format(ok="all good", fail="a check or solve failed")
                + " Run 'edopt COMMAND --help' for a command's options.")
    p.add_argument("--version", action="version", version=f"edopt {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    v = sub.add_parser("validate", help="check problem files and summarise them",
                       description="Check every problem file (folders: every *.toml below "
                       "them): the schema, the structure, and what the weight design will "
                       "meet (positive targets at t = 0 and at each redesign event). "
                       "Exit 0 if all are valid, 2 if any is invalid.")
    v.add_argument("paths", nargs="+", metavar="PATH", help="problem files or folders of them")
    v.add_argument("--quiet", action="store_true",
                   help="print only invalid files, warnings and the summary line")

    s = sub.add_parser("solve", help="solve the centralized cluster ED problem (ground truth)",
                       description="Solve the centralized cluster economic dispatch problem "
                       "(a QP) for the data in force at a time, and print edopt's own KKT "
                       "residuals beside the solver's status.",
                       epilog=_EXIT.format(ok="solved", fail="not solved (infeasible, solver "
                                           "status other than optimal)"))
    s.add_argument("file", help="problem file (TOML; schema in problems/README.md)")
    s.add_argument("--solver", default="CLARABEL", metavar="NAME",
                   help="a cvxpy solver that handles QPs (installed here: "
                   f"{_qp_solvers()}), or 'analytic' (closed-form KKT optimum, no limits on "
                   "P_M or UG outputs)")
    s.add_argument("--at", type=float, default=0.0, metavar="T",
                   help="solve the data in force at time T [s]")
    s.add_argument("--csv", default=None, metavar="FILE",
                   help="also write the result as CSV (columns kind, name, subgrid, P, "
                   "marginal_cost, gamma, P_M, D; see README); default: no CSV")
    s.add_argument("--all", action="store_true",
                   help=f"print every row (default: the first {TABLE_ROWS} of each table)")
    _common(s)

    for add in _EXTRA_PARSERS:
        add(sub)
    return p


def _objective_names():
    from ..design.weights import REGISTRY
    return tuple(REGISTRY)


def _add_weights(sub):
    from ..design.weights import REGISTRY
    w = sub.add_parser("weights", help="design the communication weights Ω and R",
                       description="Design the communication weights Ω (between subgrids) "
                       "and R (between utility grids) so that the consensus reaches the "
                       "optimum, and certify them.",
                       epilog=_EXIT.format(ok="both certificates hold (always 0 with "
                                           "--compare: a failing row is a finding)",
                                           fail="a certificate fails"))
    w.add_argument("file", help="problem file (TOML)")
    w.add_argument("--objective", default=None, metavar="NAME",
                   help=f"one of {', '.join(REGISTRY)} (default: the file's "
                   "[weights] objective, else min-norm; fastest needs lo > 0, default "
                   "0.1 x the max-min value)")
    w.add_argument("--lo", type=float, default=None,
                   help="lower bound on every edge weight (default: the file's, else 0)")
    w.add_argument("--hi", type=float, default=None,
                   help="upper bound on every edge weight (default: the file's, else none)")
    w.add_argument("--at", type=float, default=0.0, metavar="T", help="data in force at T [s]")
    w.add_argument("--method", choices=("closed-form", "cvxpy"), default="closed-form",
                   help="closed form (fast path) or the same LP/QP in cvxpy")
    w.add_argument("--solver", default=None, metavar="NAME",
                   help="cvxpy solver with --method cvxpy (default: CLARABEL; QP objectives "
                   f"need a QP solver, installed here: {_qp_solvers()})")
    w.add_argument("--compare", action="store_true",
                   help="one row per objective, with its closed loop's settling time (VF08, "
                   "simulated); with --method cvxpy an objective without a cvxpy form "
                   "(fastest) uses its own method")
    w.add_argument("--csv", default=None, metavar="FILE",
                   help="also write the weights as CSV, one row per edge (columns objective, "
                   "graph, receiver, sender, weight); default: no CSV")
    _common(w)


def _add_simulate(sub):
    from ..run.dynamics import METHODS
    s = sub.add_parser("simulate", help="simulate the closed-loop consensus scheme",
                       description="Simulate the closed-loop distributed scheme over the "
                       "problem's horizon (exact propagation between events).",
                       epilog=_EXIT.format(ok="simulated", fail="the propagation failed"))
    s.add_argument("file", help="problem file (TOML)")
    s.add_argument("--at", type=float, nargs="+", action="extend", default=[], metavar="T",
                   help="report the state at these times [s] (an event time: just before it); "
                   "repeatable: --at 400 --at 800 means both (default: the final state)")
    s.add_argument("--dt", type=float, default=None,
                   help="output grid step [s] (default: horizon/2400; horizon/240 above 10^5 states)")
    s.add_argument("--method", default="auto", metavar="NAME",
                   help="one of " + ", ".join(METHODS))
    s.add_argument("--objective", default=None, metavar="NAME",
                   help=f"weight-design objective: one of {', '.join(_objective_names())} "
                   "(default: the file's)")
    s.add_argument("--out", default=None, metavar="DIR",
                   help="write trajectory.npz, trajectory.csv and final.json into DIR "
                   "(checked before the run; complete or not at all); default: no files")
    s.add_argument("--all", action="store_true",
                   help=f"print every row (default: the first {TABLE_ROWS})")
    _common(s)
    _add_sampled_options(s)  # issue 13


def _add_verify(sub):
    v = sub.add_parser("verify", help="compare the distributed scheme with the centralized optimum",
                       description="Plan, simulate and verify one problem: coded checks per "
                       "segment between events.",
                       epilog=_EXIT.format(ok="every check passes", fail="a check fails"))
    v.add_argument("file", help="problem file (TOML)")
    v.add_argument("--out", default=None, metavar="DIR",
                   help="write verification.json, report.md, report.html and figures into DIR "
                   "(checked before the run; complete or not at all); default: no files")
    v.add_argument("--tol", action="append", default=[], metavar="NAME=VALUE",
                   help="override a tolerance (code VF01 or name mc_consensus); repeatable "
                   "(default: edopt.checks' defaults)")
    v.add_argument("--ignore", action="append", default=[], metavar="CODE",
                   help="do not count a check toward the verdict; repeatable (default: none)")
    v.add_argument("--solver", default=None, metavar="NAME",
                   help=f"ground-truth QP solver (default: CLARABEL; installed: {_qp_solvers()})")
    v.add_argument("--objective", default=None, metavar="NAME",
                   help=f"weight-design objective: one of {', '.join(_objective_names())} "
                   "(default: the file's)")
    v.add_argument("--format", choices=("png", "svg", "pdf"), default="png", dest="fig_format",
                   help="figure files of --out (default: png; report.html embeds PNG, or inline SVG)")
    _common(v, json_help="print verification.json to stdout (nothing else)")
    _add_sampled_options(v)  # issue 13
    r = sub.add_parser("report", help="verify many problems and write an index page",
                       description="Verify every problem file given (folders: every *.toml "
                       "under them), write one report per problem and an index. A file that "
                       "cannot be loaded or designed is an INVALID row with its error; the "
                       "others are still verified.",
                       epilog="exit status: 0 every file verified and passed; 1 a check "
                       "failed (or a solver crashed) in some file; 2 some file was invalid, "
                       "or bad usage or output location (checked before any work).")
    r.add_argument("paths", nargs="+", metavar="PATH", help="problem files or folders of them")
    r.add_argument("--out", required=True, metavar="DIR",
                   help="folder for index.html, index.md and one folder per problem (required)")
    r.add_argument("--tol", action="append", default=[], metavar="NAME=VALUE",
                   help="as for verify (default: edopt.checks' defaults)")
    r.add_argument("--ignore", action="append", default=[], metavar="CODE",
                   help="as for verify (default: none)")
    r.add_argument("--solver", default=None, metavar="NAME",
                   help="ground-truth QP solver (default: CLARABEL)")
    r.add_argument("--format", choices=("png", "svg", "pdf"), default="png", dest="fig_format",
                   help="figure files (default: png; report.html embeds PNG, or inline SVG)")
    _common(r, json_help="print a JSON summary (one entry per file) instead of the lines")


def _add_bench(sub):
    b = sub.add_parser("bench", help="benchmarks against baselines, printed (--out: Markdown)",
                       description="Time edopt's routes against baselines in one process; "
                       "print the table (and write Markdown with a plot only with --out).",
                       epilog="exit status: 0 done; 2 bad usage or output location (checked "
                       "before any timing). Errors go to stderr as one line 'edopt: error: ...'.")
    b.add_argument("--quick", action="store_true", help="small sizes: well under a minute")
    b.add_argument("--repeat", type=int, default=5, help="timed runs per figure (median)")
    b.add_argument("--out", default=None, metavar="FILE",
                   help="also write Markdown to FILE and a PNG plot beside it (default: print "
                   "only; the committed reports/benchmarks.md comes from a full run)")
    _common(b, json_help="print the rows and the machine as one JSON document")


def _add_selftest(sub):
    t = sub.add_parser("selftest", help="random-problem campaign: every route against an "
                       "independent answer (exit 1 on any failure)",
                       epilog=_EXIT.format(ok="no failure", fail="a route disagreed with its "
                                           "independent answer (one line per failure)"))
    t.add_argument("--count", type=int, default=100, help="number of problems (default 100)")
    t.add_argument("--seed", type=int, default=0, help="campaign seed (default 0)")


_EXTRA_PARSERS: list = [_add_weights, _add_simulate, _add_verify, _add_bench, _add_selftest]
_COMMANDS: dict = {}


def _fmt(x, spec=".3g"):
    return "-" if x is None else format(x, spec)


def _say(args, *lines) -> None:
    """Print unless --quiet (or --json: the JSON is the only stdout)."""
    if not (args.quiet or getattr(args, "json", False)):
        for ln in lines:
            print(ln)


def _progress(args, prefix: str = ""):
    from ..util.progress import Progress
    pr = Progress(enabled=not (args.quiet or getattr(args, "json", False)))
    pr.prefix = prefix
    return pr


def _table(head, rows, *, total: int | None = None, what: str = "rows") -> list[str]:
    """Text table with each column as wide as its widest cell (first column left-aligned,
    the others right-aligned, two spaces between); ``total`` > len(rows) adds a count of
    the rows left out."""
    cells = [list(map(str, head))] + [[str(c) for c in r] for r in rows]
    wid = [max(len(r[k]) for r in cells) for k in range(len(head))]
    out = ["  ".join(c.ljust(wid[k]) if k == 0 else c.rjust(wid[k]) for k, c in enumerate(r)).rstrip()
           for r in cells]
    if total is not None and total > len(rows):
        out.append(f"... {total - len(rows)} more {what} (--all prints every row; --json or "
                   "--csv holds them all)")
    return out


def _shown(args, n: int) -> int:
    return n if getattr(args, "all", False) else min(n, TABLE_ROWS)


def _check_solver(solver: str | None, kinds=("QP",)) -> None:
    """A named cvxpy solver must be installed and able to solve every kind (before work)."""
    from ..optimum.centralized import solver_name
    for kind in kinds:
        solver_name(solver or "CLARABEL", kind)


def _cmd_weights(args) -> int:
    from ..report.export import check_out_file, write_weights_csv
    from ..design.weights import OBJECTIVES, REGISTRY, design_weights

    if args.csv:
        check_out_file(args.csv)
    p = load_problem(args.file)
    opts = dict(t=args.at, lo=args.lo, hi=args.hi, method=args.method, solver=args.solver)
    if args.compare:
        objs = [o for o in REGISTRY if not (o == "lp" and p.weights.f is None)]  # lp needs f
    else:
        objs = [args.objective or p.weights.objective]
    if args.method == "cvxpy":  # a named solver must take every LP/QP asked of it, before work
        if not args.compare and any(o not in REGISTRY for o in objs):
            raise OptionError(f"unknown objective {objs[0]!r}; choose one of {', '.join(REGISTRY)}")
        # Ω by each objective; R by the same one, except that `lp` (a cost on 𝒜's edges) gives R min-norm
        cv = [o for o in objs if o in OBJECTIVES]  # --compare: the others keep their own route
        kinds = {OBJECTIVES[o] for o in cv} | {OBJECTIVES["min-norm" if o == "lp" else o] for o in cv}
        _check_solver(args.solver, sorted(kinds, reverse=True))
    with solver_output_off():
        if args.compare:
            rows = [(obj, design_weights(p, objective=obj, **(opts | {"method": (
                args.method if obj in OBJECTIVES else "closed-form")}))) for obj in objs]
            settle = {obj: _settling(p, obj, args) for obj in objs}
        else:
            d = design_weights(p, objective=args.objective, **opts)
    if args.csv:
        write_weights_csv([d for _, d in rows] if args.compare else [d], args.csv)
    if args.compare:
        if args.json:
            print(dumps([d.to_dict() | {"settling": settle[obj]} for obj, d in rows]))
            return 0
        head = ["objective", "total", "largest", "smallest", "edges", "residual", "Hurwitz",
                "rate", "rate bound", "settling [s]", "time [ms]", "certificate"]
        body = []
        for obj, d in rows:
            c = d.omega.certificate
            body.append([obj, f"{c.total_weight:.4f}", f"{c.max_weight:.4f}", f"{c.min_weight:.4f}",
                         f"{c.edges_used}/{c.edges}", f"{c.residual:.1e}", str(c.hurwitz),
                         _fmt(c.rate, ".4f"), _fmt(c.rate_bound, ".4f"), _fmt(settle[obj], ".1f"),
                         f"{d.omega.solve_time * 1e3:.3f}", "ok" if c.ok else "FAILS"])
        notes = [n for _, d in rows for n in d.omega.notes]
        _say(args, f"{p.name}: Ω between subgrids ({p.m} agents, {len(p.flex_edges)} edges), "
             f"data at t = {args.at:g} s", *_table(head, body),
             "rate: K1·(−abscissa) of (𝒜∘Ω)/ρ − I − B [1/s]; rate bound: no design within "
             "these bounds is faster (fastest only); settling: VF08 of the closed loop "
             "(R by the same objective) simulated over the segment in force at --at, "
             "into a 1 % band [s]", *notes)
        if args.csv:
            _say(args, f"wrote {args.csv}")
        return 0  # a comparison table: FAILS rows are findings, not errors
    ok = d.omega.certificate.ok and d.R.certificate.ok
    if args.json:
        print(dumps(d.to_dict()))
        return 0 if ok else 1
    for label, g, names in (("Ω (between subgrids, target Wρ)", d.omega, p.subgrid_names),
                            ("R (between utility grids, target Wᵀ P_M*)", d.R, p.ug_names)):
        c = g.certificate
        lines = [f"{label}: objective {g.objective} ({g.method}), ρ = {g.rho:.10g}"]
        if len(names) <= 12:
            M = g.weights.toarray()
            lines += _table(["receiver \\ sender", *names],
                            [[nm] + [f"{x:.4f}" if x else "0" for x in M[i]] for i, nm in enumerate(names)])
        lines += [f"  certificate: {'ok' if c.ok else 'FAILS'}; min weight {c.min_weight:.4g}, "
                  f"residual {c.residual:.1e}, irreducible {c.irreducible}, reachable {c.reachable}, "
                  f"Hurwitz {c.hurwitz}, rate {_fmt(c.rate, '.4g')} 1/s",
                  f"  weight equations (𝒜∘Ω)v = ρv: {c.equations} equations, {c.unknowns} "
                  f"unknowns, rank {c.rank}: {'determined' if c.determined else 'underdetermined'} "
                  f"(the paper's Remark predicts "
                  f"{'determined' if c.remark_predicts_determined else 'underdetermined'})"]
        if c.rate_bound is not None:  # objective fastest: its optimality certificate
            lines.append(f"  optimality: rate bound {c.rate_bound:.6g} 1/s (no design with lo = "
                         f"{g.lo:.6g}, hi = {g.hi:.6g} is faster), gap {c.optimality_gap:.1e}, "
                         f"{c.iterations} iterations, optimal {c.optimal}")
        lines += [f"  note: {n}" for n in g.notes] + [""]
        _say(args, *lines)
    if args.csv:
        _say(args, f"wrote {args.csv}")
    return 0 if ok else 1


def _settling(p, obj, args):
    """VF08 of the closed loop with Ω and R by ``obj`` and --lo/--hi, in the segment at --at
    (None when the design or the simulation fails: the table row is then a finding)."""
    from dataclasses import replace

    from ..errors import EdoptError
    from ..pipeline import verify_problem

    w = p.weights
    q = replace(p, weights=replace(w, lo=w.lo if args.lo is None else args.lo,
                                   hi=w.hi if args.hi is None else args.hi))
    try:
        with solver_output_off():
            ver = verify_problem(q, objective=obj)
    except EdoptError:
        return None
    seg = next((s for s in reversed(ver.segments) if s.t_start <= args.at), ver.segments[0])
    return float(seg.check("VF08").value)


def _cmd_validate(args) -> int:
    """Every file is checked and reported; one summary line; exit 2 if any is invalid."""
    from pathlib import Path

    import numpy as np

    files: list[tuple[str, str | None]] = []  # (path, why it cannot be read) in order
    for s in args.paths:
        pth = Path(s)
        if pth.is_dir():
            found = [f for f in sorted(pth.rglob("*.toml")) if not is_sweep_spec(f)]  # not problems
            files += [(str(f), None) for f in found] or [(s, "no problem files (*.toml) found")]
        else:
            files.append((s, None if pth.exists() else "file not found"))
    n_bad = n_warn = 0
    for f, why in files:
        try:
            if why:
                raise ProblemError(why, f)
            p = load_problem(f)
        except ProblemError as exc:
            n_bad += 1
            print(f"{f}: INVALID ({len(exc.issues)} issue{'s' if len(exc.issues) != 1 else ''})")
            for msg in exc.issues:
                print(f"  - {msg.removeprefix(f + ': ')}")
            continue
        diag = p.diagnose()
        errors = [d for d in diag if d.severity == "error"]
        warns = [d for d in diag if d.severity != "error"]
        n_warn += len(warns)
        if errors:
            n_bad += 1
            print(f"{f}: INVALID problem {p.name!r}: the weight design cannot be made "
                  f"({len(errors)} issue{'s' if len(errors) != 1 else ''})")
            for d in errors:
                print(f"  - {d}")
        elif not args.quiet:
            bal = "balanced" if p.cluster_balanced.all() else \
                f"NOT balanced in {int((~p.cluster_balanced).sum())} subgrid(s)"
            lim = int(np.count_nonzero(np.isfinite(p.p_min) | np.isfinite(p.p_max)))
            coupled = ("; coupled limits on P_M/UG outputs (no closed-form optimum)"
                       if p.has_coupled_limits else "")
            events = ", ".join(f"t={e.time:g} s ({e.weights})" for e in p.events) or "none"
            print(f"{f}: valid problem {p.name!r}")
            print(f"  {p.n} DGs in {p.m} subgrids, {p.mu} utility grids; "
                  f"{len(p.flex_edges)} inter-cluster edges, {len(p.ug_edges)} UG edges")
            print(f"  {len(p.intra_edges)} intra-cluster edges ({bal}); "
                  f"{int(p.pinned.sum())} pinned subgrid(s), "
                  f"{int(p.ug_pinned.sum())} pinned UG(s)")
            print(f"  {lim} DG(s) with output limits{coupled}")
            print(f"  horizon {p.horizon:g} s, {len(p.events)} event(s): {events}")
        elif warns:
            print(f"{f}: valid problem {p.name!r}")
        for d in warns:
            print(f"  warning: {d}")
    n = len(files)
    print(f"{n} file{'s' if n != 1 else ''}: {n - n_bad} valid, {n_bad} invalid, "
          f"{n_warn} warning{'s' if n_warn != 1 else ''}")
    return 2 if n_bad else 0


def _cmd_solve(args) -> int:
    from ..optimum.centralized import analytic_optimum, solve_centralized
    from ..report.export import check_out_file, write_dispatch_csv

    if args.csv:
        check_out_file(args.csv)
    analytic = args.solver.lower() == "analytic"
    if not analytic:
        _check_solver(args.solver)
    p = load_problem(args.file)
    with solver_output_off():
        r = analytic_optimum(p, t=args.at) if analytic else \
            solve_centralized(p, t=args.at, solver=args.solver)
    if args.csv and r.ok:
        write_dispatch_csv(r, args.csv)
    if args.json:
        print(dumps(r.to_dict()))
        return 0 if r.ok else 1
    _say(args, f"{p.name}: status {r.status} ({r.solver}), data at t = {args.at:g} s")
    if not r.ok:
        _say(args, *([f"  {r.message}"] if r.message else []))
        return 1
    k = r.kkt
    _say(args, f"objective {r.objective:.6f} $/h   build {r.build_time * 1e3:.1f} ms, "
         f"solve {r.solve_time * 1e3:.1f} ms",
         f"KKT ({r.route}): stationarity {k.stationarity:.1e} $/kWh, balance {k.balance:.1e} kW, "
         f"bounds {k.bounds:.1e} kW, complementarity {k.complementarity:.1e} $/h, "
         f"projection {k.projection:.1e} kW", "")
    ns = _shown(args, p.m)
    _say(args, *_table(["subgrid", "gamma [$/kWh]", "D [kW]", "P_M [kW]"],
                       [[p.subgrid_names[j], f"{r.gamma[j]:.6f}", f"{r.D[j]:.3f}", f"{r.P_M[j]:.3f}"]
                        for j in range(ns)], total=p.m, what="subgrids"), "")
    seg = p.segment_at(args.at)
    nu = _shown(args, p.mu)
    _say(args, *_table(["UG", "price [$/kWh]", "P_UG [kW]"],
                       [[p.ug_names[k_], f"{seg.prices[k_]:.4f}", f"{r.P_UG[k_]:.3f}"]
                        for k_ in range(nu)], total=p.mu, what="utility grids"), "")
    nd = _shown(args, p.n)
    lam = r.lam
    _say(args, *_table(["DG", "P [kW]", "MC [$/kWh]"],
                       [[p.dg_names[i], f"{r.P[i]:.3f}", f"{lam[i]:.6f}"] for i in range(nd)],
                       total=p.n, what="DGs"))
    if args.csv:
        _say(args, f"\nwrote {args.csv}")
    return 0


def _out_dir(path):
    """The output folder's atomic writer (see :func:`edopt.export.atomic_dir`), or None."""
    from ..report.export import atomic_dir
    return atomic_dir(path) if path else contextlib.nullcontext(None)


def _cmd_simulate(args) -> int:
    from ..report.export import write_trajectory
    from ..design.plan import plan

    p = load_problem(args.file)
    prog = _progress(args, f"{args.file}: ")
    with _out_dir(args.out) as tmp:  # the output location is checked before the run
        with solver_output_off():
            prog(0, 0, "planning the weights")
            pl = plan(p, objective=args.objective, ground_truth=False)
            tr = _run(p, pl, args, times=args.at, dt=args.dt, method=args.method,
                      progress=prog)  # continuous, or sampled with --sample (issue 13)
        if tmp is not None:
            prog(0, 0, "writing")
            write_trajectory(tr, tmp)
    prog.close()
    if args.json:
        print(dumps(tr.to_dict(args.at)))
        return 0
    lines = [f"{p.name}: simulated 0..{p.horizon:g} s ({len(tr.time)} output times, method "
             f"{tr.method}) in {tr.wall_time:.3f} s; invariant drift {tr.invariant_drift:.2e} kW"]
    lines += _sampled_lines(tr)  # issue 13
    for r in tr.segments:
        s_ = r.segment
        lines.append(f"  [{s_.t_start:g}, {s_.t_end:g}) s: weights {s_.weights}; Ω certificate "
                     f"{'ok' if r.cert_omega.ok else 'FAILS'} (residual {r.cert_omega.residual:.1e}), "
                     f"R certificate {'ok' if r.cert_R.ok else 'FAILS'} (residual {r.cert_R.residual:.1e})")
    lines += [f"  warning: {w}" for w in tr.warnings]
    for st in (tr.at(t) for t in args.at) if args.at else [tr.final()]:
        lamF = st["lambda"][p.flexible]
        ns = _shown(args, p.m)
        lines += ["", f"state at t = {st['t']:g} s"]
        lines += _table(["subgrid", "λ_flex [$/kWh]", "P_M [kW]"],
                        [[p.subgrid_names[j], f"{lamF[j]:.6f}", f"{st['P_M'][j]:.3f}"] for j in range(ns)],
                        total=p.m, what="subgrids")
        lines.append("UG outputs [kW]: " + ", ".join(f"{nm} {st['P_UG'][k]:.3f}"
                                                     for k, nm in enumerate(p.ug_names[:_shown(args, p.mu)]))
                     + (f", ... {p.mu - _shown(args, p.mu)} more" if p.mu > _shown(args, p.mu) else ""))
    if args.out:
        lines.append(f"\nwrote {args.out}/trajectory.npz, trajectory.csv, final.json")
    _say(args, *lines)
    return 0


def _verification(p, args, progress=None):
    """plan → run → verify, once each (edopt.pipeline)."""
    from ..pipeline import verify_problem
    from ..verify.checks import parse_tolerances

    tol = parse_tolerances(args.tol)
    model, options = _model(args)
    return verify_problem(p, objective=getattr(args, "objective", None),
                          solver=getattr(args, "solver", None), model=model, options=options,
                          tolerances=tol, ignore=args.ignore, progress=progress)


def _cmd_verify(args) -> int:
    from ..verify.checks import parse_tolerances
    from ..report.verification import verdict_sentence, write_report

    parse_tolerances(args.tol)  # bad options fail before any work
    if args.solver:
        _check_solver(args.solver)
    p = load_problem(args.file)
    prog = _progress(args, f"{args.file}: ")
    with _out_dir(args.out) as tmp:
        with solver_output_off():
            ver = _verification(p, args, prog)
            if tmp is not None:
                prog(0, 0, "writing the report")
                write_report(ver, tmp, fmt=args.fig_format)
    prog.close()
    if args.json:
        out = ver.to_dict()
        out.setdefault("execution", dict(ver.trajectory.execution))  # issue 13
        print(dumps(out))
        return 0 if ver.passed else 1
    lines = [f"{p.name}: {verdict_sentence(ver)}"] + _sampled_lines(ver.trajectory)
    for s in ver.segments:
        bad = [c for c in s.checks if not c.passed and not c.ignored]
        status = "pass" if not bad else "FAIL " + ", ".join(f"{c.code} {c.name}={c.value:.3g}" for c in bad)
        lines.append(f"  [{s.t_start:g}, {s.t_end:g}) s ({s.weights}): {status}")
    lines += [f"  warning: {w}" for w in ver.trajectory.warnings]
    if args.out:
        lines.append(f"wrote {args.out}/verification.json, report.md, report.html and the figures")
    _say(args, *lines)
    return 0 if ver.passed else 1


def _problem_files(paths) -> tuple[list, list]:
    """(problem files, [(path, error)] for paths that do not exist): folders give every
    *.toml under them, sorted."""
    from pathlib import Path

    files, missing = [], []
    for s in paths:
        pth = Path(s)
        if pth.is_dir():
            found = [f for f in sorted(pth.rglob("*.toml")) if not is_sweep_spec(f)]
            if not found:
                missing.append((str(pth), f"{pth}: no problem files (*.toml) in this folder"))
            files += found
        elif pth.exists():
            files.append(pth)
        else:
            missing.append((str(pth), f"{pth}: file not found"))
    return files, missing


def _one_line(exc, keep: int = 3) -> str:
    """An error in one line: a ProblemError's first ``keep`` issues and how many more."""
    issues = getattr(exc, "issues", None)
    if not issues:
        return " ".join(str(exc).split())
    src = getattr(exc, "source", None)
    items = [i[len(src) + 2:] if src and i.startswith(f"{src}: ") else i for i in issues]
    more = len(items) - keep
    text = "; ".join(items[:keep]) + (f"; ... {more} more (edopt validate lists them)" if more > 0 else "")
    return " ".join(text.split())


def _cmd_report(args) -> int:
    from ..verify.checks import parse_tolerances
    from ..report.verification import write_index, write_report

    parse_tolerances(args.tol)  # bad options fail before any work
    if args.solver:
        _check_solver(args.solver)
    files, missing = _problem_files(args.paths)
    if not files:
        raise ProblemError("no problem files (*.toml) found", " ".join(map(str, args.paths)))
    stems = [f.stem for f in files]
    entries, unverified, summary = [], [], []  # unverified: (file, INVALID|ERROR, message)
    for src, msg in missing:
        unverified.append((src, "INVALID", msg))
        summary.append({"file": src, "verdict": "INVALID", "report": None, "error": msg})
    prog = _progress(args)

    def line(text):
        prog.close()
        _say(args, text)

    for src, msg in missing:
        line(f"{src}: INVALID: {msg}")
    with _out_dir(args.out) as tmp:  # checked before any work; complete or not at all
        for i, f in enumerate(files):
            prog.prefix = f"[{i + 1}/{len(files)}] {f}: "
            # one folder per problem: its stem, or parent-stem where two files share a stem
            name = f.stem if stems.count(f.stem) == 1 else f"{f.parent.name}-{f.stem}"
            try:
                p = load_problem(f)
                with solver_output_off():
                    ver = _verification(p, args, prog)
            except (ProblemError, DesignError, OptionError) as exc:
                verdict, err = "INVALID", _one_line(exc)
            except (SolverError, SimulationError) as exc:
                verdict, err = "ERROR", _one_line(exc)
            else:
                prog(0, 0, "writing the report")
                write_report(ver, tmp / name, fmt=args.fig_format)
                entries.append((str(f), ver, name))
                verdict = "PASSED" if ver.passed else "FAILED"
                summary.append({"file": str(f), "verdict": verdict, "report": f"{name}/report.html",
                                "error": None})
                line(f"{f}: {verdict} -> {args.out}/{name}/report.html")
                continue
            unverified.append((str(f), verdict, err))
            summary.append({"file": str(f), "verdict": verdict, "report": None, "error": err})
            line(f"{f}: {verdict}: {err}")
        write_index(entries, tmp, invalid=[(s, m) for s, _, m in unverified])
    prog.close()
    count = {k: sum(e["verdict"] == k for e in summary) for k in ("PASSED", "FAILED", "INVALID", "ERROR")}
    status = 2 if count["INVALID"] else 1 if (count["FAILED"] or count["ERROR"]) else 0
    if args.json:
        print(dumps({"out": args.out, "index": ["index.html", "index.md"], "exit_status": status,
                     **{k.lower(): v for k, v in count.items()}, "files": summary}))
        return status
    _say(args, f"{len(summary)} file(s): {count['PASSED']} passed, {count['FAILED']} failed, "
         f"{count['INVALID']} invalid, {count['ERROR']} solver/simulation error(s); "
         f"wrote {args.out}/index.html and index.md")
    return status


def _cmd_bench(args) -> int:
    from dataclasses import asdict

    from ..studies.bench import machine, run_bench, write_markdown
    from ..report.export import check_out_file

    if args.repeat < 1:
        raise OptionError(f"--repeat: must be >= 1, found {args.repeat}")
    if args.out:
        from pathlib import Path
        check_out_file(args.out)
        check_out_file(Path(args.out).with_suffix(".png"))
    quiet = args.quiet or args.json
    if not quiet:
        print(f"{'group':<42} {'size':>9} {'method':<38} {'median':>12} (runs) speed-up  accuracy",
              flush=True)
    rows = run_bench(quick=args.quick, repeat=args.repeat,
                     log=None if quiet else (lambda s: print(s, flush=True)))
    if args.out:
        write_markdown(rows, args.out, quick=args.quick, repeat=args.repeat)
        _say(args, f"wrote {args.out}")
    if args.json:
        print(dumps({"quick": args.quick, "repeat": args.repeat, "machine": machine(),
                     "rows": [asdict(r) for r in rows]}))
    return 0


def _cmd_selftest(args) -> int:
    from ..studies.selftest import campaign

    if args.count < 1:
        raise OptionError(f"--count: must be >= 1, found {args.count}")
    c = campaign(args.count, args.seed)
    for f in c.failures:
        print(f)
    print(c.summary())
    return 0 if c.passed else 1


_COMMANDS["selftest"] = _cmd_selftest
_COMMANDS.update(validate=_cmd_validate, solve=_cmd_solve, weights=_cmd_weights,
                 simulate=_cmd_simulate, verify=_cmd_verify, report=_cmd_report, bench=_cmd_bench)


def _show_warning(quiet: bool):
    """Warnings as one line ``edopt: warning: ...`` on stderr, without source paths."""
    def show(message, category, filename, lineno, file=None, line=None):
        if not quiet:
            print(f"edopt: warning: {' '.join(str(message).split())}", file=sys.stderr)
    return show


# ------------------------------------------------------------------ sweep (issue 15)
def _add_sweep(sub):
    w = sub.add_parser("sweep", help="run a scenario sweep (grid or random axes) and report it",
                       description="Run every scenario of a sweep spec (problems/sweeps/README.md) "
                       "through plan → simulate → verify and write DIR/results.csv, base.csv, "
                       "summary.json, report.md and report.html. Exit 0 when every scenario ran "
                       "(whatever the verdicts), 1 when some scenario ended with an error, 2 "
                       "for a bad spec or option.",
                       epilog="exit status: 0 every scenario ran (whatever the verdicts); 1 some "
                       "scenario ended with an error row; 2 bad spec, option or output location.")
    w.add_argument("spec", metavar="SPEC", help="sweep spec (TOML)")
    w.add_argument("--out", required=True, metavar="DIR",
                   help="output folder (required): results.csv, summary.json, the report")
    w.add_argument("--executor", choices=("serial", "process", "dask"), default="process",
                   help="serial, process (default: concurrent.futures, local) or dask")
    w.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes (default: the CPU count)")
    w.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="tcp://host:port of a running Dask scheduler (with --executor dask; default: a "
                   "LocalCluster)")
    w.add_argument("--limit", type=int, default=None, metavar="N",
                   help="run only the first N scenarios (default: all)")
    w.add_argument("--resume", action="store_true",
                   help="keep the rows of DIR/journal.jsonl and run only the missing ones (default: off)")
    w.add_argument("--quiet", action="store_true", help="no progress line on stderr (default: off)")


def _cmd_sweep(args) -> int:
    from ..studies.sweep import load_spec, run_sweep

    spec = load_spec(args.spec)
    s = run_sweep(spec, args.out, executor=args.executor, workers=args.workers,
                  scheduler=args.scheduler, limit=args.limit, resume=args.resume,
                  quiet=args.quiet)
    errors = sum(d["error"] for d in s["problems"].values())
    for name, d in s["problems"].items():
        print(f"{name}: base {d['base']}; {d['passed']} passed, {d['failed']} failed, "
              f"{d['error']} error(s); {d['flipped']} flip(s)")
    part = "" if s["complete"] else f" (partial: {s['rows']} of {s['scenarios']})"
    print(f"{s['rows']} scenarios{part} in {s['timing']['wall_s']:.1f} s on {s['executor']}; "
          f"wrote {args.out}/results.csv, summary.json, report.md, report.html")
    return 1 if errors else 0


_EXTRA_PARSERS.append(_add_sweep)
_COMMANDS["sweep"] = _cmd_sweep
# ------------------------------------------------------------------ end of sweep block


# ----------------------------------------------------------------------------- agents
# (issue 14: the scheme as mango agents; kept in one block, edopt.agents does the work)
def _add_agents(sub):
    a = sub.add_parser("agents", help="run the scheme as message-passing agents (mango-agents)",
                       description="Run the plan's scheme as mango agents, one per DG, UG and "
                       "the VPP, in sampled rounds (forward Euler every --sample seconds, "
                       "messages delayed by --delay samples, lost with probability --loss). "
                       "Exit 0 when the run completes, 1 when an agent fell silent (the "
                       "silent agents and the round are named), 2 for bad input.",
                       epilog="exit status: 0 the run completed; 1 an agent fell silent (named, "
                       "with the round); 2 bad input, usage or output location.")
    a.add_argument("file")
    a.add_argument("--sample", type=float, required=True, metavar="H",
                   help="sample period h [s] (required); events act at the first sample at or "
                   "after their time, as simulate --sample")
    a.add_argument("--delay", type=int, default=0, metavar="D",
                   help="message delay [samples] (default: 0)")
    a.add_argument("--loss", type=float, default=0.0, metavar="P",
                   help="probability that a message on a link is lost")
    a.add_argument("--seed", type=int, default=None, metavar="S",
                   help="seed of the loss draws (default: none, fresh entropy)")
    a.add_argument("--transport", choices=("sim", "tcp"), default="sim",
                   help="sim: mango's simulation world (default); tcp: OS processes on 127.0.0.1")
    a.add_argument("--processes", type=int, default=1, metavar="N",
                   help="tcp: number of OS processes (one mango container each)")
    a.add_argument("--at", type=float, nargs="+", action="extend", default=[], metavar="T",
                   help="report the state at these times [s] (the last sample's; default: the final "
                   "state)")
    a.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="tcp: seconds an agent waits for a message before the run stops "
                   "(default 10)")
    a.add_argument("--objective", default=None, help="weight-design objective (default: the file's)")
    a.add_argument("--serve", default=None, metavar="ADDRFILE",
                   help="start one host's containers of a multi-host run (with --host; default: off)")
    a.add_argument("--host", default=None, metavar="NAME",
                   help="with --serve: this host's name (default: none)")
    a.add_argument("--result", default=None, help=argparse.SUPPRESS)  # the tcp coordinator's
    a.add_argument("--out", default=None, metavar="DIR",
                   help="write trajectory.npz/.csv, final.json and agents.json into DIR (default: none)")
    a.add_argument("--json", action="store_true", help="one JSON object on stdout (default: off)")


def _agents_print(p, d, run) -> None:
    import numpy as np

    print(f"{p.name}: {run.schedule.rounds} rounds of h = {run.schedule.sample:g} s as agents "
          f"over {d['transport']} ({d['processes']} process{'es' if d['processes'] != 1 else ''}), "
          f"delay {run.schedule.delay}, loss {run.schedule.loss:g}: {d['messages']} messages "
          f"({d['lost']} lost, {d['dropped']} dropped as malformed) in {d['wall_time']:.3f} s")
    for st in d.get("states", []):
        print(f"  t = {st['t']:g} s: MCs of the flexible agents "
              + ", ".join(f"{x:.6f}" for x in np.asarray(st["lambda"])[p.flexible][:8])
              + "; UG outputs " + ", ".join(f"{x:.3f}" for x in st["P_UG"]))


def _agents_fault_message(fault) -> str:
    procs = "; ".join(f"{h}: {v}" for h, v in fault.get("processes", {}).items())
    return (f"edopt agents: run stopped at round {fault.get('round')}: silent agents "
            + (", ".join(fault.get("silent_agents", [])) or "(none named)")
            + (f" ({procs})" if procs else ""))


def _cmd_agents(args) -> int:
    from pathlib import Path

    from ..run.agents import DEFAULT_TIMEOUT, AgentRun, assemble_trajectory, make_schedule, run_agents, serve
    from ..report.export import write_trajectory
    from ..model.io import to_jsonable, write_atomic
    from ..design.plan import plan

    p = load_problem(args.file)
    timeout = DEFAULT_TIMEOUT if args.timeout is None else args.timeout
    if not timeout > 0:
        raise OptionError(f"--timeout: must be > 0 s, found {timeout!r}")
    pl = plan(p, objective=args.objective, ground_truth=False)

    def emit(run, d) -> int:
        if args.out:
            out = Path(args.out)
            out.mkdir(parents=True, exist_ok=True)
            if run is not None and run.trajectory is not None:
                write_trajectory(run.trajectory, out)
            write_atomic(out / "agents.json", dumps(d))
        if args.json:
            print(dumps(d))
        elif run is not None and run.ok:
            _agents_print(p, d, run)
        if d.get("status") == "failed":
            print(_agents_fault_message(d["fault"]), file=sys.stderr)
            return 1
        return 0

    if args.serve:
        if not args.host:
            raise OptionError("--serve needs --host NAME (this host's name in the address file)")
        sched = make_schedule(p, sample=args.sample, delay=args.delay, loss=args.loss,
                              seed=args.seed, times=args.at)
        res = serve(p, pl, sched, args.serve, args.host, timeout=timeout)
        if args.result:
            write_atomic(args.result, dumps(to_jsonable(res)))
        if res["faults"]:
            fault = {"silent_agents": sorted({m for f in res["faults"] for m in f["missing"]}),
                     "round": min(f["round"] for f in res["faults"]), "reports": res["faults"]}
            d = {"status": "failed", "host": args.host, "fault": fault, "partial": res["partial"],
                 "messages": res["sent"], "lost": res["lost"], "dropped": res["dropped"],
                 "wall_time": res["wall_time"]}
            if args.out:  # one host's part, beside the others'
                Path(args.out).mkdir(parents=True, exist_ok=True)
                write_atomic(Path(args.out) / f"agents-{args.host}.json", dumps(d))
            if args.json:
                print(dumps(d))
            print(_agents_fault_message(fault), file=sys.stderr)
            return 1
        if "histories" not in res:
            print(f"{p.name}: host {args.host!r} ran {len(res['agents'])} agents to the end "
                  f"({res['sent']} messages sent, {res['dropped']} dropped) in "
                  f"{res['wall_time']:.3f} s; the VPP's host has the results")
            return 0
        tr = assemble_trajectory(p, pl, sched, res["histories"], "tcp", res["wall_time"], res["hosts"])
        run = AgentRun(tr, "tcp", res["hosts"], res["sent_total"], res["lost_total"],
                       res["dropped_total"], res["wall_time"], sched, run_time=res["wall_time"])
        d = run.to_dict(args.at)
        d["host"] = args.host
        return emit(run, d)

    def started(pids, hosts):
        for h, pid in pids.items():
            ip, port = hosts[h]
            print(f"edopt agents: worker {h} pid {pid} on {ip}:{port}", file=sys.stderr,
                  flush=True)

    run = run_agents(p, pl, sample=args.sample, delay=args.delay, loss=args.loss, seed=args.seed,
                     times=args.at, transport=args.transport, processes=args.processes,
                     timeout=timeout, problem_file=args.file, on_start=started)
    return emit(run, run.to_dict(args.at))


_EXTRA_PARSERS.append(_add_agents)
_COMMANDS["agents"] = _cmd_agents

# ------------------------------------------------- sampled agents and margins (issue 13)
# (kept in one block: edopt.sampled and edopt.margins do the work)
def _add_sampled_options(s):
    """--sample/--delay/--loss/--seed on simulate and verify (the sampled model)."""
    s.add_argument("--sample", type=float, default=None, metavar="H",
                   help="run sampled agents with period H [s] over delayed, lossy links "
                   "(edopt.sampled) instead of the continuous loop (default: continuous)")
    s.add_argument("--delay", type=int, default=0, metavar="D",
                   help="with --sample: link delay in whole steps (default: 0)")
    s.add_argument("--loss", type=float, default=0.0, metavar="P",
                   help="with --sample: probability a message on a link is lost (default: 0)")
    s.add_argument("--seed", type=int, default=None, metavar="S",
                   help="with --sample: seed of the loss draws (default: fresh, reported)")


def _model(args, **opts) -> tuple[str, dict]:
    """The execution model and its options: continuous, or sampled when --sample is given."""
    if getattr(args, "sample", None) is None:
        if getattr(args, "delay", 0) or getattr(args, "loss", 0.0) or \
                getattr(args, "seed", None) is not None:
            raise OptionError("--delay, --loss and --seed need --sample H")
        return "continuous", opts
    if opts.pop("method", "auto") != "auto":
        raise OptionError("--method applies to the continuous loop, not to --sample")
    return "sampled", {"sample": args.sample, "delay": args.delay, "loss": args.loss,
                       "seed": args.seed, **opts}


def _run(p, pl, args, *, progress=None, **opts):
    """The continuous run, or the sampled one when --sample is given."""
    from ..run.models import run_plan

    model, options = _model(args, **opts)
    if model == "continuous":
        options["progress"] = progress
    elif progress is not None:
        progress(0, 0, "sampled agents")
    return run_plan(p, pl, model=model, options=options)


def _sampled_lines(tr) -> list[str]:
    e = tr.execution
    if e.get("model") != "sampled":
        return []
    return [f"  sampled agents: h = {e['sample']:g} s, delay {e['delay']} step(s), loss "
            f"{e['loss']:g}, seed {e['seed']}"]


def _add_margins(sub):
    g = sub.add_parser("margins", help="exact step and delay margins of the sampled scheme",
                       description="For each segment's linear loop: the largest stable "
                       "sampling step, the delay margin at a step, and the continuous-time "
                       "delay margin (edopt.margins).",
                       epilog=_EXIT.format(ok="computed", fail="(not used: margins are "
                                           "findings, not failures)"))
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
    _common(g)


def _cmd_margins(args) -> int:
    from ..verify.margins import MAX_DELAY, margins
    from ..design.plan import plan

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
        mu = s.limiting_mode
        lines.append(f"  [{s.t_start:g}, {s.t_end:g}) s: max_step {s.max_step:.6g} s (mode "
                     f"{mu.real:.6g}{mu.imag:+.6g}j in {s.limiting_block}); {s.marginal} "
                     f"marginal of {s.n_modes} modes; every delay stable below h = "
                     f"{s.positive_step:.6g} s; continuous-time delay margin "
                     f"{s.continuous_delay_margin:g} s (max ρ(D⁻¹A) = {s.continuous_gain:.6g})")
        if s.sample is None:
            continue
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
        lines.append(f"    h = {s.sample:g} s: convergence factor {s.rate:.12g} per step; "
                     f"delay margin {txt}")
    if args.report:
        lines.append(f"wrote {args.report}/communication.md and its figures")
    _say(args, *lines)
    return 0


_EXTRA_PARSERS.append(_add_margins)
_COMMANDS["margins"] = _cmd_margins
# ------------------------------------------------------------ end of issue-13 block


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status (never raises for bad input)."""
    args = _parser().parse_args(argv)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")  # each distinct warning once
            warnings.showwarning = _show_warning(getattr(args, "quiet", False))
            return _COMMANDS[args.command](args)
    except BrokenPipeError:  # `edopt ... | head`: the reader left; not an error of ours
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print("edopt: interrupted", file=sys.stderr)
        return 130
    except (ProblemError, OptionError, DesignError) as exc:
        print(f"edopt: error: {exc}", file=sys.stderr)
        return 2
    except (SolverError, SimulationError) as exc:
        kind = "solver" if isinstance(exc, SolverError) else "simulation"
        print(f"edopt: {kind} error: {exc}", file=sys.stderr)
        return 1
    except EdoptError as exc:  # pragma: no cover - every subclass is handled above
        print(f"edopt: error: {exc}", file=sys.stderr)
        return 2
