"""The one document model of the reports and its one renderer to Markdown and to
self-contained HTML (figures inlined: PNG as base64, SVG as an inline ``<svg>``).

A report is a list of blocks (:class:`Heading`, :class:`Para`, :class:`Verdict`,
:class:`Quote`, :class:`Table`, :class:`Figure`); :func:`to_markdown` and :func:`to_html`
print any such list.  The verification report and its index, the sweep report and the
communication report build blocks and call these two functions; none writes Markdown or
HTML itself.  Text is Markdown inline (``**bold**``, ```code```, ``[text](url)``); the
HTML :class:`HtmlStyle` says how a family of reports prints it (the committed reports
regenerate byte for byte, so each family keeps its look).
"""
from __future__ import annotations

import base64
import html
import re
from dataclasses import dataclass

__all__ = ["Heading", "Para", "Verdict", "Quote", "Table", "Figure", "HtmlStyle",
           "to_markdown", "to_html", "FAIL_CELLS"]


@dataclass(frozen=True)
class Heading:
    """A heading of ``level`` 1, 2 or 3 (``#``, ``##``, ``###``)."""

    text: str
    level: int = 1


@dataclass(frozen=True)
class Para:
    """A paragraph of Markdown inline text."""

    text: str


@dataclass(frozen=True)
class Verdict:
    """The verdict paragraph: bold in Markdown, a coloured box in HTML (green when
    ``passed``)."""

    text: str
    passed: bool


@dataclass(frozen=True)
class Quote:
    """A quoted paragraph (``>``)."""

    text: str


#: Markdown column alignment by letter: default, left, right, centre.
_ALIGN = {"-": "---", "l": ":---", "r": "---:", "c": ":---:"}


@dataclass(frozen=True)
class Table:
    """A table: ``head`` (column titles) and ``rows`` (cells, turned into strings).

    ``align`` gives the Markdown alignment of each column by a letter (``-`` default,
    ``l`` left, ``r`` right, ``c`` centre), one per column; empty: every column default.
    A ``|`` in a cell is escaped in Markdown.
    """

    head: tuple
    rows: tuple
    align: str = ""

    def __post_init__(self):
        object.__setattr__(self, "head", tuple(str(h) for h in self.head))
        object.__setattr__(self, "rows", tuple(tuple(str(x) for x in r) for r in self.rows))
        if self.align and len(self.align) != len(self.head):
            raise ValueError(f"Table align {self.align!r}: one letter per column "
                             f"({len(self.head)}) expected")


@dataclass(frozen=True)
class Figure:
    """A figure file ``path`` (its stem keys the image data in :func:`to_html`), with its
    ``caption`` (printed under it; none if empty) and ``alt`` text (the caption if empty)."""

    path: str
    caption: str = ""
    alt: str = ""

    @property
    def stem(self) -> str:
        return self.path.rsplit(".", 1)[0]


@dataclass(frozen=True)
class HtmlStyle:
    """How a family of reports prints as HTML.

    Attributes
    ----------
    css : str
        The style sheet (inside ``<style>``).
    sep : str
        Written between the document's elements (and table rows).
    markup : bool
        True: text is Markdown inline (bold, links, code) and a table cell reading a
        verdict (``pass``, :data:`FAIL_CELLS`) is coloured.  False: text is escaped as
        is, with the backticks of headings and paragraphs dropped.
    """

    css: str
    sep: str = "\n"
    markup: bool = True


# ------------------------------------------------------------------ Markdown
def _md_cell(x: str) -> str:
    return x.replace("|", "\\|")


def _md_block(b) -> str:
    if isinstance(b, Heading):
        return "#" * b.level + " " + b.text
    if isinstance(b, Para):
        return b.text
    if isinstance(b, Verdict):
        return f"**{b.text}**"
    if isinstance(b, Quote):
        return f"> {b.text}"
    if isinstance(b, Table):
        align = b.align or "-" * len(b.head)
        return "\n".join(["| " + " | ".join(b.head) + " |",
                          "|" + "".join(_ALIGN[a] + "|" for a in align)]
                         + ["| " + " | ".join(_md_cell(x) for x in r) + " |" for r in b.rows])
    if isinstance(b, Figure):
        return f"![{b.alt or b.caption}]({b.path})" + (f"\n\n*{b.caption}*" if b.caption else "")
    raise TypeError(f"not a report block: {b!r}")


def to_markdown(blocks) -> str:
    """The blocks as one Markdown document (blocks separated by a blank line)."""
    return "\n\n".join(_md_block(b) for b in blocks) + "\n"


# ------------------------------------------------------------------ HTML
def _inline(text: str) -> str:
    """Markdown inline text as HTML: escaped, then bold, links and code."""
    t = html.escape(text)
    t = re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", t)
    t = re.sub(r"\[(.+?)\]\((.+?)\)", r"<a href='\2'>\1</a>", t)
    return re.sub(r"`(.+?)`", r"<code>\1</code>", t)


#: Table cells coloured as failures (their ``**`` dropped) in HTML with markup.
FAIL_CELLS = ("**FAIL**", "**FAILED**", "**fails**", "**structural**")


def _cell(x: str, markup: bool) -> str:
    if not markup:
        return f"<td>{html.escape(x)}</td>"
    cls = " class='fail'" if x in FAIL_CELLS else (" class='pass'" if x in ("pass", "PASSED") else "")
    inner = html.escape(x.strip("*")) if cls else _inline(x)
    return f"<td{cls}>{inner}</td>"


def _svg_inline(data: bytes) -> str:
    """An SVG document as an inline <svg> element (XML prolog and DOCTYPE dropped)."""
    s = data.decode()
    return s[s.index("<svg"):]


def _figure(b: Figure, images: dict, fmt: str) -> str:
    data = images[b.stem]
    if fmt == "svg":
        body = _svg_inline(data)
    else:
        body = (f"<img alt='{html.escape(b.alt or b.caption)}' "
                f"src='data:image/png;base64,{base64.b64encode(data).decode()}'>")
    return f"<figure>{body}<figcaption>{html.escape(b.caption)}</figcaption></figure>"


def _html_block(b, style: HtmlStyle, images: dict, fmt: str) -> list[str]:
    text = _inline if style.markup else (lambda t: html.escape(t).replace("`", ""))
    if isinstance(b, Heading):
        h = html.escape(b.text) if style.markup else text(b.text)
        return [f"<h{b.level}>{h}</h{b.level}>"]
    if isinstance(b, Para):
        return [f"<p>{text(b.text)}</p>"]
    if isinstance(b, Verdict):
        color = "#070" if b.passed else "#b00"
        return [f"<p class='verdict' style='border-color:{color}'>{text(b.text)}</p>"]
    if isinstance(b, Quote):
        return [f"<blockquote>{text(b.text)}</blockquote>"]
    if isinstance(b, Table):
        return (["<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in b.head) + "</tr>"]
                + ["<tr>" + "".join(_cell(x, style.markup) for x in r) + "</tr>" for r in b.rows]
                + ["</table>"])
    if isinstance(b, Figure):
        return [_figure(b, images, fmt)]
    raise TypeError(f"not a report block: {b!r}")


def to_html(blocks, title: str, style: HtmlStyle, *, images: dict | None = None,
            fmt: str = "png") -> str:
    """The blocks as one self-contained HTML document.

    Parameters
    ----------
    blocks : list
        The report's blocks.
    title : str
        The document's ``<title>``.
    style : HtmlStyle
    images : dict, optional
        Figure stem -> image data (bytes), for every :class:`Figure` among the blocks.
    fmt : {"png", "svg"}
        The format of ``images``: PNG is embedded as base64, SVG inline.
    """
    out = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
           f"<style>{style.css}</style></head><body>"]
    for b in blocks:
        out += _html_block(b, style, images or {}, fmt)
    out.append("</body></html>")
    return style.sep.join(out) + "\n"
