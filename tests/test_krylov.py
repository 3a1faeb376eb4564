"""Issue 30: the Krylov–Schur Perron route against independent answers: LAPACK's
rightmost eigenvalue on small dense copies (uniform and skewed weights), and ρ known by
construction on the selftest's cliques with tails (Perron vectors spanning > 1e300)."""
import numpy as np
import pytest
import scipy.sparse as sp

from edopt.design.krylov import perron_krylov
from edopt.design import spectra
from edopt.design.spectra import perron_root
from edopt.model.synth import random_strong_digraph
from edopt.studies.perron_cases import SPAN_DECADES, perron_case


@pytest.mark.parametrize("seed", range(8))
def test_krylov_matches_lapack_on_small_digraphs(seed):
    rng = np.random.default_rng(seed)
    m = int(rng.integers(40, 160))
    e = random_strong_digraph(m, float(rng.uniform(2.0, 4.0)), seed=seed)
    # odd seeds: weights over 12 decades, so the Perron vector is skewed too
    w = rng.uniform(0.5, 1.5, len(e)) if seed % 2 == 0 else np.exp(rng.uniform(-28, 0, len(e)))
    N = sp.csr_array((w, (e[:, 0], e[:, 1])), shape=(m, m)) + sp.diags_array(rng.uniform(0, 1, m))
    want = float(np.max(np.linalg.eigvals(N.toarray()).real))
    r = perron_krylov(N, tol=1e-13)
    assert r.converged and r.route == "krylov" and r.matvecs > 0
    np.testing.assert_allclose(r.rho, want, rtol=1e-11, atol=0)
    assert r.lower <= want * (1 + 1e-13) and r.upper >= want * (1 - 1e-13)
    # the bracket is certified by the returned vector: recompute it here
    ratio = (N @ r.x) / r.x
    assert ratio.min() >= r.lower * (1 - 1e-14) and ratio.max() <= r.upper * (1 + 1e-14)
    # a warm start from a nearby vector converges to the same root
    x0 = r.x * np.exp(0.05 * rng.standard_normal(m))
    r2 = perron_krylov(N, tol=1e-13, x0=x0)
    assert r2.converged
    np.testing.assert_allclose(r2.rho, want, rtol=1e-11, atol=0)


@pytest.mark.parametrize("seed", range(4))
def test_krylov_on_vectors_spanning_1e300_in_the_warm_basis(seed):
    """Warm-started in the basis of a rough vector (logs off by up to ~0.1), the route
    runs where that vector is 1 and returns ρ exact by construction."""
    case = perron_case(np.random.default_rng(seed))
    ref = perron_root(case.N)
    lx = ref.log_x + 0.1 * np.random.default_rng(seed).uniform(-1, 1, len(ref.log_x))
    assert np.ptp(lx) / np.log(10) > SPAN_DECADES
    x0 = np.exp(lx)
    assert x0.min() > 0  # down to ~1e-306: representable, so the route balances by it
    r = perron_krylov(case.N, tol=1e-13, x0=x0)
    assert r.converged and r.route == "krylov"
    np.testing.assert_allclose(r.rho, case.rho, rtol=1e-12, atol=0)


@pytest.mark.parametrize("seed", range(6))
def test_warm_started_power_route_matches_lapack(seed, monkeypatch):
    """fastest's inexact vectors: perron_root's in-place power route from a warm start,
    against LAPACK's rightmost eigenvalue on small primitive digraphs (odd seeds: weights
    over six decades, a vector over up to seven); the bracket is the returned vector's."""
    rng = np.random.default_rng(100 + seed)
    m = int(rng.integers(40, 160))
    e = random_strong_digraph(m, float(rng.uniform(2.0, 4.0)), seed=seed)
    w = rng.uniform(0.5, 1.5, len(e)) if seed % 2 == 0 else np.exp(rng.uniform(-6, 0, len(e)))
    N = sp.csr_array(sp.csr_array((w, (e[:, 0], e[:, 1])), shape=(m, m)) + sp.diags_array(rng.uniform(0.5, 1, m)))
    want = float(np.max(np.linalg.eigvals(N.toarray()).real))
    x0 = perron_root(N, tol=1e-13).x * np.exp(0.1 * rng.standard_normal(m))
    monkeypatch.setattr(spectra, "DENSE_RHO_MAX", 0)  # perron_root's power route at this m
    for tol in (1e-2, 1e-6, 1e-13):
        r = perron_root(N, tol=tol, x0=x0, shift=0.0)
        assert r.converged and r.route == "power" and r.matvecs > 0
        assert r.lower <= want * (1 + 1e-13) and r.upper >= want * (1 - 1e-13)
        assert r.upper - r.lower <= tol * r.upper
        ratio = (N @ r.x) / r.x  # the bracket is certified by the returned vector
        assert ratio.min() >= r.lower * (1 - 1e-14) and ratio.max() <= r.upper * (1 + 1e-14)
    np.testing.assert_allclose(r.rho, want, rtol=1e-12, atol=0)
