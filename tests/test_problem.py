"""The problem model: matrices against the paper's eq. (matr), segments, invariants."""
import numpy as np
import pytest

from edopt import load_problem
from edopt.model.synth import random_problem, random_strong_digraph

from conftest import PAPER

# eq. (matr), verbatim
L_TILDE = np.array([[0, 0, 0, 0], [-1, 3, -1, -1], [-1, -1, 3, -1], [-1, -1, -1, 3]])
B_TILDE = np.array([[3, -1, -1, -1], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]])
A_PAPER = np.array([[0, 0, 1, 0, 0, 0, 0, 0], [1, 0, 0, 1, 0, 0, 0, 0], [0, 0, 0, 1, 0, 0, 1, 0],
                    [0, 0, 0, 0, 0, 0, 0, 1], [1, 0, 0, 0, 0, 0, 0, 0], [0, 1, 0, 0, 1, 0, 0, 0],
                    [0, 0, 0, 0, 1, 0, 0, 1], [0, 0, 0, 0, 0, 1, 0, 0]])
G_PAPER = np.array([[0, 1, 0], [0, 0, 1], [1, 0, 0]])


def test_complete_digraph_gives_paper_L_tilde_and_B_tilde():
    p = load_problem(PAPER / "case1.toml")
    for j in range(p.m):
        blk = slice(4 * j, 4 * j + 4)
        np.testing.assert_array_equal(p.L_tilde.toarray()[blk, blk], L_TILDE)
        np.testing.assert_array_equal(p.B_tilde.toarray()[blk, blk], B_TILDE)
    # no coupling between clusters in the intra-cluster Laplacian
    L = p.L.toarray()
    assert np.count_nonzero(L) == p.m * 16
    np.testing.assert_array_equal(L, p.L_tilde.toarray() + p.B_tilde.toarray())


def test_paper_graphs_and_pinning():
    p = load_problem(PAPER / "case1.toml")
    np.testing.assert_array_equal(p.A.toarray(), A_PAPER)
    np.testing.assert_array_equal(p.G.toarray(), G_PAPER)
    np.testing.assert_array_equal(p.pinned, [True] + [False] * 7)
    np.testing.assert_array_equal(p.ug_pinned, [True, False, False])
    np.testing.assert_allclose(p.W @ p.prices, [0.195, 0.195, 0.585, 0.585, 0.78, 0.78, 0.39, 0.39],
                               atol=1e-15)
    assert p.cluster_balanced.all()
    Q = p.Q.toarray()
    assert Q.shape == (32, 8) and np.all(Q.sum(axis=1) == 1) and np.all(Q.sum(axis=0) == 4)


def test_default_initial_state_is_the_papers():
    p = load_problem(PAPER / "case1.toml")
    np.testing.assert_array_equal(p.initial.lam, p.beta)
    np.testing.assert_array_equal(p.initial.chi, 0)
    np.testing.assert_allclose(p.initial.P_M, 400.0, atol=0)  # P(0) = 0, D_j = 400 kW
    np.testing.assert_allclose(p.initial.P_UG, p.W.T @ np.full(8, 400.0), atol=1e-12)


def test_segments_apply_events_in_order():
    p = load_problem(PAPER / "case3.toml")
    segs = p.segments
    assert [(s.t_start, s.t_end) for s in segs] == [(0, 400), (400, 800), (800, 1200)]
    base = np.tile([40.0, 136.0, 160.0, 64.0], 8)
    np.testing.assert_allclose(segs[1].loads, 1.2 * base, atol=1e-12)
    np.testing.assert_allclose(segs[2].loads, 0.9 * base, atol=1e-12)
    assert p.segment_at(399.999).index == 0 and p.segment_at(400.0).index == 1
    assert [s.weights for s in segs] == ["initial", "fixed", "fixed"]
    q = load_problem(PAPER / "case2.toml")
    np.testing.assert_allclose(q.segment_at(1000).prices, [0.1, 0.6, 0.8], atol=0)
    r = load_problem(PAPER / "case4.toml")
    np.testing.assert_allclose(r.segment_at(900).target_prices, 0.3, atol=1e-15)
    np.testing.assert_allclose(r.segment_at(500).target_prices,
                               [0.23, 0.2, 0.55, 0.57, 0.42, 0.47, 0.38, 0.39], atol=1e-15)


def test_arrays_are_read_only():
    p = load_problem(PAPER / "case1.toml")
    with pytest.raises(ValueError):
        p.alpha[0] = 1.0
    with pytest.raises(AttributeError):
        p.K1 = 2.0


def test_random_strong_digraph_is_strongly_connected():
    import networkx as nx
    for seed in range(5):
        e = random_strong_digraph(200, 3.0, seed=seed)
        g = nx.DiGraph([(int(s), int(r)) for r, s in e])
        assert g.number_of_nodes() == 200 and nx.is_strongly_connected(g)
        assert 2.5 * 200 < len(e) <= 3 * 200


def test_unbalanced_cluster_is_detected():
    p = random_problem(3, seed=0)
    assert p.cluster_balanced.all()
    from dataclasses import replace
    # drop one edge from cluster 0's complete digraph: its Laplacian columns no longer sum to 0
    q = replace(p, intra_edges=p.intra_edges[1:], initial=None)
    np.testing.assert_array_equal(q.cluster_balanced, [False, True, True])


# ------------------------------------------------------------ events change the data in force
_W3 = "W = [" + ", ".join(["[0.6, 0.2, 0.2]"] * 8) + "]"
_EVENTS = f"""
[[event]]
time = 200.0
prices = [0.2, 0.4, 0.6]
weights = "fixed"

[[event]]
time = 300.0
load_scale = 1.5
weights = "fixed"

[[event]]
time = 600.0
loads = {{"SG1.DG1" = 10.0}}
weights = "fixed"

[[event]]
time = 700.0
loads = {{"SG2.DG2" = 0.0}}
weights = "fixed"

[[event]]
time = 800.0
{_W3}
weights = "fixed"

[[event]]
time = 900.0
load_scale = 0.5
weights = "fixed"

[[event]]
time = 1000.0
load_scale = 2.0
loads = {{"SG3.DG4" = 7.0}}
prices = [0.3, 0.3, 0.3]
weights = "fixed"
"""


def test_event_sequence_changes_the_data_in_force(write, case1_text):
    """Case 1's buses are 40, 136, 160, 64 kW in every subgrid (D_j = 400 kW).  Every event
    starts from the data in force: a `loads` event keeps the other buses' loads (scaled by
    the earlier `load_scale`), and a second `loads` event keeps the first one's change."""
    p = load_problem(write(case1_text + _EVENTS))
    D = [p.subgrid_sum(s.loads) for s in p.segments]
    rest = [600.0] * 6  # SG3..SG8 once scaled by 1.5
    expected = [
        [400.0] * 8,                                     # [0, 200): the file's loads
        [400.0] * 8,                                     # [200, 300): prices only
        [600.0] * 8,                                     # [300, 600): x1.5
        [10 + 1.5 * 360, 600.0] + rest,                  # [600, 700): SG1.DG1 = 10 kW
        [550.0, 1.5 * 264] + rest,                       # [700, 800): SG2.DG2 = 0, SG1 kept
        [550.0, 396.0] + rest,                           # [800, 900): W only
        [275.0, 198.0] + [300.0] * 6,                    # [900, 1000): x0.5 of the above
        [550.0, 396.0, 2 * 0.5 * 1.5 * 336 + 7] + [600.0] * 5,  # [1000, 1200): x2, then SG3.DG4
    ]
    for k, (got, want) in enumerate(zip(D, expected)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9, err_msg=f"segment {k}")
    np.testing.assert_allclose(expected[3][:2] + expected[7][2:3], [550.0, 600.0, 511.0], atol=0)
    # the bus that a `loads` event set keeps that value through later `loads` events
    i, i2 = p.index_of("dg", "SG1.DG1"), p.index_of("dg", "SG2.DG2")
    assert [s.loads[i] for s in p.segments] == [40.0, 40.0, 60.0, 10.0, 10.0, 10.0, 5.0, 10.0]
    assert [s.loads[i2] for s in p.segments] == [136.0, 136.0, 204.0, 204.0, 0.0, 0.0, 0.0, 0.0]
    # prices and W are in force until changed, independently of the load events
    np.testing.assert_array_equal(p.segments[0].prices, [0.1, 0.4, 0.8])
    for k in range(1, 7):
        np.testing.assert_array_equal(p.segments[k].prices, [0.2, 0.4, 0.6])
    np.testing.assert_array_equal(p.segments[7].prices, [0.3, 0.3, 0.3])
    for k in range(5):
        np.testing.assert_array_equal(p.segments[k].W, p.W)
    for k in range(5, 8):
        np.testing.assert_array_equal(p.segments[k].W, np.tile([0.6, 0.2, 0.2], (8, 1)))
    # the target prices follow: W_j ρ = 0.6·0.2 + 0.2·0.4 + 0.2·0.6 = 0.32 in [800, 1000)
    np.testing.assert_allclose(p.segment_at(850).target_prices, 0.32, atol=1e-15)


def test_issue_example_loads_after_load_scale(write, case1_text):
    """Issue 11 class 7 verbatim: x1.5 at 300 s, then SG1.DG1 = 10 kW at 600 s."""
    text = case1_text + """
[[event]]
time = 300.0
load_scale = 1.5
weights = "fixed"

[[event]]
time = 600.0
loads = {"SG1.DG1" = 10.0}
weights = "fixed"
"""
    p = load_problem(write(text))
    np.testing.assert_allclose(p.subgrid_sum(p.segment_at(700).loads), [550.0] + [600.0] * 7,
                               atol=1e-12)
