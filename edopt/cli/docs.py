"""The documentation's reference pages, generated from the code's own data, and the
placeholders that put committed numbers into the hand-written pages.

Nothing here is hand-copied: each page is a function of a registry or a table the code
reads itself, so a new check, option, schema key or issue code shows up in the site at
the next build (``mkdocs build`` calls :func:`pages` through ``docs/hooks.py``; tests call
the functions directly):

==========================  ===================================================
page                        source
==========================  ===================================================
``reference/cli.md``        the argparse parser of :func:`edopt.cli.table.parser`
``reference/checks.md``     the check registry :data:`edopt.verify.checks.CHECKS`
``reference/problem-file``  :data:`edopt.model.schema.SCHEMA` (meanings from
                            ``problems/README.md``)
``reference/sweep-spec``    :data:`edopt.studies.sweep.spec.AXES` and the spec's
                            field tables in ``problems/sweeps/README.md``
``reference/errors.md``     :data:`edopt.errors.ISSUE_CODES`
``reference/exit-codes``    each command's epilog in the command table
``reference/benchmarks``    the committed ``reports/benchmarks.md``
``reference/api.md``        ``edopt.__all__``, rendered by mkdocstrings
``changelog.md``            ``CHANGELOG.md``
==========================  ===================================================

A hand-written page quotes a number only through a placeholder ``{{ KIND ARGS }}`` that
:func:`fill` replaces at build time from committed data (``docs/README.md`` lists the
kinds): ``check DIR SEG CODE`` (a check's value in ``reports/DIR/verification.json``),
``bound DIR SEG KEY`` (its rounding bound), ``re FILE :: REGEX`` (the first group of a
regular expression in a committed file), ``bench GROUP :: SIZE :: METHOD`` (a row of
``reports/benchmarks.md``: its time, ``speedup`` or ``note REGEX``), ``cli ARGS :: PATH``
(a field of ``edopt ARGS --json`` on a committed problem file), ``py MODULE.NAME`` (a
constant of the code; ``MODULE.FUNC()[KEY]`` calls it first).  Each takes a last
``:: FORMAT``: a format spec, optionally ``*FACTOR`` first (``*1e3 .3g``: seconds as
milliseconds).
"""
from __future__ import annotations

import argparse
import importlib
import json
import re
from pathlib import Path

__all__ = ["ROOT", "PAGES", "GENERATED", "pages", "fill", "number", "subparsers", "option_matrix",
           "cli_page", "checks_page", "schema_page", "sweep_page", "errors_page", "exit_codes_page",
           "benchmarks_page", "api_page", "changelog_page", "md_tables"]

#: The repository's top folder (committed data is read relative to it).
ROOT = Path(__file__).resolve().parents[2]
GENERATED = ("<!-- generated at build time by edopt.cli.docs from the code's data: "
             "edit the source named below, not this page -->\n")


def _cell(text) -> str:
    """Text made safe for one Markdown table cell."""
    text = " ".join(str(text).split()).replace("|", "\\|")
    return re.sub(r"\[(?![^\]]*\]\()", r"\\[", text)  # [unit] is text, not a reference link


# --------------------------------------------------------------------------------- CLI
def subparsers(p: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _flags(action) -> str:
    if not action.option_strings:
        return f"`{action.metavar or action.dest}`"
    meta = "" if action.nargs == 0 else f" {action.metavar or action.dest.upper()}"
    if action.choices is not None and action.metavar is None:
        meta = " {" + ",".join(map(str, action.choices)) + "}"
    return ", ".join(f"`{s}{meta}`" for s in action.option_strings)


def _default(action) -> str:
    if not action.option_strings:
        return "(positional)"
    if action.required:
        return "required"
    if isinstance(action, argparse._StoreTrueAction):
        return "off"
    if action.default in (None, [], argparse.SUPPRESS):
        return "—"
    return f"`{action.default}`"


def option_matrix(p=None) -> dict[str, dict[str, bool]]:
    """command -> which of ``--json``, ``-q``, ``--quiet`` its parser takes."""
    from .table import parser
    subs = subparsers(p or parser())
    out = {}
    for name, sub in subs.items():
        flags = {s for a in sub._actions for s in a.option_strings}
        out[name] = {f: f in flags for f in ("--json", "-q", "--quiet")}
    return out


def cli_page(p=None) -> str:
    """Every command: synopsis, description, each option with its default, its exit
    statuses; then which commands take ``--json`` and ``-q/--quiet``."""
    from .table import COMMANDS, parser
    p = p or parser()
    subs = subparsers(p)
    helps = {c.name: c.help for c in COMMANDS}
    lines = [GENERATED, "# Command line\n",
             "Generated from the argparse parsers of `edopt.cli` (the command table "
             "`edopt.cli.table.COMMANDS`); `edopt COMMAND --help` prints the same.\n",
             "| command | what it does |", "|---|---|"]
    lines += [f"| [`{n}`](#{n}) | {_cell(helps.get(n, ''))} |" for n in subs]
    lines += ["", "## Which commands take `--json` and `--quiet`\n",
              "| command | `--json` | `-q` | `--quiet` |", "|---|:---:|:---:|:---:|"]
    for n, m in option_matrix(p).items():
        lines.append(f"| `{n}` | " + " | ".join("yes" if m[f] else "no"
                                                 for f in ("--json", "-q", "--quiet")) + " |")
    for name, sub in subs.items():
        usage = " ".join(sub.format_usage().split())
        usage = usage[len("usage: "):] if usage.startswith("usage: ") else usage
        lines += ["", f"## {name}\n", f"```text\n{usage}\n```\n"]
        if sub.description:
            lines.append(" ".join(str(sub.description).split()) + "\n")
        lines += ["| option | default | meaning |", "|---|---|---|"]
        for a in sub._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            lines.append(f"| {_flags(a)} | {_cell(_default(a))} | {_cell(a.help or '')} |")
        if sub.epilog:
            lines += ["", " ".join(str(sub.epilog).split())]
    return "\n".join(lines) + "\n"


def exit_codes_page(p=None) -> str:
    """The exit statuses: the shared rule, then each command's own wording."""
    from .options import EXIT
    from .table import parser
    subs = subparsers(p or parser())
    lines = [GENERATED, "# Exit codes\n",
             "Generated from each command's help epilog (`edopt.cli`). The shared rule "
             "(`edopt.cli.options.EXIT`):\n",
             "> " + EXIT.format(ok="all good", fail="a check or solve failed") + "\n",
             "| command | exit statuses |", "|---|---|"]
    for name, sub in subs.items():
        lines.append(f"| `{name}` | {_cell(sub.epilog or sub.description or '')} |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------ checks
def _docstring_rows(doc: str) -> dict[str, str]:
    """code -> the 'value' column of the RST table in a module docstring."""
    rows, code = {}, None
    for line in (doc or "").splitlines():
        m = re.match(r"^(VF\d+)\s+\S+\s+(.*)$", line)
        if m:
            code = m.group(1)
            rows[code] = m.group(2).strip()
        elif code and line.startswith(" " * 10) and line.strip() and not line.startswith("="):
            rows[code] += " " + line.strip()
        else:
            code = None
    return rows


def _tolerance_text(spec) -> str:
    tol = spec.tolerance
    if callable(tol):
        doc = (tol.__doc__ or "").strip().splitlines()
        return "per segment" + (f": {doc[0]}" if doc else " (see the value's definition)")
    return "—" if tol is None else _short(f"{float(tol):.3g}")


def checks_page(checks=None) -> str:
    """The check registry: code, name, what is measured, unit, default tolerance."""
    from ..verify import checks as mod
    checks = mod.CHECKS if checks is None else checks
    values = _docstring_rows(mod.__doc__)
    lines = [GENERATED, "# Check codes\n",
             "Generated from the check registry `edopt.verify.checks.CHECKS` (one `register` "
             "entry per check). `--tol CODE=VALUE` (or `NAME=VALUE`) changes a tolerance, "
             "`--ignore CODE` keeps a check in the report but out of the verdict. A check "
             "passes when its value is at most its tolerance (VF08: below it).\n",
             "| code | name | value | unit | default tolerance | counts as |",
             "|---|---|---|---|---|---|"]
    for code, s in checks.items():
        lines.append(f"| {code} | `{s.name}` | {_cell(values.get(code, s.message))} | "
                     f"{_cell(s.unit or '—')} | {_cell(_tolerance_text(s))} | "
                     f"{'the dispatch' if s.physical else 'a certificate or a timing'} |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------- schema tables
def md_tables(text: str) -> dict[str, dict[str, list[str]]]:
    """heading -> first-column name -> the row's cells, for every Markdown table under a
    heading (a cell ```a`, `b``` names two fields)."""
    out, head = {}, ""
    for line in text.splitlines():
        if line.startswith("#"):
            head = line.lstrip("#").strip()
        elif line.startswith("| `"):
            cells = [c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]]
            for name in re.findall(r"`(\w+)`", cells[0]):
                out.setdefault(head, {})[name] = cells
    return out


def _section_of(heading: str) -> str | None:
    m = re.search(r"\[\[?([\w.]+)\]\]?", heading)
    if not m:
        return None
    return m.group(1).split(".")[-1]


def schema_page(schema=None, doc=None) -> str:
    """Every section and key of the problem file: kind, required, default (from
    :data:`edopt.model.schema.SCHEMA`) and the meaning from ``problems/README.md``."""
    from ..model.schema import SCHEMA
    schema = SCHEMA if schema is None else schema
    doc = (ROOT / "problems" / "README.md").read_text() if doc is None else doc
    meaning: dict[str, dict[str, list[str]]] = {}
    for head, rows in md_tables(doc).items():
        sec = _section_of(head)
        if sec:
            meaning.setdefault(sec, {}).update(rows)
    kinds = {"str": "string", "num": "number", "lo": "number or -inf", "hi": "number or inf",
             "list": "array", "table": "table", "any": "any"}
    lines = [GENERATED, "# Problem-file schema\n",
             "Generated from `edopt.model.schema.SCHEMA` (what the loader accepts); meanings "
             "and units from [problems/README.md](../problems/README.md), which also "
             "explains graphs, events and link failures in prose. An unknown key is an "
             "error with a did-you-mean hint.\n"]
    for sec, keys in schema.items():
        if sec == "":
            lines += ["## Top level\n", "| section | kind | required |", "|---|---|---|"]
            lines += [f"| `[{k}]` | {kinds[key.kind]} | {'yes' if key.required else 'no'} |"
                      for k, key in keys.items()]
            lines.append("")
            continue
        lines += [f"## `{sec}`\n", "| field | kind | required | default | meaning |",
                  "|---|---|---|---|---|"]
        for k, key in keys.items():
            cells = meaning.get(sec, {}).get(k)
            text = cells[-1] if cells else "(not described in problems/README.md)"
            default = ("—" if key.default in (None, {}, []) else '`""`' if key.default == ""
                       else f"`{key.default}`")
            lines.append(f"| `{k}` | {kinds[key.kind]} | {'yes' if key.required else 'no'} | "
                         f"{default} | {text} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def sweep_page(axes=None, doc=None) -> str:
    """The sweep spec: every axis of :data:`edopt.studies.sweep.spec.AXES` with its meaning
    (``problems/sweeps/README.md``), the reserved axes and the distributions."""
    from ..studies.sweep import spec as mod
    axes = mod.AXES if axes is None else axes
    doc = (ROOT / "problems" / "sweeps" / "README.md").read_text() if doc is None else doc
    tables = md_tables(doc)
    axis_rows = tables.get("`[axes]`", {})
    lines = [GENERATED, "# Sweep-spec schema\n",
             "Generated from `edopt.studies.sweep.spec` (the axes, distributions and limits "
             "the reader accepts); meanings from "
             "[problems/sweeps/README.md](../problems/sweeps/README.md), which also explains "
             "the scenario numbering and the seeds.\n",
             "## `[sweep]`\n", "| field | type | default | meaning |", "|---|---|---|---|"]
    for name, cells in tables.get("`[sweep]`", {}).items():
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "## `[axes]`\n",
              "An array is a grid axis, a table a random axis. In the order the changes are "
              "applied:\n", "| axis | values | meaning |", "|---|---|---|"]
    for a in axes:
        cells = axis_rows.get(a)
        lines.append(f"| `{a}` | " + (" | ".join(cells[1:]) if cells else
                                      "— | (not described in problems/sweeps/README.md)") + " |")
    lines += ["", "Reserved (refused for now): " + ", ".join(f"`{a}`" for a in mod.RESERVED_AXES)
              + ". Distributions of a random axis: "
              + ", ".join(f"`{d}`" for d in mod.DISTRIBUTIONS) + "; `initial` takes "
              + ", ".join(f"`{s}`" for s in mod.INITIAL_STATES) + ", `weights` takes "
              + ", ".join(f"`{s}`" for s in mod.WEIGHT_OVERRIDES)
              + f". A spec holds at most {mod.MAX_SCENARIOS:,} scenarios."]
    return "\n".join(lines) + "\n"


def errors_page(codes=None) -> str:
    """Every :class:`~edopt.errors.Issue` code, grouped by area."""
    from ..errors import ISSUE_CODES
    codes = ISSUE_CODES if codes is None else codes
    lines = [GENERATED, "# Error codes\n",
             "Generated from `edopt.errors.ISSUE_CODES`. A bad input raises one error "
             "carrying every `Issue(code, field, message)` found; the CLI prints one line "
             "`edopt: error: ...` per issue and exits 2. Codes are `<area>.<rule>` and "
             "stable across versions: tell kinds apart by code, never by message text.\n",
             "| code | meaning |", "|---|---|"]
    lines += [f"| `{c}` | {_cell(m)} |" for c, m in codes.items()]
    return "\n".join(lines) + "\n"


def benchmarks_page(path=None) -> str:
    """The committed benchmark run, as written by ``edopt bench --out``."""
    path = ROOT / "reports" / "benchmarks.md" if path is None else Path(path)
    body = path.read_text().split("\n", 1)[1]
    body = body.replace("](benchmarks.png)", "](../reports/benchmarks.png)")
    return (GENERATED + "# Benchmarks: the committed run\n\n"
            "This page is `reports/benchmarks.md` as committed (regenerate with "
            "`edopt bench --out reports/benchmarks.md`); the reading of it is in "
            "[Benchmarks](../explanation/benchmarks.md).\n" + body)


def api_page() -> str:
    """The public API (``edopt.__all__``), each name rendered by mkdocstrings from its
    numpydoc docstring, grouped by the stage that defines it."""
    import edopt
    stages: dict[str, list[str]] = {}
    for name in edopt.__all__:
        obj = getattr(edopt, name)
        mod = getattr(obj, "__module__", None)
        if mod is None or not mod.startswith("edopt"):
            continue
        stage = mod.split(".")[1] if mod.count(".") else "edopt"
        stages.setdefault(stage, []).append(f"{mod}.{getattr(obj, '__qualname__', name)}")
    lines = [GENERATED, "# Python API\n",
             "Generated from `edopt.__all__` (what `import edopt` offers); each entry is its "
             "numpydoc docstring. The pipeline's chaining functions are in `edopt.pipeline`, "
             "`verify` in `edopt.verify`.\n"]
    for stage, names in stages.items():
        lines.append(f"## `{stage}`\n")
        lines += [f"::: {n}\n" for n in names]
    lines += ["## `pipeline`\n", "::: edopt.pipeline\n", "## `verify`\n",
              "::: edopt.verify.verification.verify\n"]
    return "\n".join(lines)


def changelog_page() -> str:
    """``CHANGELOG.md`` as committed."""
    return (ROOT / "CHANGELOG.md").read_text()


#: site path -> generator (no argument: the code's current data).
PAGES = {"reference/cli.md": cli_page, "reference/checks.md": checks_page,
         "reference/problem-file.md": schema_page, "reference/sweep-spec.md": sweep_page,
         "reference/errors.md": errors_page, "reference/exit-codes.md": exit_codes_page,
         "reference/benchmarks.md": benchmarks_page, "reference/api.md": api_page,
         "changelog.md": changelog_page}


def pages() -> dict[str, str]:
    """Every generated page's text, by site path."""
    return {path: make() for path, make in PAGES.items()}


# ------------------------------------------------------------------------ placeholders
PLACEHOLDER = re.compile(r"\{\{\s*(\w+)\s+(.*?)\s*\}\}", re.S)


def number(x: float, spec: str | None = None) -> str:
    """A quoted number: ``spec`` (``[*FACTOR] FORMAT``) if given, else the reports' text
    rule (3 significant digits; whole numbers from 1000 on; short exponent below 1e-3)."""
    if spec:
        m = re.match(r"\*(\S+)\s*(.*)$", spec.strip())
        if m:
            x, spec = x * float(m.group(1)), m.group(2) or None
        if spec:
            return format(x, spec)
    if abs(x) >= 1000:
        return f"{x:.0f}"
    if 0 < abs(x) < 1e-3:
        mant, _, exp = f"{x:.2e}".partition("e")
        return _short(mant.rstrip("0").rstrip(".") + "e" + exp)
    return _short(f"{x:.3g}")


def _short(s: str) -> str:
    """``4.22e-05`` as ``4.22e-5`` (the exponent without padding or plus sign)."""
    return re.sub(r"e([+-])0*(\d)", lambda m: "e" + ("-" if m.group(1) == "-" else "") + m.group(2), s)


def _verification(root: Path, folder: str) -> dict:
    return json.loads((root / "reports" / folder / "verification.json").read_text())


_CLI_CACHE: dict[tuple[str, str], dict] = {}


def _cli_json(args: str, root: Path) -> dict:
    """The JSON document of ``edopt ARGS --json`` run from ``root`` (cached per build)."""
    import contextlib
    import io
    import os
    import shlex

    from .table import main
    key = (args, str(root))
    if key not in _CLI_CACHE:
        buf, here = io.StringIO(), os.getcwd()
        try:
            os.chdir(root)
            with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(io.StringIO()):
                main(shlex.split(args) + ["--json"])
        finally:
            os.chdir(here)
        _CLI_CACHE[key] = json.loads(buf.getvalue())
    return _CLI_CACHE[key]


def _resolve(kind: str, args: str, root: Path) -> str:
    parts = [a.strip() for a in args.split("::")]
    if kind in ("check", "bound"):
        folder, seg, code, *spec = parts[0].split() + parts[1:]
        data = _verification(root, folder)
        if kind == "check":
            c = next(c for c in data["segments"][int(seg)]["checks"] if c["code"] == code)
            if c.get("bound"):  # below the noise floor: the report writes the floor
                return "< " + number(float(c["value"]))
            value = c["value"]
        else:
            value = data["rounding_bounds"][int(seg)][code]
        return number(float(value), spec[0] if spec else None)
    if kind == "re":
        path, pattern, *spec = parts
        m = re.search(pattern, (root / path).read_text(), re.M)
        if not m:
            raise KeyError(f"{path}: no match for {pattern!r}")
        return number(float(m.group(1).replace(",", "")), spec[0]) if spec else m.group(1)
    if kind == "bench":  # GROUP :: SIZE :: METHOD [:: speedup | note REGEX | FORMAT]
        group, size, method, *rest = parts
        text = (root / "reports" / "benchmarks.md").read_text()
        pat = (r"^\| " + re.escape(group) + r" \| " + re.escape(size) + r" \| " + re.escape(method)
               + r" \| ([^|]*) \| [^|]* \| ([^|]*) \| (.*) \|$")
        m = re.search(pat, text, re.M)
        if not m:
            raise KeyError(f"reports/benchmarks.md: no row {group!r}, {size}, {method!r}")
        what = rest[0] if rest else ""
        if what == "speedup":
            return number(float(m.group(2).rstrip("×")))
        if what.startswith("note "):
            n = re.search(what[5:], m.group(3))
            if not n:
                raise KeyError(f"reports/benchmarks.md: {what[5:]!r} not in the notes of {group!r}, {size}")
            return number(float(n.group(1)), rest[1]) if len(rest) > 1 else n.group(1)
        return number(float(m.group(1)), what or None)
    if kind == "cli":  # ARGS :: a.b.0.c [:: FORMAT]: a field of `edopt ARGS --json`
        args, path, *spec = parts
        value = _cli_json(args, root)
        for key in path.split("."):
            value = value[int(key)] if isinstance(value, list) else value[key]
        return number(float(value), spec[0] if spec else None)
    if kind == "py":  # MODULE.NAME, or MODULE.FUNC()[KEY]: a constant or a computed figure
        name, *spec = parts
        m = re.fullmatch(r"([\w.]+?)(\(\))?(?:\[['\"]?(\w+)['\"]?\])?", name)
        mod, _, attr = m.group(1).rpartition(".")
        value = getattr(importlib.import_module(mod), attr)
        if m.group(2):
            value = value()
        if m.group(3):
            value = value[m.group(3)]
        return number(float(value), spec[0]) if spec else str(value)
    raise KeyError(f"unknown placeholder kind {kind!r} (check, bound, re, bench, cli, py)")


def fill(text: str, *, root: Path | None = None, where: str = "") -> str:
    """``text`` with every ``{{ KIND ARGS }}`` replaced by its committed value; a
    placeholder that does not resolve is a ``KeyError`` naming the page and the source."""
    root = ROOT if root is None else Path(root)

    def sub(m):
        try:
            return _resolve(m.group(1), m.group(2), root)
        except (KeyError, StopIteration, IndexError, OSError, ValueError) as exc:
            raise KeyError(f"{where}: placeholder {m.group(0)!r}: {exc}") from exc
    return PLACEHOLDER.sub(sub, text)
