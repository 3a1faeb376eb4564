"""Commands on one problem before any run: ``validate`` (files and what the design will
meet), ``solve`` (the centralized ground truth) and ``weights`` (the weight design and its
certificates).  Each command parses, calls the API and prints."""
from __future__ import annotations

from ..errors import OptionError, ProblemError
from . import common
from .options import (EXIT, LazyText, add_all, add_common, add_csv, add_json, add_objective, add_quiet,
                      add_solver, default_solver, objective_names, qp_solvers)
from .output import fmt, say, shown, table

__all__ = ["add_solve", "add_validate", "add_weights", "run_solve", "run_validate", "run_weights"]

VALIDATE = dict(help="check problem files and summarise them",
                description="Check every problem file (folders: every *.toml below them): the "
                "schema, the structure, and what the weight design will meet (positive targets "
                "at t = 0 and at each redesign event). Exit 0 if all are valid, 2 if any is "
                "invalid.")
SOLVE = dict(help="solve the centralized cluster ED problem (ground truth)",
             description="Solve the centralized cluster economic dispatch problem (a QP) for the "
             "data in force at a time, and print edopt's own KKT residuals beside the solver's "
             "status.",
             epilog=EXIT.format(ok="solved (status optimal)", fail="not solved (infeasible, "
                                "optimal_inaccurate or any status other than optimal)"))
WEIGHTS = dict(help="design the communication weights Ω and R",
               description="Design the communication weights Ω (between subgrids) and R (between "
               "utility grids) so that the consensus reaches the optimum, and certify them.",
               epilog=EXIT.format(ok="both certificates hold (always 0 with --compare: a failing "
                                  "row is a finding)", fail="a certificate fails"))


# ---------------------------------------------------------------------------- validate
def add_validate(v) -> None:
    v.add_argument("paths", nargs="+", metavar="PATH", help="problem files or folders of them")
    add_quiet(v, "print only invalid files, warnings and the summary line")
    add_json(v, "print one JSON document: every file with its verdict, issues (code, field, "
             "message) and warnings, and the counts")


def _summary(p) -> list[str]:
    """A valid problem in four lines: sizes, edges, limits, horizon and events."""
    import numpy as np

    bal = "balanced" if p.cluster_balanced.all() else \
        f"NOT balanced in {int((~p.cluster_balanced).sum())} subgrid(s)"
    lim = int(np.count_nonzero(np.isfinite(p.p_min) | np.isfinite(p.p_max)))
    coupled = ("; coupled limits on P_M/UG outputs (no closed-form optimum)"
               if p.has_coupled_limits else "")
    events = ", ".join(f"t={e.time:g} s ({e.weights})" for e in p.events) or "none"
    return [f"  {p.n} DGs in {p.m} subgrids, {p.mu} utility grids; "
            f"{len(p.flex_edges)} inter-cluster edges, {len(p.ug_edges)} UG edges",
            f"  {len(p.intra_edges)} intra-cluster edges ({bal}); "
            f"{int(p.pinned.sum())} pinned subgrid(s), {int(p.ug_pinned.sum())} pinned UG(s)",
            f"  {lim} DG(s) with output limits{coupled}",
            f"  horizon {p.horizon:g} s, {len(p.events)} event(s): {events}"]


def run_validate(args) -> int:
    """Every file is checked and reported; one summary line; exit 2 if any is invalid."""
    from ..model.io import load_problem

    why_text = {"folder": "no problem files (*.toml) found", "missing": "file not found"}
    files = [(given, why_text.get(why)) for given, _, why in common.problem_paths(args.paths)]
    n_bad = n_warn = 0
    records = []
    text = print if not args.json else (lambda *a, **k: None)  # --json: the document only
    for f, why in files:
        try:
            if why:
                raise ProblemError(why, f)
            p = load_problem(f)
        except ProblemError as exc:
            n_bad += 1
            records.append({"file": f, "valid": False, "problem": None, "warnings": [],
                            "issues": [{"code": i.code, "field": i.field, "message": i.message}
                                       for i in exc.records]})
            text(f"{f}: INVALID ({len(exc.issues)} issue{'s' if len(exc.issues) != 1 else ''})")
            for msg in exc.issues:
                text(f"  - {msg.removeprefix(f + ': ')}")
            continue
        diag = p.diagnose()
        errors = [d for d in diag if d.severity == "error"]
        warns = [d for d in diag if d.severity != "error"]
        n_warn += len(warns)
        records.append({"file": f, "valid": not errors, "problem": p.name,
                        "issues": [{"code": d.code, "field": d.where, "message": d.message} for d in errors],
                        "warnings": [{"code": d.code, "field": d.where, "message": d.message} for d in warns]})
        if errors:
            n_bad += 1
            text(f"{f}: INVALID problem {p.name!r}: the weight design cannot be made "
                 f"({len(errors)} issue{'s' if len(errors) != 1 else ''})")
            for d in errors:
                text(f"  - {d}")
        elif not args.quiet or warns:
            text(f"{f}: valid problem {p.name!r}")
            if not args.quiet:
                text("\n".join(_summary(p)))
        for d in warns:
            text(f"  warning: {d}")
    n = len(files)
    text(f"{n} file{'s' if n != 1 else ''}: {n - n_bad} valid, {n_bad} invalid, "
         f"{n_warn} warning{'s' if n_warn != 1 else ''}")
    if args.json:
        from ..model.io import dumps
        print(dumps({"files": records, "valid": n - n_bad, "invalid": n_bad, "warnings": n_warn,
                     "exit_status": 2 if n_bad else 0}))
    return 2 if n_bad else 0


# ------------------------------------------------------------------------------- solve
def add_solve(s) -> None:
    s.add_argument("file", help="problem file (TOML; schema in problems/README.md)")
    add_solver(s, LazyText(lambda: f"a cvxpy solver that handles QPs (installed here: "
                           f"{qp_solvers()}), or 'analytic' (closed-form KKT optimum, no limits "
                           f"on P_M or UG outputs) (default: {default_solver()})"))
    s.add_argument("--at", type=float, default=0.0, metavar="T",
                   help="solve the data in force at time T [s]")
    add_csv(s, "the result as CSV (columns kind, name, subgrid, P, marginal_cost, gamma, P_M, D; "
            "see README)")
    add_all(s, " of each table")
    add_common(s)


def _solve_lines(args, p, r) -> list[str]:
    """The solved dispatch: objective, KKT residuals, then the subgrid, UG and DG tables."""
    k = r.kkt
    lines = [f"objective {r.objective:.6f} $/h   build {r.build_time * 1e3:.1f} ms, "
             f"solve {r.solve_time * 1e3:.1f} ms",
             f"KKT ({r.route}): stationarity {k.stationarity:.1e} $/kWh, balance {k.balance:.1e} kW, "
             f"bounds {k.bounds:.1e} kW, complementarity {k.complementarity:.1e} $/h, "
             f"projection {k.projection:.1e} kW", ""]
    lines += table(["subgrid", "gamma [$/kWh]", "D [kW]", "P_M [kW]"],
                   [[p.subgrid_names[j], f"{r.gamma[j]:.6f}", f"{r.D[j]:.3f}", f"{r.P_M[j]:.3f}"]
                    for j in range(shown(args, p.m))], total=p.m, what="subgrids") + [""]
    seg = p.segment_at(args.at)
    lines += table(["UG", "price [$/kWh]", "P_UG [kW]"],
                   [[p.ug_names[u], f"{seg.prices[u]:.4f}", f"{r.P_UG[u]:.3f}"]
                    for u in range(shown(args, p.mu))], total=p.mu, what="utility grids") + [""]
    lam = r.lam
    lines += table(["DG", "P [kW]", "MC [$/kWh]"],
                   [[p.dg_names[i], f"{r.P[i]:.3f}", f"{lam[i]:.6f}"] for i in range(shown(args, p.n))],
                   total=p.n, what="DGs")
    return lines


def run_solve(args) -> int:
    from ..model.io import dumps, load_problem
    from ..optimum.analytic import analytic_optimum
    from ..optimum.solve import solve_centralized
    from ..report.export import check_out_file, write_dispatch_csv
    from ..util.console import solver_output_off

    if args.csv:
        check_out_file(args.csv)
    solver = args.solver or default_solver()
    analytic = solver.lower() == "analytic"
    if not analytic:
        common.check_solver(solver)
    p = load_problem(args.file)
    with solver_output_off():
        r = analytic_optimum(p, t=args.at) if analytic else \
            solve_centralized(p, t=args.at, solver=solver)
    if args.csv and r.ok:
        write_dispatch_csv(r, args.csv)
    # exit 0 only for `optimal` (the help's promise); an `optimal_inaccurate` point is
    # still printed (and written with --csv), with why, and exits 1
    if args.json:
        print(dumps(r.to_dict()))
        return 0 if r.solved else 1
    say(args, f"{p.name}: status {r.status} ({r.solver}), data at t = {args.at:g} s")
    if not r.ok:
        say(args, *([f"  {r.message}"] if r.message else []))
        return 1
    if not r.solved:
        say(args, *([f"  {r.message}"] if r.message else []), *(f"  {w}" for w in r.warnings))
    say(args, *_solve_lines(args, p, r))
    if args.csv:
        say(args, f"\nwrote {args.csv}")
    return 0 if r.solved else 1


# ----------------------------------------------------------------------------- weights
def add_weights(w) -> None:
    w.add_argument("file", help="problem file (TOML)")
    add_objective(w, LazyText(lambda: f"one of {', '.join(objective_names())} (default: the "
                              "file's [weights] objective, else min-norm; fastest needs lo > 0, "
                              "default 0.1 x the max-min value)"))
    w.add_argument("--lo", type=float, default=None,
                   help="lower bound on every edge weight (default: the file's, else 0)")
    w.add_argument("--hi", type=float, default=None,
                   help="upper bound on every edge weight (default: the file's, else none)")
    w.add_argument("--at", type=float, default=0.0, metavar="T", help="data in force at T [s]")
    w.add_argument("--sample", type=float, default=None, metavar="H",
                   help="sampling step h [s] the network-aware objectives (robust-delay, "
                   "fastest-sampled) design for; with --compare also each design's delay "
                   "margin and ρ at h (default: the file's [weights] sample, else none)")
    w.add_argument("--delay", type=int, default=None, metavar="D",
                   help="link delay d [steps] fastest-sampled designs for and --compare's ρ "
                   "is at (default: the file's [weights] delay, else 0)")
    w.add_argument("--method", choices=("closed-form", "cvxpy"), default="closed-form",
                   help="closed form (fast path) or the same LP/QP in cvxpy")
    add_solver(w, LazyText(lambda: f"cvxpy solver with --method cvxpy (default: "
                           f"{default_solver()}; QP objectives need a QP solver, installed "
                           f"here: {qp_solvers()})"))
    w.add_argument("--compare", action="store_true",
                   help="one row per objective, with its closed loop's settling time (VF08, "
                   "simulated); with --method cvxpy an objective without a cvxpy form "
                   "(fastest) uses its own method")
    add_csv(w, "the weights as CSV, one row per edge (columns objective, graph, receiver, "
            "sender, weight)")
    add_common(w)


def _check_weights_solver(args, objs) -> None:
    """With --method cvxpy a named solver must take every LP/QP asked of it, before work."""
    from ..design.weights import OBJECTIVES, REGISTRY

    if not args.compare and any(o not in REGISTRY for o in objs):
        raise OptionError(f"unknown objective {objs[0]!r}; choose one of {', '.join(REGISTRY)}")
    # Ω by each objective; R by the same one, except that `lp` (a cost on 𝒜's edges) gives R min-norm
    cv = [o for o in objs if o in OBJECTIVES]  # --compare: the others keep their own route
    kinds = {OBJECTIVES[o] for o in cv} | {OBJECTIVES["min-norm" if o == "lp" else o] for o in cv}
    common.check_solver(args.solver, sorted(kinds, reverse=True))


def _compare(args, p, rows, settle) -> int:
    """The --compare table: one row per objective (FAILS rows are findings: exit 0)."""
    from ..model.io import dumps

    if args.json:
        print(dumps([d.to_dict() | settle[obj] for obj, d in rows]))
        return 0
    h = args.sample if args.sample is not None else p.weights.sample
    dl = int((args.delay if args.delay is not None else p.weights.delay) or 0)
    head = ["objective", "total", "largest", "smallest", "edges", "residual", "Hurwitz",
            "rate", "rate bound", "settling [s]", "max step [s]"]
    if h is not None:
        head += [f"delay margin @ h = {h:g} s", f"ρ @ (h, d = {dl})"]
    head += ["time [ms]", "certificate"]
    body = []
    for obj, d in rows:
        c, s = d.omega.certificate, settle[obj]
        dm = s["delay_margin"]
        extra = [] if h is None else [
            "?" if dm is None else ("∞" if dm == float("inf") else
                                    ("unstable" if dm < 0 else f"{dm:g}")),
            fmt(s["radius"], ".6f")]
        body.append([obj, f"{c.total_weight:.4f}", f"{c.max_weight:.4f}", f"{c.min_weight:.4f}",
                     f"{c.edges_used}/{c.edges}", f"{c.residual:.1e}", str(c.hurwitz),
                     fmt(c.rate, ".4f"), fmt(c.rate_bound, ".4f"), fmt(s["settling"], ".1f"),
                     fmt(s["max_step"], ".4f"), *extra,
                     f"{d.omega.solve_time * 1e3:.3f}", "ok" if c.ok else "FAILS"])
    notes = [n for _, d in rows for n in d.omega.notes]
    say(args, f"{p.name}: Ω between subgrids ({p.m} agents, {len(p.flex_edges)} edges), "
        f"data at t = {args.at:g} s", *table(head, body),
        "rate: K1·(−abscissa) of (𝒜∘Ω)/ρ − I − B [1/s]; rate bound: no design within "
        "these bounds is faster (fastest only); settling: VF08 of the closed loop "
        "(R by the same objective) simulated over the segment in force at --at, "
        "into a 1 % band [s]; max step, delay margin, ρ: the whole sampled loop's "
        "(edopt margins; every block, the ones inside subgrids too, which no Ω or R "
        "changes)", *notes)
    if args.csv:
        say(args, f"wrote {args.csv}")
    return 0


def _graph_lines(label, g, names) -> list[str]:
    """One designed graph (Ω or R): its matrix when small, its certificate and notes."""
    c = g.certificate
    lines = [f"{label}: objective {g.objective} ({g.method}), ρ = {g.rho:.10g}"]
    if len(names) <= 12:
        M = g.weights.toarray()
        lines += table(["receiver \\ sender", *names],
                       [[nm] + [f"{x:.4f}" if x else "0" for x in M[i]] for i, nm in enumerate(names)])
    lines += [f"  certificate: {'ok' if c.ok else 'FAILS'}; min weight {c.min_weight:.4g}, "
              f"residual {c.residual:.1e}, irreducible {c.irreducible}, reachable {c.reachable}, "
              f"Hurwitz {c.hurwitz}, rate {fmt(c.rate, '.4g')} 1/s",
              f"  weight equations (𝒜∘Ω)v = ρv: {c.equations} equations, {c.unknowns} "
              f"unknowns, rank {c.rank}: {'determined' if c.determined else 'underdetermined'} "
              f"(the paper's Remark predicts "
              f"{'determined' if c.remark_predicts_determined else 'underdetermined'})"]
    if c.rate_bound is not None:  # objective fastest: its optimality certificate
        lines.append(f"  optimality: rate bound {c.rate_bound:.6g} 1/s (no design with lo = "
                     f"{g.lo:.6g}, hi = {g.hi:.6g} is faster), gap {c.optimality_gap:.1e}, "
                     f"{c.iterations} iterations, optimal {c.optimal}")
    return lines + [f"  note: {n}" for n in g.notes] + [""]


def run_weights(args) -> int:
    from ..design.robust import ROBUST_MAX
    from ..design.weights import OBJECTIVES, REGISTRY, design_weights
    from ..model.rules import LO_OBJECTIVES, SAMPLED_OBJECTIVES

    ROBUST = [o for o in LO_OBJECTIVES if o != "fastest"]
    from ..model.io import dumps, load_problem
    from ..report.export import check_out_file, write_weights_csv
    from ..util.console import solver_output_off

    if args.csv:
        check_out_file(args.csv)
    p = load_problem(args.file)
    opts = dict(t=args.at, lo=args.lo, hi=args.hi, method=args.method, solver=args.solver,
                sample=args.sample, delay=args.delay)
    sampled = (args.sample if args.sample is not None else p.weights.sample) is not None
    if args.compare:
        # lp needs f; the network-aware objectives need m <= ROBUST_MAX, two of them a step h
        objs = [o for o in REGISTRY if not (o == "lp" and p.weights.f is None)
                and not (o in ROBUST and p.m > ROBUST_MAX)
                and not (o in SAMPLED_OBJECTIVES and not sampled)]
    else:
        objs = [args.objective or p.weights.objective]
    if args.method == "cvxpy":
        _check_weights_solver(args, objs)
    with solver_output_off():
        if args.compare:
            rows = [(obj, design_weights(p, objective=obj, **(opts | {"method": (
                args.method if obj in OBJECTIVES else "closed-form")}))) for obj in objs]
            settle = {obj: common.settling(p, obj, args) for obj in objs}
        else:
            d = design_weights(p, objective=args.objective, **opts)
    if args.csv:
        write_weights_csv([d for _, d in rows] if args.compare else [d], args.csv)
    if args.compare:
        return _compare(args, p, rows, settle)
    ok = d.omega.certificate.ok and d.R.certificate.ok
    if args.json:
        print(dumps(d.to_dict()))
        return 0 if ok else 1
    for label, g, names in (("Ω (between subgrids, target Wρ)", d.omega, p.subgrid_names),
                            ("R (between utility grids, target Wᵀ P_M*)", d.R, p.ug_names)):
        say(args, *_graph_lines(label, g, names))
    if args.csv:
        say(args, f"wrote {args.csv}")
    return 0 if ok else 1
