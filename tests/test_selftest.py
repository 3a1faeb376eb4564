"""The random-problem campaign (issue 11): it passes at a fixed seed, and it can fail."""
import numpy as np

from edopt.cli import main
from edopt.studies.selftest import campaign, generate


def test_campaign_passes_at_the_ci_seed(capsys):
    assert main(["selftest", "--count", "6", "--seed", "3"]) == 0
    out = capsys.readouterr().out
    assert "0 failure(s)" in out and "ground-truth" in out and "objective:min-norm" in out


def test_campaign_is_reproducible():
    a = [generate(np.random.default_rng(s), i) for i, s in enumerate(np.random.SeedSequence(5).spawn(4))]
    b = [generate(np.random.default_rng(s), i) for i, s in enumerate(np.random.SeedSequence(5).spawn(4))]
    for p, q in zip(a, b):
        assert p.description == q.description
        np.testing.assert_array_equal(p.alpha, q.alpha)
        np.testing.assert_array_equal(p.flex_edges, q.flex_edges)


def test_campaign_catches_a_wrong_ground_truth(monkeypatch):
    """With the analytic optimum shifted by 1 kW on one DG the ground-truth class fails."""
    import edopt.optimum.analytic as c
    real = c.analytic_optimum

    def shifted(p, **kw):
        r = real(p, **kw)
        P = r.P.copy()
        P[0] += 1.0
        object.__setattr__(r, "P", P)
        return r
    monkeypatch.setattr(c, "analytic_optimum", shifted)
    res = campaign(2, seed=3)
    assert any(f.kind == "ground-truth" and "differs from the analytic optimum" in f.message
               for f in res.failures)


def test_campaign_catches_a_wrong_certificate(monkeypatch):
    from dataclasses import replace

    import edopt.design.events as events_mod
    real = events_mod.design_weights

    def lying(*a, **k):
        d = real(*a, **k)
        bad = replace(d.omega.certificate, reachable=not d.omega.certificate.reachable)
        return replace(d, omega=replace(d.omega, certificate=bad))
    monkeypatch.setattr(events_mod, "design_weights", lying)
    res = campaign(3, seed=3)
    assert any(f.kind == "certificate" and "networkx says" in f.message for f in res.failures)
