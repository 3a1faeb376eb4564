"""The CLI's parser pieces: the help formatter, the parser, and every shared option group.

Each option that more than one command takes is defined here once (name, default, metavar,
help): ``-q/--quiet`` and ``--json``; ``--objective`` and ``--solver``; ``--tol`` and
``--ignore``; ``--sample/--delay/--loss/--seed``; the output options (``--out``,
``--csv``, ``--all``, ``--format``, ``--at T...``).  Help text that names what is installed
or registered (QP solvers, the default solver, objective names, propagation methods) is a
:class:`LazyText`, filled in only when a help page is printed, so that building the parser
(``edopt --help``) imports neither cvxpy nor the numerical stages.
"""
from __future__ import annotations

import argparse
import sys
from collections import UserString

from .output import TABLE_ROWS

__all__ = ["EXIT", "Formatter", "LazyText", "Parser", "add_all", "add_common",
           "add_csv", "add_figure_format", "add_json", "add_objective", "add_out_dir",
           "add_quiet", "add_sampled", "add_solver", "add_times", "add_tolerances",
           "default_solver", "objective_names", "qp_solvers"]

#: The exit-status epilog of a command: ``EXIT.format(ok=..., fail=...)``.
EXIT = ("exit status: 0 {ok}; 1 {fail}; 2 bad input or usage (a bad problem file, option "
        "or output location). Errors go to stderr as one line 'edopt: error: ...'.")


class LazyText(UserString):
    """A help string made by ``make()`` the first time it is read (when help is printed)."""

    def __init__(self, make):
        self._make = make if callable(make) else (lambda: make)
        self._text = None

    @property
    def data(self) -> str:
        if self._text is None:
            self._text = self._make()
        return self._text


class Formatter(argparse.HelpFormatter):
    """Every option's default in its help: ``(default: X)``, ``(default: off)`` for a
    flag; an option whose default is None says what None means in its own help."""

    def _get_help_string(self, action):
        h = str(action.help) if action.help is not None else ""
        if (not action.option_strings or "default" in h or action.required
                or action.default is argparse.SUPPRESS
                or isinstance(action, (argparse._HelpAction, argparse._VersionAction))):
            return h
        if isinstance(action, argparse._StoreTrueAction):
            return h + " (default: off)"
        if action.default is None or action.default == []:
            return h
        return h + " (default: %(default)s)"


class Parser(argparse.ArgumentParser):
    """argparse with :class:`Formatter` and usage errors as ``edopt: error: ...`` (exit 2)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", Formatter)
        super().__init__(*args, **kwargs)

    def error(self, message):  # usage errors exit 2, as argparse does, with our prefix
        self.print_usage(sys.stderr)
        self.exit(2, f"edopt: error: {message}\n")


# ------------------------------------------------- what the API has (read when help prints)
def qp_solvers() -> str:
    """The installed cvxpy solvers that take QPs, comma-separated (imports cvxpy)."""
    from ..optimum.solvers import solvers_for
    return ", ".join(solvers_for("QP"))


def default_solver() -> str:
    """The API's default cvxpy solver (the CLI never names one itself)."""
    from ..optimum.solvers import DEFAULT_SOLVER
    return DEFAULT_SOLVER


def objective_names() -> tuple[str, ...]:
    """The weight-design objectives, in the registry's order."""
    from ..model.problem import OBJECTIVE_NAMES
    return tuple(OBJECTIVE_NAMES)


# ------------------------------------------------------------------ the option groups
JSON_HELP = "print one JSON document on stdout (nothing else)"


def add_json(parser, help=JSON_HELP) -> None:
    parser.add_argument("--json", action="store_true", help=help)


def add_quiet(parser, help=None, *, short: bool = True) -> None:
    """``-q/--quiet`` (``short=False``: ``--quiet`` only, with the command's own help)."""
    if help is None:
        help = "print nothing but errors (with --json: only the JSON); no progress line, no warnings"
    parser.add_argument(*(("-q", "--quiet") if short else ("--quiet",)), action="store_true",
                        help=help)


def add_common(parser, *, json_help=JSON_HELP) -> None:
    """``--json`` and ``-q/--quiet``."""
    add_json(parser, json_help)
    add_quiet(parser)


def add_objective(parser, help=None) -> None:
    """``--objective NAME`` (default None: the file's ``[weights] objective``)."""
    if help is None:
        help = LazyText(lambda: f"weight-design objective: one of {', '.join(objective_names())} "
                        "(default: the file's)")
    parser.add_argument("--objective", default=None, metavar="NAME", help=help)


def add_solver(parser, help=None) -> None:
    """``--solver NAME`` (default None: the API's default solver); the help names the
    installed QP solvers: the ground truth's wording unless the command gives its own."""
    if help is None:
        help = LazyText(lambda: f"ground-truth QP solver (default: {default_solver()}; "
                        f"installed: {qp_solvers()})")
    parser.add_argument("--solver", default=None, metavar="NAME", help=help)


def add_tolerances(parser) -> None:
    """``--tol NAME=VALUE`` and ``--ignore CODE``, repeatable (edopt.verify.checks)."""
    parser.add_argument("--tol", action="append", default=[], metavar="NAME=VALUE",
                        help="override a tolerance (code VF01 or name mc_consensus); repeatable "
                        "(default: edopt.verify.checks' defaults)")
    parser.add_argument("--ignore", action="append", default=[], metavar="CODE",
                        help="do not count a check toward the verdict; repeatable (default: none)")


def add_sampled(parser, *, required: bool = False) -> None:
    """``--sample/--delay/--loss/--seed``: the sampled execution model (edopt.run.sampled).

    ``required=False`` (simulate, verify): without ``--sample`` the continuous loop runs;
    ``required=True`` (agents): the agents always run in sampled rounds.
    """
    if required:
        parser.add_argument("--sample", type=float, required=True, metavar="H",
                            help="sample period h [s] (required); events act at the first "
                            "sample at or after their time, as simulate --sample")
    else:
        parser.add_argument("--sample", type=float, default=None, metavar="H",
                            help="run sampled agents with period H [s] over delayed, lossy links "
                            "(edopt.run.sampled) instead of the continuous loop (default: continuous)")
    w = "" if required else "with --sample: "
    parser.add_argument("--delay", type=int, default=0, metavar="D",
                        help=f"{w}link delay in whole steps (default: 0)")
    parser.add_argument("--loss", type=float, default=0.0, metavar="P",
                        help=f"{w}probability a message on a link is lost (default: 0)")
    parser.add_argument("--seed", type=int, default=None, metavar="S",
                        help=f"{w}seed of the loss draws (default: fresh, reported)")
    if not required:  # the agents do not implement it (the sampled model does)
        parser.add_argument("--loss-compensation", choices=("none", "running-sum"),
                            default="none",
                            help=f"{w}how the estimator's messages survive loss: none (the "
                            "receiver keeps the last value; the invariant drifts) or "
                            "running-sum (mass-preserving running sums: P_M settles at the "
                            "deficit; edopt.run.sampled) (default: none)")


def add_out_dir(parser, files: str) -> None:
    """``--out DIR``, checked before the run and written complete or not at all."""
    parser.add_argument("--out", default=None, metavar="DIR",
                        help=f"write {files} into DIR (checked before the run; complete or not "
                        "at all); default: no files")


def add_csv(parser, what: str) -> None:
    """``--csv FILE``: ``what`` is also written as CSV."""
    parser.add_argument("--csv", default=None, metavar="FILE",
                        help=f"also write {what}; default: no CSV")


def add_all(parser, tables: str = "") -> None:
    """``--all``: every row of the printed tables (default: the first :data:`TABLE_ROWS`)."""
    parser.add_argument("--all", action="store_true",
                        help=f"print every row (default: the first {TABLE_ROWS}{tables})")


def add_figure_format(parser) -> None:
    parser.add_argument("--format", choices=("png", "svg", "pdf"), default="png",
                        dest="fig_format", help="figure files of --out (default: png; "
                        "report.html embeds PNG, or inline SVG)")


def add_times(parser, help: str) -> None:
    """``--at T [T ...]``, repeatable: the times whose state is reported."""
    parser.add_argument("--at", type=float, nargs="+", action="extend", default=[],
                        metavar="T", help=help)
