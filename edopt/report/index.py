"""The index of many verification reports: ``index.md`` and ``index.html``, one row per
problem (verdict, worst check, settling time, link), the files that could not be verified,
and for the paper's cases the verdicts of both readings of Cases 2 and 3
(:func:`edopt.paper.readings`) and the errata (:func:`edopt.paper.errata`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .blocks import Heading, Para, Table, to_html, to_markdown
from .numbers import NOISE_FACTOR, check_text, fmt, value_text
from .verification import html_style
from ..model.io import write_atomic
from ..paper import errata, readings
from ..verify.verification import Verification

__all__ = ["write_index"]


def _worst_cell(ver: Verification) -> tuple[str, str]:
    s, c = ver.worst()
    ratio = c.value / c.tolerance if c.tolerance > 0 and np.isfinite(c.value) else np.inf
    if ver.passed and ratio < NOISE_FACTOR:
        return f"every check >= {1 / NOISE_FACTOR:g}× below its tolerance", "-"
    return (f"{c.code} {c.name} in [{s.t_start:g}, {s.t_end:g}) s",
            f"{value_text(c.value, c.tolerance)} / {fmt(c.tolerance)}")


def _errata_blocks(entries) -> list:
    """The section "Errata and gaps" (empty unless the paper's Case 1 is among ``entries``)."""
    items = errata({v.problem.name: v for _, v, _ in entries}, check_text)
    if not items:
        return []
    tail = [Heading("Errata and gaps", 2),
            Para("Typos and proof gaps found while running the paper as printed, each with "
                 "its evidence (numbers from the reports above).")]
    for k, (title, text) in enumerate(items, 1):
        tail += [Heading(f"{k}. {title}", 3), Para(text)]
    return tail


def _readings_blocks(entries) -> list:
    """The section "Readings of Cases 2 and 3" (empty unless their problems are among ``entries``)."""
    rows = readings({v.problem.name: v for _, v, _ in entries}, check_text)
    if not rows:
        return []
    return [Heading("Readings of Cases 2 and 3", 2),
            Para("Case 2 keeps “the communication weights between clusters” (Ω) of Case 1 and Case 3 "
                 "is “based on Case 1”; neither says what happens to R. Keeping Ω and R, or keeping Ω "
                 "and redesigning R for the new targets, are edopt's two readings; each is run, beside "
                 "the redesign of both, which is not the paper's setting."),
            Table(["case", "reading", "problem", "verdict", "failing checks", "worst VF01 (MCs)",
                   "worst VF06 (UG outputs)"], rows, align="l" * 7)]


def write_index(entries: list[tuple[str, Verification, str]], out, *,
                invalid: list[tuple[str, str]] = ()) -> None:
    """index.md and index.html: one row per problem (verdict, worst check, settling time),
    then, for the paper's cases, the section "Errata and gaps" (:func:`edopt.paper.errata`).

    ``invalid`` holds ``(file, error)`` for files that could not be verified (a load or
    design error): each is a row ``INVALID`` with its error, after the verified ones.
    """
    out = Path(out)
    head = ["problem", "file", "verdict", "worst check", "value / tolerance", "settling [s]", "report"]
    rows = []
    for src, ver, rel in entries:
        w, r = _worst_cell(ver)
        rows.append([ver.problem.name, src, "PASSED" if ver.passed else "**FAILED**", w, r,
                     fmt(ver.settling_time), rel])
    npass = sum(v.passed for _, v, _ in entries)
    bad = [["-", src, "**INVALID**", " ".join(err.split()), "", "", ""] for src, err in invalid]
    extra = f" {len(bad)} file(s) could not be verified (INVALID rows)." if bad else ""
    blocks = [Heading("edopt verification index"),
              Para(f"{npass} of {len(entries)} problem(s) pass every check.{extra}")]
    tail = _readings_blocks(entries) + _errata_blocks(entries)

    def table(ext):
        return Table(head, [r[:-1] + [f"[report]({r[-1]}/report.{ext})"] for r in rows] + bad,
                     align="l" * len(head))
    write_atomic(out / "index.md", to_markdown(blocks + [table("md")] + tail))
    write_atomic(out / "index.html", to_html(blocks + [table("html")] + tail,
                                             "edopt verification index", html_style(left=True)))
