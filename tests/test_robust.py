"""The network-aware objectives (edopt.design.robust) against brute force, their bounds,
and the sampled model one step inside and outside the margin they certify."""
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from edopt import OptionError, load_problem
from edopt.design.plan import plan
from edopt.design.robust import ROBUST_MAX
from edopt.design.weights import design_graph
from edopt.run.sampled import simulate_sampled
from edopt.verify.margins import margins
from edopt.verify.verification import verify

from conftest import PAPER, ROOT

IEEE = ROOT / "problems" / "ieee"


def _grid_points(A, v, rho, lo, n):
    """Each row of the complete digraph on 3 nodes has two in-edges: its polytope is the
    segment ω = (lo + t·s, rest) — parametrised by t ∈ [0, 1]; every grid combination."""
    m = 3
    segs = []
    for i in range(m):
        j, k = [x for x in range(m) if x != i]
        c = rho * v[i]
        # ω_j v_j + ω_k v_k = c, ω >= lo: ω_j from lo to (c − lo v_k)/v_j
        wj = np.linspace(lo, (c - lo * v[k]) / v[j], n)
        wk = (c - wj * v[j]) / v[k]
        segs.append((j, k, wj, wk))
    ts = np.array(np.meshgrid(*[np.arange(n)] * m, indexing="ij")).reshape(m, -1).T
    W = np.zeros((len(ts), m, m))
    for i, (j, k, wj, wk) in enumerate(segs):
        W[:, i, j] = wj[ts[:, i]]
        W[:, i, k] = wk[ts[:, i]]
    return W


def _block_modes(W, rho, pinned, K):
    W.shape[-1]
    return np.linalg.eigvals(K * (W / rho - np.diag(1.0 + pinned)))


CASES = [(np.array([1.0, 2.0, 3.0]), np.array([1.0, 0, 0]), 1.0),
         (np.array([3.0, 1.0, 0.4]), np.array([0, 1.0, 0]), 2.0),
         (np.array([1.0, 1.1, 5.0]), np.array([0, 0, 1.0]), 0.7)]


@pytest.mark.parametrize("v, pinned, K", CASES)
def test_robust_step_against_a_brute_force_grid_and_its_trace_bound(v, pinned, K):
    A = np.ones((3, 3)) - np.eye(3)
    g = design_graph(A, v, objective="robust-step", pinned=pinned.astype(bool), K=K)
    c = g.certificate
    assert c.ok
    mu = _block_modes(_grid_points(A, v, g.rho, g.lo, 41), g.rho, pinned, K)
    h = np.where(mu.real < 0, 2 * np.abs(mu.real) / np.abs(mu) ** 2, 0.0).min(axis=-1)
    best = float(h.max())
    # the search is not worse than the grid (it may be better: the grid is finite) and the
    # achieved value is the design's own exact step margin
    assert c.design_value >= best * (1 - 1e-3)
    own = _block_modes(g.weights.toarray()[None], g.rho, pinned, K)[0]
    assert c.design_value == pytest.approx(np.min(2 * np.abs(own.real) / np.abs(own) ** 2),
                                           rel=1e-12)
    assert c.design_value <= c.design_bound == pytest.approx(2 * 3 / (K * np.sum(1 + pinned)))
    assert c.design_gap == pytest.approx(c.design_bound - c.design_value)


@pytest.mark.parametrize("v, pinned, K", CASES)
@pytest.mark.parametrize("h", [0.3, 0.6])
def test_fastest_sampled_against_a_brute_force_grid_and_its_bounds(v, pinned, K, h):
    A = np.ones((3, 3)) - np.eye(3)
    g = design_graph(A, v, objective="fastest-sampled", pinned=pinned.astype(bool), K=K,
                     sample=h)
    c = g.certificate
    W = _grid_points(A, v, g.rho, g.lo, 41)
    nu = 1 + h * _block_modes(W, g.rho, pinned, K)
    best = float(np.abs(nu).max(axis=-1).min())
    assert c.design_radius <= best + 1e-9
    assert c.design_value == pytest.approx(1 - c.design_radius)
    assert c.design_value <= c.design_bound + 1e-12  # 1 − ρ <= 1 − (lower bound on ρ)
    assert best >= 1 - c.design_bound - 1e-12  # the bound holds for every grid design too


def test_fastest_sampled_with_delay_against_a_brute_force_grid():
    from edopt.design.sampling import Block, spectral_radius_delayed
    import scipy.sparse as sp
    v, pinned, K, h, d = np.array([1.0, 2.0, 3.0]), np.array([1.0, 0, 0]), 1.0, 0.5, 2
    A = np.ones((3, 3)) - np.eye(3)
    g = design_graph(A, v, objective="fastest-sampled", pinned=pinned.astype(bool), K=K,
                     sample=h, delay=d)
    W = _grid_points(A, v, g.rho, g.lo, 9)  # 729 designs (17 per row, 4913, took 10-25 s)
    rads = [spectral_radius_delayed(Block("b", K, 1 + pinned, sp.csr_array(Wk / g.rho)), h, d)
            for Wk in W]
    assert g.certificate.design_radius <= min(rads) + 1e-9
    assert g.certificate.design_delay == d


def test_case30_robust_step_beats_min_norm_and_fastest_inside_and_outside_its_margin():
    """The whole loop's margin (every block) grows from min-norm's and fastest's to
    robust-step's; the sampled model converges just inside it and diverges just outside."""
    p0 = load_problem(IEEE / "case30.toml")
    steps = {}
    for obj in ("min-norm", "fastest", "robust-step"):
        q = replace(p0, weights=replace(p0.weights, objective=obj))
        pl = plan(q, ground_truth=True)
        steps[obj] = (q, pl, margins(q, pl).segments[0])
    h_rs = steps["robust-step"][2].max_step
    assert h_rs > 1.1 * steps["min-norm"][2].max_step
    assert h_rs > 1.1 * steps["fastest"][2].max_step
    q, pl, _ = steps["robust-step"]
    inside = simulate_sampled(q, pl, sample=0.98 * h_rs)
    assert inside.diverged_at is None and verify(pl, inside).passed
    outside = simulate_sampled(q, pl, sample=1.02 * h_rs)
    assert outside.diverged_at is not None
    # min-norm at robust-step's inside step: beyond its own margin, it diverges
    qm, plm, mm = steps["min-norm"]
    assert 0.98 * h_rs > mm.max_step
    assert simulate_sampled(qm, plm, sample=0.98 * h_rs).diverged_at is not None


def test_case1_no_omega_or_r_raises_the_margin_the_follower_block_sets():
    """Case 1's margin is set inside SG1 (the follower block, which neither Ω nor R
    enters): every objective has max_step 0.5 s there, robust-step included, though its
    Ω block alone is the most robust."""
    p0 = load_problem(PAPER / "case1.toml")
    blocks = {}
    for obj in ("min-norm", "fastest", "robust-step"):
        q = replace(p0, weights=replace(p0.weights, objective=obj))
        pl = plan(q, ground_truth=False)
        mg = margins(q, pl).segments[0]
        assert mg.max_step == pytest.approx(0.5, rel=1e-12)
        assert mg.limiting_block == "mc-followers:SG1"
        blocks[obj] = pl.segments[0].omega.certificate
    assert blocks["robust-step"].design_value > 0.9  # its own block: 0.955 s vs 0.868/0.842


def _with_weights(extra: str):
    import tomllib

    from edopt.model.io import parse_problem
    raw = tomllib.loads((PAPER / "case1.toml").read_text())
    raw["weights"] = {**raw.get("weights", {}), **tomllib.loads(extra)}
    return parse_problem(raw, "case1.toml")


def test_sample_is_required_and_checked_in_the_file_and_the_size_is_capped():
    from edopt.errors import ProblemError
    with pytest.raises(ProblemError, match="weights.sample: objective 'fastest-sampled' designs"):
        _with_weights('objective = "fastest-sampled"')
    with pytest.raises(ProblemError, match="weights.delay: must be a whole number"):
        _with_weights("sample = 0.4\ndelay = 1.5")
    with pytest.raises(ProblemError, match="weights.sample: must be a sampling step > 0"):
        _with_weights("sample = -1.0")
    p = _with_weights('objective = "fastest-sampled"\nsample = 0.4\ndelay = 1')
    assert (p.weights.sample, p.weights.delay) == (0.4, 1)
    m = ROBUST_MAX + 1
    A = np.roll(np.eye(m), 1, axis=1)
    with pytest.raises(OptionError, match=f"at most {ROBUST_MAX} agents"):
        design_graph(A, np.ones(m), objective="robust-delay", sample=0.4)


def test_weights_compare_lists_the_new_objectives_with_their_margins():
    r = subprocess.run([sys.executable, "-m", "edopt", "weights", str(IEEE / "case14.toml"),
                        "--compare", "--sample", "0.4", "--delay", "1"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    for name in ("robust-step", "robust-delay", "fastest-sampled"):
        assert name in r.stdout
    assert "max step [s]" in r.stdout and "ρ @ (h, d = 1)" in r.stdout


def test_codesign_report_on_case14(tmp_path):
    """`edopt codesign`: every objective's row, the network-aware ones per (h, d), whole-loop
    numbers that equal edopt margins on the same design."""
    import json

    from edopt.cli import main
    f = IEEE / "case14.toml"
    assert main(["codesign", str(f), "--steps", "0.4", "--delays", "0,1", "--out",
                 str(tmp_path), "-q"]) == 0
    data = json.loads((tmp_path / "codesign.json").read_text())[0]
    rows = {(r["objective"], r["designed_for"]): r for r in data["rows"]}
    assert ("fastest-sampled", "h = 0.4 s, d = 1") in rows and ("robust-delay", "h = 0.4 s") in rows
    p = load_problem(f)
    q = replace(p, weights=replace(p.weights, objective="robust-step"))
    mg = margins(q, plan(q, ground_truth=False), sample=0.4).segments[0]
    r = rows[("robust-step", "")]
    assert r["max_step"] == pytest.approx(mg.max_step, rel=1e-5)
    assert r["radius"]["0.4,0"] == pytest.approx(mg.rate, rel=1e-5)
    assert "ρ @ h = 0.4, d = 1" in (tmp_path / "codesign.md").read_text()
    assert main(["codesign", str(f), "--steps", "0,1"]) == 2
