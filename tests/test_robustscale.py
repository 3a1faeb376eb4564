"""The scalable route of robust-step / fastest-sampled (edopt.design.robustscale) against
dense eigenvalues of the same design, brute force on 3-node graphs, and its bounds."""
import numpy as np
import pytest
import scipy.sparse as sp

from edopt import OptionError
from edopt.design import robustscale as rs
from edopt.design.fastest import default_lo
from edopt.design.rows import RowProblem, edges_of
from edopt.design.spectra import perron_root
from edopt.design.weights import design_graph
from edopt.model.synth import random_strong_digraph

from test_robust import CASES, _grid_points


def _graph(m, seed=1):
    e = random_strong_digraph(m, 3.0, seed=seed)
    return sp.csr_array((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m, m))


def _rp(A, v, pinned, K=1.0):
    rows, cols = edges_of(A)
    rho = perron_root(A).rho
    rp0 = RowProblem(rows, cols, A.shape[0], v, rho, 0.0, np.inf, pinned=pinned, K=K)
    return RowProblem(rows, cols, A.shape[0], v, rho, default_lo(rp0), np.inf, pinned=pinned,
                      K=K)


def _dense_h(rp, w):
    N = sp.csr_array((w / rp.rho, (rp.rows, rp.cols)), shape=(rp.m, rp.m)).toarray()
    mu = np.linalg.eigvals(rp.K * (N - np.diag(1.0 + rp.pinned)))
    return float(np.min(2 * np.abs(mu.real) / np.abs(mu) ** 2))


@pytest.mark.parametrize("m, K", [(40, 1.0), (70, 2.5)])
def test_scaled_step_between_its_bounds_and_equal_to_the_dense_margin(m, K):
    v = np.random.default_rng(m).uniform(0.1, 1.0, m)
    pinned = np.zeros(m)
    pinned[[0, 7]] = 1.0
    rp = _rp(_graph(m), v, pinned, K)
    from edopt.design.robust import RobustResult
    r = RobustResult(**rs.scaled_step(rp))
    assert r.value == pytest.approx(_dense_h(rp, r.weights), rel=1e-10)
    assert r.lower == pytest.approx((1 - 1e-12) * 2 / (K * 3.0))
    assert r.lower <= r.value <= r.bound == pytest.approx(2 * m / (K * (m + 2)))
    assert r.gap == pytest.approx(r.bound - r.value)
    # the design satisfies the Lemma's rows: N v = v, ω >= lo
    N = sp.csr_array((r.weights / rp.rho, (rp.rows, rp.cols)), shape=(m, m))
    assert np.allclose(N @ v, v, rtol=1e-12) and r.weights.min() >= rp.lo * (1 - 1e-12)


def test_sparse_modes_equal_the_dense_margin_above_the_dense_size(monkeypatch):
    monkeypatch.setattr(rs, "DENSE_CHECK_MAX", 60)  # the sparse route on a graph dense can check
    m = 150
    v = np.random.default_rng(3).uniform(0.1, 1.0, m)
    pinned = np.zeros(m)
    pinned[0] = 1.0
    rp = _rp(_graph(m, seed=3), v, pinned)
    for w in [c[1] for c in rs._candidates(rp)]:
        h, tail, route = rs.step_modes(rp, w)
        assert h == pytest.approx(_dense_h(rp, w), rel=1e-9)
        assert route == ("sparse" if h <= tail else "estimate")
        assert tail <= 1.0 + 1e-12  # an unpinned disc passes through 0: tail <= 1/K


@pytest.mark.parametrize("v, pinned, K", CASES)
def test_disc_lower_bound_holds_for_every_grid_design_and_no_scaling_beats_it(v, pinned, K):
    A = np.ones((3, 3)) - np.eye(3)
    rp = _rp(sp.csr_array(A), v, pinned, K)
    W = _grid_points(A, v, rp.rho, rp.lo, 21)
    mu = np.linalg.eigvals(K * (W / rp.rho - np.diag(1.0 + pinned)))
    h = (2 * np.abs(mu.real) / np.abs(mu) ** 2).min(axis=-1)
    low = rs.step_lower(rp, W[0][rp.rows, rp.cols])[0]
    assert low == pytest.approx(2 / (K * 3.0))
    assert np.all(h >= low)
    # the claim that no diagonal scaling certifies more: just above h0, rho(E^-1 N) > 1
    h1 = low * 1.01
    E = np.minimum(1 + pinned, 2 / (h1 * K) - (1 + pinned))
    rad = np.abs(np.linalg.eigvals(W / rp.rho / E[None, :, None])).max(axis=-1)
    assert np.all(rad > 1)


def test_tail_step_closed_form_against_sampled_points():
    rng = np.random.default_rng(0)
    K, D, r = 1.3, np.array([1.0, 2.0, 1.5]), np.array([1.0, 0.8, 1.2])
    for R in (0.5, 1.7, 2.9, 10.0):
        z = []
        for a, rr in zip(K * D, K * r):
            p = -a + rr * np.sqrt(rng.uniform(0, 1, 20000)) * np.exp(
                1j * rng.uniform(0, 2 * np.pi, 20000))
            z.append(p[np.abs(p) <= R])
        z = np.concatenate(z)
        f = 2 * np.abs(z.real) / np.abs(z) ** 2
        t = rs.tail_step(K, D, r, R)
        assert np.all(f >= t * (1 - 1e-12))
        assert f.min() == pytest.approx(t, rel=2e-2)


def test_design_graph_dispatches_above_robust_max_with_a_certificate(monkeypatch):
    import edopt.design.robust as robust
    monkeypatch.setattr(robust, "ROBUST_MAX", 30)  # the dispatch, on a graph that is quick
    m = 60
    A = _graph(m, seed=5)
    v = np.random.default_rng(5).uniform(0.1, 1.0, m)
    g = design_graph(A, v, objective="robust-step", eig_check=False)
    c = g.certificate
    assert c.design_lower <= c.design_value <= c.design_bound
    assert "dense: exact" in c.design_note
    h, d = 0.2, 0
    g = design_graph(A, v, objective="fastest-sampled", sample=h, delay=d, eig_check=False)
    c = g.certificate
    W = g.weights.toarray()
    N = W / g.rho
    b = np.zeros(m)
    b[0] = 1.0
    rho_it = np.abs(np.linalg.eigvals(np.eye(m) + h * (N - np.diag(1 + b)))).max()
    assert c.design_radius == pytest.approx(rho_it, rel=1e-10)
    assert c.design_lower <= c.design_value + 1e-15 and c.design_value <= c.design_bound + 1e-15
    with pytest.raises(OptionError, match="certified for d = 0 and"):
        design_graph(A, v, objective="fastest-sampled", sample=h, delay=1, eig_check=False)
    with pytest.raises(OptionError, match="certified for d = 0 and"):
        design_graph(A, v, objective="fastest-sampled", sample=0.6, eig_check=False)


def test_ascent_stays_feasible_never_lowers_the_margin_and_reports_it_exactly(monkeypatch):
    monkeypatch.setattr(rs, "ASCENT_STEPS", 3)
    m = 120
    v = np.random.default_rng(4).uniform(0.1, 1.0, m)
    pinned = np.zeros(m)
    pinned[0] = 1.0
    rp = _rp(_graph(m, seed=4), v, pinned)
    w0 = rs._candidates(rp)[0][1]
    w, h, evals = rs.ascend(rp, w0)
    assert h == pytest.approx(_dense_h(rp, w), rel=1e-9)  # the modes found set the margin
    assert h >= _dense_h(rp, w0) * (1 - 1e-9) and evals >= 1
    N = sp.csr_array((w / rp.rho, (rp.rows, rp.cols)), shape=(m, m))
    assert np.allclose(N @ v, v, rtol=1e-10) and w.min() >= rp.lo * (1 - 1e-12)
