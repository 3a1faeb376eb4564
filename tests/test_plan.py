"""The Plan stage: decided once, read by every later stage, never redone downstream."""
import json
from dataclasses import replace

import numpy as np
import pytest

from edopt import OptionError, load_problem
from edopt.cli import main
from edopt.model.io import dumps
from edopt.design.plan import plan, with_ground_truth
from edopt.run.continuous import simulate
from edopt.verify.verification import verify
from edopt.pipeline import verify_problem

from conftest import PAPER


def test_fixed_rule_keeps_the_same_weights_and_certifies_them_against_the_new_targets():
    p = load_problem(PAPER / "case2.toml")
    pl = plan(p)
    s0, s1 = pl.segments[0], pl.segments[1]
    assert s1.omega is s0.omega and s1.R is s0.R  # kept, not redesigned
    assert [(d.graph, d.action) for d in s1.decisions] == [("omega", "kept"), ("R", "kept")]
    # Case 1's Ω against Case 2's target W ρ': the residual is that of an independent product
    v_new = p.segments[1].W @ p.segments[1].prices
    A = p.A.toarray() * s0.omega.weights.toarray()
    res = np.max(np.abs(A @ v_new - s0.omega.rho * v_new)) / np.max(np.abs(s0.omega.rho * v_new))
    np.testing.assert_allclose(s1.cert_omega.residual, res, rtol=1e-12, atol=0)
    assert s0.cert_omega.residual < 1e-12 and not s1.cert_omega.ok


def test_ground_truth_and_reachable_point_per_segment():
    p = load_problem(PAPER / "case3.toml")
    pl = plan(p)
    for s in pl.segments:
        D = p.subgrid_sum(s.segment.loads)
        np.testing.assert_allclose(s.optimum.gamma, s.segment.W @ s.segment.prices, atol=1e-9)
        np.testing.assert_allclose(s.reachable.P_M, s.optimum.P_M, atol=1e-6)
        np.testing.assert_allclose(s.ug_target, s.segment.W.T @ s.reachable.P_M, atol=1e-12)
        np.testing.assert_allclose(p.subgrid_sum(s.reachable.P) + s.reachable.P_M, D, atol=1e-9)
    assert pl.unreachable == []
    json.loads(dumps(pl.to_dict()))  # JSON-safe


def test_nonpositive_ug_target_is_a_recorded_decision_not_a_caught_exception(write, case1_text):
    p = load_problem(write(case1_text + """
[[event]]
time = 600.0
prices = [1.5, 1.6, 1.7]
weights = "redesign"
"""))
    pl = plan(p, ground_truth=False)
    s0, s1 = pl.segments
    assert np.all(s1.ug_target < 0)
    assert s1.R is s0.R and s1.omega is not s0.omega
    (dR,) = [d for d in s1.decisions if d.graph == "R"]
    assert dR.action == "kept" and "UG 'UG1'" in dR.reason and "positive target" in dR.reason
    assert s1.cert_omega.ok and not s1.cert_R.ok
    assert any("R is kept" in w for w in pl.warnings)


def test_nothing_downstream_resolves_or_redesigns(monkeypatch):
    """simulate and verify read the plan: with the solver and the design disabled after
    the plan is built, the whole walk still runs."""
    import edopt.optimum.analytic as a
    import edopt.optimum.solve as c
    import edopt.design.events as events_mod
    import edopt.design.plan as plan_mod
    import edopt.design.plug as plug_mod
    import edopt.design.weights as w

    p = load_problem(PAPER / "case4.toml")
    pl = plan(p)

    def boom(*a, **k):
        raise AssertionError("called after the plan")
    for mod, names in ((c, ("solve_centralized",)), (a, ("analytic_optimum",)),
                       (w, ("design_weights", "design_graph", "certify")),
                       (events_mod, ("design_weights", "design_graph", "given_design", "certify")),
                       (plan_mod, ("certify",)),
                       (plug_mod, ("solve_centralized", "certify", "analytic_optimum", "design_weights"))):
        for nm in names:
            monkeypatch.setattr(mod, nm, boom)
    tr = simulate(p, pl)
    v = verify(pl, tr)
    assert v.passed and v.plan is pl and tr.plan is pl


def test_with_ground_truth_keeps_the_weights():
    p = load_problem(PAPER / "case4.toml")
    bare = plan(p, ground_truth=False)
    assert not bare.has_ground_truth and bare.solver is None
    full = with_ground_truth(bare, solver="OSQP")
    assert full.solver == "OSQP" and full.has_ground_truth
    for a, b in zip(bare.segments, full.segments):
        assert a.omega is b.omega and a.R is b.R and b.optimum.ok
    v = verify(full, simulate(p, bare))
    assert v.passed and v.solver == "OSQP"


def test_tolerance_reaches_the_certificate_checks():
    """--tol VF09=10 decides VF09 (the certificate reports the residual; the check decides)."""
    p = load_problem(PAPER / "case2.toml")
    pl = plan(p)
    tr = simulate(p, pl)
    r = pl.segments[1].cert_omega.residual
    assert 0.1 < r < 10
    v = verify(pl, tr)
    assert not v.segments[1].check("VF09").passed
    v = verify(pl, tr, tolerances={"VF09": 10.0, "R_certificate": 10.0})
    c9, c10 = v.segments[1].check("VF09"), v.segments[1].check("VF10")
    assert c9.passed and c9.tolerance == 10.0 and c9.where == "" and c10.passed


def test_stages_are_strict_and_never_build_the_stage_before():
    """simulate needs the plan, verify needs the plan with its ground truth and the run."""
    p = load_problem(PAPER / "case1.toml")
    pl = plan(p, ground_truth=False)
    with pytest.raises(OptionError, match="plan: expected the Plan to run .* found NoneType"):
        simulate(p, None)
    with pytest.raises(OptionError, match="verify: expected the Plan that was run, found Problem"):
        verify(p, simulate(p, pl))
    with pytest.raises(OptionError, match="verify: expected the Trajectory of the run, found NoneType"):
        verify(with_ground_truth(pl), None)
    with pytest.raises(OptionError, match="the plan has no ground truth"):
        verify(pl, simulate(p, pl))
    with pytest.raises(OptionError, match="unknown propagation method 'nosuch'"):
        simulate(p, pl, method="nosuch")


def test_cli_at_repeated_means_every_time(capsys):
    assert main(["simulate", str(PAPER / "case3.toml"), "--at", "400", "--at", "800", "--json",
                 "--dt", "10"]) == 0
    states = json.loads(capsys.readouterr().out)["states"]
    assert [s["t"] for s in states] == [400.0, 800.0]
    assert main(["simulate", str(PAPER / "case1.toml"), "--method", "nosuch"]) == 2
    assert "unknown propagation method 'nosuch'" in capsys.readouterr().err


def test_invariant_drift_tolerance_scales_with_the_loads(write, case1_text):
    """VF11: 1e-6 kW on the paper's 400 kW subgrids; 1e-10 of the largest load above 10^4 kW."""
    v = verify_problem(load_problem(PAPER / "case1.toml"))
    assert v.segments[0].check("VF11").tolerance == 1e-6
    big = write(case1_text.replace("load = 40.0", "load = 4.0e7"))
    p = load_problem(big)
    D = p.subgrid_sum(p.load)
    pl = plan(p)
    v = verify(pl, simulate(p, pl, dt=10.0))
    np.testing.assert_allclose(v.segments[0].check("VF11").tolerance, 1e-10 * D.max(), rtol=1e-12, atol=0)
    assert verify(pl, v.trajectory, tolerances={"VF11": 0.5}).segments[0].check("VF11").tolerance == 0.5


def test_verify_refuses_a_trajectory_of_another_plan():
    p = load_problem(PAPER / "case1.toml")
    a, b = plan(p), plan(p, objective="max-min")
    with pytest.raises(OptionError, match="the trajectory ran another plan"):
        verify(b, simulate(p, a))
    bare = plan(p, ground_truth=False)
    assert verify(with_ground_truth(bare), simulate(p, bare)).passed  # the same weights


# ------------------------------------------------------------ the weight-rule registry
def test_a_new_weight_rule_is_one_registry_entry(monkeypatch, write):
    """A toy rule registered once (and named in the model's tuple, which validates events)
    is the one plan() uses for an event naming it; its weights are certified as any."""
    import sys

    import edopt.design.events as events
    from edopt.design.events import Decision, RuleResult

    seen = []

    def toy(ctx):
        seen.append(ctx.segment.index)
        om = replace(ctx.omega, weights=2 * ctx.omega.weights)  # (sle) fails by a factor 2
        return RuleResult(om, ctx.R, (Decision("omega", "doubled", "toy rule"),
                                      Decision("R", "kept", "toy rule")), ("toy warning",))

    for mod in [m for n, m in sys.modules.items() if n.startswith("edopt.model")]:
        if "toy" not in getattr(mod, "WEIGHT_RULES", ("toy",)):
            monkeypatch.setattr(mod, "WEIGHT_RULES", mod.WEIGHT_RULES + ("toy",))
    monkeypatch.setitem(events.RULES, "toy", toy)
    text = (PAPER / "case2.toml").read_text()
    p = load_problem(write(text.replace('weights = "fixed"', 'weights = "toy"', 1)))
    pl = plan(p, ground_truth=False)
    assert seen == [1] and pl.segments[2].segment.weights == "fixed"
    s0, s1 = pl.segments[0], pl.segments[1]
    assert [(d.action, d.reason) for d in s1.decisions] == [("doubled", "toy rule"), ("kept", "toy rule")]
    np.testing.assert_allclose(s1.omega.weights.toarray(), 2 * s0.omega.weights.toarray(), rtol=0, atol=0)
    assert s1.R is s0.R and not s1.cert_omega.ok and "toy warning" in pl.warnings
    assert pl.segments[2].omega is s1.omega  # `fixed` keeps what the toy rule left


def test_weight_rule_names_have_one_source():
    """The model's WEIGHT_RULES are the names; the rule registry is checked against them
    when it is imported, so a name without a rule fails there, named."""
    import subprocess
    import sys

    from edopt.design.events import RULES
    from edopt.model.timeline import WEIGHT_RULES
    assert tuple(RULES) == WEIGHT_RULES
    code = ("import edopt.model.timeline as m; m.WEIGHT_RULES += ('toy',); "
            "import edopt.design.events")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode != 0
    assert "in edopt.model.timeline.WEIGHT_RULES but not registered: 'toy'" in r.stderr, r.stderr


def _rule(write, case, rule):
    """Paper case ``case`` with every event's weight rule set to ``rule``."""
    text = (PAPER / f"{case}.toml").read_text()
    return load_problem(write(text.replace('weights = "fixed"', f'weights = "{rule}"')))


def test_keep_omega_rule_keeps_omega_and_designs_R_for_the_new_targets(write):
    """Case 2's second reading: Ω is Case 1's (the same object), R solves (G∘R)v = ρ(G)v
    for this segment's v = Wᵀ P_M* (an independent product) and is the R `redesign` gives."""
    p = _rule(write, "case2", "keep-omega")
    pl, full = plan(p), plan(_rule(write, "case2", "redesign"))
    s0 = pl.segments[0]
    G = p.G.toarray()
    rho_G = max(abs(np.linalg.eigvals(G)))
    for s, r in zip(pl.segments[1:], full.segments[1:]):
        assert s.omega is s0.omega
        assert [(d.graph, d.action) for d in s.decisions] == [("omega", "kept"), ("R", "designed")]
        v = s.ug_target
        np.testing.assert_allclose((G * s.R.weights.toarray()) @ v, rho_G * v, rtol=0, atol=1e-9 * v.max())
        np.testing.assert_allclose(s.R.weights.toarray(), r.R.weights.toarray(), rtol=1e-12, atol=0)
        assert s.cert_R.ok and not s.cert_omega.ok
    # Case 3: the prices do not change, so the kept Ω is the redesigned one: the same plan
    k3, r3 = plan(_rule(write, "case3", "keep-omega")), plan(_rule(write, "case3", "redesign"))
    for s, r in zip(k3.segments, r3.segments):
        np.testing.assert_allclose(s.omega.weights.toarray(), r.omega.weights.toarray(), rtol=1e-12, atol=0)
        np.testing.assert_allclose(s.R.weights.toarray(), r.R.weights.toarray(), rtol=1e-12, atol=0)
        assert s.cert_omega.ok and s.cert_R.ok


def test_keep_omega_with_a_nonpositive_ug_target_keeps_R_and_says_so(write, case1_text):
    p = load_problem(write(case1_text + """
[[event]]
time = 600.0
prices = [1.5, 1.6, 1.7]
weights = "keep-omega"
"""))
    pl = plan(p, ground_truth=False)
    s0, s1 = pl.segments
    assert s1.omega is s0.omega and s1.R is s0.R
    (dR,) = [d for d in s1.decisions if d.graph == "R"]
    assert dR.action == "kept" and "UG 'UG1'" in dR.reason and "positive target" in dR.reason
    assert any("R is kept" in w for w in pl.warnings)
    (d,) = [d for d in p.diagnose() if "keep-omega" in d.where + d.message]
    assert d.severity == "warning" and "t = 600" in d.where + d.message


def test_a_certified_but_too_slow_design_is_warned_about():
    """The certificate says stable at any positive rate; the plan warns when the slowest
    mode's time constant exceeds the segment.  R's rate is 𝒦₂ times its abscissa, so
    𝒦₂ = 1e-8 scales it by 1e-8 of the paper's: warned in each of Case 1's three
    segments, with the rate the certificate carries; Ω (𝒦₁ as printed) is not."""
    p = load_problem(PAPER / "case1.toml")
    assert not [w for w in plan(p, ground_truth=False).warnings if "slowest mode" in w]
    slow = replace(p, K2=p.K2 * 1e-8)
    pl = plan(slow, ground_truth=False)
    ws = [w for w in pl.warnings if "slowest mode" in w]
    assert len(ws) == len(p.segments) and all(w.split(": ")[1].startswith("R's") for w in ws)
    rate = pl.segments[0].R.certificate.rate
    assert rate == pytest.approx(plan(p, ground_truth=False).segments[0].R.certificate.rate * 1e-8,
                                 rel=1e-9)
    assert f"{rate:.3g} 1/s" in ws[0] and f"time constant {1 / rate:.3g} s" in ws[0]
