"""Validation is the gate (issue 11 class 9, issue 19): what would fail later is rejected
at construction (structure) or by Problem.diagnose / `edopt validate` (data in force)."""
from dataclasses import replace

import networkx as nx
import numpy as np
import pytest

from edopt import ProblemError, analytic_optimum, load_problem
from edopt.cli import main
from edopt.model.rules import OBJECTIVE_NAMES
from edopt.model.synth import random_problem

from conftest import ALL_PROBLEMS, PAPER, ROOT


def _err(write, text) -> str:
    with pytest.raises(ProblemError) as info:
        load_problem(write(text))
    return str(info.value)


def test_objective_names_match_the_design_registry():
    from edopt.design.objectives import REGISTRY
    assert set(OBJECTIVE_NAMES) == set(REGISTRY)


def _nx_facts(p, drop):
    """Strong components and who cannot hear / be heard by a root, from networkx."""
    nm = p.subgrid_names
    g = nx.DiGraph()
    g.add_nodes_from(nm)
    g.add_edges_from((nm[s], nm[r]) for r, s in p.flex_edges if (nm[r], nm[s]) not in drop)
    comps = sorted(nx.strongly_connected_components(g),
                   key=lambda c: (-len(c), min(map(nm.index, c))))
    return g, comps


@pytest.mark.parametrize("drop", [{("SG3", "SG4"), ("SG3", "SG7")},   # SG3 hears nobody
                                  {("SG2", "SG1"), ("SG5", "SG1")},   # nobody hears SG1
                                  {("SG6", "SG5"), ("SG7", "SG5")}])
def test_flexible_graph_not_strongly_connected_names_components(write, case1_text, drop):
    text = case1_text
    for r, s in drop:
        text = text.replace(f'["{r}", "{s}"], ', "")
    msg = _err(write, text)
    assert "communication.flexible_edges: digraph 𝒜 is not strongly connected" in msg
    p = load_problem(PAPER / "case1.toml")
    g, comps = _nx_facts(p, drop)
    order = p.subgrid_names.index
    assert f"({len(comps)} strong components: " in msg
    for c in comps:  # each component named, its first 6 agents in file order
        c = sorted(c, key=order)
        assert "{" + ", ".join(map(repr, c[:6])) + (" ..." if len(c) > 6 else "") + "}" in msg
    root = min(comps[0], key=order)
    unheard = sorted(set(g) - nx.descendants(g, root) - {root}, key=order)
    deaf = sorted(set(g) - nx.ancestors(g, root) - {root}, key=order)
    assert unheard or deaf
    if unheard:
        assert ", ".join(map(repr, unheard)) + f" cannot hear {root!r}" in msg
    if deaf:
        assert f"{root!r} cannot hear " + ", ".join(map(repr, deaf)) in msg


def test_ug_graph_not_strongly_connected(write, case1_text):
    msg = _err(write, case1_text.replace('ug_edges = [["UG1", "UG2"], ["UG2", "UG3"], '
                                         '["UG3", "UG1"]]',
                                         'ug_edges = [["UG1", "UG2"], ["UG2", "UG3"]]'))
    assert "communication.ug_edges: digraph G is not strongly connected (3 strong " in msg
    # UG3 hears nobody and UG1 is heard by nobody: named both ways from the first component
    assert "cannot hear" in msg


def test_intra_cluster_graph_not_strongly_connected(write, case1_text):
    # SG1 as a one-way star: followers hear the flexible agent, it hears nobody
    edges = '[["SG1.DG2", "SG1.DG1"], ["SG1.DG3", "SG1.DG1"], ["SG1.DG4", "SG1.DG1"]]'
    text = case1_text.replace('name = "SG1"\nflexible = "SG1.DG1"\ntopology = "complete"',
                              f'name = "SG1"\nflexible = "SG1.DG1"\nedges = {edges}')
    msg = _err(write, text)
    assert ("subgrid 'SG1': intra-cluster digraph is not strongly connected (4 strong "
            "components; Assumption assu0): the flexible agent cannot hear 'SG1.DG2', "
            "'SG1.DG3', 'SG1.DG4'") in msg


def test_unknown_objective_and_lp_without_f(write, case1_text):
    text = case1_text.replace('objective = "min-norm"', 'objective = "min-sum"')
    msg = _err(write, text)
    assert "weights.objective: unknown objective 'min-sum'; choose one of min-norm" in msg
    assert "--" not in msg  # no CLI flag the user never gave
    msg = _err(write, case1_text.replace('objective = "min-norm"', 'objective = "lp"'))
    assert "weights.f: objective 'lp' needs a cost vector f" in msg
    msg = _err(write, case1_text.replace('objective = "min-norm"',
                                         'objective = "min-norm"\nlo = 2.0\nhi = 1.0'))
    assert "weights.hi: 1.0 < lo 2.0" in msg


def _ug_target_by_hand(p, t):
    """Wᵀ P_M* from the closed form, written out independently of Problem.ug_target."""
    seg = p.segment_at(t)
    out = np.zeros(p.mu)
    for j in range(p.m):
        g = seg.W[j] @ seg.prices
        idx = np.flatnonzero(p.dg_subgrid == j)
        P = [min(max((g - p.beta[i]) / (2 * p.alpha[i]), p.p_min[i]), p.p_max[i]) for i in idx]
        out += seg.W[j] * (seg.loads[idx].sum() - sum(P))
    return out


@pytest.mark.parametrize("path", ALL_PROBLEMS, ids=lambda p: p.stem)
def test_ug_target_is_the_analytic_optimums(path):
    p = load_problem(path)
    for s in p.segments:
        t = s.t_start
        np.testing.assert_allclose(p.ug_target(t), _ug_target_by_hand(p, t), rtol=1e-13,
                                   atol=1e-9)
        np.testing.assert_allclose(p.ug_target(t),
                                   analytic_optimum(p, t=t, ignore_coupled=True).P_UG,
                                   rtol=1e-12, atol=1e-9)
    assert p.diagnose() == ()


def test_nonpositive_ug_target_at_t0_is_an_error(write, case1_text, capsys):
    """Prices so high that every subgrid exports: the Lemma cannot design R at t = 0."""
    text = case1_text.replace("price = 0.1 ", "price = 1.5 ").replace(
        "price = 0.4 ", "price = 1.6 ").replace("price = 0.8 ", "price = 1.7 ")
    path = write(text)
    p = load_problem(path)  # solvable (solve works), but not designable
    assert np.all(_ug_target_by_hand(p, 0) < 0)
    (d,) = p.diagnose()
    assert d.severity == "error" and d.where == "utility_grid 'UG1'"
    assert f"UG target Wᵀ P_M* is {_ug_target_by_hand(p, 0)[0]:.6g} kW at t = 0" in d.message
    assert "give [weights] R" in d.message
    assert main(["validate", str(path)]) == 2
    out = capsys.readouterr().out
    assert "INVALID" in out and "utility_grid 'UG1': UG target" in out
    assert "1 file: 0 valid, 1 invalid" in out
    # an explicit R is certified, not designed: nothing to diagnose
    q = replace(p, weights=replace(p.weights, R=np.ones((3, 3)) - np.eye(3)), initial=None)
    assert q.diagnose() == ()


def test_nonpositive_ug_target_at_a_redesign_is_a_warning(write, case1_text, capsys):
    text = case1_text + """
[[event]]
time = 600.0
prices = [1.5, 1.6, 1.7]
weights = "redesign"
"""
    path = write(text)
    p = load_problem(path)
    (d,) = p.diagnose()
    assert d.severity == "warning" and d.where == "event[0] (t = 600 s): utility_grid 'UG1'"
    assert "from t = 600 s (weights = 'redesign')" in d.message and "keeps the R" in d.message
    assert main(["validate", str(path)]) == 0
    out = capsys.readouterr().out
    assert "warning: event[0] (t = 600 s): utility_grid 'UG1'" in out
    assert "1 file: 1 valid, 0 invalid, 1 warning" in out
    # the same prices with the weights fixed: no design, nothing to report
    p2 = load_problem(write(text.replace('weights = "redesign"', 'weights = "fixed"')))
    assert p2.diagnose() == ()


def test_zero_target_price_is_an_error(write, case1_text):
    text = case1_text.replace("price = 0.1 ", "price = 0.0 ").replace(
        "price = 0.4 ", "price = 0.0 ").replace("price = 0.8 ", "price = 0.0 ")
    (d,) = load_problem(write(text)).diagnose()
    assert d.severity == "error" and d.where == "subgrid 'SG1'"
    assert "target price W_j ρ is 0 $/kWh at t = 0 (8 subgrid(s) <= 0" in d.message


def test_single_subgrid_cannot_be_designed():
    p = random_problem(1, mu=2, seed=0)
    (d,) = p.diagnose()
    assert d.severity == "error" and "at least 2 subgrids" in d.message


def test_generator_problems_diagnose_clean():
    for seed in range(20):
        assert random_problem(4, dgs=3, mu=3, seed=seed).diagnose() == ()


def test_segment_at_speaks_of_time_not_flags():
    p = load_problem(PAPER / "case1.toml")
    with pytest.raises(ProblemError, match=r"time t = 5000.0 is outside \[0, horizon = 1200.0\]") \
            as info:
        p.segment_at(5000.0)
    assert "--" not in str(info.value)


def test_validate_many_files_and_folders(write, case1_text, tmp_path, capsys):
    bad = write(case1_text.replace("alpha = 0.003", "alpha = -1.0", 1), "bad.toml")
    sub = tmp_path / "more"
    sub.mkdir()
    (sub / "c1.toml").write_text(case1_text)
    (sub / "deeper").mkdir()
    (sub / "deeper" / "c2.toml").write_text(case1_text + "\nzz = 1\n")
    rc = main(["validate", str(bad), str(sub), str(tmp_path / "missing.toml"),
               str(ROOT / "problems" / "limits")])
    out = capsys.readouterr().out
    assert rc == 2
    assert f"{bad}: INVALID" in out and "alpha must be > 0" in out
    assert f"{sub / 'c1.toml'}: valid problem 'paper-case1'" in out
    assert f"{sub / 'deeper' / 'c2.toml'}: INVALID" in out
    assert "missing.toml: INVALID (1 issue)\n  - file not found" in out
    nlim = len(list((ROOT / "problems" / "limits").glob("*.toml")))
    assert out.strip().splitlines()[-1] == f"{4 + nlim} files: {1 + nlim} valid, 3 invalid, 0 warnings"
    assert main(["validate", str(ROOT / "problems"), "--quiet"]) == 0
    out = capsys.readouterr().out
    k = len(ALL_PROBLEMS)
    assert out.strip() == f"{k} files: {k} valid, 0 invalid, 0 warnings"
