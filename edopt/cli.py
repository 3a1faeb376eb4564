"""The ``edopt`` command line: parse, call the API, print.  No mathematics here.

Exit status: 0 all good, 1 a check or solve failed, 2 bad input or usage.
"""
from __future__ import annotations

import argparse
import sys

from . import __version__
from .errors import DesignError, EdoptError, OptionError, ProblemError, SolverError
from .io import dumps, load_problem

__all__ = ["main"]


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # usage errors exit 2, as argparse does, with our prefix
        self.print_usage(sys.stderr)
        self.exit(2, f"edopt: error: {message}\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="edopt", description="Design and verify distributed cluster economic "
                "dispatch schemes for VPP-aggregated microgrids.")
    p.add_argument("--version", action="version", version=f"edopt {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    v = sub.add_parser("validate", help="check a problem file and summarise it")
    v.add_argument("file")

    s = sub.add_parser("solve", help="solve the centralized cluster ED problem (ground truth)")
    s.add_argument("file")
    s.add_argument("--solver", default="CLARABEL",
                   help="cvxpy solver: CLARABEL (default), OSQP, or 'analytic' (closed form)")
    s.add_argument("--at", type=float, default=0.0, metavar="T",
                   help="solve the data in force at time T [s] (default 0)")
    s.add_argument("--json", action="store_true", help="one JSON object on stdout")

    for add in _EXTRA_PARSERS:
        add(sub)
    return p


_EXTRA_PARSERS: list = []
_COMMANDS: dict = {}


def _cmd_validate(args) -> int:
    p = load_problem(args.file)
    bal = "balanced" if p.cluster_balanced.all() else \
        f"NOT balanced in {int((~p.cluster_balanced).sum())} subgrid(s)"
    print(f"{args.file}: valid problem {p.name!r}")
    print(f"  {p.n} DGs in {p.m} subgrids, {p.mu} utility grids; "
          f"{len(p.flex_edges)} inter-cluster edges, {len(p.ug_edges)} UG edges")
    print(f"  {len(p.intra_edges)} intra-cluster edges ({bal}); "
          f"{int(p.pinned.sum())} pinned subgrid(s), {int(p.ug_pinned.sum())} pinned UG(s)")
    print(f"  horizon {p.horizon:g} s, {len(p.events)} event(s): "
          + (", ".join(f"t={e.time:g} s ({e.weights})" for e in p.events) or "none"))
    return 0


def _cmd_solve(args) -> int:
    from .centralized import analytic_optimum, solve_centralized

    p = load_problem(args.file)
    if args.solver.lower() == "analytic":
        r = analytic_optimum(p, t=args.at)
    else:
        r = solve_centralized(p, t=args.at, solver=args.solver)
    if args.json:
        print(dumps(r.to_dict()))
        return 0 if r.ok else 1
    print(f"{p.name}: status {r.status} ({r.solver}), data at t = {args.at:g} s")
    if not r.ok:
        return 1
    print(f"objective {r.objective:.6f} $/h   build {r.build_time * 1e3:.1f} ms, "
          f"solve {r.solve_time * 1e3:.1f} ms")
    k = r.kkt
    print(f"KKT (relative): stationarity {k.stationarity:.1e}, balance {k.balance:.1e}, "
          f"bounds {k.bounds:.1e}, complementarity {k.complementarity:.1e}")
    rows = min(p.m, 40)
    print(f"\n{'subgrid':<16}{'gamma [$/kWh]':>14}{'D [kW]':>12}{'P_M [kW]':>12}")
    for j in range(rows):
        print(f"{p.subgrid_names[j]:<16}{r.gamma[j]:>14.6f}{r.D[j]:>12.3f}{r.P_M[j]:>12.3f}")
    if p.m > rows:
        print(f"... {p.m - rows} more subgrids (use --json)")
    print(f"\n{'UG':<16}{'price':>10}{'P_UG [kW]':>12}")
    seg = p.segment_at(args.at)
    for k_, nm in enumerate(p.ug_names):
        print(f"{nm:<16}{seg.prices[k_]:>10.4f}{r.P_UG[k_]:>12.3f}")
    if p.n <= 64:
        print(f"\n{'DG':<16}{'P [kW]':>10}{'MC [$/kWh]':>12}")
        lam = r.lam
        for i, nm in enumerate(p.dg_names):
            print(f"{nm:<16}{r.P[i]:>10.3f}{lam[i]:>12.6f}")
    return 0


_COMMANDS.update(validate=_cmd_validate, solve=_cmd_solve)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status (never raises for bad input)."""
    args = _parser().parse_args(argv)
    try:
        return _COMMANDS[args.command](args)
    except (ProblemError, OptionError, DesignError) as exc:
        print(f"edopt: error: {exc}", file=sys.stderr)
        return 2
    except SolverError as exc:
        print(f"edopt: solver error: {exc}", file=sys.stderr)
        return 1
    except EdoptError as exc:  # pragma: no cover - every subclass is handled above
        print(f"edopt: error: {exc}", file=sys.stderr)
        return 2
