"""Issue 26 (trust, second round), items 1, 3 and 5: each example and a property family.

1. ``min-total`` is eq. (opti) with f = 1 and never reads the file's ``[weights] f``.
3. A tiny joint infeasibility of the coupled UG limits is ``infeasible`` (exit 1).
5. An explicit Ω at an event while a link is down puts no weight on the down link.

The independent answers are computed here (scipy's linprog, dense eigenvalues, exact
fractions), not by edopt's own routes.
"""
import json
from fractions import Fraction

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


# ------------------------------------------------------- item 3: a tiny joint infeasibility
def _one_subgrid(u0_min, u1_max, W=(0.5, 0.5), load=100.0, p_lim=(-np.inf, np.inf),
                 pm=(-np.inf, np.inf)):
    """One subgrid (one DG) feeding two UGs by W: P_UG,0 = W_0·P_M and P_UG,1 = W_1·P_M."""
    from edopt.model.problem import Problem
    return Problem(name="gap", dg_names=("A",), dg_subgrid=[0], alpha=[0.01], beta=[0.1],
                   p_min=[p_lim[0]], p_max=[p_lim[1]], load=[load], subgrid_names=("S",),
                   flexible=[0], intra_edges=np.zeros((0, 2)), ug_names=("U0", "U1"),
                   prices=[0.3, 0.3], W=[list(W)], flex_edges=np.zeros((0, 2)), pinned=[True],
                   ug_edges=[(0, 1), (1, 0)], ug_pinned=[True, False],
                   pm_min=np.array([pm[0]]), pm_max=np.array([pm[1]]),
                   ug_min=np.array([u0_min, -np.inf]), ug_max=np.array([np.inf, u1_max]))


def _exactly_infeasible(p) -> bool:
    """The independent answer: the intersection of P_M's intervals, in fractions."""
    lo, hi = Fraction(-10**30), Fraction(10**30)
    W = p.segment_at(0.0).W[0]
    D = Fraction(float(p.load[0]))
    for a, z in ((p.pm_min[0], p.pm_max[0]),
                 (D - Fraction(p.p_max[0]) if np.isfinite(p.p_max[0]) else -np.inf,
                  D - Fraction(p.p_min[0]) if np.isfinite(p.p_min[0]) else np.inf)):
        lo = max(lo, Fraction(a)) if np.isfinite(float(a)) else lo
        hi = min(hi, Fraction(z)) if np.isfinite(float(z)) else hi
    lo = max(lo, Fraction(float(p.ug_min[0])) / Fraction(float(W[0])))
    hi = min(hi, Fraction(float(p.ug_max[1])) / Fraction(float(W[1])))
    return lo > hi


def test_the_issues_tiny_joint_infeasibility_is_infeasible(tmp_path, capsys):
    """Issue 26 item 3: infeasible by 9e-8 kW; was `optimal_inaccurate` with exit 0."""
    from edopt.model.write import write_problem
    from edopt.optimum.solve import solve_centralized
    p = _one_subgrid(900.000000045, 899.999999955)
    r = solve_centralized(p)
    assert r.status == "infeasible" and r.route == "infeasibility certificate"
    assert "'U0'" in r.message and "'U1'" in r.message and "cannot be met together" in r.message
    assert "900.000000045" in r.message and "899.999999955" in r.message
    assert "infeasible by 9e-08 kW" in r.message
    path = tmp_path / "gap.toml"
    write_problem(p, path)
    for solver in ("CLARABEL", "OSQP", "HIGHS", "analytic"):
        rc = main(["solve", str(path), "--json", "--solver", solver])
        out, err = capsys.readouterr()
        if solver == "analytic":  # no closed form with coupled limits: a clear error
            assert rc in (1, 2) and "Traceback" not in err
            continue
        assert rc == 1 and json.loads(out)["status"] == "infeasible", solver


@pytest.mark.parametrize("rel", [1e-12, 1e-11, 1e-10, 1e-9, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3])
@pytest.mark.parametrize("side", [+1, -1])
def test_joint_ug_gaps_across_scales(rel, side):
    """Property family: gaps from 1e-12 to 1e-3 of the scale, both sides, random W and
    scale; infeasible exactly when the interval intersection (in fractions) is empty."""
    from edopt.optimum.solve import solve_centralized
    rng = np.random.default_rng(int(rel ** -0.5) + (side > 0))
    w0 = float(rng.uniform(0.1, 0.9))
    scale = float(10 ** rng.uniform(0, 4))
    x = scale / w0  # P_M at which U0 = scale
    gap = side * rel * scale  # > 0: infeasible by gap kW in U0's terms
    u0_min = scale + gap / 2
    u1_max = (1 - w0) * (x - gap / 2 / w0)
    p = _one_subgrid(u0_min, u1_max, W=(w0, 1 - w0), load=float(rng.uniform(0, 2 * x)))
    want = _exactly_infeasible(p)
    assert want == (side > 0)  # the data's floats keep the sign of the gap
    r = solve_centralized(p)
    if want:
        assert r.status == "infeasible" and "cannot be met together" in r.message
    else:
        assert r.status == "optimal", (r.status, r.message)
        Pug = p.segment_at(0.0).W.T @ r.P_M
        assert Pug[0] >= u0_min - 1e-9 * scale and Pug[1] <= u1_max + 1e-9 * scale


def test_solve_exits_1_for_optimal_inaccurate(monkeypatch, capsys):
    """`solve --help` promises exit 1 for any status other than optimal."""
    from dataclasses import replace
    import edopt.optimum.solve as S
    real = S.solve_centralized
    monkeypatch.setattr(S, "solve_centralized", lambda *a, **k: replace(
        real(*a, **k), status="optimal_inaccurate", message="no route met the tolerance"))
    case = str(PAPER / "case1.toml")
    assert main(["solve", case, "--json", "--solver", "CLARABEL"]) == 1
    assert json.loads(capsys.readouterr().out)["status"] == "optimal_inaccurate"
    assert main(["solve", case, "--solver", "CLARABEL"]) == 1
    assert "no route met the tolerance" in capsys.readouterr().out
    monkeypatch.undo()
    assert main(["solve", case, "--json", "--solver", "CLARABEL"]) == 0


@pytest.mark.parametrize("seed", range(24))
def test_joint_gaps_with_two_subgrids_and_dg_limits(seed):
    """Property family: two subgrids sharing two UGs (one component, W rows random), DG
    limits bounding P_M, and U0 >= a, U1 <= b a relative gap 1e-12 … 1e-3 apart, on
    either side; U0 = U1 always, so the exact answer is a <= b (in fractions)."""
    from edopt.model.problem import Problem
    from edopt.optimum.solve import solve_centralized
    rng = np.random.default_rng(7100 + seed)
    rel = 10.0 ** -float(rng.integers(3, 13))
    side = 1 if seed % 2 else -1
    W = np.array([[0.5, 0.5], [0.5, 0.5]])  # U0 = U1 = (P_M,A + P_M,B)/2
    cap = float(10 ** rng.uniform(1, 3))
    # P_M,j = 100 − P_j in [100 − cap, 100 + cap]: U ranges over [100 − cap, 100 + cap]
    u = float(rng.uniform(100 - cap, 100 + cap))
    gap = side * rel * max(abs(u), 1.0)
    p = Problem(name="gap2", dg_names=("A", "B"), dg_subgrid=[0, 1], alpha=[0.01, 0.01],
                beta=[0.1, 0.1], p_min=[-cap] * 2, p_max=[cap] * 2, load=[100.0, 100.0],
                subgrid_names=("SA", "SB"), flexible=[0, 1], intra_edges=np.zeros((0, 2)),
                ug_names=("U0", "U1"), prices=[0.3, 0.3], W=W.tolist(),
                flex_edges=[(0, 1), (1, 0)], pinned=[True, False], ug_edges=[(0, 1), (1, 0)],
                ug_pinned=[True, False], ug_min=np.array([u + gap / 2, -np.inf]),
                ug_max=np.array([np.inf, u - gap / 2]))
    # exact answer: U0 = U1 = U, so feasible iff ug_min0 <= ug_max1 (both inside the range)
    want = Fraction(float(p.ug_min[0])) > Fraction(float(p.ug_max[1]))
    assert want == (side > 0)
    r = solve_centralized(p)
    assert r.status == ("infeasible" if want else "optimal"), (rel, side, r.message)


# ------------------------------------------- item 5: an explicit Ω while a link is down
EDGES = [("SG1", "SG3"), ("SG2", "SG1"), ("SG2", "SG4"), ("SG3", "SG4"), ("SG3", "SG7"),
         ("SG4", "SG8"), ("SG5", "SG1"), ("SG6", "SG2"), ("SG6", "SG5"), ("SG7", "SG5"),
         ("SG7", "SG8"), ("SG8", "SG6")]  # case1's flexible_edges, [receiver, sender]


def _matrix(Om) -> str:
    return "[" + ", ".join("[" + ", ".join(repr(float(x)) for x in r) + "]" for r in Om) + "]"


def _explicit_while_down(case1_text, down, Om, *, drop_edge=False):
    """case1; at 300 s link ``down`` fails (rule fixed); at 600 s an explicit Ω.

    ``drop_edge``: the reference, whose graph has no such edge at all (the event at 300 s
    changes nothing), and whose explicit Ω has 0 there."""
    text = case1_text
    event = f'link_down = [["{down[0]}", "{down[1]}"]]\n'
    if drop_edge:
        old = f'["{down[0]}", "{down[1]}"]'
        text = text.replace(old + ", ", "", 1) if old + ", " in text else text.replace(", " + old, "", 1)
        event = "load_scale = 1.0\n"
    return text + f"""
[[event]]
time = 300.0
{event}weights = "fixed"

[[event]]
time = 600.0
weights = "explicit"
omega = {_matrix(Om)}
"""


def _segment2(write, text, name, h=0.25):
    """The problem, its plan's segment at 700 s, and its margins there (free and at h)."""
    from edopt.design.plan import plan
    from edopt.verify.margins import margins
    p = load_problem(write(text, name))
    pl = plan(p, ground_truth=False)
    return (p, pl.segments[2], margins(p, pl, at=700.0).segments[0],
            margins(p, pl, sample=h, at=700.0).segments[0])


def _check_down_link(write, case1_text, down, Om):
    names = load_problem(PAPER / "case1.toml").subgrid_names
    i, j = names.index(down[0]), names.index(down[1])
    p, seg, free, mg = _segment2(write, _explicit_while_down(case1_text, down, Om), "down.toml")
    W = seg.omega.weights.toarray()
    assert W[i, j] == 0.0  # no weight on the down link, in the plan every consumer reads
    keep = Om.copy()
    keep[i, j] = 0.0
    A_in_force = p.adjacency(p.segment_at(700.0))[0].toarray()
    np.testing.assert_array_equal(W, A_in_force * keep)
    from scipy.sparse.csgraph import connected_components
    if connected_components(A_in_force, connection="strong")[0] > 1:
        return seg  # no file can have that graph (the Lemma needs it strongly connected)
    # the reference: the same explicit Ω on a graph that never had the link
    _, ref_seg, ref_free, ref = _segment2(
        write, _explicit_while_down(case1_text, down, keep, drop_edge=True), "ref.toml")
    np.testing.assert_array_equal(ref_seg.omega.weights.toarray(), W)
    assert seg.omega.rho == ref_seg.omega.rho  # ρ of the graph in force
    assert free.max_step == pytest.approx(ref_free.max_step, rel=1e-12, abs=1e-15)
    assert mg.rate == pytest.approx(ref.rate, rel=1e-12, abs=1e-15)
    for key in ("residual", "irreducible", "edges_used", "ok"):
        assert getattr(seg.omega.certificate, key) == pytest.approx(
            getattr(ref_seg.omega.certificate, key), abs=1e-12), key
    return seg


def test_explicit_omega_while_a_link_is_down_has_no_weight_on_it(write, case1_text, capsys):
    """Issue 26 item 5: the down link's weight was kept (report, margins); now it is 0 and
    margins' rate is the one on the graph in force."""
    from edopt.design.plan import plan
    p0 = load_problem(PAPER / "case1.toml")
    Om = plan(p0, ground_truth=False).segments[0].omega.weights.toarray()
    Om = Om * np.linspace(0.6, 1.4, Om.size).reshape(Om.shape)  # not the design: ρ matters
    seg = _check_down_link(write, case1_text, ("SG3", "SG4"), Om)
    (d,) = [d for d in seg.decisions if d.graph == "omega"]
    assert d.action == "given" and "'SG3'←'SG4'" in d.reason and "not in force" in d.reason
    path = write(_explicit_while_down(case1_text, ("SG3", "SG4"), Om), "cli.toml")
    assert main(["margins", str(path), "--at", "700", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["segments"][0]["index"] == 2


@pytest.mark.parametrize("k", range(2 * len(EDGES)))
def test_explicit_omega_on_every_down_link(write, case1_text, k):
    """Property family: each of case1's 12 links down in turn, two random explicit Ω each;
    where the graph in force is strongly connected, margins equal those of a file whose
    graph never had the link."""
    from edopt.design.plan import plan
    rng = np.random.default_rng(5500 + k)
    p0 = load_problem(PAPER / "case1.toml")
    Om = plan(p0, ground_truth=False).segments[0].omega.weights.toarray()
    Om = Om * rng.uniform(0.3, 3.0, Om.shape)
    _check_down_link(write, case1_text, EDGES[k % len(EDGES)], Om)
