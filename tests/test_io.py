"""Problem files: every shipped file loads; every bad input gets a message naming it."""
import re

import numpy as np
import pytest

from edopt import ProblemError, load_problem

from conftest import ALL_PROBLEMS, PAPER, assert_generator_output_matches


@pytest.mark.parametrize("path", ALL_PROBLEMS, ids=lambda p: p.stem)
def test_shipped_problem_loads(path):
    p = load_problem(path)
    assert p.n > 0 and p.m > 0 and p.mu > 0


def test_shipped_paper_files_match_generator(tmp_path, monkeypatch):
    assert_generator_output_matches(PAPER / "generate.py", tmp_path, monkeypatch)


def _err(write, text) -> str:
    path = write(text)
    with pytest.raises(ProblemError) as info:
        load_problem(path)
    msg = str(info.value)
    assert str(path) in msg  # every message names the file
    return msg


def test_toml_syntax_error_names_line(write, case1_text):
    msg = _err(write, case1_text.replace('name = "SG2"', 'name = "SG2'))
    assert "TOML syntax error" in msg and re.search(r"line \d+", msg)


def test_unknown_field_suggests(write, case1_text):
    msg = _err(write, case1_text.replace("alpha = 0.003", "alpah = 0.003", 1))
    assert "unknown field 'alpah'" in msg and "did you mean 'alpha'" in msg
    assert "subgrid 'SG1'.dg[1].alpha: missing required field" in msg


def test_missing_field(write, case1_text):
    msg = _err(write, case1_text.replace('ug_pinned = ["UG1"]', ""))
    assert "vpp.ug_pinned: missing required field" in msg


def test_duplicate_names(write, case1_text):
    msg = _err(write, case1_text.replace('name = "UG2"', 'name = "UG1"'))
    assert "utility_grid name 'UG1': duplicate name" in msg


def test_edge_names_unknown_agent(write, case1_text):
    msg = _err(write, case1_text.replace('["SG1", "SG3"]', '["SG1", "SG9"]'))
    assert "communication.flexible_edges[0]" in msg and "unknown subgrid 'SG9'" in msg


def test_alpha_not_positive(write, case1_text):
    msg = _err(write, case1_text.replace("alpha = 0.003", "alpha = 0.0", 1))
    assert "dg 'SG1.DG2': alpha must be > 0" in msg


@pytest.mark.parametrize("literal", ["nan", "inf", "-inf"])
def test_nan_or_infinite(write, case1_text, literal):
    msg = _err(write, case1_text.replace("beta = 0.12", f"beta = {literal}", 1))
    assert "subgrid 'SG1'.dg[1].beta: must be finite" in msg


def test_W_negative_and_row_sum(write, case1_text):
    text = case1_text.replace("[0.71, 0.27, 0.02]", "[0.71, 0.27, -0.02]")
    text = text.replace("[0.79, 0.13, 0.08]", "[0.79, 0.13, 0.05]")
    msg = _err(write, text)
    assert "subgrid 'SG1', UG 'UG3': entry -0.02 is negative" in msg
    assert "subgrid 'SG2': W row sums to 0.97, expected 1 (±1e-09)" in msg
    assert "vpp.W: subgrid 'SG1': W row sums to 0.96" in msg
    assert "3 problems" in msg  # gathered at once


def test_shape_mismatch(write, case1_text):
    msg = _err(write, case1_text.replace("[0.71, 0.27, 0.02]", "[0.71, 0.29]"))
    assert "vpp.W" in msg and "rows of equal length" in msg or "expected shape (8, 3)" in msg


def test_empty_subgrid(write, case1_text):
    text = case1_text + '\n[[subgrid]]\nname = "SG9"\nflexible = "x"\ntopology = "complete"\ndg = []\n'
    msg = _err(write, text)
    assert "subgrid 'SG9': empty subgrid" in msg


def test_flexible_agent_rules(write, case1_text):
    msg = _err(write, case1_text.replace('flexible = "SG2.DG1"', 'flexible = ["SG2.DG1", "SG2.DG2"]'))
    assert "subgrid[1].flexible: expected a string" in msg
    msg = _err(write, case1_text.replace('flexible = "SG2.DG1"\n', ""))
    assert "subgrid[1].flexible: missing required field" in msg
    msg = _err(write, case1_text.replace('flexible = "SG2.DG1"', 'flexible = "SG1.DG1"'))
    assert "subgrid 'SG2'.flexible: 'SG1.DG1' is not a DG of this subgrid" in msg


def test_p_min_above_p_max(write):
    # the paper cases are limit-free; their limited variant has p_min = 0, p_max = 120
    text = (PAPER.parent / "limits" / "case1-limited.toml").read_text()
    msg = _err(write, text.replace("p_min = 0.0", "p_min = 130.0", 1))
    assert "dg 'SG1.DG1': p_min 130.0 > p_max 120.0" in msg


def test_event_times(write):
    text = (PAPER / "case2.toml").read_text()
    msg = _err(write, text.replace("time = 800.0", "time = 1300.0"))
    assert "event[1] (t = 1300.0): time must lie in (0, horizon = 1200.0)" in msg
    msg = _err(write, text.replace("time = 800.0", "time = 300.0"))
    assert "event[1] (t = 300.0): event times must be strictly increasing" in msg


def test_event_weight_rule(write):
    text = (PAPER / "case2.toml").read_text()
    msg = _err(write, text.replace('weights = "fixed"', 'weights = "frozen"', 1))
    assert ("event[0].weights: must be one of ('fixed', 'redesign', 'explicit', 'renormalize', 'local', "
            "'keep-omega', 'warm')") in msg


def test_all_problems_reported_at_once(write, case1_text):
    text = case1_text.replace("alpha = 0.003", "alpah = 0.003", 1).replace(
        '["SG1", "SG3"]', '["SG1", "SG9"]').replace('name = "UG2"', 'name = "UG1"')
    msg = _err(write, text)
    assert "alpah" in msg and "SG9" in msg
    with pytest.raises(ProblemError) as info:
        load_problem(write(text))
    assert len(info.value.issues) >= 3


def test_missing_file_named(tmp_path):
    with pytest.raises(ProblemError, match="nope.toml: file not found"):
        load_problem(tmp_path / "nope.toml")


def test_explicit_initial_state(write, case1_text):
    lam = ", ".join(["0.2"] * 32)
    p = load_problem(write(case1_text + f"\n[initial]\nlambda = [{lam}]\n"))
    np.testing.assert_allclose(p.initial.lam, 0.2, atol=0)
    P0 = (0.2 - p.beta) / (2 * p.alpha)
    np.testing.assert_allclose(p.initial.P_M, p.subgrid_sum(p.load - P0), atol=1e-12)
    msg = _err(write, case1_text + "\n[initial]\nlambda = [0.2, 0.3]\n")
    assert "initial.lambda: expected shape (32,), found (2,)" in msg


def test_schema_document_names_every_field():
    """problems/README.md documents every field the loader accepts (and no stale one)."""
    import re
    from edopt.model.schema import SCHEMA
    doc = (PAPER.parent / "README.md").read_text()
    documented = set(re.findall(r"^\| `(\w+)`(?:, `(\w+)`)? \|", doc, flags=re.M))
    names = {n for pair in documented for n in pair if n}
    for table, fields in SCHEMA.items():
        for key in fields:
            if table == "" or (table == "subgrid" and key == "dg"):
                continue  # top-level tables and the DG array have their own headings
            assert key in names, f"{table}.{key} is not documented in problems/README.md"
    accepted = {k for t, f in SCHEMA.items() for k in f}
    assert names <= accepted, f"documented but not accepted: {names - accepted}"
