"""Commands that verify: ``verify`` (plan → run → verify one problem, its report with
--out) and ``report`` (many problems, one report each and an index).  Each command parses,
calls the API (:func:`edopt.cli.common.verification`, i.e. :mod:`edopt.pipeline`) and prints."""
from __future__ import annotations

from ..errors import DesignError, OptionError, ProblemError, SimulationError, SolverError
from . import common
from .options import EXIT, add_common, add_figure_format, add_objective, add_out_dir, add_sampled, \
    add_solver, add_tolerances
from .output import one_line, out_dir, progress, say, sampled_lines

__all__ = ["add_report", "add_verify", "run_report", "run_verify"]

VERIFY = dict(help="compare the distributed scheme with the centralized optimum",
              description="Plan, simulate and verify one problem: coded checks per segment "
              "between events.",
              epilog=EXIT.format(ok="every check passes", fail="a check fails"))
REPORT = dict(help="verify many problems and write an index page",
              description="Verify every problem file given (folders: every *.toml under them), "
              "write one report per problem and an index. A file that cannot be loaded or "
              "designed is an INVALID row with its error; the others are still verified.",
              epilog="exit status: 0 every file verified and passed; 1 a check failed (or a "
              "solver crashed) in some file; 2 some file was invalid, or bad usage or output "
              "location (checked before any work).")


def _check_options(args) -> None:
    """--tol and --solver are checked before any work."""
    from ..verify.checks import parse_tolerances

    parse_tolerances(args.tol)
    if args.solver:
        common.check_solver(args.solver)


# ------------------------------------------------------------------------------ verify
def add_verify(v) -> None:
    v.add_argument("file", help="problem file (TOML)")
    add_out_dir(v, "verification.json, report.md, report.html and figures")
    add_tolerances(v)
    add_solver(v)
    add_objective(v)
    add_figure_format(v)
    add_common(v, json_help="print verification.json to stdout (nothing else)")
    add_sampled(v)


def run_verify(args) -> int:
    from ..model.io import dumps, load_problem
    from ..report.verification import verdict_sentence, write_report
    from ..util.console import solver_output_off

    _check_options(args)
    p = load_problem(args.file)
    prog = progress(args, f"{args.file}: ")
    prog.hold = True  # each stage reports once, when it starts: show a long one (Progress)
    try:
        with out_dir(args.out) as tmp:
            with solver_output_off():
                ver = common.verification(p, args, prog)
                if tmp is not None:
                    prog(0, 0, "writing the report")
                    write_report(ver, tmp, fmt=args.fig_format)
    finally:
        prog.close()
    if args.json:
        out = ver.to_dict()
        out.setdefault("execution", dict(ver.trajectory.execution))
        print(dumps(out))
        return 0 if ver.passed else 1
    lines = [f"{p.name}: {verdict_sentence(ver)}"] + sampled_lines(ver.trajectory)
    for s in ver.segments:
        bad = [c for c in s.checks if not c.passed and not c.ignored]
        status = "pass" if not bad else "FAIL " + ", ".join(f"{c.code} {c.name}={c.value:.3g}" for c in bad)
        lines.append(f"  [{s.t_start:g}, {s.t_end:g}) s ({s.weights}): {status}")
    lines += [f"  warning: {w}" for w in ver.trajectory.warnings]
    if args.out:
        lines.append(f"wrote {args.out}/verification.json, report.md, report.html and the figures")
    say(args, *lines)
    return 0 if ver.passed else 1


# ------------------------------------------------------------------------------ report
def add_report(r) -> None:
    r.add_argument("paths", nargs="+", metavar="PATH", help="problem files or folders of them")
    r.add_argument("--out", required=True, metavar="DIR",
                   help="folder for index.html, index.md and one folder per problem (required)")
    add_tolerances(r)
    add_solver(r)
    add_figure_format(r)
    add_common(r, json_help="print a JSON summary (one entry per file) instead of the lines")


def _report_one(args, f, name, tmp, prog) -> tuple:
    """Verify one file and write its report: (verdict, Verification or None, error or None)."""
    from ..model.io import load_problem
    from ..report.verification import write_report
    from ..util.console import solver_output_off

    try:
        p = load_problem(f)
        with solver_output_off():
            ver = common.verification(p, args, prog)
    except (ProblemError, DesignError, OptionError) as exc:
        return "INVALID", None, one_line(exc)
    except (SolverError, SimulationError) as exc:
        return "ERROR", None, one_line(exc)
    prog(0, 0, "writing the report")
    write_report(ver, tmp / name, fmt=args.fig_format)
    return ("PASSED" if ver.passed else "FAILED"), ver, None


def run_report(args) -> int:
    from ..model.io import dumps
    from ..report.index import write_index

    _check_options(args)
    listed = common.problem_paths(args.paths)
    files = [pth for _, pth, why in listed if why is None]
    missing = [(str(pth), f"{pth}: " + ("no problem files (*.toml) in this folder"
                                        if why == "folder" else "file not found"))
               for _, pth, why in listed if why is not None]
    if not files:
        raise ProblemError("no problem files (*.toml) found", " ".join(map(str, args.paths)))
    stems = [f.stem for f in files]
    entries, unverified = [], list(missing)  # unverified: (file, message) for the index
    summary = [{"file": src, "verdict": "INVALID", "report": None, "error": msg} for src, msg in missing]
    prog = progress(args)
    prog.hold = True  # as verify: a long stage that began early is still shown

    def line(text):
        prog.close()
        say(args, text)

    for src, msg in missing:
        line(f"{src}: INVALID: {msg}")
    written = []  # each file's line, printed once the folder is written (not on Ctrl-C)
    try:
        with out_dir(args.out) as tmp:  # checked before any work; complete or not at all
            for i, f in enumerate(files):
                prog.prefix = f"[{i + 1}/{len(files)}] {f}: "
                # one folder per problem: its stem, or parent-stem where two files share a stem
                name = f.stem if stems.count(f.stem) == 1 else f"{f.parent.name}-{f.stem}"
                verdict, ver, err = _report_one(args, f, name, tmp, prog)
                if ver is not None:
                    entries.append((str(f), ver, name))
                    summary.append({"file": str(f), "verdict": verdict, "report": f"{name}/report.html",
                                    "error": None})
                    written.append(f"{f}: {verdict} -> {args.out}/{name}/report.html")
                    continue
                unverified.append((str(f), err))
                summary.append({"file": str(f), "verdict": verdict, "report": None, "error": err})
                written.append(f"{f}: {verdict}: {err}")
            write_index(entries, tmp, invalid=unverified)
    finally:
        prog.close()
    for text in written:
        line(text)
    count = {k: sum(e["verdict"] == k for e in summary) for k in ("PASSED", "FAILED", "INVALID", "ERROR")}
    status = 2 if count["INVALID"] else 1 if (count["FAILED"] or count["ERROR"]) else 0
    if args.json:
        print(dumps({"out": args.out, "index": ["index.html", "index.md"], "exit_status": status,
                     **{k.lower(): v for k, v in count.items()}, "files": summary}))
        return status
    say(args, f"{len(summary)} file(s): {count['PASSED']} passed, {count['FAILED']} failed, "
        f"{count['INVALID']} invalid, {count['ERROR']} solver/simulation error(s); "
        f"wrote {args.out}/index.html and index.md")
    return status
