"""Stability margins against independent answers: dense eigenvalues of the whole loop and
of its whole delayed companion matrix, closed forms on Case 1's follower block and on
scalar delayed iterations."""
import json
import math
from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp

from edopt import OptionError, load_problem
from edopt.cli import main
from edopt.run.loop import closed_loop
from edopt.verify.margins import (Block, companion, frequency_sweep, full_companion, loop_blocks,
                           margins, spectral_radius_delayed)
from edopt.design.plan import plan
from edopt.run.sampled import split_loop
from edopt.model.synth import random_problem

from conftest import PAPER


def _small(seed=4, K2=0.6):
    """A random problem with K1 != K2 (no repeated modes across the cascade)."""
    p = random_problem(4, dgs=3, mu=3, seed=seed)
    return replace(p, K2=K2, initial=None)


@pytest.mark.parametrize("seed", [4, 9])
def test_max_step_and_rate_against_dense_eigenvalues_of_the_whole_loop(seed):
    p = _small(seed)
    pl = plan(p, ground_truth=False)
    s = pl.segments[0]
    M, _ = closed_loop(p, s.segment, s.omega, s.R)
    ev = np.linalg.eigvals(M.toarray())
    zero = np.abs(ev) < 1e-9
    assert zero.sum() == 2 * p.m  # the marginal modes: χ_f and P_M per subgrid
    assert np.linalg.matrix_rank(M.toarray(), tol=1e-9) == M.shape[0] - 2 * p.m  # semisimple
    mu = ev[~zero]
    expect = float(np.min(2 * np.abs(mu.real) / np.abs(mu) ** 2))
    mg = margins(p, pl, sample=0.3).segments[0]
    assert mg.marginal == 2 * p.m and mg.n_modes == M.shape[0]
    np.testing.assert_allclose(mg.max_step, expect, rtol=1e-9)
    # ρ(I + hM) is 1 (the marginal modes); the rate is the rest's spectral radius
    z = np.linalg.eigvals(np.eye(M.shape[0]) + 0.3 * M.toarray())
    assert np.max(np.abs(z)) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(mg.rate, np.max(np.abs(z[np.abs(z - 1) > 1e-9])), rtol=1e-10)
    # at the boundary the limiting mode sits on the unit circle
    np.testing.assert_allclose(abs(1 + mg.max_step * mg.limiting_mode), 1.0, atol=1e-12)


def test_case1_closed_forms():
    """Case 1 (K1 = K2 = 1, complete 4-agent clusters): the followers' block is
    −3I + (J − I) with modes −1, −4, −4, so max_step = 2/4 = 0.5 s; with one step of delay
    the Perron direction obeys z² − (1 − 3h)z − 2h = 0, whose root z = −1 appears at
    h = 0.4 s exactly, and the certificate γ = 2h/(1 − |1 − 3h|) < 1 holds below it."""
    p = load_problem(PAPER / "case1.toml")
    pl = plan(p, ground_truth=False)
    mg = margins(p, pl).segments[0]
    assert mg.max_step == pytest.approx(0.5, rel=1e-14)
    assert mg.positive_step == pytest.approx(1 / 3, rel=1e-14)
    assert mg.continuous_delay_margin == math.inf
    below = margins(p, pl, sample=0.39).segments[0]
    assert below.delay_margin_steps == math.inf and below.delay_method == "certificate"
    h = 0.41
    above = margins(p, pl, sample=h).segments[0]
    assert above.delay_margin_steps == 0 and above.delay_margin_s == 0.0
    root = max(abs(np.roots([1, -(1 - 3 * h), -2 * h])))
    np.testing.assert_allclose(above.rho_past_margin, root, rtol=1e-12)
    fol = next(b for b in loop_blocks(p, pl.segments[0].omega, pl.segments[0].R)
               if b.name.startswith("mc-followers"))
    assert fol.count == 8
    np.testing.assert_allclose(fol.certificate(0.39), 0.78 / (1 - abs(1 - 1.17)), rtol=1e-12)
    assert margins(p, pl, sample=0.6).segments[0].delay_margin_steps == -1  # h > max_step


def test_block_delay_margins_equal_the_whole_delayed_companion():
    """ρ of the whole loop's companion (dense, N(d+1)) minus its marginal eigenvalue 1
    equals the largest block ρ, for several h and d (the block factorisation)."""
    p = _small(4)
    pl = plan(p, ground_truth=False)
    s = pl.segments[0]
    Ml, Mn, _ = split_loop(p, s.segment, s.omega, s.R)
    blocks = loop_blocks(p, s.omega, s.R)
    for h, d in ((0.2, 0), (0.2, 3), (0.55, 1), (0.7, 2)):
        z = np.linalg.eigvals(full_companion(Ml, Mn, h, d))
        ones = np.abs(z - 1) < 1e-7
        assert ones.sum() == 2 * p.m
        whole = float(np.max(np.abs(z[~ones])))
        np.testing.assert_allclose(max(spectral_radius_delayed(b, h, d) for b in blocks), whole,
                                   rtol=1e-8)


def test_scalar_delayed_iteration_against_polynomial_roots():
    """A scalar block x[k+1] = a x[k] + b x[k−d]: the companion's ρ is the largest root of
    z^{d+1} − a z^d − b (np.roots), stable for every d iff |a| + |b| < 1."""
    for D, A, h in ((1.0, 0.8, 1.5), (2.0, 1.5, 0.45), (1.0, 0.5, 0.3)):
        b = Block("s", 1.0, np.array([D]), sp.csr_array(np.array([[A]])))
        a, c = 1 - h * D, h * A
        for d in range(0, 6):
            poly = np.zeros(d + 2)
            poly[0], poly[1], poly[-1] = 1.0, -a, -c
            if d == 0:
                poly = np.array([1.0, -(a + c)])
            np.testing.assert_allclose(spectral_radius_delayed(b, h, d),
                                       max(abs(np.roots(poly))), rtol=1e-10)
        assert (b.certificate(h) < 1) == (abs(a) + abs(c) < 1)


def test_frequency_sweep_decides_what_the_scan_cannot():
    """A directed ring whose certificate fails but whose unit-circle sweep stays below 1 is
    stable for every delay (checked at d = 60 by the companion); past the sweep's
    boundary a long delay is unstable."""
    m = 3
    A = np.zeros((m, m))
    A[np.arange(m), (np.arange(m) - 1) % m] = 1.0
    D = np.array([2.0, 1.0, 1.0])
    ring = Block("ring", 1.0, D, sp.csr_array(A))
    h = 0.75
    assert ring.certificate(h) > 1 and frequency_sweep(ring, h) < 1
    assert spectral_radius_delayed(ring, h, 60) < 1
    from edopt.design.sampling import delay_margin as _delay_margin
    assert _delay_margin(ring, h, 10)[0] == math.inf
    h = 0.84
    assert frequency_sweep(ring, h) > 1
    assert max(spectral_radius_delayed(ring, h, d) for d in range(1, 40)) > 1


def test_continuous_margin_is_infinite_and_small_steps_agree():
    """h → 0: below positive_step every delay is stable (the discrete cross-check of the
    continuous result), verified on the whole loop's companion at τ = 1.5 s."""
    p = replace(random_problem(3, dgs=2, mu=2, seed=9), K2=0.6, initial=None)
    pl = plan(p, ground_truth=False)
    s = pl.segments[0]
    mg = margins(p, pl, sample=0.01).segments[0]
    assert mg.continuous_delay_margin == math.inf and mg.continuous_gain < 1
    assert mg.delay_margin_steps == math.inf
    Ml, Mn, _ = split_loop(p, s.segment, s.omega, s.R)
    z = np.linalg.eigvals(full_companion(Ml, Mn, 0.05, 30))  # τ = 1.5 s, size 16·31
    assert np.max(np.abs(z[np.abs(z - 1) > 1e-7])) < 1


def test_companion_shape_and_bad_options():
    b = Block("s", 1.0, np.array([1.0, 2.0]), sp.csr_array(np.array([[0, 1.0], [1.0, 0]])))
    assert companion(b, 0.1, 3).shape == (8, 8)
    p = load_problem(PAPER / "case1.toml")
    with pytest.raises(OptionError, match="sample: must be a finite number > 0"):
        margins(p, plan(p, ground_truth=False), sample=-1.0)
    with pytest.raises(OptionError, match="max_delay: must be a whole number >= 0"):
        margins(p, plan(p, ground_truth=False), sample=0.1, max_delay=-3)


def test_cli_margins_json_and_text(capsys):
    assert main(["margins", str(PAPER / "case4.toml"), "--sample", "0.45", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["segments"]) == 3
    s = out["segments"][0]
    assert s["max_step"] == pytest.approx(0.5) and s["delay_margin_steps"] == 0
    assert main(["margins", str(PAPER / "case1.toml"), "--at", "10"]) == 0
    txt = capsys.readouterr().out
    assert "max_step 0.5 s" in txt and "continuous-time delay margin inf" in txt


def test_cli_sampled_simulate_and_verify(capsys):
    f = str(PAPER / "case1.toml")
    assert main(["simulate", f, "--sample", "0.2", "--delay", "2", "--loss", "0.1",
                 "--seed", "7", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["execution"] == {"model": "sampled", "sample": 0.2, "delay": 2, "loss": 0.1,
                                "seed": 7}
    assert main(["verify", f, "--sample", "0.6", "--json"]) == 1  # h > max_step: diverges
    ver = json.loads(capsys.readouterr().out)
    vf15 = next(c for c in ver["segments"][0]["checks"] if c["code"] == "VF15")
    # |1 − 0.6·4| = 1.4 per step; K1 = K2 makes that mode defective (λ drives χ at the same
    # rate), so the short run measures 1.4 times a polynomial factor (k/(k − K))^{1/K} > 1
    assert not vf15["passed"] and 1.4 <= vf15["value"] <= 1.5
    assert ver["execution"]["sample"] == 0.6
    assert main(["simulate", f, "--delay", "2"]) == 2
    assert "--delay, --loss, --seed and --loss-compensation need --sample" in capsys.readouterr().err


def test_communication_report_renders_the_computed_study(tmp_path):
    """The report's numbers are the margins' and the verification's (rendering only)."""
    from edopt.report.comm import render_comm_report
    from edopt.studies.comm import comm_study

    p = load_problem(PAPER / "case1.toml")
    pl = plan(p)
    st = comm_study(p, pl, steps=[0.1, 0.41, 0.55], delays=[0, 1, 2], losses=[0.0, 0.3])
    assert st.margin_by_step == [math.inf, 0, -1]
    assert (st.rho[1] < 1).tolist() == [True, False, True]  # d = 2 stable, d = 1 not
    assert st.loss_runs[0]["passed"] and not st.loss_runs[1]["passed"]
    render_comm_report(st, tmp_path)
    md = (tmp_path / "communication.md").read_text()
    assert "| 0.41 | 0 |" in md and (tmp_path / "stability_map.png").stat().st_size > 1000


def test_dense_companion_is_the_sparse_one_entry_for_entry():
    """companion_dense (the small-block route of spectral_radius_delayed) has the sparse
    companion's entries bit for bit, self-loops included; and a hand case: b = 1, d = 1,
    x⁺ = (1 − hKD)x[k] + hKa·x[k−1] is [[1 − hKD, hKa], [1, 0]]."""
    from edopt.design.sampling import companion_dense
    rng = np.random.default_rng(3)
    for t in range(30):
        b = int(rng.integers(1, 10))
        A = sp.random_array((b, b), density=0.5, rng=t).tocsr()
        if t % 2:
            A = (A + sp.diags_array(rng.random(b))).tocsr()
        blk = Block("x", float(rng.uniform(0.1, 3)), 1 + rng.random(b), A)
        for d in range(4):
            h = float(rng.uniform(0.01, 1))
            assert np.array_equal(companion(blk, h, d).toarray(), companion_dense(blk, h, d))
            dense = Block("x", blk.K, blk.D, A.toarray())
            assert np.array_equal(companion_dense(dense, h, d), companion_dense(blk, h, d))
            assert dense.certificate(h) == blk.certificate(h)
            assert dense.gain() == blk.gain()
    one = Block("x", 2.0, np.array([1.5]), sp.csr_array(np.array([[0.25]])))
    assert np.array_equal(companion_dense(one, 0.1, 1), [[1 - 0.1 * 2 * 1.5, 0.1 * 2 * 0.25], [1, 0]])


def test_large_nonnegative_companion_radius_is_the_certified_perron_root():
    """Above DENSE_MAX states a nonnegative companion (h K D <= 1, A >= 0) takes the
    certified Perron root, not ARPACK, whose answer near ρ = 1 varied from call to call
    (b = 30, d = 51: 1.01373, 1.00097, 0.98561 against the dense 1.01373; found by review)."""
    from edopt.design.sampling import DENSE_MAX, rho_dense, spectral_radius_delayed
    rng = np.random.default_rng(0)
    A = sp.csr_array(sp.random(30, 30, density=0.2, random_state=2, format="csr"))
    A.setdiag(rng.random(30) * 0.1)
    blk = Block("s", 0.7, 1.0 + rng.random(30), sp.csr_array(A))
    assert 30 * 52 > DENSE_MAX
    r = [spectral_radius_delayed(blk, 0.3, 51) for _ in range(3)]
    assert r[0] == r[1] == r[2]
    assert abs(r[0] - rho_dense(companion(blk, 0.3, 51).toarray())) < 1e-10
    assert r[0] > 1.0  # unstable at d = 51: the answer ARPACK sometimes got wrong
