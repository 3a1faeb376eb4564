"""Issue 26 item 2 and issue 30: ρ(𝒜) when the Perron vector under- or overflows, the
bracket and ``converged`` flag carried to every consumer, and the certificate's costs.

Independent answers: ρ known by construction (a clique K_k has ρ = k − 1, and tails whose
vector product is below 1e-300 cannot move it in floating point, see
:mod:`edopt.studies.perron_cases`), and LAPACK on a matrix balanced by the distances from
the clique (computed here, not by edopt).
"""
import dataclasses
import json

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.sparse.csgraph import shortest_path

from edopt.cli import main
from edopt.design.certificate import EIG_AUTO_MAX, certify
from edopt.design.spectra import perron_root, spectral_radius
from edopt.design.weights import design_graph
from edopt.model.synth import random_problem, random_strong_digraph
from edopt.model.write import write_problem
from edopt.studies.perron_cases import SPAN_DECADES, perron_case


def clique_tail(k: int, m: int, shuffle_seed=None) -> np.ndarray:
    """Edges (receiver, sender): K_k plus a directed cycle 0 → k → k+1 → … → m−1 → 0."""
    e = [(i, j) for i in range(k) for j in range(k) if i != j]
    chain = [0, *range(k, m)]
    e += [(chain[t + 1], chain[t]) for t in range(len(chain) - 1)] + [(0, chain[-1])]
    e = np.array(e, np.int64)
    if shuffle_seed is not None:
        e = np.random.default_rng(shuffle_seed).permutation(m)[e]
    return e


def _adj(e, m):
    return sp.csr_array((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m, m))


def balanced_dense_rho(A: sp.csr_array, clique) -> float:
    """ρ by LAPACK on D⁻¹AD, D = diag(ρ₀^−dist), dist = hops from the clique along the flow
    (sender → receiver): the balanced matrix's entries lie in [0, ρ₀] up to the return
    edges, whose entries ρ₀^−L underflow (below rounding in ρ anyway)."""
    m = A.shape[0]
    rho0 = len(clique) - 1.0
    dist = shortest_path(A.T, unweighted=True, indices=clique, directed=True).min(axis=0)
    r, c = A.nonzero()
    with np.errstate(under="ignore"):
        vals = np.exp(np.log(rho0) * (dist[r] - dist[c]))
    M = np.zeros((m, m))
    M[r, c] = vals
    return float(np.max(np.linalg.eigvals(M).real))


def _problem_file(tmp_path, e, m, name="g"):
    p = dataclasses.replace(random_problem(m, dgs=1, mu=2, seed=1), flex_edges=e)
    path = tmp_path / f"{name}.toml"
    write_problem(p, path)
    return path


@pytest.mark.parametrize("m", [241, 271])
def test_issue26_clique_with_a_long_cycle_gives_rho_40(tmp_path, capsys, m):
    """The issue's example: at m = 241 ρ was 39.9955 (not converged, dropped flag), at
    m = 271 the vector underflowed (ρ = inf, LinAlgError traceback)."""
    e = clique_tail(41, m)
    A = _adj(e, m)
    want = balanced_dense_rho(A, np.arange(41))
    assert want == pytest.approx(40.0, rel=1e-13)
    r = spectral_radius(A)
    assert r.converged and r.lower <= 40.0 * (1 + 1e-15) and r.upper >= 40.0
    np.testing.assert_allclose(r.rho, 40.0, rtol=1e-11, atol=0)
    assert np.ptp(r.log_x) / np.log(10) > 300 or m == 241  # 40^-230 < 1e-368
    assert np.all(np.isfinite(r.log_x))
    path = _problem_file(tmp_path, e, m)
    capsys.readouterr()
    assert main(["weights", "--json", str(path)]) == 0
    d = json.loads(capsys.readouterr().out)
    lo, hi = d["spectral_radius_bracket"]
    assert lo <= 40.0 * (1 + 1e-15) and hi >= 40.0
    np.testing.assert_allclose(d["spectral_radius"], 40.0, rtol=1e-11, atol=0)
    c = d["certificate"]
    assert c["ok"] and c["rho_converged"] and c["hurwitz_route"] == "structural"


def test_issue26_half_clique_503():
    """503 subgrids: a clique on half the nodes (252) plus a cycle through the rest
    (shuffled labels).  ρ = 251 exactly in floating point: >= 251 (the clique is a
    principal submatrix), <= 251 + 251^-251 (the Collatz–Wielandt bound at x = 1 on the
    clique, 251^-t along the cycle)."""
    m, k = 503, 252
    A = _adj(clique_tail(k, m, shuffle_seed=3), m)
    v = np.random.default_rng(0).uniform(0.1, 1.0, m)
    d = design_graph(A, v)
    c = d.certificate
    np.testing.assert_allclose(d.rho, k - 1.0, rtol=1e-11, atol=0)
    assert c.rho_lower <= (k - 1.0) * (1 + 1e-15) and c.rho_upper >= k - 1.0
    assert c.ok and c.rho_converged and c.abscissa is None  # m > EIG_AUTO_MAX


def test_issue26_dense_checks_on_request_run_on_a_finite_matrix():
    """m = 271 gave ρ = inf and a LinAlgError in the dense abscissa; asked for, the dense
    checks now run and agree with the structural verdict."""
    m = 271
    A = _adj(clique_tail(41, m), m)
    d = design_graph(A, np.random.default_rng(1).uniform(0.1, 1.0, m), eig_check=True)
    c = d.certificate
    assert c.ok and c.eig_note is None and c.abscissa is not None
    assert c.hurwitz_route == "structural" and c.hurwitz_eig is True
    np.testing.assert_allclose(c.eig_rho, d.rho, rtol=1e-9, atol=0)


@settings(max_examples=25, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**32 - 1))
def test_property_perron_vectors_spanning_1e300_give_the_exact_rho(seed):
    """The selftest family: weighted cliques with tails, ρ exact by construction."""
    case = perron_case(np.random.default_rng(seed))
    r = perron_root(case.N)
    assert r.converged
    np.testing.assert_allclose(r.rho, case.rho, rtol=1e-12, atol=0)
    assert r.lower <= case.rho * (1 + 4e-16) and r.upper >= case.rho * (1 - 4e-16)
    assert np.ptp(r.log_x) / np.log(10) > SPAN_DECADES
    # the returned bracket is certified by exp(log_x): recompute it here in logs
    N = sp.csr_array(case.N)
    rr, cc = N.nonzero()
    lx = r.log_x
    ratio = np.zeros(N.shape[0])
    np.add.at(ratio, rr, N[rr, cc] * np.exp(lx[cc] - lx[rr]))
    # (rounding of exp at |log x| ~ 700: ~1e-13 relative)
    assert ratio.min() >= r.lower * (1 - 1e-12) and ratio.max() <= r.upper * (1 + 1e-12)


def test_a_rho_that_did_not_converge_fails_the_certificate(tmp_path, capsys, monkeypatch):
    """Never used as if converged: the certificate fails with a note, `weights` exits 1."""
    import edopt.design.weights as W

    def unconverged(A):  # a bracket that did not close (as at m = 241 before the fix)
        r = perron_root(A)
        return dataclasses.replace(r, lower=0.999 * r.rho, upper=1.001 * r.rho, converged=False)

    monkeypatch.setattr(W, "spectral_radius", unconverged)
    m = 300
    e = random_strong_digraph(m, 3.0, seed=4)
    d = design_graph(_adj(e, m), np.ones(m))
    c = d.certificate
    assert c.rho_converged is False and not c.ok
    assert c.rho_lower < d.rho < c.rho_upper
    assert any("ρ did not converge" in n for n in d.notes)
    path = _problem_file(tmp_path, e, m)
    capsys.readouterr()
    assert main(["weights", "--json", str(path)]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["certificate"]["rho_converged"] is False and not out["certificate"]["ok"]


def test_certify_never_raises_on_a_non_finite_rho():
    """_abscissa's LinAlgError (issue 26): a NaN ρ gives no eigen check and its reason."""
    A = _adj(clique_tail(4, 6), 6)
    W = A.toarray()
    c = certify(A, W, np.ones(6), np.nan, np.eye(6, dtype=bool)[0], eig_check=True)
    assert c.abscissa is None and "non-finite" in c.eig_note and not c.ok


def test_dense_checks_by_default_only_up_to_EIG_AUTO_MAX():
    """Issue 30: above EIG_AUTO_MAX the structural verdict decides (dense eig on request)."""
    for m, want in ((EIG_AUTO_MAX, True), (EIG_AUTO_MAX + 1, False)):
        A = _adj(random_strong_digraph(m, 3.0, seed=m), m)
        v = np.random.default_rng(m).uniform(0.1, 1.0, m)
        c = design_graph(A, v).certificate
        assert (c.abscissa is not None) == want and c.hurwitz_route == "structural"
        assert c.ok and c.rho_converged
    c = design_graph(A, v, eig_check=True).certificate
    assert c.abscissa is not None and c.hurwitz_eig is True


def test_power_iteration_on_random_digraphs_is_plain_and_certified():
    """Shift 0 on an aperiodic random digraph (the disk spectrum's optimal polynomial),
    against LAPACK; and a periodic graph (a bidirectional even ring) moves to a shift."""
    m = 600
    A = _adj(random_strong_digraph(m, 3.0, seed=9), m)
    r = spectral_radius(A)
    want = float(np.max(np.linalg.eigvals(A.toarray()).real))
    assert r.converged and r.route == "power" and r.matvecs == r.iterations
    np.testing.assert_allclose(r.rho, want, rtol=1e-11, atol=0)
    n = 400  # a bidirectional path: period 2, ρ = 2 cos(π/(n + 1)) (eigenvalues ±)
    path = np.array([(i, i + s) for i in range(n) for s in (1, -1) if 0 <= i + s < n])
    r = spectral_radius(_adj(path, n))
    assert r.converged
    np.testing.assert_allclose(r.rho, 2 * np.cos(np.pi / (n + 1)), rtol=1e-11, atol=0)


def test_warm_start_from_the_previous_vector_takes_few_steps():
    m = 3000
    A = _adj(random_strong_digraph(m, 3.0, seed=5), m)
    cold = perron_root(A)
    B = sp.csr_array(A, copy=True)
    B.data[:5] *= 1.5  # a few rows changed, as between two `fastest` iterates
    warm = perron_root(B, x0=cold.x)
    fresh = perron_root(B)
    assert warm.converged and warm.iterations < fresh.iterations
    np.testing.assert_allclose(warm.rho, fresh.rho, rtol=1e-12, atol=0)


def _cw(A, x):
    """Collatz–Wielandt bounds of A at x > 0, computed here (not by edopt)."""
    r = (A @ x) / x
    return r.min(), r.max()


def _skewed_digraph(m, seed, decades):
    """A random strong digraph whose weights span ``decades`` (Perron vector skewed)."""
    e = random_strong_digraph(m, 3.0, seed=seed)
    w = 10.0 ** np.random.default_rng(seed).uniform(-decades / 2, decades / 2, len(e))
    return sp.csr_array((w, (e[:, 0], e[:, 1])), shape=(m, m))


@pytest.mark.parametrize("scale", [1.0, 1e200, 1e-200])
@pytest.mark.parametrize("kind", ["random", "skewed", "cycle+chord", "periodic"])
def test_power_route_with_buffers_and_carried_bounds_matches_lapack(kind, scale):
    """Above DENSE_RHO_MAX (the power route): ρ against LAPACK's eigenvalues on small
    graphs, with weights scaled so that an iterate would overflow / underflow within a
    few unnormalised steps; the returned bracket is the CW bracket of the returned x."""
    m = 260
    if kind == "random":
        A = _adj(random_strong_digraph(m, 3.0, seed=3), m)
    elif kind == "skewed":
        A = _skewed_digraph(m, 4, decades=8)
    elif kind == "cycle+chord":  # a long cycle and one chord: cycles 260 and 131, gcd 1
        e = np.array([((i + 1) % m, i) for i in range(m)] + [(0, 130)])
        A = _adj(e, m)
    else:  # a bidirectional ring of even length: period 2
        e = np.array([(i, (i + s) % m) for i in range(m) for s in (1, -1)])
        A = _adj(e, m)
    want = float(np.max(np.linalg.eigvals(A.toarray()).real)) * scale
    r = spectral_radius(A * scale)
    assert r.converged and r.lower <= r.rho <= r.upper
    np.testing.assert_allclose(r.rho, want, rtol=2e-11, atol=0)
    x = np.exp(r.log_x)
    lo, hi = _cw(A * scale, x)
    np.testing.assert_allclose([r.lower, r.upper], [lo, hi], rtol=1e-13, atol=0)
    np.testing.assert_allclose(r.x, x, rtol=1e-13, atol=0)


@pytest.mark.parametrize("shift", [1.0, 0.5, -0.3])
def test_given_shifts_give_the_same_root(shift):
    """N + sI with a given shift (fastest passes 1.0), and a negative one (tried while
    the iterate stays positive): the same ρ as LAPACK."""
    m = 300
    A = _adj(random_strong_digraph(m, 3.0, seed=11), m)
    want = float(np.max(np.linalg.eigvals(A.toarray()).real))
    r = perron_root(A, tol=1e-12, shift=shift)
    assert r.converged and r.route == "power"
    np.testing.assert_allclose(r.rho, want, rtol=1e-11, atol=0)
    assert r.lower <= r.rho <= r.upper and r.width <= 1e-12


def test_a_reducible_input_above_the_dense_size_still_brackets_rho():
    """Two strong blocks, the first feeding the second: ρ = the larger block's; the answer
    never raises and its bracket holds the LAPACK value."""
    m = 240
    a = random_strong_digraph(120, 3.0, seed=1)
    b = random_strong_digraph(120, 2.0, seed=2) + 120
    e = np.vstack([a, b, [[120, 0]]])  # receiver 120 (block b) hears sender 0 (block a)
    A = _adj(e, m)
    want = float(np.max(np.linalg.eigvals(A.toarray()).real))
    r = perron_root(A, tol=1e-11)
    assert r.lower <= want * (1 + 1e-12) and r.upper >= want * (1 - 1e-12)
    if r.converged:
        np.testing.assert_allclose(r.rho, want, rtol=1e-10, atol=0)


def test_int64_and_int32_indices_and_duplicates_give_the_same_answer():
    """The 32-bit copy of the indices and the kept duplicates change nothing: duplicate
    entries add (scipy's product), as in the matrix the caller meant."""
    m = 400
    e = random_strong_digraph(m, 3.0, seed=6)
    A = _adj(e, m)
    A64 = sp.csr_array((A.data, A.indices.astype(np.int64), A.indptr.astype(np.int64)),
                       shape=A.shape)
    rows = np.repeat(np.arange(m), np.diff(A.indptr))
    order = np.argsort(np.r_[rows, rows], kind="stable")
    dup = sp.csr_array((np.ones(2 * A.nnz), np.r_[A.indices, A.indices][order],
                        2 * A.indptr), shape=(m, m))  # every entry twice, not summed
    assert not dup.has_canonical_format
    r32, r64, r2 = spectral_radius(A), spectral_radius(A64), spectral_radius(dup)
    assert r32.matvecs == r64.matvecs and r32.rho == r64.rho
    np.testing.assert_allclose(r2.rho, 2 * r32.rho, rtol=1e-11, atol=0)


def test_tiny_entries_are_scaled_up_exactly_not_run_into_the_dense_fallback():
    """ρ(2^e N) = 2^e ρ(N): a matrix with entries near 1e-200 (or subnormal) is scaled up by
    a power of two first.  Unscaled, the long cycle's shift-invert LU underflowed and the
    power route ran 10^5 products into the dense fallback (5 s at m = 260)."""
    m = 260
    e = np.array([((i + 1) % m, i) for i in range(m)] + [(0, 130)])
    A = _adj(e, m)
    base = perron_root(A, tol=1e-11)
    for scale in (1e-200, 1e-310):
        r = perron_root(A * scale, tol=1e-11, shift=None)
        assert r.converged and r.route != "dense" and r.matvecs < 1000
        assert r.lower <= r.rho <= r.upper
        assert r.rho / scale == pytest.approx(base.rho, rel=1e-10)
    r = perron_root(A * 1e-200, tol=1e-11, shift=1e-200)  # a given shift is scaled with N
    assert r.converged and r.rho / 1e-200 == pytest.approx(base.rho, rel=1e-10)
