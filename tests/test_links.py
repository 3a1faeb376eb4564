"""Link failures and repairs (issue 13): events, the graph in force, the weight rules.

Known answers on the paper's Case 1 with the link SG2 <- SG1 of 𝒜 down at 400 s (SG2
keeps its in-edge from SG4).  With v = Wρ and the min-norm design, row SG2 of eq. (sle)
is ω_21 v_1 + ω_24 v_4 = c v_2 with ω_2j = c v_2 v_j / (v_1² + v_4²) (eq. (Wm) by rows), so
after the failure the closed forms are:

- ``fixed``: ω_24 kept, relative residual v_2 v_1² / ((v_1² + v_4²) max v);
- ``renormalize``: ω_24' = ω_21 + ω_24, residual v_2 |v_1² − v_1 v_4| / ((v_1² + v_4²) max v);
- ``local``: ω_24' = c v_2 / v_4 exactly, residual 0;
- the MC steady state of a rule is λ_f* = −S'⁻¹ B v with S' = (𝒜'∘Ω')/c − I − B
  (eq. (lame)), solved here by numpy, independent of the simulator.
"""
import dataclasses

import numpy as np
import pytest

from conftest import PAPER, ROOT, assert_generator_output_matches
from edopt import load_problem
from edopt.errors import DesignError, ProblemError
from edopt.model.write import problem_to_toml
from edopt.design.plan import plan
from edopt.model.problem import Problem
from edopt.model.timeline import Event
from edopt.run.sampled import simulate_sampled
from edopt.run.continuous import simulate
from edopt.pipeline import verify_problem
from edopt.verify.verification import verify

LINKS = ROOT / "problems" / "links"
CASE1 = load_problem(PAPER / "case1.toml")
SG = CASE1.subgrid_names.index


def _with_events(*events) -> Problem:
    kw = {f.name: getattr(CASE1, f.name) for f in dataclasses.fields(CASE1)}
    kw.update(events=tuple(events), initial=None)
    return Problem(**kw)


def _flex(*pairs):
    return tuple(("flexible", SG(r), SG(s)) for r, s in pairs)


def _v():
    return CASE1.W @ CASE1.prices


def _steady_mc(pl, seg_index):
    """λ_f* = −S'⁻¹ B v of the segment's loop (flexible agents), from the plan's weights."""
    sp_ = pl.segments[seg_index]
    A, _ = CASE1.adjacency(sp_.segment)
    Om = (A.multiply(sp_.omega.weights)).toarray()
    B = np.diag(CASE1.pinned.astype(float))
    S = Om / sp_.omega.rho - np.eye(CASE1.m) - B
    return np.linalg.solve(S, -B @ sp_.target_prices)


@pytest.fixture(scope="module")
def runs():
    out = {}
    for rule in ("fixed", "renormalize", "local", "redesign"):
        p = load_problem(LINKS / f"case1-link-{rule}.toml")
        pl = plan(p)
        out[rule] = (p, pl, verify(pl, simulate(pl.problem, pl)))
    return out


def test_local_reaches_the_optimum(runs):
    p, pl, ver = runs["local"]
    assert ver.passed
    s = ver.segments[1]
    assert s.check("VF01").value < 1e-9 and s.check("VF03").value < 1e-6
    assert s.check("VF06").value < 1e-6 and s.check("VF09").value < 1e-14
    v, om0, om1 = _v(), pl.segments[0].omega, pl.segments[1].omega
    # the design's constant is kept: ρ(𝒜) of the file's graph, not of the reduced one
    assert om1.rho == om0.rho
    assert np.isclose(om0.rho, np.max(np.abs(np.linalg.eigvals(CASE1.A.toarray()))), rtol=1e-12)
    w = om1.weights.toarray()
    assert w[SG("SG2"), SG("SG1")] == 0
    assert w[SG("SG2"), SG("SG4")] == pytest.approx(om0.rho * v[SG("SG2")] / v[SG("SG4")],
                                                    rel=1e-14)
    # every other row is untouched
    others = np.arange(CASE1.m) != SG("SG2")
    np.testing.assert_array_equal(w[others], om0.weights.toarray()[others])
    d = [x for x in pl.segments[1].decisions if x.graph == "omega"][0]
    assert d.action == "re-solved rows" and "'SG2'" in d.reason and "c = ρ" in d.reason


def test_fixed_does_not(runs):
    p, pl, ver = runs["fixed"]
    v = _v()
    s = ver.segments[1]
    v1, v2, v4 = v[SG("SG1")], v[SG("SG2")], v[SG("SG4")]
    assert s.check("VF09").value == pytest.approx(v2 * v1**2 / ((v1**2 + v4**2) * v.max()),
                                                  rel=1e-12)
    assert s.check("VF09").value == pytest.approx(0.025, rel=1e-12)
    lam = _steady_mc(pl, 1)
    assert s.check("VF01").value == pytest.approx(np.max(np.abs(lam - v)), rel=1e-6)
    assert s.check("VF01").value > 1e-3 and not s.check("VF01").passed
    assert not s.check("VF06").passed and not ver.passed
    assert ver.segments[0].passed  # before the failure the design is the paper's


def test_renormalize_keeps_row_sums_not_sle(runs):
    p, pl, ver = runs["renormalize"]
    v = _v()
    w0, w1 = pl.segments[0].omega.weights.toarray(), pl.segments[1].omega.weights.toarray()
    np.testing.assert_allclose(w1.sum(axis=1), w0.sum(axis=1), rtol=1e-15)
    i = SG("SG2")
    assert w1[i, SG("SG4")] == pytest.approx(w0[i, SG("SG1")] + w0[i, SG("SG4")], rel=1e-15)
    v1, v2, v4 = v[SG("SG1")], v[i], v[SG("SG4")]
    s = ver.segments[1]
    assert s.check("VF09").value == pytest.approx(
        v2 * abs(v1**2 - v1 * v4) / ((v1**2 + v4**2) * v.max()), rel=1e-12)
    assert s.check("VF09").value == pytest.approx(0.05, rel=1e-12)
    lam = _steady_mc(pl, 1)
    assert s.check("VF01").value == pytest.approx(np.max(np.abs(lam - v)), rel=1e-6)
    assert not s.check("VF01").passed and not ver.passed


def test_redesign_passes_on_the_graph_in_force(runs):
    p, pl, ver = runs["redesign"]
    assert ver.passed
    A1, _ = p.adjacency(pl.segments[1].segment)
    assert A1.nnz == CASE1.A.nnz - 1
    assert pl.segments[1].omega.rho == pytest.approx(
        np.max(np.abs(np.linalg.eigvals(A1.toarray()))), rel=1e-10)
    assert pl.segments[1].omega.rho < pl.segments[0].omega.rho  # a subgraph's ρ is smaller


def test_repair_with_local_passes_and_restores_the_design():
    down = _flex(("SG2", "SG1"))
    p = _with_events(Event(400.0, weights="local", link_down=down),
                     Event(800.0, weights="local", link_up=down))
    pl = plan(p)
    ver = verify(pl, simulate(pl.problem, pl))
    assert ver.passed and len(ver.segments) == 3
    assert all(s.check("VF09").value < 1e-14 for s in ver.segments)
    assert p.adjacency(p.segments[2])[0] is p.A  # the file's graph is back
    # the min-norm row re-solved on the full in-neighbourhood is the initial design's row
    np.testing.assert_allclose(pl.segments[2].omega.weights.toarray(),
                               pl.segments[0].omega.weights.toarray(), rtol=1e-14, atol=0)


def test_fixed_repair_gets_the_remembered_weight_back():
    down = _flex(("SG2", "SG1"))
    p = _with_events(Event(400.0, weights="fixed", link_down=down),
                     Event(800.0, weights="fixed", link_up=down))
    ver = verify_problem(p)
    assert [s.passed for s in ver.segments] == [True, False, True]


def test_receiver_without_in_edge_is_reported():
    down = _flex(("SG2", "SG1"), ("SG2", "SG4"))
    p = _with_events(Event(400.0, weights="local", link_down=down))
    warn = [str(d) for d in p.diagnose() if d.severity == "warning"]
    assert any("subgrid 'SG2' has no in-edge left in 𝒜" in w for w in warn)
    assert any("not strongly connected" in w and "'SG2' cannot hear 'SG1'" in w for w in warn)
    pl = plan(p)
    assert any("'SG2' has no in-edge left" in w for w in pl.warnings)
    s = verify(pl, simulate(pl.problem, pl)).segments[1]
    assert not s.passed and not s.check("VF09").passed
    assert "an agent hears no pinned agent" in s.check("VF09").where
    # with no in-neighbour and no pin, SG2's MC decays to 0: VF01 = its target
    assert s.check("VF01").value == pytest.approx(_v()[SG("SG2")], rel=1e-9)
    p = _with_events(Event(400.0, weights="redesign", link_down=down))
    with pytest.raises(DesignError, match="event\\[0\\] \\(t = 400 s\\): subgrid 'SG2' has no "
                       "in-edge left in 𝒜.*weights = 'redesign' cannot design"):
        plan(p)


def test_sampled_reaches_the_same_steady_state():
    p = load_problem(LINKS / "case1-link-local.toml")
    pl = plan(p, ground_truth=False)
    ts = simulate_sampled(p, pl, sample=0.1)
    tc = simulate(p, pl)
    np.testing.assert_allclose(ts.lam[:, -1], tc.lam[:, -1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(ts.P_UG[:, -1], tc.P_UG[:, -1], rtol=0, atol=1e-6)
    np.testing.assert_allclose(ts.lam[:, -1], _v()[CASE1.dg_subgrid], rtol=0, atol=1e-9)
    # and the sampled run of `fixed` settles where the fixed loop's equilibrium is
    p = load_problem(LINKS / "case1-link-fixed.toml")
    pl = plan(p, ground_truth=False)
    ts = simulate_sampled(p, pl, sample=0.1)
    lam = _steady_mc(pl, 1)
    np.testing.assert_allclose(ts.lam[CASE1.flexible, -1], lam, rtol=0, atol=1e-8)


def _case1_event(write, case1_text, lines):
    return write(case1_text + "\n[[event]]\ntime = 400.0\nweights = \"local\"\n" + lines + "\n")


@pytest.mark.parametrize("lines, expected", [
    ('link_down = [["SG2", "SGX"]]', "event[0].link_down[0]: unknown name 'SGX'"),
    ('link_down = [["SG2", "SG3"]]',
     "event[0] (t = 400.0): link_down ['SG2', 'SG3']: not an edge of 𝒜 "
     "(communication.flexible_edges)"),
    ('link_down = [["UG2", "UG1"]]', "link_down ['UG2', 'UG1']: not an edge of G"),
    ('link_down = [["SG2", "UG1"]]', "joins a subgrid and a utility grid"),
    ('link_up = [["SG2", "SG1"]]', "event[0] (t = 400.0): link_up ['SG2', 'SG1']: the link "
     "is not down"),
    ('link_down = [["SG2", "SG1"], ["SG2", "SG1"]]', "link_down ['SG2', 'SG1']: listed twice"),
    ('link_down = "SG2"', "event[0].link_down: expected an array"),
    ('link_down = {edges = [["SG2", "SG1"]]}', "event[0].link_down.edges: unknown key"),
])
def test_link_validation_names_event_field_and_pair(write, case1_text, lines, expected):
    with pytest.raises(ProblemError) as info:
        load_problem(_case1_event(write, case1_text, lines))
    assert expected in str(info.value)


def test_already_down_across_events(write, case1_text):
    text = case1_text + ('\n[[event]]\ntime = 400.0\nweights = "local"\n'
                         'link_down = [["SG2", "SG1"]]\n'
                         '\n[[event]]\ntime = 800.0\nweights = "local"\n'
                         'link_down = [["SG2", "SG1"]]\n')
    with pytest.raises(ProblemError, match=r"event\[1\] \(t = 800.0\): link_down \['SG2', "
                       r"'SG1'\]: the link is already down"):
        load_problem(write(text))


def test_table_form_and_shared_names_round_trip(write, case1_text, tmp_path):
    # a UG named like a subgrid: the array form is ambiguous, the table form says the graph
    text = case1_text.replace('name = "UG3"', 'name = "SG1"').replace('"UG3"', '"SG1"')
    bad = text + '\n[[event]]\ntime = 400.0\nweights = "fixed"\nlink_down = [["SG2", "SG1"]]\n'
    with pytest.raises(ProblemError, match="'SG1' names both a subgrid and a utility grid: "
                       "say the graph with the table form"):
        load_problem(write(bad))
    good = text + ('\n[[event]]\ntime = 400.0\nweights = "fixed"\n'
                   'link_down = {flexible_edges = [["SG2", "SG1"]], ug_edges = [["UG2", "SG1"]]}\n')
    p = load_problem(write(good))
    ev = p.events[0]
    assert ev.link_down == (("flexible", 1, 0), ("ug", 1, 2))
    out = problem_to_toml(p)
    assert 'link_down = {flexible_edges = [["SG2", "SG1"]], ug_edges = [["UG2", "SG1"]]}' in out
    q = load_problem(write(out, "q.toml"))
    assert q.events[0].link_down == ev.link_down
    A, G = q.adjacency(q.segments[1])
    assert A.nnz == CASE1.A.nnz - 1 and G.nnz == CASE1.G.nnz - 1
    # G (a 3-cycle) without one edge is not strongly connected: a warning with `fixed`
    assert any("digraph G is not strongly connected" in str(d) for d in q.diagnose())


def test_closed_loop_uses_the_graph_in_force():
    from edopt.run.loop import closed_loop

    p = load_problem(LINKS / "case1-link-fixed.toml")
    pl = plan(p, ground_truth=False)
    s1 = pl.segments[1]
    # weights that still hold the failed edge: the loop must drop it (adjacency in force)
    full = dataclasses.replace(s1.omega, weights=pl.segments[0].omega.weights)
    M_full, _ = closed_loop(p, s1.segment, full, s1.R)
    M, _ = closed_loop(p, s1.segment, s1.omega, s1.R)
    assert abs(M - M_full).max() == 0


def test_generator_output_matches(tmp_path, monkeypatch):
    assert_generator_output_matches(LINKS / "generate.py", tmp_path, monkeypatch)


def test_report_link_table_matches_the_shipped_variants(runs):
    from edopt.report.blocks import to_markdown
    from edopt.report.comm import link_blocks
    from edopt.studies.comm import CommStudy, failing_link, link_study

    pair = failing_link(CASE1)
    assert pair == (SG("SG2"), SG("SG1"))
    rows = link_study(CASE1, pair, time=400.0)
    assert [r["rule"] for r in rows] == ["fixed", "renormalize", "local", "redesign"]
    for r in rows:
        s = runs[r["rule"]][2].segments[1]
        assert r["mc_error"] == pytest.approx(s.check("VF01").value, rel=1e-9, abs=1e-13)
        assert r["ug_error"] == pytest.approx(s.check("VF06").value, rel=1e-9, abs=1e-9)
        assert r["passed"] == s.passed == (r["rule"] in ("local", "redesign"))
    st = CommStudy(CASE1.name, 0, np.zeros(0), np.zeros(0), None, 0.0, 0.0, [], 0.0, [],
                   ("SG2", "SG1", 400.0), rows)
    text = to_markdown(link_blocks(st))
    assert "| `local` |" in text and "| pass |" in text and "| fail |" in text
    assert "Reach the optimum: local, redesign; do not: fixed, renormalize." in text


def test_weights_vanish_on_down_links_through_later_events():
    """Every execution model may read the plan's weights on the file's pattern (the
    mango agents and the margins do): a link that is down must carry weight 0 in every
    segment it is down, whatever the later events' rules."""
    down = _flex(("SG2", "SG1"))
    p = _with_events(Event(300.0, weights="local", link_down=down),
                     Event(600.0, weights="fixed", prices=np.array([0.2, 0.4, 0.6])),
                     Event(900.0, weights="renormalize", link_up=down))
    pl = plan(p, ground_truth=False)
    i, k = SG("SG2"), SG("SG1")
    w = [s.omega.weights.toarray() for s in pl.segments]
    assert w[1][i, k] == 0 and w[2][i, k] == 0 and w[3][i, k] > 0
    # the repaired edge gets its remembered weight back, then the row is rescaled to keep
    # the row sum in force: ω_21 : ω_24 as before the failure
    assert w[3][i].sum() == pytest.approx(w[2][i].sum(), rel=1e-15)
    assert w[3][i, k] / w[3][i, SG("SG4")] == pytest.approx(w[0][i, k] / w[1][i, SG("SG4")],
                                                           rel=1e-14)
    assert pl.segments[3].omega.rho == pl.segments[0].omega.rho


def test_local_when_the_graph_loses_strong_connectivity():
    """SG3 <- SG7 is SG7's only out-edge: SG3 keeps SG4, so `local` solves (sle) again, but
    nobody hears SG7 any more.  Every agent still hears the pinned SG1, so the MCs reach
    W_jρ (S is Hurwitz by the structural test); the Perron certificate fails, as said."""
    p = _with_events(Event(400.0, weights="local", link_down=_flex(("SG3", "SG7"))))
    warn = [str(d) for d in p.diagnose() if d.severity == "warning"]
    assert len(warn) == 1 and "digraph 𝒜 is not strongly connected" in warn[0]
    assert "Perron certificate (irreducible support) fails" in warn[0]
    pl = plan(p)
    c = pl.segments[1].cert_omega
    assert c.residual < 1e-15 and not c.irreducible and c.reachable and c.hurwitz
    s = verify(pl, simulate(pl.problem, pl)).segments[1]
    assert s.check("VF01").passed and s.check("VF06").passed
    assert not s.check("VF09").passed and "support not strongly connected" in s.check("VF09").where
    np.testing.assert_allclose(_steady_mc(pl, 1), _v(), rtol=1e-12)


def test_a_later_redesign_designs_on_the_graph_still_in_force():
    """Regression (review): SG2 ← SG1 down at 400 s with `fixed`, then a price change with
    `redesign` at 800 s: the redesign must use 𝒜' (its own ρ), not the file's 𝒜 — on 𝒜 it
    put a weight on the failed edge and (sle) failed (VF01 0.024 $/kWh, VF03 13 kW)."""
    import tomllib

    from edopt import parse_problem
    from edopt.design.plan import plan
    from edopt.run.continuous import simulate
    from edopt.verify.verification import verify
    from edopt.design.weights import spectral_radius

    text = (ROOT / "problems" / "links" / "case1-link-fixed.toml").read_text() + """
[[event]]
time = 800.0
prices = [0.1, 0.45, 0.8]
weights = "redesign"
"""
    p = parse_problem(tomllib.loads(text))
    pl = plan(p)
    s = pl.segments[2]
    A_seg, _ = p.adjacency(s.segment)
    np.testing.assert_allclose(s.omega.rho, spectral_radius(A_seg).rho, rtol=1e-12, atol=0)
    assert s.omega.rho < spectral_radius(p.A).rho - 0.05  # 1.2976 against 1.3953
    W = s.omega.weights.toarray()
    assert np.all(W[A_seg.toarray() == 0] == 0)  # nothing on the failed edge
    assert s.cert_omega.ok and s.cert_omega.residual < 1e-12
    v = verify(pl, simulate(p, pl))
    assert v.segments[2].passed and v.segments[2].check("VF01").value < 1e-9


def test_design_weights_at_a_time_with_a_link_down_uses_the_graph_in_force():
    """``design_weights(p, t=T)`` (the public call behind ``edopt weights``) designs on the
    graph in force at T: the down link SG2 <- SG1 carries no weight, ρ is the in-force
    graph's, and the result is the plan's `redesign` segment to the last bit; the row of
    SG2 is eq. (Wm) on its remaining in-edge: ω_24 = c v_2 / v_4 exactly."""
    from edopt.design.weights import design_weights

    p = load_problem(LINKS / "case1-link-redesign.toml")
    T = p.segments[1].t_start
    d = design_weights(p, t=T)
    seg_plan = plan(p, ground_truth=False).segments[1]
    W = d.omega.weights.toarray()
    assert W[SG("SG2"), SG("SG1")] == 0.0 and d.omega.weights.nnz == p.A.nnz - 1
    assert np.array_equal(W, seg_plan.omega.weights.toarray())
    assert np.array_equal(d.R.weights.toarray(), seg_plan.R.weights.toarray())
    assert d.omega.rho == seg_plan.omega.rho
    assert d.omega.certificate.ok
    v = p.segments[1].target_prices
    assert W[SG("SG2"), SG("SG4")] == pytest.approx(d.omega.rho * v[SG("SG2")] / v[SG("SG4")], rel=1e-12)
    # at t = 0 the file's graph is in force: the link carries its weight
    assert design_weights(p, t=0.0).omega.weights.toarray()[SG("SG2"), SG("SG1")] > 0
