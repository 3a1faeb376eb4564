"""The IEEE/MATPOWER problem family: generator rules, hand-checked conversions, every file."""
import importlib.util
import tomllib

import networkx as nx
import numpy as np
import pytest
from conftest import ROOT, assert_generator_output_matches

from edopt import analytic_optimum, load_problem, solve_centralized

IEEE = ROOT / "problems" / "ieee"
FILES = sorted(IEEE.glob("*.toml"))
#: case -> number of subgrids the generator is asked for (case30: its 3 areas)
SUBGRIDS = {"case14": 3, "case30": 3, "case57": 3, "case118": 8, "case300": 50}


def _generator():
    spec = importlib.util.spec_from_file_location("gen_ieee", IEEE / "generate.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    return gen


def _pypower():
    return pytest.importorskip("pypower", reason="pypower (the `data`/`test` extra) is not "
                               "installed: the generator cannot run")


def test_every_case_is_shipped():
    assert [f.stem for f in FILES] == sorted(SUBGRIDS)


def test_generator_output_matches_shipped_files(tmp_path, monkeypatch):
    _pypower()
    assert_generator_output_matches(IEEE / "generate.py", tmp_path, monkeypatch)


def _dg(doc, name):
    return next(d for s in doc["subgrid"] for d in s["dg"] if d["name"] == name)


def test_case14_conversion_by_hand():
    """MATPOWER case14 (gen, gencost and bus rows copied from case14.m by hand).

    gen 1: bus 1, Pmax 332.4, Pmin 0, cost 0.0430293 P^2 + 20 P; gen 2: bus 2, Pmax 140,
    cost 0.25 P^2 + 20 P.  Loads (Pd, MW): bus 1: 0, 2: 21.7, 4: 47.8, 5: 7.6, 9: 29.5.
    Generator buses 1, 2, 3, 6, 8.  Branches at bus 5: 1, 2, 4, 6 (generator buses 1, 2, 6
    one hop away: tie to bus 1).  Bus 4: 2, 3, 5, 7, 9 (generator buses 2, 3: tie to 2).
    Bus 9: 4, 7, 10, 14; two hops to generator buses 2, 3 (via 4) and 8 (via 7), three to
    1 and 6: tie to 2.  So gen 1 carries buses 1 + 5 = 7.6 MW, gen 2 buses 2 + 4 + 9 =
    99.0 MW.
    """
    doc = tomllib.loads((IEEE / "case14.toml").read_text())
    g1, g2 = _dg(doc, "G1-b1"), _dg(doc, "G2-b2")
    assert g1["alpha"] == pytest.approx(0.0430293e-6, rel=1e-15)  # $/MW^2h -> $/kW^2h
    assert g1["beta"] == pytest.approx(20e-3, rel=1e-15)  # $/MWh -> $/kWh
    assert (g1["p_min"], g1["p_max"]) == (0.0, 332400.0)
    assert g1["load"] == 7600.0
    assert g2["alpha"] == pytest.approx(0.25e-6, rel=1e-15) and g2["beta"] == pytest.approx(0.02)
    assert (g2["p_min"], g2["p_max"], g2["load"]) == (0.0, 140000.0, 99000.0)
    # the cost in the file equals the case's at an operating point: 100 MW = 1e5 kW [$/h]
    assert g1["alpha"] * 1e5**2 + g1["beta"] * 1e5 == pytest.approx(0.0430293 * 100**2 + 20 * 100)


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.stem)
def test_shipped_ieee_problem_structure(path):
    p = load_problem(path)
    assert p.m == SUBGRIDS[path.stem] and p.mu == 3
    assert np.all(p.cluster_balanced)  # 1ᵀL_j = 0: the estimator's invariant holds
    for j in range(p.m):  # each intra-cluster digraph strongly connected
        members = np.flatnonzero(p.dg_subgrid == j)
        g = nx.DiGraph()
        g.add_nodes_from(members.tolist())
        g.add_edges_from((int(s), int(r)) for r, s in p.intra_edges if p.dg_subgrid[r] == j)
        assert nx.is_strongly_connected(g), p.subgrid_names[j]
    a = nx.DiGraph()
    a.add_nodes_from(range(p.m))
    a.add_edges_from((int(s), int(r)) for r, s in p.flex_edges)
    assert nx.is_strongly_connected(a)
    assert {(int(r), int(s)) for r, s in p.flex_edges} == {(int(s), int(r)) for r, s in p.flex_edges}
    assert p.pinned.sum() == 1 and p.ug_pinned.sum() == 1
    assert np.all(p.W >= 0.1) and np.allclose(p.W.sum(axis=1), 1, atol=1e-12)


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.stem)
def test_shipped_ieee_problem_solves(path):
    """cvxpy + Clarabel against the closed form, at tolerances scaled to the system (MW-size
    loads in kW); every UG's target Wᵀ P_M* > 0, as R's design needs."""
    p = load_problem(path)
    r, a = solve_centralized(p, solver="CLARABEL"), analytic_optimum(p)
    assert r.status == "optimal" and r.kkt.worst <= 1e-7
    atol = 1e-10 * np.sum(np.abs(p.load))  # [kW]: 2e-3 kW on case300's 23.5 GW
    np.testing.assert_allclose(r.P, a.P, rtol=0, atol=atol)
    np.testing.assert_allclose(r.P_M, a.P_M, rtol=0, atol=atol)
    np.testing.assert_allclose(r.gamma, p.W @ p.prices, rtol=0, atol=1e-12)
    np.testing.assert_allclose(r.objective, a.objective, rtol=1e-9)
    assert np.all(p.W.T @ a.P_M > 0)
    assert np.all(p.prices < np.max(2 * p.alpha * p.p_max + p.beta))


@pytest.mark.parametrize("case", sorted(SUBGRIDS))
def test_shipped_files_keep_the_case_data(case):
    """Totals against the case itself: every generator kept (none has Pmax <= 0), every
    bus load placed once, costs and limits converted."""
    _pypower()
    gen = _generator()
    ppc = gen.load_case(case)
    p = load_problem(IEEE / f"{case}.toml")
    assert p.n == len(ppc["gen"])
    np.testing.assert_allclose(p.load.sum(), 1000 * ppc["bus"][:, 2].sum(), rtol=1e-12)
    rows = [int(nm.split("-")[0][1:]) - 1 for nm in p.dg_names]
    np.testing.assert_allclose(p.alpha, 1e-6 * ppc["gencost"][rows, 4], rtol=1e-14)
    np.testing.assert_allclose(p.beta, 1e-3 * ppc["gencost"][rows, 5], rtol=1e-14)
    np.testing.assert_allclose(p.p_max, 1000 * ppc["gen"][rows, 8], rtol=1e-14)
    np.testing.assert_allclose(p.p_min, 1000 * ppc["gen"][rows, 9], rtol=1e-14)


# ------------------------------------------------------ the generator's rules, on a toy case
def _toy(areas=(1, 1, 1, 1, 1, 1), pmax=(50.0, 30.0, 80.0, 0.0), cost=None):
    """6 buses on a path 1-2-3-4-5-6, generators at buses 1, 1, 4, 6 (the last Pmax as
    given), loads 10 MW at every bus; costs 0.01 P^2 + 20 P unless ``cost`` rows given."""
    bus = np.zeros((6, 13))
    bus[:, 0] = np.arange(1, 7)
    bus[:, 1] = 1
    bus[0, 1] = 3  # reference bus 1
    bus[:, 2] = 10.0
    bus[:, 6] = areas
    gen = np.zeros((4, 21))
    gen[:, 0] = [1, 1, 4, 6]
    gen[:, 7] = 1
    gen[:, 8] = pmax
    branch = np.zeros((5, 13))
    branch[:, 0], branch[:, 1], branch[:, 10] = [1, 2, 3, 4, 5], [2, 3, 4, 5, 6], 1
    gencost = np.array([[2, 0, 0, 3, 0.01, 20, 0]] * 4, float) if cost is None else np.array(cost)
    return {"baseMVA": 100.0, "bus": bus, "gen": gen, "branch": branch, "gencost": gencost}


def test_toy_case_rules():
    gen = _generator()
    model = gen.convert(_toy(), "toy", 2)
    # the Pmax = 0 unit at bus 6 is dropped; buses {1,2} -> bus 1's cell, {3,4,5,6} -> bus 4's
    # (bus 3: one hop from 4, two from 1; bus 6 two hops from 4 once its unit is dropped)
    assert [s["buses"] for s in model["subgrids"]] == [[1, 2], [3, 4, 5, 6]]
    sg1, sg2 = model["subgrids"]
    assert [d["name"] for d in sg1["dgs"]] == ["G1-b1", "G2-b1"]
    # two units on one bus: linked both ways; the bus load goes to the first unit
    assert sg1["edges"] == [("G1-b1", "G2-b1"), ("G2-b1", "G1-b1")]
    assert [d["load"] for d in sg1["dgs"]] == [20000.0, 0.0]
    assert sg2["edges"] == [] and sg2["dgs"][0]["load"] == 40000.0
    assert model["flex_edges"] == [(0, 1), (1, 0)] and model["pinned"] == ["SG1"]
    # the mean load 10 MW per DG: G2 (Pmax 30) and G1 cost the same; ties go to file order
    assert sg1["flexible"] == "G1-b1"
    text = gen.render(model, 600.0, 1.0, 1.0, by_area=False)
    doc = tomllib.loads(text)
    assert doc["problem"]["horizon"] == 600.0 and len(doc["subgrid"]) == 2


def test_toy_area_without_generator_is_merged():
    gen = _generator()
    # area 2 = buses 2, 3 has no generator: merged into a neighbour (1 branch each way:
    # tie to the lowest bus, area 1)
    model = gen.convert(_toy(areas=(1, 2, 2, 3, 3, 3)), "toy", None)
    assert [s["buses"] for s in model["subgrids"]] == [[1, 2, 3], [4, 5, 6]]


@pytest.mark.parametrize("cost, match", [
    ([[2, 0, 0, 3, 0.01, 20, 0]] * 2 + [[2, 0, 0, 3, 0.0, 20, 0]] * 2, r"gencost row 3 .*c2 = 0"),
    ([[2, 0, 0, 2, 20, 0, 0]] * 4, r"gencost row 1 .*2 coefficients"),
    ([[1, 0, 0, 2, 0, 0, 100, 2000]] * 4, r"gencost row 1 .*piecewise-linear"),
])
def test_toy_costs_edopt_cannot_take_are_errors(cost, match):
    gen = _generator()
    with pytest.raises(ValueError, match=match):
        gen.convert(_toy(cost=cost), "toy", 2)


@pytest.mark.parametrize("k, match", [(3, "3 subgrids requested but only 2 generator buses"),
                                      (1, "1 subgrid.* requested: the scheme needs at least 2")])
def test_toy_subgrid_count_errors(k, match):
    gen = _generator()
    with pytest.raises(ValueError, match=match):
        gen.convert(_toy(), "toy", k)


def test_toy_without_costs_is_an_error():
    gen = _generator()
    ppc = _toy()
    del ppc["gencost"]
    with pytest.raises(ValueError, match="no gencost table"):
        gen.convert(ppc, "toy", 2)
