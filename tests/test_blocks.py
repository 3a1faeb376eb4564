"""report/blocks: the one Markdown/HTML renderer of every report."""
import pytest

from edopt.report.blocks import (Figure, Heading, HtmlStyle, Para, Quote, Table, Verdict, to_html,
                                 to_markdown)


def test_markdown_of_every_block():
    md = to_markdown([Heading("T"), Heading("S", 3), Verdict("PASSED: ok", True), Quote("q"),
                      Para("a `b`"), Table(["x", "y"], [[1, "a|b"]], align="lc"),
                      Figure("f.png", "cap"), Figure("g.png", alt="alt only")])
    assert md == ("# T\n\n### S\n\n**PASSED: ok**\n\n> q\n\na `b`\n\n| x | y |\n|:---|:---:|\n"
                  "| 1 | a\\|b |\n\n![cap](f.png)\n\n*cap*\n\n![alt only](g.png)\n")


def test_table_align_needs_one_letter_per_column():
    with pytest.raises(ValueError, match="one letter per column"):
        Table(["x", "y"], [], align="r")


def test_html_markup_and_plain_styles():
    blocks = [Heading("`h`", 2), Para("**b** [l](u) `c`"), Table(["v"], [["**FAIL**"], ["pass"]]),
              Figure("f.png", "c<"), Verdict("FAILED", False)]
    rich = to_html(blocks, "t", HtmlStyle("css"), images={"f": b"\x89PNG"})
    assert rich.startswith("<!DOCTYPE html><html><head><meta charset='utf-8'><title>t</title>\n"
                           "<style>css</style></head><body>\n<h2>`h`</h2>\n")
    assert "<p><strong>b</strong> <a href='u'>l</a> <code>c</code></p>" in rich
    assert "<td class='fail'>FAIL</td>" in rich and "<td class='pass'>pass</td>" in rich
    assert "<img alt='c&lt;' src='data:image/png;base64,iVBORw=='><figcaption>c&lt;" in rich
    assert "style='border-color:#b00'" in rich and rich.endswith("</body></html>\n")
    plain = to_html(blocks[:3], "t", HtmlStyle("css", sep="", markup=False))
    assert "<h2>h</h2><p>**b** [l](u) c</p><table><tr><th>v</th></tr><tr><td>**FAIL**</td></tr>" in plain
