"""Objective `fastest` (issue 17): the rate itself, against enumeration of every vertex."""
from itertools import product

import numpy as np
import pytest
import scipy.sparse as sp

from edopt import load_problem
from edopt.design.fastest import GAP_ATOL, GAP_RTOL
from edopt.design.rows import row_vertices
from edopt.model.synth import random_problem
from edopt.design.objectives import REGISTRY
from edopt.design.weights import design_graph, design_weights

from conftest import PAPER


def _small_digraph(m, rng, max_in=3):
    """A random strongly connected digraph (a Hamiltonian cycle plus chords), <= max_in
    in-edges per row; edge (i, j): i hears j."""
    perm = rng.permutation(m)
    A = np.zeros((m, m))
    A[perm, np.roll(perm, -1)] = 1
    for _ in range(3 * m):
        i, j = rng.integers(m, size=2)
        if i != j and A[i].sum() < max_in:
            A[i, j] = 1
    return A


def _rates(A, W_stack, rho, pinned, K):
    """K·(−max Re λ) of (𝒜∘Ω)/ρ − I − B for a stack of Ω (dense LAPACK, batched)."""
    m = A.shape[0]
    S = W_stack / rho - np.eye(m) - np.diag(pinned.astype(float))
    return -K * np.linalg.eigvals(S).real.max(axis=-1)


def _enumerate(A, v, rho, pinned, K, lo, hi, limit=40_000):
    """Every vertex combination of the rows' polytopes: (best rate, all rates) or None."""
    m = A.shape[0]
    verts, cols = [], []
    for i in range(m):
        nb = np.flatnonzero(A[i])
        verts.append(row_vertices(v[nb], rho * v[i], lo, hi))
        cols.append(nb)
    n = int(np.prod([len(V) for V in verts]))
    if n > limit:
        return None
    idx = np.array(list(product(*[range(len(V)) for V in verts])))
    W = np.zeros((n, m, m))
    for i in range(m):
        W[:, i, cols[i]] = verts[i][idx[:, i]]
    return _rates(A, W, rho, pinned, K), W, verts, cols


def _check_against_enumeration(A, v, pinned, K, lo, hi, rng):
    d = design_graph(A, v, objective="fastest", pinned=pinned, K=K, lo=lo, hi=hi)
    c, info = d.certificate, d.info
    got = _enumerate(A, v, d.rho, pinned, K, d.lo, d.hi)
    if got is None:
        return None
    rates, W, verts, cols = got
    best = rates.max()
    # the greedy's design is the best vertex combination, and certified as such
    np.testing.assert_allclose(c.rate, best, rtol=1e-9, atol=1e-12)
    assert c.optimal and c.optimality_gap <= GAP_RTOL * c.rate_bound + GAP_ATOL * K
    assert best <= c.rate_bound + 1e-12
    # the bound holds for every feasible design, not only vertices: random interior points
    for _ in range(20):
        Wm = np.zeros_like(A)
        for i in range(A.shape[0]):
            lam = rng.dirichlet(np.ones(len(verts[i])))
            Wm[i, cols[i]] = lam @ verts[i]
        assert _rates(A, Wm, d.rho, pinned, K) <= c.rate_bound + 1e-12
    # (sle) to 1e-12 and the bounds exactly
    w = d.weights.toarray()[A > 0]
    assert c.residual <= 1e-12 and np.all(w >= d.lo) and np.all(w <= d.hi)
    np.testing.assert_allclose(c.rate, _rates(A, d.weights.toarray(), d.rho, pinned, K),
                               rtol=1e-10, atol=1e-13)  # the design's own rate, by LAPACK
    assert np.all(np.diff(info.history) >= -1e-12 * K)  # up to the Perron brackets' width
    return len(rates)


@pytest.mark.parametrize("bounded", [False, True])
def test_fastest_equals_the_best_vertex_combination(bounded):
    rng = np.random.default_rng(17 + bounded)
    checked = 0
    for _ in range(40):
        m = int(rng.integers(3, 9))
        A = _small_digraph(m, rng)
        v = rng.uniform(0.05, 1.0, m) ** 2  # skewed targets
        pinned = np.zeros(m, bool)
        pinned[rng.choice(m, size=int(rng.integers(1, 3)), replace=False)] = True
        K = float(rng.uniform(0.5, 3.0))
        lo = hi = None
        if bounded:
            rho = np.max(np.linalg.eigvals(A).real)
            s_star = np.min(rho * v / (A @ v))  # the largest lo every row meets
            lo = float(rng.uniform(0.05, 0.6)) * s_star
            hi = float(np.max(rho * v / (A @ v) * 1.2)) * float(rng.uniform(1.0, 3.0))
            hi = max(hi, 2 * lo)
            needs = rho * v / (A @ v)  # uniform rows are feasible, so each row is too
            if np.any(needs > hi):
                hi = float(needs.max() * 1.01)
        n = _check_against_enumeration(A, v, pinned, K, lo, hi, rng)
        checked += n is not None
    assert checked >= 30  # most draws were small enough to enumerate


def test_fastest_on_the_paper_graph_against_min_norm_and_enumeration():
    p = load_problem(PAPER / "case1.toml")
    v = p.W @ p.prices
    A = p.A.toarray()
    d = design_weights(p, objective="fastest")
    c = d.omega.certificate
    assert c.ok and c.optimal and "lo defaulted" in d.omega.notes[0]
    assert _check_against_enumeration(A, v, p.pinned, p.K1, None, None,
                                      np.random.default_rng(0)) == 16
    mn = design_weights(p)  # min-norm: its weights are all >= the default lo, so feasible
    assert mn.omega.certificate.min_weight >= d.omega.lo
    assert c.rate > mn.omega.certificate.rate  # 0.1753 vs 0.1231 1/s (K1 = 1)
    assert mn.omega.certificate.rate <= c.rate_bound
    for obj in ("min-norm", "min-total", "prior", "min-max", "max-min"):  # same bounds
        other = design_weights(p, objective=obj, lo=d.omega.lo).omega.certificate
        assert other.rate <= c.rate + 1e-12
    # bounded (SG5's single in-edge needs 5.58, so hi = 6 is feasible): 2·2·2·… vertices
    d6 = design_graph(p.A, v, objective="fastest", lo=0.05, hi=6.0, pinned=p.pinned, K=p.K1)
    got = _enumerate(A, v, d6.rho, p.pinned, p.K1, 0.05, 6.0)
    np.testing.assert_allclose(d6.certificate.rate, got[0].max(), rtol=1e-10, atol=0)


def test_fastest_R_on_G():
    p = random_problem(6, dgs=2, mu=5, seed=3)
    d = design_weights(p, objective="fastest")
    c = d.R.certificate
    G = p.G.toarray()
    assert (G.sum(axis=1) > 1).any()  # R is not determined by (sle) here
    got = _enumerate(G, d.R.v, d.R.rho, p.ug_pinned, p.K2, d.R.lo, d.R.hi)
    np.testing.assert_allclose(c.rate, got[0].max(), rtol=1e-10, atol=1e-13)
    assert c.optimal and c.ok and d.R.notes and d.R.notes[0].startswith("R: lo defaulted")


def test_rate_never_decreases_over_iterations():
    from edopt.model.synth import random_strong_digraph
    long_runs = 0
    for seed in range(6):
        rng = np.random.default_rng(seed)
        m = int(rng.integers(200, 1500))
        e = random_strong_digraph(m, float(rng.uniform(2.0, 5.0)), seed=seed)
        A = sp.csr_array((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m, m))
        v = rng.uniform(0.01, 1.0, m) ** 2
        pinned = rng.random(m) < 0.05
        d = design_graph(A, v, objective="fastest", pinned=pinned, eig_check=False)
        h = np.array(d.info.history)
        assert np.all(np.diff(h) >= -1e-12) and d.certificate.optimal  # up to bracket widths
        assert h[-1] - h[0] > 0.1  # the greedy did improve on its start
        assert d.certificate.rate_bound >= h[-1] - 1e-13
        assert d.certificate.residual <= 1e-12 and d.certificate.min_weight >= d.lo
        long_runs += len(h) >= 3
    assert long_runs >= 3


def test_fastest_is_in_the_registry_with_its_description():
    o = REGISTRY["fastest"]
    assert o.needs_lo and o.cvxpy_form is None and "lo > 0" in o.description


def _dense_rate(A, Om, rho, pinned, K):
    """K·(−max Re λ) of (𝒜∘Ω)/ρ − I − B by dense LAPACK: independent of edopt.design.spectra."""
    m = A.shape[0]
    S = A * Om / rho - np.eye(m) - np.diag(np.asarray(pinned, float))
    return -K * float(np.linalg.eigvals(S).real.max())


def test_compare_shows_fastest_with_its_bound_and_the_fastest_settling(capsys):
    import json

    from edopt.cli import main
    p = load_problem(PAPER / "case1.toml")
    assert main(["weights", str(PAPER / "case1.toml"), "--compare", "--json"]) == 0
    rows = {d["objective"]: d for d in json.loads(capsys.readouterr().out)}
    # case1 has no cost vector f (lp), no [weights] sample (robust-delay, fastest-sampled)
    assert set(rows) == set(REGISTRY) - {"lp", "robust-delay", "fastest-sampled"}
    rate = {k: d["certificate"]["rate"] for k, d in rows.items()}
    for k, d in rows.items():  # each row's rate against dense LAPACK on its own Ω
        np.testing.assert_allclose(rate[k], _dense_rate(p.A.toarray(), np.array(d["omega"]),
                                                        d["spectral_radius"], p.pinned, p.K1),
                                   rtol=1e-10, atol=1e-13)
    f = rows["fastest"]["certificate"]
    assert max(rate, key=rate.get) == "fastest" and f["optimal"]
    assert f["rate_bound"] >= f["rate"] - 1e-13 and rows["min-norm"]["certificate"]["rate_bound"] is None
    settle = {k: d["settling"] for k, d in rows.items()}
    assert min(settle, key=settle.get) == "fastest"
    assert settle["fastest"] < 0.8 * settle["min-norm"]  # 30 s vs 39.5 s into the 1 % band
    assert main(["weights", str(PAPER / "case1.toml"), "--compare"]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("fastest"))
    assert f"{f['rate']:.4f}" in line and "lo defaulted" in out


def test_shipped_case1_fastest_settles_faster_than_min_norm_and_the_printed_omega():
    from edopt.paper import WT1
    from edopt.design.plan import plan
    from edopt.run.continuous import simulate
    from edopt.verify.verification import verify
    from edopt.design.certificate import certify

    runs = {}
    for stem in ("case1", "case1-fastest"):
        p = load_problem(PAPER / f"{stem}.toml")
        pl = plan(p)
        runs[stem] = (p, pl, verify(pl, simulate(p, pl)))
    p, pl, ver = runs["case1-fastest"]
    assert p.weights.objective == "fastest" and p.weights.lo == 0.03
    om = pl.segments[0].omega
    c = om.certificate
    A = p.A.toarray()
    W = om.weights.toarray()
    assert ver.passed and runs["case1"][2].passed  # the same verification, both pass
    assert c.optimal and W[A > 0].min() >= 0.03  # the bound holds exactly
    assert np.abs(W @ om.v - om.rho * om.v).max() <= 1e-12 * om.rho * om.v.max()  # (sle)
    np.testing.assert_allclose(c.rate, _dense_rate(A, W, om.rho, p.pinned, p.K1), rtol=1e-10)
    mn = runs["case1"][1].segments[0].omega.certificate
    printed = certify(p.A, WT1, om.v, om.rho, p.pinned, K=p.K1)
    assert c.rate > 1.4 * mn.rate and c.rate > 1.4 * printed.rate  # 0.1761 vs 0.1231, 0.1231
    t_fast = ver.segments[0].check("VF08").value
    t_mn = runs["case1"][2].segments[0].check("VF08").value
    assert t_fast < 0.8 * t_mn  # 30 s vs 39.5 s


def test_bench_fastest_against_slsqp_stays_under_the_bound():
    from edopt.studies.bench import _bench_fastest
    rows = []
    _bench_fastest({"fastest": [300], "fastest_slsqp": [8]}, 1, rows, lambda r: None)
    assert [r.group for r in rows] == ["fastest (selective greedy)"] * 2 + ["fastest vs SLSQP"] * 2
    assert rows[0].note.startswith("baseline") and "mat-vecs" in rows[1].accuracy
    assert "optimal True" in rows[1].accuracy and rows[3].ratio > 0
    slsqp = float(rows[2].accuracy.split()[1])
    ours, bound = float(rows[3].accuracy.split()[1]), float(rows[3].accuracy.split()[3][:-2])
    assert slsqp <= bound + 1e-9 and ours >= slsqp - 1e-9  # a local optimum cannot beat the bound


def test_fastest_answers_exactly_whatever_max_iter():
    """Phase 2 (exact) always runs: max_iter = 1 evaluates the bounded min-norm start
    exactly (its rate = −abscissa of K(N − D) by a dense eigenvalue problem), and small
    max_iter values return certified brackets (phase 1 once used them all and the result
    was unpacked from None)."""
    from edopt.design.fastest import fastest
    from edopt.design.rows import RowProblem, edges_of, waterfill
    from edopt.model.synth import random_strong_digraph

    m = 50
    e = random_strong_digraph(m, 3.0, seed=4)
    A = sp.csr_array((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m, m))
    rows, cols = edges_of(A)
    rng = np.random.default_rng(4)
    v = rng.uniform(0.2, 1.2, m)
    pinned = np.zeros(m, bool)
    pinned[0] = True
    rp = RowProblem(rows, cols, m, v, 1.0, 0.05 * float(np.min(v)) / 4, np.inf, pinned=pinned, K=1.0)

    def dense_rate(w):
        N = sp.csr_array((w / rp.rho, (rows, cols)), shape=(m, m)).toarray()
        return -float(np.max(np.linalg.eigvals(N - np.diag(1.0 + pinned)).real))

    w0 = waterfill(rows, m, np.zeros(len(rows)), rp.v_cols, rp.v_cols, rp.c, rp.lo, rp.hi)
    one = fastest(rp, max_iter=1)
    np.testing.assert_array_equal(one.weights, w0)
    assert one.iterations == 1 and one.rate == pytest.approx(dense_rate(w0), rel=1e-12, abs=1e-13)
    full = fastest(rp)
    assert full.optimal
    for k in (2, 3, 4):
        r = fastest(rp, max_iter=k)
        assert r.iterations <= k
        assert r.rate_lower - 1e-13 <= dense_rate(r.weights) <= r.rate_upper + 1e-13
        assert r.rate <= full.rate_bound + 1e-13 and r.rate_bound >= full.rate - 1e-13


@pytest.mark.parametrize("seed", range(6))
def test_greedy_step_in_buffers_is_the_knapsack_bit_for_bit(seed):
    """The greedy's in-place step (rows grouped by in-degree, one gather of x) against
    rows.knapsack and the bincount formulas it replaces, on random rows of degree 1 to
    8 with tied ratios (x and v from a few values) and skewed x (seeds 2, 3), and with
    rows without in-edges and rows whose equation lo already meets (seeds 4, 5: the
    masked route of the final correction)."""
    from edopt.design.fastest import _Greedy
    from edopt.design.rows import RowProblem, knapsack

    rng = np.random.default_rng(seed)
    m = 300
    deg = rng.integers(1 if seed < 4 else 0, 9, m)
    rows = np.repeat(np.arange(m), deg)
    cols = np.concatenate([np.sort(rng.choice(m, d, replace=False)) for d in deg])
    v = rng.choice([0.25, 0.5, 1.0], m)
    x = rng.choice([0.5, 1.0, 2.0], m) if seed < 2 else np.exp(rng.uniform(-30, 0, m))
    pinned = rng.random(m) < 0.1
    rp = RowProblem(rows, cols, m, v, 1.7, 0.05, np.inf, pinned=pinned, K=2.0)
    if seed >= 4:  # some rows' right-hand side is what lo gives: no partial edge there
        tight = rng.random(m) < 0.2
        lo_sum = np.bincount(rows, weights=0.05 * rp.v_cols, minlength=m)
        rp = RowProblem(rows, cols, m, v, 1.7, 0.05, np.inf, pinned=pinned, K=2.0)
        object.__setattr__(rp, "c", np.where(tight | (deg == 0), lo_sum, rp.c))  # 0 without edges
        assert (deg == 0).any() and tight.any()
    b = pinned.astype(float)
    w = rng.uniform(0.05, 1.0, len(rows))
    g = _Greedy(rp, b)
    g.at(x, w)
    want = knapsack(rows, m, x[cols], rp.v_cols, rp.c, rp.lo, rp.hi)
    w_star, improve, bound = g.step(w)
    assert np.array_equal(w_star, want)
    cur = np.bincount(rows, weights=w * x[cols], minlength=m)
    new = np.bincount(rows, weights=want * x[cols], minlength=m)
    assert np.array_equal(improve, (cur - new) > 1e-12 * np.abs(cur))
    assert bound == rp.K * float(np.max(1.0 + b - new / (rp.rho * x)))
    g_ = 1.0 + b - (cur / rp.rho) / x
    assert g.bracket() == (rp.K * float(g_.min()), rp.K * float(g_.max()))
    # every row's equation holds, and each row's cost is the least over its vertices
    np.testing.assert_allclose(np.bincount(rows, weights=w_star * rp.v_cols, minlength=m), rp.c, rtol=1e-14)
    for i in range(0, m, 37):
        e = np.flatnonzero(rows == i)
        if len(e) == 0:
            continue
        verts = row_vertices(rp.v_cols[e], rp.c[i], rp.lo, rp.hi)
        assert new[i] <= (verts @ x[cols[e]]).min() * (1 + 1e-12)
