"""The command line: one command table, shared option groups, commands that parse, call
the API and print (no mathematics here).

``main`` (:mod:`edopt.cli.table`) builds the parser from the table :data:`~edopt.cli.table.COMMANDS`;
:mod:`~edopt.cli.options` defines each shared option once, :mod:`~edopt.cli.output` what
is printed, :mod:`~edopt.cli.common` the steps several commands share (plan → run → verify
through :mod:`edopt.pipeline`); the commands live by topic in :mod:`~edopt.cli.design`
(validate, solve, weights), :mod:`~edopt.cli.run` (simulate, margins, agents),
:mod:`~edopt.cli.verify` (verify, report) and :mod:`~edopt.cli.studies` (sweep, bench,
selftest).  This stage may import every other stage.
"""
from .table import main

__all__ = ["main"]
