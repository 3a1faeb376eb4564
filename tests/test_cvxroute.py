"""Issue 26 item 4: the ``--method cvxpy`` weight route, scaled and polished, against the
closed form and against independent answers (an enumeration of each row's active sets,
scipy's linprog).  Plus item 1's family: files with and without ``[weights] f`` for
every objective.

Each example of the issue is rebuilt here as a small problem; the independent answers
never call edopt's row kernels.
"""
import itertools
import json

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from edopt import load_problem
from edopt.cli import main
from edopt.design import cvxroute
from edopt.design.objectives import OBJECTIVES, REGISTRY
from edopt.design.weights import design_graph, design_weights
from edopt.errors import OptionError, ProblemError, SolverError
from edopt.model.rules import SAMPLED_OBJECTIVES
from edopt.model.synth import random_strong_digraph

from conftest import PAPER


def _graph(m, kind):
    e = ([(a, b) for a in range(m) for b in range(m) if a != b] if kind == "complete" else
         [(i, (i + 1) % m) for i in range(m)] + [((i + 1) % m, i) for i in range(m)])
    e = np.array(e)
    return sp.csr_array((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m, m))


def _rho(A):
    return float(max(abs(np.linalg.eigvals(A.toarray()))))


def _enumerated(A, v, rho, a=None, lo=0.0, hi=np.inf):
    """The clip-form QP min Σ(ω − a)² per row by enumerating every active set {lo, free,
    hi}^d and keeping the one whose KKT conditions hold (τ from the row equation)."""
    A = sp.csr_array(A)
    W = np.zeros(A.shape)
    for i in range(A.shape[0]):
        nb = A.indices[A.indptr[i]:A.indptr[i + 1]]
        ai = np.zeros(len(nb)) if a is None else np.asarray(a[i, nb], float)
        vj, c = v[nb], rho * v[i]
        levels = ("lo", "free", "hi") if np.isfinite(hi) else ("lo", "free")
        sols = []
        for cls in itertools.product(levels, repeat=len(nb)):
            free = np.array([k == "free" for k in cls])
            fixed = np.array([lo if k == "lo" else hi if k == "hi" else 0.0 for k in cls])
            if not free.any():
                continue
            tau = (c - vj[~free] @ fixed[~free] - vj[free] @ ai[free]) / (vj[free] @ vj[free])
            x = ai + tau * vj
            ok = all((k == "free" and lo <= x[n] <= hi) or (k == "lo" and x[n] <= lo) or
                     (k == "hi" and x[n] >= hi) for n, k in enumerate(cls))
            if ok:
                sols.append(np.where(free, x, fixed))
        assert sols, i
        W[i, nb] = sols[0]
    return W


def _linprog(A, v, rho, f, lo=0.0, hi=None):
    A = sp.csr_array(A)
    rows, cols = A.nonzero()
    order = np.lexsort((cols, rows))
    rows, cols = rows[order], cols[order]
    Aeq = np.zeros((A.shape[0], len(rows)))
    Aeq[rows, np.arange(len(rows))] = v[cols]
    r = linprog(f, A_eq=Aeq, b_eq=rho * v, bounds=[(lo, hi)] * len(rows), method="highs")
    assert r.status == 0, r.message
    return r.fun


# ----------------------------------------------- the examples, rebuilt small
@pytest.mark.parametrize("solver", ["CLARABEL", "OSQP"])
def test_min_norm_weight_on_its_lower_bound(solver):
    """A min-norm design whose optimum has a weight on lo (issue: 0.03305 returned where
    the optimum sits on lo): the polished weight is lo exactly, the rest as enumerated."""
    A = _graph(3, "complete")
    v = np.array([1.0, 3.0, 0.2])
    rho, lo = 2.0, 0.08  # row 0: unbounded ω_02 = 2·0.2/9.04 = 0.044 < lo
    want = _enumerated(A, v, rho, lo=lo)
    assert want[0, 2] == lo and want[0, 1] == pytest.approx((rho - lo * 0.2) / 3.0, rel=1e-15)
    cf = design_graph(A, v, objective="min-norm", lo=lo)
    cv = design_graph(A, v, objective="min-norm", lo=lo, method="cvxpy", solver=solver)
    for d in (cf, cv):
        np.testing.assert_allclose(d.weights.toarray(), want, rtol=1e-12, atol=0)
        assert d.weights.toarray()[0, 2] == lo and d.certificate.ok
    assert cv.status == "optimal"


@pytest.mark.parametrize("solver", ["CLARABEL", "OSQP"])
def test_min_norm_on_lo_with_skewed_targets(solver):
    """Targets over seven decades and a lo that binds: the old route was off by 1e-3 of the
    largest weight with both certificates ok; now it equals the enumeration to 1e-9."""
    A = _graph(4, "complete")
    v = np.array([44.8, 1760.0, 0.000534, 8.68e-05])
    lo = 9.583e-09
    want = _enumerated(A, v, 3.0, lo=lo)
    assert np.any(want[A.toarray() > 0] == lo)  # the optimum has weights on lo
    for method in ("closed-form", "cvxpy"):
        d = design_graph(A, v, objective="min-norm", lo=lo, method=method, solver=solver)
        np.testing.assert_allclose(d.weights.toarray(), want, rtol=1e-9, atol=1e-12 * want.max())
        assert d.certificate.ok


@pytest.mark.parametrize("kind, solver", [("ring", "CLARABEL"), ("complete", "OSQP"),
                                          ("complete", "CLARABEL")])
def test_prior_with_skewed_targets_has_no_negative_weight(kind, solver):
    """`prior` on targets 1.3e-5 … 332: the old route gave weights of −1e-8 (certificate
    FAILS while the closed form's holds) or OSQP's "infeasible" (exit 2)."""
    m = 4 if kind == "ring" or solver == "OSQP" else 5
    A = _graph(m, kind)
    v = np.array([float(f"{x:.3g}") for x in np.geomspace(1.3e-5, 332, m)])
    rho = _rho(A)
    want = _enumerated(A, v, rho, a=np.ones((m, m)))
    cf = design_graph(A, v, objective="prior")
    cv = design_graph(A, v, objective="prior", method="cvxpy", solver=solver)
    for d in (cf, cv):
        W = d.weights.toarray()
        np.testing.assert_allclose(W, want, rtol=1e-9, atol=1e-12 * want.max())
        assert d.certificate.nonnegative and d.certificate.min_weight >= 0
    assert cf.certificate.ok == cv.certificate.ok


@pytest.mark.parametrize("solver", ["CLARABEL", "HIGHS", "OSQP"])
@pytest.mark.parametrize("m", [3, 4, 5])
def test_lp_route_gives_the_closed_forms_verdict(solver, m):
    """min-total on skewed targets: the LP leaves edges at 0.  The old cvxpy route left
    ~1e-15 there, so its support was the whole graph and its certificate passed where the
    closed form's fails: now both put exact zeros and give the same verdict."""
    A = _graph(m, "complete")
    v = np.array([float(f"{x:.3g}") for x in np.geomspace(1.3e-5, 332, m)])
    rho = _rho(A)
    want = _linprog(A, v, rho, np.ones(A.nnz))
    cf = design_graph(A, v, objective="min-total")
    cv = design_graph(A, v, objective="min-total", method="cvxpy", solver=solver)
    for d in (cf, cv):
        assert d.certificate.total_weight == pytest.approx(want, rel=1e-9)
        assert not d.certificate.irreducible and not d.certificate.ok
    np.testing.assert_array_equal(cf.weights.toarray() == 0, cv.weights.toarray() == 0)
    np.testing.assert_allclose(cv.weights.toarray(), cf.weights.toarray(), rtol=1e-12)


def test_cli_gives_one_verdict_for_both_routes(capsys):
    """case1 with min-total (an LP that drops edges): both routes exit 1, same weights."""
    case = str(PAPER / "case1.toml")
    out = {}
    for method in ("closed-form", "cvxpy"):
        rc = main(["weights", case, "--objective", "min-total", "--method", method, "--json"])
        out[method] = (rc, json.loads(capsys.readouterr().out))
    assert out["closed-form"][0] == out["cvxpy"][0] == 1
    np.testing.assert_allclose(out["cvxpy"][1]["omega"], out["closed-form"][1]["omega"],
                               rtol=1e-12, atol=0)


def test_a_solver_failure_is_exit_1_with_the_status(monkeypatch, capsys):
    """A solver that stops without a point is a solver failure (exit 1, its status named),
    never bad input (exit 2)."""
    monkeypatch.setitem(cvxroute.WEIGHT_OPTIONS, "OSQP", {"max_iter": 1, "polishing": False})
    A = _graph(3, "complete")
    with pytest.raises(SolverError, match=r"solver OSQP returned status user_limit"):
        design_graph(A, np.array([1.0, 2.0, 3.0]), objective="prior", method="cvxpy",
                     solver="OSQP")
    rc = main(["weights", str(PAPER / "case1.toml"), "--method", "cvxpy", "--solver", "OSQP"])
    err = capsys.readouterr().err
    assert rc == 1 and "solver error" in err and "status user_limit" in err
    assert "Traceback" not in err


def test_an_unpolishable_point_is_a_solver_failure(monkeypatch):
    """A point whose active set the polish cannot settle is a SolverError, not a design."""
    from edopt.design import polish as P
    monkeypatch.setattr(P, "MAX_ITER", 0)
    with pytest.raises(SolverError, match="could not settle"):
        design_graph(_graph(3, "complete"), np.array([1.0, 2.0, 3.0]), objective="min-norm",
                     method="cvxpy")


def test_the_polish_corrects_a_wrong_active_set():
    """From a solver point that puts every edge of a row at lo (a wrong guess), the polish
    reaches the exact optimum (the primal-dual active-set correction)."""
    from edopt.design.polish import polish_clip, polish_vertex
    from edopt.design.rows import RowProblem, edges_of
    A = _graph(4, "complete")
    v = np.array([0.3, 1.0, 2.0, 5.0])
    rows, cols = edges_of(A)
    rp = RowProblem(rows, cols, 4, v, 3.0, 0.0, np.inf)
    want = _enumerated(A, v, 3.0)[rows, cols]
    for start in (np.zeros(len(rows)), np.full(len(rows), 1e3), want[::-1].copy()):
        pw = polish_clip(rp, start, 0.0, v[cols])
        assert pw.converged
        np.testing.assert_allclose(pw.weights, want, rtol=1e-14)
        lp = polish_vertex(rp, start, 1.0)
        assert lp.converged
        assert lp.weights.sum() == pytest.approx(_linprog(A, v, 3.0, np.ones(len(rows))), rel=1e-12)


def test_an_unknown_solver_is_an_option_error():
    with pytest.raises(OptionError, match="not installed solver"):
        design_graph(_graph(3, "complete"), np.ones(3), method="cvxpy", solver="NOPE")


# ---------------------------------------------------------------- the property family
def _skewed(seed, m, objective):
    """A random strong digraph, targets 10^U(-5, 3) (spanning up to 1e-5 … 1e3) and bounds
    that keep every row feasible (lo below each row's smallest uniform value, hi above its
    largest)."""
    rng = np.random.default_rng(seed)
    e = random_strong_digraph(m, float(rng.uniform(1.5, 3.5)), seed=seed)
    A = sp.csr_array((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m, m))
    v = 10 ** rng.uniform(-5, 3, m)
    rho = _rho(A)
    rows, cols = A.nonzero()
    uni = rho * v / np.bincount(rows, weights=v[cols], minlength=m)
    lo = float(rng.choice([0.0, 0.0, rng.uniform(0.05, 0.9) * uni.min()]))
    hi = None if rng.random() < 0.6 else float(uni.max() * rng.uniform(1.2, 5.0) *
                                               (rng.uniform(1, 1e3) if objective == "min-total" else 1))
    f = rng.uniform(0.1, 10.0, A.nnz) if objective == "lp" else None
    return A, v, rho, lo, hi, f


def same_design(A, v, *, objective, lo, hi, f, solver):
    """(closed form, cvxpy) on one graph: same verdict, the same weights."""
    a = design_graph(A, v, objective=objective, lo=lo, hi=hi, f=f)
    b = design_graph(A, v, objective=objective, lo=lo, hi=hi, f=f, method="cvxpy", solver=solver)
    Wa, Wb = a.weights.toarray(), b.weights.toarray()
    return a, b, Wa, Wb


SOLVERS = {"QP": ("CLARABEL", "OSQP"), "LP": ("CLARABEL", "HIGHS")}


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10**6), m=st.integers(2, 9),
       objective=st.sampled_from(sorted(OBJECTIVES)), k=st.integers(0, 1))
def test_cvxpy_route_equals_the_closed_form_on_skewed_targets(seed, m, objective, k):
    """Property family (issue 26 item 4): the cvxpy route against the closed form on skewed
    targets, same certificate verdict and the same weights (1e-9 relative)."""
    A, v, rho, lo, hi, f = _skewed(seed, m, objective)
    solver = SOLVERS[OBJECTIVES[objective]][k]
    a, b, Wa, Wb = same_design(A, v, objective=objective, lo=lo, hi=hi, f=f, solver=solver)
    assert b.status == "optimal"
    assert a.certificate.ok == b.certificate.ok
    np.testing.assert_array_equal(Wa == 0, Wb == 0)
    np.testing.assert_allclose(Wb, Wa, rtol=1e-9, atol=1e-13 * np.max(Wa))
    if objective in ("lp", "min-total"):  # and both are the LP's optimum (linprog)
        cost = f if f is not None else np.ones(A.nnz)
        want = _linprog(A, v, rho, cost, lo, hi)
        rows, cols = A.nonzero()
        order = np.lexsort((cols, rows))
        got = cost @ Wa[rows[order], cols[order]]
        assert got == pytest.approx(want, rel=1e-7, abs=1e-12)


# ------------------------------------- item 1's family: files with and without f
def _with_f(case1_text, objective, f):
    line = 'objective = "min-norm"  # eq. (opti1), solved by eq. (Wm)'
    extra = "" if f is None else "\nf = [" + ", ".join(repr(float(x)) for x in f) + "]"
    return case1_text.replace(line, f'objective = "{objective}"' + extra)


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("objective", list(REGISTRY))
def test_every_objective_with_and_without_f_in_the_file(write, case1_text, objective, seed):
    """Property family (issue 26 item 1): for every objective, a file with a random
    `[weights] f` and the same file without it.  Only `lp` reads f (its optimum is
    linprog's with that f; without f it is refused, naming f); every other objective gives
    the same design with or without it, by both routes.  (`fastest` has no cvxpy form.)"""
    E = len(load_problem(PAPER / "case1.toml").flex_edges)
    f = np.random.default_rng(900 + seed).uniform(0.01, 100.0, E)
    if objective in SAMPLED_OBJECTIVES:  # they design for a step h: give one
        case1_text = case1_text.replace("[weights]", "[weights]\nsample = 0.4", 1)
    with_f = load_problem(write(_with_f(case1_text, objective, f), "f.toml"))
    if objective == "lp":  # lp without f: refused at load, naming the field
        with pytest.raises(ProblemError, match=r"weights\.f: objective 'lp' needs a cost vector"):
            load_problem(write(_with_f(case1_text, objective, None), "nof.toml"))
    else:
        without = load_problem(write(_with_f(case1_text, objective, None), "nof.toml"))
    methods = ("closed-form", "cvxpy") if objective in OBJECTIVES else ("closed-form",)
    for method in methods:
        d = design_weights(with_f, method=method)
        if objective == "lp":
            p = with_f
            cost = f[np.argsort(p.flex_edges[:, 0] * p.m + p.flex_edges[:, 1], kind="stable")]
            want = _linprog(p.A, p.segment_at(0.0).target_prices, d.omega.rho, cost)
            rows, cols = p.A.nonzero()
            order = np.lexsort((cols, rows))
            W = d.omega.weights.toarray()
            assert cost @ W[rows[order], cols[order]] == pytest.approx(want, rel=1e-9)
            continue
        d0 = design_weights(without, method=method)
        np.testing.assert_allclose(d.omega.weights.toarray(), d0.omega.weights.toarray(),
                                   rtol=1e-12, atol=0)
        assert d.omega.certificate.ok == d0.omega.certificate.ok


# ----------------------------------------------------- the family in `edopt selftest`
def test_selftest_runs_the_skewed_family():
    from edopt.studies.selftest import campaign
    res = campaign(6, seed=3)
    assert res.runs.get("routes:skewed", 0) >= 8
    assert not [f for f in res.failures if f.kind == "routes:skewed"], res.failures
    assert res.worst["routes:skewed"] <= 1e-9


def test_selftest_family_catches_an_unpolished_route(monkeypatch):
    """Without the polish (the solver's raw point) the family reports the difference."""
    from edopt.design import cvxroute as C
    from edopt.studies.skewed import skewed_routes

    real = C.design

    def raw(entry, rp, solver):
        w, status, name, s = C.solve(entry, rp, solver)
        return w * (1 + 1e-6), status, name, ()
    monkeypatch.setattr(C, "design", raw)

    class Run:
        def __init__(self):
            self.failures, self.n, self.worst = [], 0, 0.0

        def count(self, kind):
            self.n += 1

        def value(self, kind, v):
            self.worst = max(self.worst, v)

        def fail(self, kind, i, msg):
            self.failures.append(msg)
    from edopt.studies.selftest import generate
    p = generate(np.random.default_rng(np.random.SeedSequence(3).spawn(6)[2]), 2)
    run = Run()
    skewed_routes(p, 2, np.random.default_rng(0), run, per_problem=3)
    assert run.n == 3 and len(run.failures) == 3 and run.worst > 1e-7
    assert all("weights differ" in m for m in run.failures)
    monkeypatch.setattr(C, "design", real)
