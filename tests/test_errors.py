"""Structured error records: every Issue code is listed in one table, and ProblemError /
DesignError carry records whose codes and fields name the kind of each finding."""
import ast
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from edopt import load_problem
from edopt.design.plan import plan
from edopt.design.weights import design_graph, design_weights
from edopt.errors import ISSUE_CODES, DesignError, Issue, ProblemError
from edopt.model import rules
from edopt.model.synth import random_problem

ROOT = Path(__file__).resolve().parents[1] / "edopt"
# where a call passes its code: (function name, index of the positional argument)
_CODE_ARG = {"Issue": 0, "_link_issue": 0, "at": 2, "Diagnostic": 3}


def _name(func) -> str:
    return func.id if isinstance(func, ast.Name) else getattr(func, "attr", "")


def _strings(node) -> set[str]:
    return {n.value for n in ast.walk(node) if isinstance(n, ast.Constant) and isinstance(n.value, str)}


def _codes_in(tree) -> set[str]:
    """The code literals of a module: the code argument of Issue/_link_issue/Issues.at/
    Diagnostic, any ``code=`` keyword, and the default of a parameter or field named code."""
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            k = _CODE_ARG.get(_name(node.func))
            if k is not None and len(node.args) > k:
                out |= _strings(node.args[k])
            out |= {s for kw in node.keywords if kw.arg == "code" for s in _strings(kw.value)}
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            args = node.args
            pos = args.posonlyargs + args.args
            for a, d in zip(pos[len(pos) - len(args.defaults):], args.defaults):
                out |= _strings(d) if a.arg == "code" else set()
            for a, d in zip(args.kwonlyargs, args.kw_defaults):
                out |= _strings(d) if a.arg == "code" and d is not None else set()
        elif isinstance(node, ast.AnnAssign) and getattr(node.target, "id", "") == "code" \
                and node.value is not None:
            out |= _strings(node.value)
    return out


def _all_codes() -> dict[str, set[str]]:
    return {str(f.relative_to(ROOT.parent)): _codes_in(ast.parse(f.read_text()))
            for f in sorted(ROOT.rglob("*.py"))}


def test_every_code_used_is_in_the_table_and_every_entry_is_used():
    used = _all_codes()
    unknown = {f: sorted(c - set(ISSUE_CODES)) for f, c in used.items() if c - set(ISSUE_CODES)}
    assert not unknown, f"codes missing from errors.ISSUE_CODES: {unknown}"
    stale = set(ISSUE_CODES) - set().union(*used.values())
    assert not stale, f"ISSUE_CODES entries no code emits: {sorted(stale)}"


def _rule_codes(fn, seen=None) -> set[str]:
    """The codes a rule emits: those in its source and in the rules helpers it calls."""
    import inspect
    import textwrap
    seen = set() if seen is None else seen
    seen.add(fn.__name__)
    tree = ast.parse(textwrap.dedent(inspect.getsource(fn)))
    codes = _codes_in(tree)
    for node in ast.walk(tree):
        helper = getattr(rules, getattr(node, "id", ""), None)
        if callable(helper) and getattr(helper, "__module__", "") == rules.__name__ \
                and helper.__name__ not in seen:
            codes |= _rule_codes(helper, seen)
    return codes


@pytest.mark.parametrize("rule", rules.RULES, ids=lambda r: r.__name__)
def test_each_rule_emits_codes_of_the_table(rule):
    """Each rule of rules.RULES (with the helpers it calls) names its codes; all listed."""
    codes = _rule_codes(rule)
    assert codes, rule.__name__
    assert codes <= set(ISSUE_CODES), codes - set(ISSUE_CODES)


def test_code_scheme():
    """Codes are short ``area.rule`` strings (or one word), each with a description."""
    import re
    for code, what in ISSUE_CODES.items():
        assert re.fullmatch(r"[A-Za-z]+(\.[a-z_]+)?", code), code
        assert what and len(code) <= 20, code


def _problem_error(write, text) -> ProblemError:
    with pytest.raises(ProblemError) as info:
        load_problem(write(text))
    return info.value


def test_problem_error_records_name_code_and_field(write, case1_text):
    # a W row that does not sum to 1, and a pinned subgrid that does not exist
    text = case1_text.replace('pinned = ["SG1"]', 'pinned = ["SG1", "SG9"]')
    exc = _problem_error(write, text)
    (r,) = exc.records
    assert (r.code, r.field) == ("names.unknown", "vpp.pinned[1]")
    assert exc.issues == [f"{exc.source}: {r.message}"]
    # structural rules on a well-formed file: not strongly connected, a bad gain
    text = case1_text.replace('["SG1", "SG3"], ', "").replace("K1 = 1.0", "K1 = -1.0")
    exc = _problem_error(write, text)
    codes = {(r.code, r.field) for r in exc.records}
    assert ("gains.value", "K1") in codes
    assert ("graph.strong", "communication.flexible_edges") in codes
    assert [str(r) for r in exc.records] == [m.split(": ", 1)[1] for m in exc.issues]
    # a schema typo
    exc = _problem_error(write, case1_text.replace("[problem]\n", "[problem]\nhorizn = 10.0\n"))
    assert [(r.code, r.field) for r in exc.records] == [("schema.unknown", "problem")]


def test_problem_error_from_rules_keeps_the_text():
    p = random_problem(3, dgs=2, mu=2, seed=1)
    W = np.array(p.W)
    W[0, 0] += 0.5
    from dataclasses import replace
    with pytest.raises(ProblemError) as info:
        replace(p, W=W, initial=None)
    (r,) = info.value.records
    assert (r.code, r.field) == ("W.row_sum", "vpp.W")
    assert r.message.startswith(f"vpp.W: subgrid {p.subgrid_names[0]!r}: W row sums to 1.5")
    assert str(info.value) == "invalid input:\n  - " + r.message
    # a plain string is recorded with the code 'input'
    assert ProblemError("bad", "f.toml").records == (Issue("input", "", "bad"),)


def test_design_error_records(write, case1_text):
    # every subgrid exports at the optimum: the UG target is not positive
    text = case1_text.replace("price = 0.1 ", "price = 1.5 ").replace(
        "price = 0.4 ", "price = 1.6 ").replace("price = 0.8 ", "price = 1.7 ")
    p = load_problem(write(text))
    with pytest.raises(DesignError) as info:
        plan(p)
    (r,) = info.value.records
    assert (r.code, r.field) == ("design.ug_target", "utility_grid 'UG1'")
    assert str(info.value) == r.message and "UG target" in r.message
    with pytest.raises(DesignError) as info:
        design_weights(load_problem(write(case1_text)), ug_target=-np.ones(3))
    assert [(r.code, r.field) for r in info.value.records] == [("design.ug_target", "utility_grid 'UG1'")]
    # one agent: the Lemma needs two
    with pytest.raises(DesignError) as info:
        design_graph(sp.csr_array((1, 1)), np.ones(1), what="omega")
    assert [(r.code, r.field) for r in info.value.records] == [("design.size", "omega")]
    # a single subgrid: refused by plan's diagnosis with the same code
    with pytest.raises(DesignError) as info:
        plan(random_problem(1, mu=2, seed=0))
    assert "design.size" in {r.code for r in info.value.records}
