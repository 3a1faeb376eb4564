"""Weight design: the paper's literal route, the scalable route, objectives, certificates."""
import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings, strategies as st

from edopt import DesignError, OptionError, load_problem
from edopt.design import lemma
from edopt.model.synth import random_strong_digraph
from edopt.design.certificate import certify
from edopt.design.objectives import OBJECTIVES
from edopt.design.weights import design_graph, design_weights, spectral_radius

from conftest import PAPER

# the paper's printed matrices (eqs. (Wt1), (Wt2), (Wt3))
WT1 = np.array([[0, 0, 0.4651, 0, 0, 0, 0, 0], [0.1395, 0, 0, 0.4186, 0, 0, 0, 0],
                [0, 0, 0, 0.9660, 0, 0, 0.6440, 0], [0, 0, 0, 0, 0, 0, 0, 2.0930],
                [5.5813, 0, 0, 0, 0, 0, 0, 0], [0, 0.3283, 0, 0, 1.3133, 0, 0, 0],
                [0, 0, 0, 0, 0.5581, 0, 0, 0.2791], [0, 0, 0, 0, 0, 0.6977, 0, 0]])
WT2 = np.array([[0, 0, 0.5833, 0, 0, 0, 0, 0], [0.1698, 0, 0, 0.421, 0, 0, 0, 0],
                [0, 0, 0, 0.9323, 0, 0, 0.6214, 0], [0, 0, 0, 0, 0, 0, 0, 2.0393],
                [2.5486, 0, 0, 0, 0, 0, 0, 0], [0, 0.6059, 0, 0, 1.2728, 0, 0, 0],
                [0, 0, 0, 0, 0.6778, 0, 0, 0.6294], [0, 0, 0, 0, 0, 1.158, 0, 0]])
WT3 = np.array([[0, 0, 1.3953, 0, 0, 0, 0, 0], [0.6977, 0, 0, 0.6977, 0, 0, 0, 0],
                [0, 0, 0, 0.6977, 0, 0, 0.6977, 0], [0, 0, 0, 0, 0, 0, 0, 1.3953],
                [1.3953, 0, 0, 0, 0, 0, 0, 0], [0, 0.6977, 0, 0, 0.6977, 0, 0, 0],
                [0, 0, 0, 0, 0.6977, 0, 0, 0.6977], [0, 0, 0, 0, 0, 1.3953, 0, 0]])
R_PAPER = np.array([[0, 0.6, 0], [0, 0, 2.5], [0.6667, 0, 0]])
HALF_ULP4 = 0.5e-4 + 1e-12  # a 4-decimal print is within half a unit of its last digit


# ------------------------------------------------------------ the literal route
def test_vec_and_den_spar_follow_the_definitions():
    Theta = np.array([[11, 12, 13], [21, 22, 23]])
    np.testing.assert_array_equal(lemma.vec(Theta), [11, 21, 12, 22, 13, 23])
    np.testing.assert_array_equal(lemma.vec_inv(lemma.vec(Theta), (2, 3)), Theta)
    theta = np.array([11, 0, 12, 0, 13, 0])
    r = [1, 3, 5]  # the paper's r = {2, 4, 6}, 0-based
    np.testing.assert_array_equal(lemma.den(theta, r), [11, 12, 13])
    np.testing.assert_array_equal(lemma.spar(np.array([11, 12, 13]), r, 6), theta)


def test_kron_M_vectorises_the_eigen_equation():
    rng = np.random.default_rng(0)
    X, v = rng.random((5, 5)), rng.random(5)
    np.testing.assert_allclose(lemma.kron_M(v) @ lemma.vec(X), X @ v, atol=1e-14)
    A = (rng.random((5, 5)) < 0.5).astype(float)
    np.fill_diagonal(A, 0)
    np.testing.assert_allclose(lemma.M_hat(A, v) @ lemma.den(lemma.vec(A * X), lemma.zero_index(A)),
                               (A * X) @ v, atol=1e-14)


def test_paper_case1_omega_matches_to_4_decimals():
    p = load_problem(PAPER / "case1.toml")
    d = design_weights(p)
    np.testing.assert_allclose(d.omega.rho, 1.3953369944670735, atol=1e-13)
    np.testing.assert_allclose(d.omega.weights.toarray(), WT1, atol=HALF_ULP4)
    # the paper's route (eq. (Wm)) gives the same matrix
    np.testing.assert_allclose(lemma.min_norm_pinv(p.A.toarray(), p.W @ p.prices, d.omega.rho),
                               d.omega.weights.toarray(), atol=1e-13)


def test_paper_case4_omegas():
    """Wt1 and Wt3 match to 4 decimals.  Wt2 does not: largest deviation 6.1e-4.

    Most likely cause: eq. (Wt2) was computed from a target that differs from the printed
    W_{400<=t<800} ρ in the 4th significant digit.  The rows with one in-edge fix
    ρ·v_i/v_j exactly; the ρ each printed entry implies (ω·v_j/v_i) spreads over
    [1.3949, 1.3957], far more than 4-decimal rounding allows (±1.3e-4), so neither a
    rounded ρ(𝒜) nor rounding of the print explains it.
    """
    p = load_problem(PAPER / "case4.toml")
    got = [design_weights(p, t=t).omega.weights.toarray() for t in (0, 400, 800)]
    np.testing.assert_allclose(got[0], WT1, atol=HALF_ULP4)
    np.testing.assert_allclose(got[2], WT3, atol=HALF_ULP4)
    dev = np.abs(got[1] - WT2)
    assert 5e-4 < dev.max() < 7e-4  # documented: 6.1e-4 at SG5 <- SG1 (2.5480 vs 2.5486)
    assert np.unravel_index(dev.argmax(), dev.shape) == (4, 0)
    v = p.segment_at(500).target_prices
    single = [(0, 2), (3, 7), (4, 0), (7, 5)]  # rows with one in-edge
    implied = [WT2[i, j] * v[j] / v[i] for i, j in single]
    assert max(implied) - min(implied) > 6e-4  # > the ±1.3e-4 that rounding allows
    np.testing.assert_allclose(got[1], WT2, atol=7e-4)


def test_paper_R_is_not_reproducible_and_its_implied_ratio():
    """R (eq. Wt1) is built on the ring G, so it fixes the target ratios v1/v2 = 0.6,
    v2/v3 = 2.5, v3/v1 = 0.6667: v ∝ [0.3, 0.5, 0.2], which is exactly W's last row
    (subgrid 8), not Wᵀ P_M* at any optimum.  With 8 identical subgrids P_M,j = D − S(γ_j)
    and P_UG = D·Wᵀ1 − WᵀS: no common load D gives the ratio 3:5:2 (least-squares residual
    of 239 kW on the default DG data)."""
    ratio = np.array([R_PAPER[0, 1] * R_PAPER[1, 2], R_PAPER[1, 2], 1.0])
    np.testing.assert_allclose(ratio / ratio.sum(), [0.3, 0.5, 0.2], atol=1e-4)
    p = load_problem(PAPER / "case1.toml")
    np.testing.assert_allclose(p.W[7], [0.3, 0.5, 0.2], atol=0)
    d = design_weights(p)
    np.testing.assert_allclose(d.R.rho, 1.0, atol=1e-12)
    np.testing.assert_allclose(d.R.v / d.R.v.sum(), [0.436, 0.362, 0.201], atol=1e-3)
    assert np.abs(d.R.weights.toarray() - R_PAPER).max() > 0.5
    from edopt import analytic_optimum
    S = p.subgrid_sum(analytic_optimum(p).P)
    M = np.stack([p.W.sum(axis=0), -np.array([3.0, 5.0, 2.0])], axis=1)
    x, *_ = np.linalg.lstsq(M, p.W.T @ S, rcond=None)
    resid = np.abs(M @ x - p.W.T @ S).max()
    assert resid > 200  # inconsistent: 239 kW


def test_remark_on_determinacy_is_wrong():
    """The Remark says (sle) is determined iff v has distinct entries; in fact it is
    determined iff every row has exactly one in-edge (|E| = m), whatever v is."""
    p = load_problem(PAPER / "case1.toml")
    c = design_weights(p).omega.certificate
    assert (c.equations, c.unknowns, c.rank, c.determined) == (8, 12, 8, False)
    ring = np.roll(np.eye(5), 1, axis=1)
    d = design_graph(ring, np.ones(5))  # equal entries: the Remark says underdetermined
    assert d.certificate.determined and not d.certificate.remark_predicts_determined
    d = design_graph(p.A, np.arange(1.0, 9.0))  # distinct entries: Remark says determined
    assert not d.certificate.determined and d.certificate.remark_predicts_determined


# ------------------------------------------------------------ objectives
@pytest.mark.parametrize("objective", [o for o in OBJECTIVES if o != "lp"])
@pytest.mark.parametrize("bounds", [(None, None), (0.05, 6.0), (0.1, None)])
def test_closed_form_equals_cvxpy(objective, bounds):
    p = load_problem(PAPER / "case1.toml")
    v = p.W @ p.prices
    lo, hi = bounds
    a = design_graph(p.A, v, objective=objective, lo=lo, hi=hi)
    b = design_graph(p.A, v, objective=objective, lo=lo, hi=hi, method="cvxpy")
    ca, cb = a.certificate, b.certificate
    for c in (ca, cb):
        assert c.nonnegative and c.residual <= 1e-9 and c.min_weight >= (lo or 0) - 1e-9
        assert hi is None or c.max_weight <= hi + 1e-9
    if objective in ("min-max", "max-min"):  # optimal value unique, weights not
        key = "max_weight" if objective == "min-max" else "min_weight"
        np.testing.assert_allclose(getattr(ca, key), getattr(cb, key), atol=1e-7)
    else:
        np.testing.assert_allclose(a.weights.toarray(), b.weights.toarray(), atol=1e-6)
    if objective == "min-total":
        np.testing.assert_allclose(ca.total_weight, cb.total_weight, atol=1e-8)


def test_min_total_drops_edges_and_the_certificate_says_so():
    p = load_problem(PAPER / "case1.toml")
    d = design_graph(p.A, p.W @ p.prices, objective="min-total", pinned=p.pinned)
    c = d.certificate
    assert c.edges_used < c.edges and not c.irreducible and not c.perron and not c.ok
    d = design_graph(p.A, p.W @ p.prices, objective="min-total", lo=0.1, pinned=p.pinned)
    assert d.certificate.irreducible and d.certificate.ok and d.certificate.min_weight == pytest.approx(0.1)


def test_lp_with_cost_vector_against_cvxpy():
    p = load_problem(PAPER / "case1.toml")
    v = p.W @ p.prices
    f = np.random.default_rng(1).uniform(0.5, 2.0, len(p.flex_edges))
    a = design_graph(p.A, v, objective="lp", f=f, lo=0.02, hi=6.0)
    for solver in ("CLARABEL", "HIGHS"):
        b = design_graph(p.A, v, objective="lp", f=f, lo=0.02, hi=6.0, method="cvxpy", solver=solver)
        rows, cols = p.A.nonzero()
        wa, wb = a.weights.toarray(), b.weights.toarray()
        order = np.lexsort((cols, rows))
        np.testing.assert_allclose(f @ wa[rows[order], cols[order]], f @ wb[rows[order], cols[order]],
                                   atol=1e-7)


def test_prior_all_ones_is_least_change_and_osqp_agrees():
    p = load_problem(PAPER / "case1.toml")
    v = p.W @ p.prices
    a = design_graph(p.A, v, objective="prior")
    b = design_graph(p.A, v, objective="prior", method="cvxpy", solver="OSQP")
    np.testing.assert_allclose(a.weights.toarray(), b.weights.toarray(), atol=1e-6)
    # the projection of ones onto each row's hyperplane: ω = 1 + τ v_j
    A = p.A.toarray()
    for i in range(8):
        nb = A[i] > 0
        tau = (a.rho * v[i] - v[nb].sum()) / (v[nb] ** 2).sum()
        np.testing.assert_allclose(a.weights.toarray()[i, nb], np.maximum(1 + tau * v[nb], 0), atol=1e-12)


# ------------------------------------------------------------ random graphs
@settings(max_examples=30, deadline=None)
@given(m=st.integers(2, 60), deg=st.floats(1.0, 4.0), seed=st.integers(0, 10**6))
def test_random_digraphs_perron_vector_is_v(m, deg, seed):
    e = random_strong_digraph(m, deg, seed=seed)
    A = sp.csr_array((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m, m))
    v = np.random.default_rng(seed).uniform(0.05, 1.0, m)
    d = design_graph(A, v)
    c = d.certificate
    assert c.residual <= 1e-10 and c.perron and c.irreducible and c.reachable and c.hurwitz
    np.testing.assert_allclose(c.eig_rho, d.rho, rtol=1e-9, atol=0)
    assert c.eig_vector_error <= 1e-8
    np.testing.assert_allclose(lemma.min_norm_pinv(A.toarray(), v, d.rho), d.weights.toarray(), atol=1e-10)


def test_spectral_radius_power_iteration_matches_dense():
    from edopt.design.spectra import DENSE_RHO_MAX

    m = 800  # > DENSE_RHO_MAX: power iteration; the dense check stays under a second
    assert m > DENSE_RHO_MAX
    e = random_strong_digraph(m, 3.0, seed=2)
    A = sp.csr_array((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m, m))
    r = spectral_radius(A)
    rho, x = r.rho, r.x
    assert r.route == "power" and r.converged and r.lower <= rho <= r.upper
    w = np.linalg.eigvals(A.toarray())
    np.testing.assert_allclose(rho, w.real.max(), rtol=1e-10, atol=0)
    np.testing.assert_allclose(A @ x, rho * x, atol=1e-9)


def test_certify_flags_weights_for_another_target():
    p = load_problem(PAPER / "case1.toml")
    d = design_weights(p)
    v2 = p.W @ np.array([0.2, 0.4, 0.6])
    c = certify(p.A, d.omega.weights, v2, d.omega.rho, p.pinned)
    assert c.residual > 0.1 and not c.perron and not c.ok and c.hurwitz  # stable, wrong target


# ------------------------------------------------------------ bad input
def test_not_strongly_connected_names_agents():
    A = np.zeros((4, 4))
    A[1, 0] = A[0, 1] = A[2, 1] = 1  # agent 3 hears nobody; nobody hears 2
    with pytest.raises(DesignError, match="not strongly connected") as info:
        design_graph(A, np.ones(4), names=["a", "b", "c", "d"])
    assert "'c'" in str(info.value) and "'d'" in str(info.value)


def test_self_loop_and_nonpositive_target():
    A = np.array([[1.0, 1], [1, 0]])
    with pytest.raises(DesignError, match="self-loop at 'x'"):
        design_graph(A, np.ones(2), names=["x", "y"])
    A = np.array([[0.0, 1], [1, 0]])
    with pytest.raises(DesignError, match="target of 'y' is -0.1; the Lemma needs a positive"):
        design_graph(A, np.array([1.0, -0.1]), names=["x", "y"])


def test_zero_price_names_subgrid(write, case1_text):
    text = case1_text.replace("price = 0.1 ", "price = 0.0 ").replace("price = 0.4 ", "price = 0.0 ")
    p = load_problem(write(text))  # SG6's W row is [0, 0.05, 0.95]: W_6 ρ > 0 still; SG1..: 0.02*0.8
    text = text.replace("price = 0.8 ", "price = 0.0 ")
    p = load_problem(write(text))
    with pytest.raises(DesignError, match="omega: target of 'SG1' is 0"):
        design_weights(p)


def test_infeasible_bounds_name_the_row():
    p = load_problem(PAPER / "case1.toml")
    with pytest.raises(DesignError, match="row 'SG5' infeasible: hi"):
        design_graph(p.A, p.W @ p.prices, hi=3.0, names=p.subgrid_names)
    with pytest.raises(DesignError, match="row 'SG2' infeasible: lo"):
        design_graph(p.A, p.W @ p.prices, lo=1.0, names=p.subgrid_names)


def test_bad_options():
    p = load_problem(PAPER / "case1.toml")
    with pytest.raises(OptionError, match="unknown objective 'min-sum'"):
        design_weights(p, objective="min-sum")
    with pytest.raises(OptionError, match=r"f: expected one cost per edge \(12\)"):
        design_weights(p, objective="lp", f=np.ones(5))
    with pytest.raises(OptionError, match="needs a cost vector f"):
        design_graph(p.A, p.W @ p.prices, objective="lp")
    # a NaN cost used to leave its row unsatisfied silently (the knapsack's minimum is NaN)
    f = np.ones(p.A.nnz)
    f[[3, 7]] = np.nan
    with pytest.raises(OptionError, match=r"f: every cost must be finite; entry 3 .* is nan and 1 more"):
        design_graph(p.A, p.W @ p.prices, objective="lp", f=f)


def test_nonpositive_ug_target_is_explained():
    p = load_problem(PAPER / "case1.toml")
    with pytest.raises(DesignError, match="R: desired output of UG 'UG2' is -5 kW"):
        design_weights(p, ug_target=[1.0, -5.0, 1.0])


# ------------------------------------------------------------ issue 11, class 2: f's order
def _lp_by_linprog(edges, m, v, rho, f, lo, hi):
    """The LP (opti) posed on the file's edge list directly (scipy HiGHS): an independent
    formulation that never sees 𝒜's CSR order."""
    from scipy.optimize import linprog
    e = np.asarray(edges)
    A_eq = np.zeros((m, len(e)))
    A_eq[e[:, 0], np.arange(len(e))] = v[e[:, 1]]
    r = linprog(f, A_eq=A_eq, b_eq=rho * v, bounds=[(lo, hi)] * len(e), method="highs")
    assert r.status == 0
    return r.fun, r.x


def test_lp_cost_vector_follows_the_file_order(write, case1_text):
    """Issue 11 class 2: `[weights] f` is one cost per `flexible_edges` entry in file order."""
    import re
    rng = np.random.default_rng(11)
    listed = case1_text.split("flexible_edges = ")[1].split("\n")[0]
    pairs = re.findall(r'\["(SG\d)", "(SG\d)"\]', listed)
    pairs = [pairs[k] for k in rng.permutation(len(pairs))]  # file order != row-major order
    f = rng.uniform(0.1, 10.0, len(pairs))
    line = "flexible_edges = [" + ", ".join(f'["{a}", "{b}"]' for a, b in pairs) + "]"
    text = re.sub(r"^flexible_edges = .*$", line, case1_text, flags=re.MULTILINE)
    costs = ", ".join(repr(float(x)) for x in f)
    text = text.replace('objective = "min-norm"',
                        f'objective = "lp"\nlo = 0.05\nhi = 6.0\nf = [{costs}]')
    p = load_problem(write(text))
    e = np.asarray(p.flex_edges)
    assert not np.all(np.diff(e[:, 0] * p.m + e[:, 1]) > 0)  # the order matters here
    v = p.W @ p.prices
    d = design_weights(p)
    W = d.omega.weights.toarray()
    cost = float(f @ W[e[:, 0], e[:, 1]])
    best, x = _lp_by_linprog(e, p.m, v, d.omega.rho, f, 0.05, 6.0)
    np.testing.assert_allclose(cost, best, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(W[e[:, 0], e[:, 1]], x, atol=1e-9)  # this LP's optimum is unique
    for solver in ("CLARABEL", "HIGHS"):
        Wc = design_weights(p, method="cvxpy", solver=solver).omega.weights.toarray()
        np.testing.assert_allclose(f @ Wc[e[:, 0], e[:, 1]], best, rtol=1e-7, atol=1e-7)
    # the bug this guards against: f applied in row-major order costs more
    order = np.lexsort((e[:, 1], e[:, 0]))
    wrong = design_graph(p.A, v, objective="lp", f=f, lo=0.05, hi=6.0).weights.toarray()
    assert f @ wrong[e[:, 0], e[:, 1]] > best * 1.05
    fo = np.empty_like(f)
    fo[:] = f[order]
    np.testing.assert_allclose(design_graph(p.A, v, objective="lp", f=fo, lo=0.05, hi=6.0)
                               .weights.toarray(), W, atol=1e-12)


# ------------------------------------------------------------ class 3: irreducibility
def test_skewed_three_cycle_is_irreducible():
    ring = np.roll(np.eye(3), 1, axis=1)  # i hears i+1
    d = design_graph(ring, np.array([1.0, 1e5, 1.0]))
    c = d.certificate
    assert c.min_weight == pytest.approx(1e-5, rel=1e-12)
    assert c.max_weight == pytest.approx(1e5, rel=1e-12)
    assert c.edges_used == 3 and c.irreducible and c.perron and c.hurwitz and c.ok


def test_skewed_star_is_irreducible():
    m = 27
    A = np.zeros((m, m))
    A[0, 1:] = A[1:, 0] = 1  # hub 0 hears every leaf, every leaf hears the hub
    v = np.r_[1e-5, np.random.default_rng(3).uniform(0.5, 1.0, m - 1)]
    d = design_graph(A, v)
    c = d.certificate
    assert c.max_weight / c.min_weight > 1e11  # what a threshold relative to max|ω| would drop
    assert c.edges_used == 52 and c.irreducible and c.perron and c.reachable and c.ok
    np.testing.assert_allclose(d.rho, np.sqrt(m - 1), rtol=1e-13, atol=0)


def test_R_with_a_tiny_ug_share_is_irreducible():
    p = load_problem(PAPER / "case1.toml")
    d = design_weights(p, ug_target=[500.0, 5e-3, 300.0])
    c = d.R.certificate
    assert c.max_weight / c.min_weight > 1e9 and c.irreducible and c.ok
    np.testing.assert_allclose(d.R.weights.toarray() @ d.R.v, d.R.rho * d.R.v, rtol=1e-14, atol=0)


# ------------------------------------------------------------ class 4: long cycles
def _cycle_chord(m, k):
    """Directed m-cycle (i hears i+1) plus the chord 0 hears k: cycles of length m and
    m − k + 1 (0 ← k ← k+1 ← … ← m−1 ← 0)."""
    r = np.arange(m)
    return sp.csr_array((np.ones(m + 1), (np.r_[r, 0], np.r_[(r + 1) % m, k])), shape=(m, m))


def _cycle_chord_root(m, k):
    """ρ from det(λI − A) = λ^m − λ^(m−k) − 1 (two cycles sharing a path), by bisection on
    t = log λ in m·t = log(1 + e^((m−k)t))."""
    lo_, hi_ = 0.0, 1.0
    for _ in range(200):
        t = 0.5 * (lo_ + hi_)
        if m * t > np.log1p(np.exp((m - k) * t)):
            hi_ = t
        else:
            lo_ = t
    return float(np.exp(0.5 * (lo_ + hi_)))


def test_long_cycle_with_chord_against_dense_eig():
    from edopt.design.spectra import perron_root
    A = _cycle_chord(300, 100)
    r = perron_root(A)
    assert r.converged and r.route in ("shift-invert", "dense")
    dense = np.linalg.eigvals(A.toarray()).real.max()
    np.testing.assert_allclose(r.rho, dense, rtol=1e-12, atol=0)
    np.testing.assert_allclose(r.rho, _cycle_chord_root(300, 201), rtol=1e-12, atol=0)
    assert r.lower <= _cycle_chord_root(300, 201) * (1 + 1e-15) and r.upper >= r.lower
    d = design_graph(A, np.random.default_rng(0).uniform(0.1, 1, 300))  # `edopt weights` path
    assert d.certificate.ok and d.certificate.hurwitz_route == "structural"


def test_5000_cycle_with_chord_is_fast_and_certified():
    import time
    from edopt.design.spectra import perron_root
    A = _cycle_chord(5000, 1234)
    t0 = time.perf_counter()
    r = perron_root(A)
    assert time.perf_counter() - t0 < 5.0  # seconds; power iteration alone needs ~1e8 steps
    exact = _cycle_chord_root(5000, 5000 - 1234 + 1)
    assert r.converged and r.lower <= exact * (1 + 2e-16) and exact <= r.upper * (1 + 2e-16)
    np.testing.assert_allclose(r.rho, exact, rtol=1e-13, atol=0)
    x = r.x
    np.testing.assert_allclose(A @ x, r.rho * x, atol=1e-12)


def test_perron_root_always_answers_on_reducible_input():
    from edopt.design.spectra import perron_root
    N = sp.diags_array([np.ones(49)], offsets=[1]).tocsr()  # nilpotent: ρ = 0, no positive x
    r = perron_root(N)
    assert r.lower <= 0.0 <= r.upper and np.isfinite(r.rho)
    r = perron_root(np.array([[1.0, 1.0], [0.0, 2.0]]))
    assert r.converged and r.rho == pytest.approx(2.0, abs=1e-13)


# ------------------------------------------------------------ class 6: hurwitz structurally
def _unreached(A_support, pinned):
    """Agents no pinned agent reaches through the support (networkx, sender -> receiver)."""
    import networkx as nx
    G = nx.DiGraph()
    G.add_nodes_from(range(A_support.shape[0]))
    r, c = A_support.nonzero()
    G.add_edges_from(zip(c.tolist(), r.tolist()))  # i hears j: information j -> i
    seen = set(np.flatnonzero(pinned).tolist())
    for s in list(seen):
        seen |= nx.descendants(G, s)
    return np.array(sorted(set(range(A_support.shape[0])) - seen), int)


def test_hurwitz_is_structural_where_an_agent_hears_no_pinned_one():
    """Issue 11 class 6: LP-type designs drop edges; where some agent then hears no pinned
    agent the exact abscissa is 0 (S_UU v_U = 0 on the unreached set U), so not Hurwitz."""
    kinds = {True: 0, False: 0}
    for seed in range(60):
        rng = np.random.default_rng(seed)
        m = int(rng.integers(4, 25))
        e = random_strong_digraph(m, float(rng.uniform(1.5, 3.5)), seed=seed)
        A = sp.csr_array((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m, m))
        v = rng.uniform(0.05, 1.0, m) ** 3
        pinned = np.zeros(m, bool)
        pinned[rng.integers(m)] = True
        obj = ("min-total", "lp", "prior")[seed % 3]
        kw = {"f": rng.uniform(0.1, 5, len(e))} if obj == "lp" else {}
        if obj == "prior":
            kw["prior"] = rng.uniform(0, 2, len(e)) * (rng.random(len(e)) < 0.5)
        d = design_graph(A, v, objective=obj, pinned=pinned, **kw)
        c = d.certificate
        W = d.weights.toarray()
        U = _unreached(W > 0, pinned)
        assert c.hurwitz_route == "structural" and c.reachable == (len(U) == 0)
        S = W / d.rho - np.eye(m) - np.diag(pinned.astype(float))
        if len(U):
            # an exact eigenvalue 0: S_UU v_U = 0
            np.testing.assert_allclose(S[np.ix_(U, U)] @ v[U], 0.0, atol=1e-12)
            assert not S[np.ix_(U, np.setdiff1d(np.arange(m), U))].any()  # U hears only U
            assert c.hurwitz is False and c.rate == 0.0 and not c.ok
            assert abs(c.abscissa) < 1e-8  # the eigenvalue route sees only rounding of 0
        else:
            assert c.hurwitz is True and c.abscissa < 0 and c.rate > 0
            np.testing.assert_allclose(c.abscissa, np.linalg.eigvals(S).real.max(), atol=1e-12)
        kinds[bool(len(U))] += 1
    assert kinds[True] >= 5 and kinds[False] >= 5  # both kinds of case were exercised


def test_hurwitz_eigenvalue_route_when_the_target_is_wrong():
    p = load_problem(PAPER / "case1.toml")
    d = design_weights(p)
    c = certify(p.A, d.omega.weights, p.W @ np.array([0.2, 0.4, 0.6]), d.omega.rho, p.pinned)
    assert c.hurwitz_route == "eigenvalue" and c.hurwitz == (c.abscissa < -1e-9)
    none = certify(p.A, d.omega.weights, p.W @ p.prices, d.omega.rho, np.zeros(8, bool))
    assert none.hurwitz is False and none.rate == 0.0 and none.hurwitz_route == "structural"


# ------------------------------------------------------------ issue 10: the objective registry
def test_registry_is_the_one_list_of_objectives():
    from edopt.design.objectives import REGISTRY
    assert set(OBJECTIVES) == {n for n, o in REGISTRY.items() if o.cvxpy_form is not None}
    assert all(OBJECTIVES[n] == REGISTRY[n].kind in ("LP", "QP") for n in OBJECTIVES)
    assert REGISTRY["fastest"].kind == "spectral" and "fastest" not in OBJECTIVES


# the packages that still spell the default solver out (the cli split and the studies take
# DEFAULT_SOLVER from edopt.optimum.solvers when they are reworked); each entry goes then
KNOWN_SOLVER_LITERALS = ("edopt/cli/", "edopt/studies/")


def test_the_default_solver_is_one_constant():
    """The literal "CLARABEL" occurs once in edopt/: optimum.solvers.DEFAULT_SOLVER, which
    the plan and the weight design import.  Keys of the per-solver option tables
    (SOLVER_OPTIONS, ROUTE_OPTIONS) are data and not counted."""
    import ast
    import inspect

    from edopt.design import plan as plan_mod
    from edopt.design import weights as wmod
    from edopt.optimum import solve, solvers

    root = PAPER.parents[1]
    found = []
    for f in sorted((root / "edopt").rglob("*.py")):
        rel = f.relative_to(root).as_posix()
        if rel.startswith(KNOWN_SOLVER_LITERALS):
            continue
        tree = ast.parse(f.read_text())
        keys = {id(k) for n in ast.walk(tree) if isinstance(n, ast.Dict) for k in n.keys}
        found += [(rel, n.lineno) for n in ast.walk(tree)
                  if isinstance(n, ast.Constant) and n.value == "CLARABEL" and id(n) not in keys]
    assert [rel for rel, _ in found] == ["edopt/optimum/solvers.py"], found
    assert solvers.DEFAULT_SOLVER == "CLARABEL"
    assert plan_mod.DEFAULT_SOLVER is wmod.DEFAULT_SOLVER is solvers.DEFAULT_SOLVER
    # not named, the ground truth takes its default route: the closed form accepted on its
    # residuals (no coupled limits), else DEFAULT_SOLVER's; fallback=False is that solver's
    assert inspect.signature(solve.solve_centralized).parameters["solver"].default is None
    r = solve.solve_centralized(load_problem(PAPER / "case1.toml"), fallback=False)
    assert r.solver == solvers.DEFAULT_SOLVER and r.route == f"{solvers.DEFAULT_SOLVER}+polish"


def test_objective_names_have_one_source():
    """The model's OBJECTIVE_NAMES are the names; the registry is checked against them when
    it is imported, so a name without an entry (or an entry the model rejects) fails there."""
    import subprocess
    import sys

    from edopt.design.objectives import check_registry
    with pytest.raises(RuntimeError, match=r"registered but not in names: 'toy'; "
                                           r"in names but not registered: 'gone'"):
        check_registry({"a": 1, "toy": 2}, ("a", "gone"), what="objective", source="names")
    code = ("import edopt.model.rules as m; m.OBJECTIVE_NAMES += ('toy',); "
            "import edopt.design.objectives")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode != 0
    assert ("in edopt.model.rules.OBJECTIVE_NAMES but not registered: 'toy'" in r.stderr), r.stderr


def test_a_new_objective_is_one_registry_entry(monkeypatch):
    """A toy objective (least squares towards 2·v_j per edge) registered once gets the
    checks, the certificate and the cvxpy route; its closed form is checked by hand."""
    import cvxpy as cp

    from edopt.design import objectives as wmod
    from edopt.design.rows import waterfill

    def closed(rp):
        return waterfill(rp.rows, rp.m, 2 * rp.v_cols, rp.v_cols, rp.v_cols, rp.c, rp.lo, rp.hi)

    def posed(w, rp):
        return cp.Minimize(cp.sum_squares(w - 2 * rp.v_cols)), []

    entry = wmod.Objective("toy", "QP", "toy", closed, posed)
    monkeypatch.setitem(wmod.REGISTRY, "toy", entry)
    p = load_problem(PAPER / "case1.toml")
    v = p.W @ p.prices
    a = design_graph(p.A, v, objective="toy")
    b = design_graph(p.A, v, objective="toy", method="cvxpy", solver="OSQP")
    np.testing.assert_allclose(a.weights.toarray(), b.weights.toarray(), atol=1e-6)
    A = p.A.toarray()
    for i in range(8):  # projection of 2·v onto row i's hyperplane: ω = 2 v_j + τ v_j
        nb = A[i] > 0
        tau = (a.rho * v[i] - 2 * (v[nb] ** 2).sum()) / (v[nb] ** 2).sum()
        np.testing.assert_allclose(a.weights.toarray()[i, nb], np.maximum((2 + tau) * v[nb], 0),
                                   atol=1e-12)
    assert a.certificate.residual <= 1e-12


def test_fastest_has_no_cvxpy_form_and_needs_positive_lo():
    p = load_problem(PAPER / "case1.toml")
    with pytest.raises(OptionError, match="objective 'fastest' is not a convex program"):
        design_graph(p.A, p.W @ p.prices, objective="fastest", method="cvxpy")
    with pytest.raises(OptionError, match="--lo: objective 'fastest' needs lo > 0, found 0.0"):
        design_graph(p.A, p.W @ p.prices, objective="fastest", lo=0.0)
