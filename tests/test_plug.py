"""Plug-and-play subgrids (issue 28): events, validation, the hand-over, the new steady state.

Known answers on the paper's Case 1 (every subgrid: α = (0.004, 0.003, 0.0035, 0.004),
β = (0.08, 0.12, 0.16, 0.10), loads (40, 136, 160, 64) kW, so D_j = 400 kW) with the link
SG4 <- SG6 added (problems/plug/generate.py).  The optimum is separable by subgrid
(eq. (MCc)): γ_j = W_j ρ, P_i = (γ_j − β_i)/(2α_i), P_M,j = D_j − Σ_i P_i, and
P_UG = Σ_{j in the scheme} W_jᵀ P_M,j, computed here by numpy from the file's numbers.

- SG8 (W_8 ρ = 0.39) leaves at 400 s: the other seven keep their Case 1 optimum, the UGs
  lose SG8's share; SG8's states stay frozen.
- The ``naive`` hand-over at a join restarts the joiner's estimator (P_M,j = 0, χ_j = 0):
  its invariant term is c_j = −𝒬_jᵀΔP at the join, and P_M,j settles off its deficit by
  exactly that.  SG8 rejoins at its Case 1 optimum, so c = −P_M,8* = −(400 − 152.857) =
  −247.143 kW; the new SG9 joins at λ = β (P = 0), so c = −D_9 = −400 kW.
"""
import tomllib

import numpy as np
import pytest

from conftest import PAPER, ROOT, assert_generator_output_matches
from edopt import load_problem
from edopt.errors import ProblemError
from edopt.design.plan import plan
from edopt.model.read import parse_problem
from edopt.pipeline import verify_problem
from edopt.verify.plug import terms

PLUG = ROOT / "problems" / "plug"
ALPHA = np.array([0.004, 0.003, 0.0035, 0.004])
BETA = np.array([0.08, 0.12, 0.16, 0.10])
D = 400.0
RHO = np.array([0.1, 0.4, 0.8])


def _deficit(w_row) -> float:
    """P_M,j* of a Case 1 subgrid with aggregation row ``w_row`` (closed form)."""
    return D - float(np.sum((np.dot(w_row, RHO) - BETA) / (2 * ALPHA)))


def _raw(name="case1-sg8-redesign"):
    return tomllib.loads((PLUG / f"{name}.toml").read_text())


def _issues(raw) -> list:
    with pytest.raises(ProblemError) as exc:
        parse_problem(raw, "x.toml")
    return exc.value.records


def _at(tr, t):
    return int(np.argmin(np.abs(tr.time - t)))


def test_generator_writes_the_shipped_files(tmp_path, monkeypatch):
    assert_generator_output_matches(PLUG / "generate.py", tmp_path, monkeypatch)


def test_join_table_appends_an_absent_subgrid():
    p = load_problem(PLUG / "case1-sg9-redesign.toml")
    assert p.m == 9 and p.n == 36 and list(p.absent) == [False] * 8 + [True]
    np.testing.assert_array_equal(p.W[8], [0.4, 0.4, 0.2])
    assert (8, 2) in map(tuple, p.flex_edges.tolist()) and (1, 8) in map(tuple, p.flex_edges.tolist())
    s0, s1 = p.segments
    assert not s0.active[8] and s1.active is None and s1.joined == (8,)
    np.testing.assert_array_equal(s0.W[8], 0.0)
    np.testing.assert_array_equal(s0.loads[p.dg_subgrid == 8], 0.0)
    assert not np.any(np.isin(s0.flex_edges, 8))


def test_leave_and_rejoin_masks():
    p = load_problem(PLUG / "case1-sg8-local.toml")
    s0, s1, s2 = p.segments
    assert s0.active is None and s1.left == (7,) and s2.joined == (7,) and s2.active is None
    assert list(s1.active) == [True] * 7 + [False]
    assert s1.handover == "conserve" and s1.weights == "local"


def test_leave_that_disconnects_the_graph_is_refused_with_the_reason():
    raw = tomllib.loads((PAPER / "case1.toml").read_text())
    raw["event"] = [{"time": 400.0, "subgrid_leave": "SG8", "weights": "redesign"}]
    issues = _issues(raw)
    assert [i.code for i in issues] == ["plug.disconnected"]
    msg = issues[0].message
    assert "event[0] (t = 400.0)" in msg and "'SG4' cannot hear" in msg and "disconnects" in msg


def test_leave_of_the_only_pinned_subgrid_is_refused():
    raw = _raw()
    raw["event"][0]["subgrid_leave"] = "SG1"
    raw["event"][1]["subgrid_join"] = "SG1"
    codes = [i.code for i in _issues(raw)]
    assert "plug.no_pinned" in codes
    msg = next(i.message for i in _issues(raw) if i.code == "plug.no_pinned")
    assert "only pinned agent 'SG1'" in msg


@pytest.mark.parametrize("edit, code, text", [
    (lambda r: r["event"][1].update(subgrid_join="SG2"), "plug.already_active", "'SG2' cannot join"),
    (lambda r: r["event"][0].update(subgrid_leave="SG99"), "plug.unknown", "unknown subgrid 'SG99'"),
    (lambda r: r["event"][0].update(subgrid_leave=3), "plug.form", "expected a subgrid name"),
    (lambda r: r["event"][0].update(handover="magic"), "plug.handover", "handover must be one of"),
    (lambda r: r["event"].append({"time": 1000.0, "subgrid_leave": "SG8", "subgrid_join": "SG8",
                                  "weights": "redesign"}), "plug.both", "both leaves and joins"),
])
def test_bad_membership_events_name_the_rule(edit, code, text):
    raw = _raw()
    edit(raw)
    issues = _issues(raw)
    assert code in [i.code for i in issues], issues
    assert any(text in i.message for i in issues if i.code == code)


def test_leave_of_a_subgrid_not_in_the_scheme():
    raw = _raw()
    raw["event"][1] = {"time": 800.0, "subgrid_leave": "SG8", "weights": "redesign"}
    issues = _issues(raw)
    assert [i.code for i in issues] == ["plug.not_active"]
    assert "'SG8' cannot leave: it is not in the scheme" in issues[0].message


def test_join_table_needs_its_links_w_row_and_links_touching_it():
    raw = _raw("case1-sg9-redesign")
    join = raw["event"][0]["subgrid_join"]
    del join["W"]
    join["links"] = [["SG1", "SG2"], ["SG9", "SG3"], ["SG2", "SG9"]]
    issues = _issues(raw)
    codes = [i.code for i in issues]
    assert "schema.missing" in codes and "plug.join" in codes
    assert any("subgrid_join.W" in i.message for i in issues)
    assert any("does not touch the joining subgrid 'SG9'" in i.message for i in issues)


@pytest.mark.parametrize("rule", ["redesign", "local"])
def test_after_a_leave_the_others_reach_their_optimum_closed_form(rule):
    v = verify_problem(load_problem(PLUG / f"case1-sg8-{rule}.toml"))
    assert v.passed, [(s.index, [c.code for c in s.checks if not c.passed]) for s in v.segments]
    p, tr = v.plan.problem, v.trajectory
    W = p.W
    k = _at(tr, 799.5)
    expect = np.array([_deficit(W[j]) for j in range(7)])
    np.testing.assert_allclose(tr.P_M[:7, k], expect, atol=1e-6)
    np.testing.assert_allclose(tr.P_UG[:, k], W[:7].T @ expect, atol=1e-6)
    # SG8 is frozen while out: its states at 400 s and at 799.5 s are the same numbers
    k0 = _at(tr, 400.0) + 1
    on8 = p.dg_subgrid == 7
    np.testing.assert_array_equal(tr.lam[on8, k0], tr.lam[on8, k])
    assert tr.P_M[7, k0] == tr.P_M[7, k]
    # after the rejoin: Case 1's optimum again, every UG back to its Case 1 share
    full = np.array([_deficit(W[j]) for j in range(8)])
    np.testing.assert_allclose(tr.P_M[:, -1], full, atol=1e-6)
    np.testing.assert_allclose(tr.P_UG[:, -1], W.T @ full, atol=1e-6)


def test_a_new_subgrid_joins_and_reaches_its_closed_form():
    v = verify_problem(load_problem(PLUG / "case1-sg9-local.toml"))
    assert v.passed
    p, tr = v.plan.problem, v.trajectory
    full = np.array([_deficit(p.W[j]) for j in range(9)])
    assert full[8] == pytest.approx(400 - (35 + 40 + 0.2 / 0.007 + 32.5), abs=1e-9)
    np.testing.assert_allclose(tr.P_M[:, -1], full, atol=1e-6)
    np.testing.assert_allclose(tr.P_UG[:, -1], p.W.T @ full, atol=1e-6)
    before = np.array([_deficit(p.W[j]) for j in range(8)])
    np.testing.assert_allclose(tr.P_UG[:, _at(tr, 599.5)], p.W[:8].T @ before, atol=1e-6)


@pytest.mark.parametrize("name, subgrid, offset", [
    ("case1-sg8-naive", "SG8", _deficit([0.3, 0.5, 0.2])),  # 247.142857 kW
    ("case1-sg9-naive", "SG9", D),
])
def test_naive_hand_over_misses_the_joiners_mismatch(name, subgrid, offset):
    """No correction: the joiner's P_M settles off its deficit by exactly c_j = −𝒬_jᵀΔP at
    the join (VF04, VF11 name it); the conserve rule passes on the same run otherwise."""
    v = verify_problem(load_problem(PLUG / f"{name}.toml"))
    assert not v.passed
    last = v.segments[-1]
    checks = {c.code: c for c in last.checks}
    assert checks["VF04"].value == pytest.approx(offset, abs=1e-4) and checks["VF04"].where == subgrid
    assert checks["VF11"].value == pytest.approx(offset, abs=1e-6) and not checks["VF11"].passed
    assert f"hand-over at t = {last.t_start:g} s: {subgrid}" in checks["VF11"].where
    p, tr = v.plan.problem, v.trajectory
    j = p.subgrid_names.index(subgrid)
    np.testing.assert_allclose(tr.P_M[j, -1], _deficit(p.W[j]) - offset, atol=1e-6)
    good = verify_problem(load_problem(PLUG / f"{name.replace('naive', 'redesign')}.toml"))
    assert good.passed and {c.code: c for c in good.segments[-1].checks}["VF11"].value < 1e-6


def test_the_conserved_quantity_holds_across_leave_and_join():
    """Per subgrid c_j = 𝒬_jᵀ(χ − ΔP) + P_M,j, computed here from the trajectory: the
    stayers keep theirs across each event, the rejoiner starts from 0, so the set's sum
    is its deficit's invariant (0 from Case 1's practical initial conditions)."""
    v = verify_problem(load_problem(PLUG / "case1-sg8-redesign.toml"))
    p, tr = v.plan.problem, v.trajectory
    for e, seg in enumerate(p.segments[1:], start=1):
        prev = p.segments[e - 1]
        x = tr.segments[e - 1].state_end
        c0 = terms(p, x[:p.n], x[p.n:2 * p.n], x[2 * p.n:2 * p.n + p.m], prev.loads)
        k = int(np.flatnonzero(tr.time == seg.t_start)[-1])
        c1 = terms(p, tr.lam[:, k], tr.chi[:, k], tr.P_M[:, k], seg.loads)
        on = np.ones(p.m, bool) if seg.active is None else seg.active
        np.testing.assert_allclose(c1[on], np.where(np.isin(np.arange(p.m), seg.joined), 0, c0)[on],
                                   atol=1e-9)
        assert abs(c1[on].sum()) < 1e-8


def test_local_rule_recomputes_only_rows_adjacent_to_the_change():
    pl = plan(load_problem(PLUG / "case1-sg8-local.toml"))
    om0, om1 = (s.omega.weights.toarray() for s in pl.segments[:2])
    changed = {i for i in range(8) if not np.allclose(om0[i], om1[i], rtol=0, atol=1e-15)}
    assert changed == {3, 6, 7}  # SG4 and SG7 lost SG8, SG8 itself
    assert not om1[7].any() and not om1[:, 7].any()
    for s in pl.segments:
        assert s.cert_omega.residual < 1e-9 and s.cert_R.residual < 1e-9
        assert s.cert_omega.irreducible and s.cert_omega.reachable
    np.testing.assert_equal(pl.segments[1].omega.rho, pl.segments[0].omega.rho)
    assert pl.segments[1].handover.left == (7,) and pl.segments[2].handover.joined == (7,)


def test_redesign_designs_on_the_subgrids_in_the_scheme():
    pl = plan(load_problem(PLUG / "case1-sg9-redesign.toml"))
    om = pl.segments[0].omega.weights.toarray()
    assert om.shape == (9, 9) and not om[8].any() and not om[:, 8].any()
    assert pl.segments[0].cert_omega.residual < 1e-9 and pl.segments[0].cert_omega.irreducible
    assert pl.segments[0].optimum.P_M[8] == 0.0


@pytest.mark.parametrize("name", ["case1-sg8-local", "case1-sg9-naive"])
def test_sampled_model_honours_the_events(name):
    p = load_problem(PLUG / f"{name}.toml")
    v = verify_problem(p, model="sampled", options={"sample": 0.05})
    c = verify_problem(p)
    assert v.passed == c.passed
    for s, sc in zip(v.segments, c.segments):
        for a, b in zip(s.checks, sc.checks):
            if a.code in ("VF03", "VF04", "VF06"):
                assert abs(a.value - b.value) < 1e-4 + 1e-6 * abs(b.value), (s.index, a.code)


def test_a_plug_problem_round_trips_through_write(tmp_path):
    from edopt.model.write import write_problem
    src = load_problem(PLUG / "case1-sg9-naive.toml")
    write_problem(src, tmp_path / "x.toml")
    back = load_problem(tmp_path / "x.toml")
    np.testing.assert_array_equal(back.absent, src.absent)
    assert back.events[0].join == (8,) and back.events[0].handover == "naive"
    np.testing.assert_array_equal(back.flex_edges, src.flex_edges)
