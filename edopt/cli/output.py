"""What the commands print and write: text tables, quiet-aware lines, the progress line,
the atomic output folder, and errors in one line.  No mathematics, no API calls."""
from __future__ import annotations

import contextlib

__all__ = ["TABLE_ROWS", "fmt", "one_line", "out_dir", "progress", "sampled_lines", "say", "shown", "table"]

#: Rows shown per table unless ``--all`` (the rest are counted; ``--json``/``--csv`` hold all).
TABLE_ROWS = 40


def fmt(x, spec=".3g"):
    """``x`` formatted by ``spec``, or ``-`` for None."""
    return "-" if x is None else format(x, spec)


def say(args, *lines) -> None:
    """Print unless --quiet (or --json: the JSON is the only stdout)."""
    if not (args.quiet or getattr(args, "json", False)):
        for ln in lines:
            print(ln)


def progress(args, prefix: str = ""):
    """The progress line on stderr (off with --quiet or --json)."""
    from ..util.progress import Progress
    pr = Progress(enabled=not (args.quiet or getattr(args, "json", False)))
    pr.prefix = prefix
    return pr


def table(head, rows, *, total: int | None = None, what: str = "rows") -> list[str]:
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


def shown(args, n: int) -> int:
    """How many of ``n`` rows a table prints: all with --all, else at most :data:`TABLE_ROWS`."""
    return n if getattr(args, "all", False) else min(n, TABLE_ROWS)


def out_dir(path):
    """The output folder's atomic writer (see :func:`edopt.report.export.atomic_dir`), or None."""
    from ..report.export import atomic_dir
    return atomic_dir(path) if path else contextlib.nullcontext(None)


def one_line(exc, keep: int = 3) -> str:
    """An error in one line: a ProblemError's first ``keep`` issues and how many more."""
    issues = getattr(exc, "issues", None)
    if not issues:
        return " ".join(str(exc).split())
    src = getattr(exc, "source", None)
    items = [i[len(src) + 2:] if src and i.startswith(f"{src}: ") else i for i in issues]
    more = len(items) - keep
    text = "; ".join(items[:keep]) + (f"; ... {more} more (edopt validate lists them)" if more > 0 else "")
    return " ".join(text.split())


def sampled_lines(tr) -> list[str]:
    """The sampled model's settings as a printed line (none for the continuous loop)."""
    e = tr.execution
    if e.get("model") != "sampled":
        return []
    return [f"  sampled agents: h = {e['sample']:g} s, delay {e['delay']} step(s), loss "
            f"{e['loss']:g}, seed {e['seed']}"
            + ("" if e.get("loss_compensation", "none") == "none"
               else f", loss compensation {e['loss_compensation']}")]
