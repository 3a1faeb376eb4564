"""The documentation (issue 23): the README is short and says what CI runs; the reference
pages are generated from the code's data and change with it; every number a page quotes
comes from committed data (a placeholder filled at build time, or a test that reads it);
every bash and python block of the README and docs/ runs."""
import json
import re
import shlex
from pathlib import Path

import pytest

from edopt.cli import docs

from conftest import ROOT

DOCS = ROOT / "docs"
README = (ROOT / "README.md").read_text()
# pages other branches write (the lead merges their content over the placeholders here);
# they are held to the number rule once they move out of this list
OTHERS: set = set()  # pages exempt from the number guard and the code-block runs: none
NO_RUN = re.compile(r"<!--\s*no-run:\s*(.+?)\s*-->")


def _pages():
    return sorted(p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md"))


def _nav_files():
    text = (ROOT / "mkdocs.yml").read_text().split("\nnav:", 1)[1]
    return re.findall(r":\s+([\w/.-]+\.md)\s*$", text, re.M)


# ------------------------------------------------------------------------ the README
def test_readme_is_short_and_answers_the_first_questions():
    assert len(README.encode()) <= 12 * 1024
    first = README.split("## Documentation")[0]
    for s in ("PASSED", "FAILED", "exit status 0", "exit status 1", "exit status 2",
              "VF01", "VF03", "VF06", "## Set up", "## Quickstart"):
        assert s in first, s
    assert not re.search(r"\bissue \d+", README, re.I)


def test_readme_test_command_is_what_ci_runs():
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    blocks = re.findall(r"```bash\n(.*?)```", README.split("## Quickstart")[0], re.S)
    assert ci in [b.strip() for b in blocks]
    assert "mkdocs build --strict" in ci and ci.endswith("python -m pytest -n auto")


def test_readme_headline_numbers_are_the_committed_reports():
    head = README.split("## Set up")[0]
    for folder, seg, code, unit in (("paper/case1-printed", 0, "VF06", "kW"),
                                    ("paper/case2", 1, "VF01", "$/kWh"),
                                    ("paper/case2", 1, "VF14", "$/kWh"),
                                    ("paper/case3", 1, "VF06", "kW")):
        value = docs.fill(f"{{{{ check {folder} {seg} {code} }}}}")
        assert f"{value} {unit}" in head, (folder, code, value)
    assert _figures(head) <= {docs.fill(f"{{{{ check {f} {s} {c} }}}}") for f, s, c in
                              (("paper/case1-printed", 0, "VF06"), ("paper/case2", 1, "VF01"),
                               ("paper/case2", 1, "VF14"), ("paper/case3", 1, "VF06"))}


# ------------------------------------------------------------------------ the site
def test_nav_names_every_page_and_every_page_exists():
    nav = _nav_files()
    generated = set(docs.PAGES)
    on_disk = set(_pages())
    assert set(nav) - generated <= on_disk, set(nav) - generated - on_disk
    assert on_disk - {"README.md"} <= set(nav), on_disk - set(nav)
    assert generated <= set(nav)
    assert OTHERS <= on_disk


def test_no_issue_numbers_in_user_text():
    for page in _pages():
        assert not re.search(r"\bissue \d+", (DOCS / page).read_text(), re.I), page


def test_generated_pages_are_not_committed():
    for path in docs.PAGES:
        assert not (DOCS / path).exists(), f"docs/{path} is generated at build time"


def test_every_placeholder_resolves():
    for page in _pages():
        if page == "README.md":
            continue
        text = (DOCS / page).read_text()
        filled = docs.fill(text, where=page)
        assert "{{" not in filled, page


def test_placeholder_errors_name_the_page_and_the_source():
    with pytest.raises(KeyError, match="p.md.*check paper/case9"):
        docs.fill("{{ check paper/case9 0 VF01 }}", where="p.md")
    with pytest.raises(KeyError, match="no row"):
        docs.fill("{{ bench nope :: 1 :: x }}")
    with pytest.raises(KeyError, match="unknown placeholder kind"):
        docs.fill("{{ guess 1 }}")


def test_number_formats():
    assert docs.number(1903.6) == "1904" and docs.number(0.45881) == "0.459"
    assert docs.number(4.2171e-5) == "4.22e-5" and docs.number(3.1874e-4) == "3.19e-4" and docs.number(5e-5) == "5e-5"
    assert docs.number(9.646e-05, "*1e3 .2f") == "0.10" and docs.number(39.5) == "39.5"


# ------------------------------------------------------------ references follow the code
def test_cli_page_follows_the_parser(monkeypatch):
    from edopt.cli import table

    def add(p):
        p.add_argument("--fake-option", type=float, default=2.5, metavar="X", help="a fake option")

    fake = table.Command("fakecmd", "a fake command", add, lambda a: 0, epilog="exit status: 0 fake")
    monkeypatch.setattr(table, "COMMANDS", table.COMMANDS + (fake,))
    page = docs.cli_page()
    assert "## fakecmd" in page and "| `--fake-option X` | `2.5` | a fake option |" in page
    assert "| `fakecmd` | no | no | no |" in page and "exit status: 0 fake" in docs.exit_codes_page()
    monkeypatch.undo()
    assert "fakecmd" not in docs.cli_page()


def test_cli_page_lists_every_option_of_every_command():
    from edopt.cli.table import COMMANDS, parser
    page = docs.cli_page()
    subs = docs.subparsers(parser())
    assert [c.name for c in COMMANDS] == list(subs)
    for name, sub in subs.items():
        section = page.split(f"\n## {name}\n", 1)[1].split("\n## ", 1)[0]
        for a in sub._actions:
            for s in a.option_strings:
                if s not in ("-h", "--help"):
                    assert f"`{s}" in section, (name, s)


def test_checks_page_follows_the_registry(monkeypatch):
    from edopt.verify import checks
    spec = checks.CheckSpec("fake_check", "kW", "a fake check", 0.25, True, lambda c, t: (0, True, ""))
    monkeypatch.setitem(checks.CHECKS, "VF99", spec)
    page = docs.checks_page()
    assert "| VF99 | `fake_check` | a fake check | kW | 0.25 | the dispatch |" in page
    monkeypatch.undo()
    page = docs.checks_page()
    assert "VF99" not in page
    for code, s in checks.CHECKS.items():
        assert f"| {code} | `{s.name}` |" in page
    assert "| VF01 | `mc_consensus` |" in page and "| $/kWh | 1e-6 |" in page


def test_schema_page_follows_the_schema(monkeypatch):
    from edopt.model.schema import SCHEMA, Key
    monkeypatch.setitem(SCHEMA["problem"], "fake_key", Key("num", False, 3.5))
    page = docs.schema_page()
    assert "| `fake_key` | number | no | `3.5` | (not described in problems/README.md) |" in page
    monkeypatch.undo()
    page = docs.schema_page()
    assert "fake_key" not in page and "(not described" not in page  # every key has a meaning
    for section, keys in SCHEMA.items():
        for k in keys:
            assert f"`{k}`" in page or f"`[{k}]`" in page, (section, k)


def test_sweep_page_follows_the_axes(monkeypatch):
    from edopt.studies.sweep import spec
    monkeypatch.setattr(spec, "AXES", spec.AXES + ("fake_axis",))
    assert "| `fake_axis` | — | (not described in problems/sweeps/README.md) |" in docs.sweep_page()
    monkeypatch.undo()
    page = docs.sweep_page()
    assert "(not described" not in page and all(f"| `{a}` |" in page for a in spec.AXES)


def test_errors_page_follows_issue_codes(monkeypatch):
    from edopt import errors
    monkeypatch.setitem(errors.ISSUE_CODES, "fake.code", "a fake rule")
    assert "| `fake.code` | a fake rule |" in docs.errors_page()
    monkeypatch.undo()
    assert "fake.code" not in docs.errors_page()


def test_every_command_takes_json_and_quiet():
    m = docs.option_matrix()
    assert all(v["--json"] and v["-q"] and v["--quiet"] for v in m.values()), m


def test_validate_json_and_quiet(tmp_path, capsys):
    from edopt.cli import main
    bad = tmp_path / "bad.toml"
    bad.write_text('[problem]\nname = "x"\n')
    case1 = str(ROOT / "problems" / "paper" / "case1.toml")
    assert main(["validate", case1, str(bad), str(tmp_path / "nope.toml"), "--json"]) == 2
    d = json.loads(capsys.readouterr().out)
    assert (d["valid"], d["invalid"], d["exit_status"]) == (1, 2, 2)
    assert [f["valid"] for f in d["files"]] == [True, False, False]
    assert {"code": "schema.missing", "field": "vpp", "message": "vpp: missing required field"} \
        in d["files"][1]["issues"]
    assert main(["validate", case1, "-q"]) == 0
    assert capsys.readouterr().out == "1 file: 1 valid, 0 invalid, 0 warnings\n"


def test_selftest_and_sweep_json_and_quiet(tmp_path, capsys):
    from edopt.cli import main
    assert main(["selftest", "--count", "1", "--seed", "3", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["passed"] is True and d["count"] == 1 and d["failures"] == []
    assert main(["selftest", "--count", "1", "--seed", "3", "-q"]) == 0
    assert capsys.readouterr().out == ""
    tiny = str(ROOT / "problems" / "sweeps" / "tiny.toml")
    assert main(["sweep", tiny, "--out", str(tmp_path / "a"), "--executor", "serial", "--limit", "2",
                 "--json"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out) == json.loads((tmp_path / "a" / "summary.json").read_text())
    assert main(["sweep", tiny, "--out", str(tmp_path / "b"), "--executor", "serial", "--limit", "2",
                 "-q"]) == 0
    out = capsys.readouterr()
    assert out.out == "" and out.err == ""


def test_agents_quiet_is_parsed():
    from edopt.cli.table import parser
    a = parser().parse_args(["agents", "f.toml", "--sample", "0.1", "-q", "--json"])
    assert a.quiet and a.json


def test_option_matrix_is_what_the_docs_claim():
    m = docs.option_matrix()
    # the docs never claim "every command" for a flag some command lacks
    text = " ".join((DOCS / p).read_text() for p in _pages()) + README
    for flag in ("--json", "--quiet", "-q"):
        if not all(v[flag] for v in m.values()):
            assert not re.search(r"`" + re.escape(flag) + r"`[^.]{0,40}every command", text), flag


# ----------------------------------------------------------------- numbers come from data
LABEL = re.compile(r"(Figs?\.|eqs?\.|Cases?|Lemmas?|Theorems?|Table|Section|Remark|IEEE|"
                   r"Python|version|v)\s*$")
UNITS = re.compile(r"^\s*(kW|MW|ms|MiB|GiB|%|×|\$|kWh|bytes|switches|iterations|scenarios)")


def _prose(text: str) -> str:
    """The text a reader reads as prose: no code, no placeholders, comments or link targets."""
    text = re.sub(r"```.*?```", " ", text, flags=re.S)
    text = re.sub(r"\{\{.*?\}\}", " ", text, flags=re.S)
    text = re.sub(r"<!--.*?-->", " ", text, flags=re.S)
    text = re.sub(r"`[^`]*`", " ", text)
    text = re.sub(r"\]\([^)]*\)", "]", text)
    return text


def _figures(text: str) -> set[str]:
    """Quoted figures: decimals and exponents, and integers >= 10 with a unit of measure."""
    out = set()
    for m in re.finditer(r"(?<![\w.−-])(\d+(?:\.\d+)?(?:e[-+−]?\d+)?)(?![\w.]*\w)", _prose(text)):
        tok, before, after = m.group(1), text_before(m), m.string[m.end():]
        if LABEL.search(before):
            continue
        if "." in tok or "e" in tok or (int(tok) >= 10 and UNITS.match(after)):
            out.add(tok)
    return out


def text_before(m) -> str:
    return m.string[max(0, m.start() - 12):m.start()]


@pytest.mark.parametrize("page", [p for p in _pages() if p not in OTHERS and p != "README.md"])
def test_no_hand_copied_number(page):
    """A figure in a page's prose must be a {{ placeholder }} filled from committed data."""
    assert _figures((DOCS / page).read_text()) == set(), page


def test_number_guard_sees_figures():
    assert _figures("UG outputs 563 kW off, MCs 0.459 $/kWh, rate 1.2e-4") == {"563", "0.459", "1.2e-4"}
    assert _figures("Case 2 (Figs. 10–11) at 400 s, eq. (Wt1), 3 : 5 : 2, `--at 500`") == set()
    assert _figures("{{ check paper/case2 1 VF01 }} $/kWh") == set()


# ------------------------------------------------------------------ code blocks run
def _blocks(text: str):
    """(language, code, skip reason) of every bash/python fenced block, in order."""
    for m in re.finditer(r"(?:^|\n)((?:<!--[^\n]*-->\n)?)```(bash|python)\n(.*?)```", text, re.S):
        skip = NO_RUN.search(m.group(1))
        yield m.group(2), m.group(3), skip.group(1) if skip else None


def _bash_lines(code: str):
    for line in code.replace("\\\n", " ").splitlines():
        cmd, _, comment = line.partition("  #") if "  #" in line else (line, "", "")
        if cmd.strip():
            m = re.search(r"exit (\d)", comment)
            yield shlex.split(cmd), int(m.group(1)) if m else 0


def _sources():
    out = [("README.md", README)]
    out += [(p, (DOCS / p).read_text()) for p in _pages() if p not in OTHERS and p != "README.md"]
    return [(name, docs.fill(text, where=name)) for name, text in out]


def test_no_run_markers_are_few_and_give_a_reason():
    skips = [(name, why) for name, text in _sources() for _, _, why in _blocks(text) if why]
    assert all(len(why) > 10 for _, why in skips)
    # installs, CI itself, long runs (the two days), other hosts, committed-file rewrites
    assert len(skips) <= 20, skips


RUNNABLE = [(n, t) for n, t in _sources() if any(not why for _, _, why in _blocks(t))]


@pytest.mark.parametrize("name, text", RUNNABLE, ids=[n for n, _ in RUNNABLE])
def test_code_blocks_run(name, text, tmp_path, monkeypatch, capfd, figures_drawn_once):
    from edopt.cli import main
    blocks = [(lang, code) for lang, code, why in _blocks(text) if not why]
    for folder in ("problems", "reports"):
        (tmp_path / folder).symlink_to(ROOT / folder)
    monkeypatch.chdir(tmp_path)
    for lang, code in blocks:
        if lang == "python":
            exec(compile(code, f"{name} (python block)", "exec"), {"__name__": "__docs__"})
            continue
        for argv, expected in _bash_lines(code):
            assert argv[0] == "edopt", f"{name}: only edopt commands run in CI; mark the block no-run: {argv}"
            rc = main(argv[1:])
            out, err = capfd.readouterr()
            assert rc == expected, (name, argv, rc, err[-2000:])
            if "--json" in argv:
                json.loads(out)
    written = {p.name for p in tmp_path.iterdir()} - {"problems", "reports"}
    assert written <= {"out"}, f"{name}: a block wrote outside out/: {written}"


def test_output_fields_page_names_the_codes_columns_and_fields(capsys):
    from edopt.cli import main
    from edopt.report.export import DISPATCH_CSV_COLUMNS, WEIGHTS_CSV_COLUMNS
    page = (DOCS / "reference" / "outputs.md").read_text()
    for col in DISPATCH_CSV_COLUMNS + WEIGHTS_CSV_COLUMNS:
        assert f"`{col}`" in page, col
    case1 = str(ROOT / "problems" / "paper" / "case1.toml")
    for argv in (["solve", case1], ["weights", case1]):
        assert main(argv + ["--json"]) == 0
        for key in json.loads(capsys.readouterr().out):
            assert f"`{key}`" in page, (argv[0], key)


def test_markdown_links_in_hand_written_pages_exist():
    """Relative links of the README point at files of the repository."""
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", README):
        if "://" not in target:
            assert (ROOT / target).exists(), target


def test_docs_readme_documents_every_placeholder_kind():
    text = (DOCS / "README.md").read_text()
    for kind in ("check", "bound", "re", "bench", "cli", "py"):
        assert f"`{kind} " in text, kind


def test_generated_pages_render(tmp_path):
    pages = docs.pages()
    assert set(pages) == set(docs.PAGES)
    assert all(p.startswith(docs.GENERATED) or p.startswith("# Changelog") for p in pages.values())
    assert "\nhooks:\n  - docs/hooks.py\n" in Path(ROOT / "mkdocs.yml").read_text()
