"""The ``edopt`` command line: the one command table, the parser built from it, and the
dispatch that maps errors to exit statuses.

Exit status of every command: 0 all good, 1 a check or solve failed, 2 bad input or
usage (a bad problem file, option or output location).  ``report`` over many files:
2 if any file was invalid, else 1 if any failed, else 0.

Standard output carries results only: with ``--json`` exactly one JSON document (solver
chatter is kept off it at the file-descriptor level, :mod:`edopt.util.console`); errors,
warnings and the progress line go to stderr; ``--quiet`` leaves only errors.

Building the parser imports no numerical code (the commands import the API when they
run; help text naming installed solvers is filled in when it is printed).
"""
from __future__ import annotations

import sys
import warnings
from dataclasses import dataclass
from typing import Callable

from .. import __version__
from ..errors import DesignError, EdoptError, OptionError, ProblemError, SimulationError, SolverError
from . import codesign, design, run, studies, verify
from .options import EXIT, Parser

__all__ = ["COMMANDS", "Command", "main", "parser"]


@dataclass(frozen=True)
class Command:
    """One ``edopt`` command: its name, one-line help, ``add_arguments(parser)``,
    ``run(args) -> exit status``, and the help page's description and epilog."""
    name: str
    help: str
    add_arguments: Callable
    run: Callable
    description: str | None = None
    epilog: str | None = None


def _command(name, module, texts) -> Command:
    return Command(name, add_arguments=getattr(module, f"add_{name}"),
                   run=getattr(module, f"run_{name}"), **texts)


#: Every command, in the order ``edopt --help`` lists them.
COMMANDS: tuple[Command, ...] = (
    _command("validate", design, design.VALIDATE),
    _command("solve", design, design.SOLVE),
    _command("weights", design, design.WEIGHTS),
    _command("simulate", run, run.SIMULATE),
    _command("verify", verify, verify.VERIFY),
    _command("report", verify, verify.REPORT),
    _command("bench", studies, studies.BENCH),
    _command("selftest", studies, studies.SELFTEST),
    _command("sweep", studies, studies.SWEEP),
    _command("day", studies, studies.DAY),
    _command("agents", run, run.AGENTS),
    _command("margins", run, run.MARGINS),
    _command("codesign", codesign, codesign.CODESIGN),
)


def parser() -> Parser:
    """The ``edopt`` parser: one subcommand per entry of :data:`COMMANDS`."""
    p = Parser(prog="edopt", description="Design and verify distributed cluster economic "
               "dispatch schemes for VPP-aggregated microgrids.",
               epilog=EXIT.format(ok="all good", fail="a check or solve failed")
               + " Run 'edopt COMMAND --help' for a command's options.")
    p.add_argument("--version", action="version", version=f"edopt {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    for c in COMMANDS:
        kw = {k: v for k, v in (("description", c.description), ("epilog", c.epilog)) if v}
        c.add_arguments(sub.add_parser(c.name, help=c.help, **kw))
    return p


def _show_warning(quiet: bool):
    """Warnings as one line ``edopt: warning: ...`` on stderr, without source paths."""
    def show(message, category, filename, lineno, file=None, line=None):
        if not quiet:
            print(f"edopt: warning: {' '.join(str(message).split())}", file=sys.stderr)
    return show


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status (never raises for bad input)."""
    args = parser().parse_args(argv)
    command = next(c for c in COMMANDS if c.name == args.command)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")  # each distinct warning once
            warnings.showwarning = _show_warning(getattr(args, "quiet", False))
            return command.run(args)
    except BrokenPipeError:  # `edopt ... | head`: the reader left; not an error of ours
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print("edopt: interrupted", file=sys.stderr)
        return 130
    except ProblemError as exc:  # one line per issue, each greppable on its own
        for issue in exc.issues:
            print(f"edopt: error: {issue}", file=sys.stderr)
        return 2
    except (OptionError, DesignError) as exc:
        print(f"edopt: error: {exc}", file=sys.stderr)
        return 2
    except (SolverError, SimulationError) as exc:
        kind = "solver" if isinstance(exc, SolverError) else "simulation"
        print(f"edopt: {kind} error: {exc}", file=sys.stderr)
        return 1
    except EdoptError as exc:  # pragma: no cover - every subclass is handled above
        print(f"edopt: error: {exc}", file=sys.stderr)
        return 2
