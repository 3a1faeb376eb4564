"""Issue 26 (trust, second round), items 1, 3 and 5: each example and a property family.

1. ``min-total`` is eq. (opti) with f = 1 and never reads the file's ``[weights] f``.
3. A tiny joint infeasibility of the coupled UG limits is ``infeasible`` (exit 1).
5. An explicit Ω at an event while a link is down puts no weight on the down link.

The independent answers are computed here (scipy's linprog, dense eigenvalues, exact
fractions), not by edopt's own routes.
"""
import json

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.optimize import linprog

from edopt import load_problem
from edopt.cli import main
from edopt.design.weights import design_graph, design_weights
from edopt.model.synth import random_strong_digraph

from conftest import PAPER


# ------------------------------------------------------------------ item 1: min-total
def _min_total_lp(A, v, lo=0.0, hi=None):
    """Σω at the optimum of min 1ᵀω s.t. (sle) on A's edges, lo <= ω <= hi (linprog, HiGHS)."""
    A = sp.csr_array(A)
    rows, cols = A.nonzero()
    m = A.shape[0]
    rho = max(abs(np.linalg.eigvals(A.toarray())))
    Aeq = np.zeros((m, len(rows)))
    Aeq[rows, np.arange(len(rows))] = v[cols]
    res = linprog(np.ones(len(rows)), A_eq=Aeq, b_eq=rho * v,
                  bounds=[(lo, hi)] * len(rows), method="highs")
    assert res.status == 0, res.message
    return res.fun


def _case1_with_f(case1_text, f):
    return case1_text.replace('objective = "min-norm"  # eq. (opti1), solved by eq. (Wm)',
                              'objective = "min-total"\nf = [' + ", ".join(map(str, f)) + "]")


@pytest.mark.parametrize("method", ["closed-form", "cvxpy"])
def test_min_total_ignores_the_files_f(write, case1_text, method):
    """Issue 26 item 1: with an f in the file, min-total is still the f = 1 optimum."""
    p0 = load_problem(PAPER / "case1.toml")
    f = [1.0 + 10.0 * k for k in range(len(p0.flex_edges))]  # skewed: a wrong route shows
    p = load_problem(write(_case1_with_f(case1_text, f)))
    assert p.weights.objective == "min-total" and p.weights.f is not None
    want = _min_total_lp(p.A, p.segment_at(0.0).target_prices)
    d = design_weights(p, method=method)
    assert d.omega.certificate.total_weight == pytest.approx(want, rel=1e-7)
    # and the same design as the file without f
    d0 = design_weights(p0, objective="min-total", method=method)
    np.testing.assert_allclose(d.omega.weights.toarray(), d0.omega.weights.toarray(), atol=1e-7)


def test_min_total_ignores_f_in_the_cli(write, case1_text, capsys):
    p0 = load_problem(PAPER / "case1.toml")
    f = [1.0 + 10.0 * k for k in range(len(p0.flex_edges))]
    path = write(_case1_with_f(case1_text, f))
    want = _min_total_lp(p0.A, p0.segment_at(0.0).target_prices)
    for method in ("closed-form", "cvxpy"):
        main(["weights", str(path), "--json", "--method", method])  # exit 1: a finding
        doc = json.loads(capsys.readouterr().out)
        assert doc["certificate"]["total_weight"] == pytest.approx(want, rel=1e-7), method


@pytest.mark.parametrize("seed", range(36))
def test_min_total_is_the_f_equal_one_lp_with_or_without_f(seed):
    """Property family: random strong digraphs, targets, bounds and an f that must be ignored."""
    rng = np.random.default_rng(2600 + seed)
    m = int(rng.integers(3, 12))
    e = random_strong_digraph(m, float(rng.uniform(1.5, 3.5)), seed=seed)
    A = sp.csr_array((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m, m))
    v = rng.uniform(0.05, 1.0, m) ** 2
    lo = float(rng.choice([0.0, 0.0, 1e-3]))
    f = rng.uniform(0.01, 100.0, A.nnz)
    want = _min_total_lp(A, v, lo=lo)
    methods = ("closed-form", "cvxpy") if seed % 3 == 0 else ("closed-form",)
    for method in methods:
        for ff in (None, f):
            d = design_graph(A, v, objective="min-total", lo=lo, f=ff, method=method)
            assert d.certificate.total_weight == pytest.approx(want, rel=1e-6, abs=1e-9), \
                (method, ff is None)
