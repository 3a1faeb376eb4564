"""Problems from Python (Problem.build with networkx) and back to TOML (write_problem)."""
import dataclasses

import networkx as nx
import numpy as np
import pytest

from edopt import Event, Problem, ProblemError, WeightSpec, load_problem, write_problem
from edopt.model.synth import random_problem

from conftest import ALL_PROBLEMS, PAPER, ROOT
from test_problem import A_PAPER, G_PAPER


def _fields(p) -> dict:
    """Every array and value of a problem, its events, initial state and segments."""
    out = {}

    def add(prefix, obj):
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if dataclasses.is_dataclass(v):
                add(f"{prefix}{f.name}.", v)
            elif isinstance(v, tuple) and v and dataclasses.is_dataclass(v[0]):
                for k, e in enumerate(v):
                    add(f"{prefix}{f.name}[{k}].", e)
            else:
                out[prefix + f.name] = v
    add("", p)
    for k, s in enumerate(p.segments):
        add(f"segment[{k}].", s)
    return out


def assert_identical(p, q):
    a, b = _fields(p), _fields(q)
    assert a.keys() == b.keys()
    for k in a:
        x, y = a[k], b[k]
        if x is None or y is None:
            assert x is None and y is None, k
        elif isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert np.asarray(x).dtype == np.asarray(y).dtype, k
            np.testing.assert_array_equal(x, y, err_msg=k)  # bit for bit, NaN-free
        else:
            assert x == y, k


@pytest.mark.parametrize("path", ALL_PROBLEMS, ids=lambda p: p.stem)
def test_load_write_load_is_identical(path, tmp_path):
    p = load_problem(path)
    out = tmp_path / "sub" / f"{path.stem}.toml"
    write_problem(p, out)
    assert_identical(p, load_problem(out))
    assert not [f for f in out.parent.iterdir() if f.name.startswith(".")]  # no temp left


def test_round_trip_of_everything_the_schema_holds(write, case1_text, tmp_path):
    """Infinite limits, coupled limits, explicit weights, an initial state, every event kind."""
    text = case1_text.replace("p_max = 120.0", "p_max = inf", 3).replace(
        "p_min = 0.0", "p_min = -inf", 2).replace(
        'name = "SG2"\nflexible', 'name = "SG2"\npm_max = 350.5\nflexible', 1).replace(
        'objective = "min-norm"  # eq. (opti1), solved by eq. (Wm)',
        'objective = "lp"\nlo = 0.01\nhi = 7.5\nf = [' + ", ".join(
            str(0.1 * k) for k in range(12)) + "]")
    text += """
[initial]
chi = [""" + ", ".join(["0.5"] * 32) + """]

[[event]]
time = 300.0
load_scale = 1.5
weights = "redesign"

[[event]]
time = 600.0
loads = {"SG1.DG1" = 10.0}
prices = [0.2, 0.4, 1e-3]
weights = "explicit"
R = [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]
"""
    p = load_problem(write(text))
    assert p.p_max[0] == np.inf and p.p_min[1] == -np.inf and p.pm_max[1] == 350.5
    write_problem(p, tmp_path / "rt.toml")
    q = load_problem(tmp_path / "rt.toml")
    assert_identical(p, q)
    write_problem(q, tmp_path / "rt2.toml")  # and the text is a fixed point
    assert (tmp_path / "rt.toml").read_text() == (tmp_path / "rt2.toml").read_text()


def test_random_problem_round_trips(tmp_path):
    for p in (random_problem(7, dgs=3, mu=4, seed=5, limits=True),
              random_problem(2, dgs=1, mu=2, seed=1)):
        write_problem(p, tmp_path / "r.toml")
        assert_identical(p, load_problem(tmp_path / "r.toml"))


def test_names_are_escaped(tmp_path):
    p = random_problem(2, dgs=2, mu=2, seed=0)
    odd = ('S "quoted"', "S\\back\tslash")
    q = dataclasses.replace(p, subgrid_names=odd, description='line1\nline2 "x" é',
                            initial=None)
    write_problem(q, tmp_path / "o.toml")
    r = load_problem(tmp_path / "o.toml")
    assert r.subgrid_names == odd and r.description == q.description


# ------------------------------------------------------------------ Problem.build
def _case1_graphs(p):
    """networkx digraphs of a loaded problem: edge u -> v where v hears u."""
    nm = p.subgrid_names
    clusters = {}
    for j, s in enumerate(nm):
        g = nx.DiGraph()
        members = [p.dg_names[i] for i in np.flatnonzero(p.dg_subgrid == j)]
        g.add_nodes_from(members)
        g.add_edges_from((p.dg_names[snd], p.dg_names[rcv]) for rcv, snd in p.intra_edges
                         if p.dg_names[rcv] in members)
        clusters[s] = g
    return clusters


def test_build_case1_from_networkx_equals_the_file():
    p = load_problem(PAPER / "case1.toml")
    sg, ug = p.subgrid_names, p.ug_names
    # 𝒜 and G straight from the paper's matrices: a_ij = 1 means i hears j, so j -> i
    A = nx.DiGraph([(sg[j], sg[i]) for i, j in zip(*np.nonzero(A_PAPER))])
    G = nx.DiGraph([(ug[j], ug[i]) for i, j in zip(*np.nonzero(G_PAPER))])
    b = Problem.build(
        p.name, description=p.description, clusters=_case1_graphs(p),
        flexible={s: p.dg_names[p.flexible[j]] for j, s in enumerate(sg)},
        alpha=p.alpha, beta=dict(zip(p.dg_names, p.beta)), load=p.load, p_min=p.p_min,
        p_max=p.p_max, prices=dict(zip(ug, p.prices)), W=p.W, flexible_graph=A, ug_graph=G,
        pinned=["SG1"], ug_pinned=["UG1"], weights=p.weights, horizon=p.horizon)
    np.testing.assert_array_equal(b.A.toarray(), A_PAPER)
    np.testing.assert_array_equal(b.G.toarray(), G_PAPER)
    np.testing.assert_array_equal(b.L.toarray(), p.L.toarray())
    # the same edge set; the file lists 𝒜 row by row, networkx in insertion order
    for f in ("alpha", "beta", "load", "p_min", "p_max", "W", "prices", "pinned", "ug_pinned",
              "flexible", "dg_subgrid"):
        np.testing.assert_array_equal(getattr(b, f), getattr(p, f), err_msg=f)
    assert b.dg_names == p.dg_names and b.subgrid_names == sg and b.ug_names == ug


def test_build_undirected_and_events_then_write(tmp_path):
    cl = {"S1": nx.complete_graph(["a", "b", "c"], nx.DiGraph),
          "S2": nx.path_graph(["d", "e"])}  # undirected: both ways
    p = Problem.build("demo", clusters=cl, flexible={"S1": "a", "S2": "e"},
                      alpha=np.full(5, 0.004), beta=np.linspace(0.1, 0.14, 5),
                      load={"a": 90.0, "d": 120.0}, prices={"U1": 0.2, "U2": 0.5},
                      W=[[0.5, 0.5], [0.2, 0.8]], p_max={"b": 30.0},
                      flexible_graph=nx.Graph([("S1", "S2")]),
                      ug_graph=nx.DiGraph([("U1", "U2"), ("U2", "U1")]),
                      pinned=["S2"], ug_pinned=["U2"], weights=WeightSpec(objective="min-max"),
                      events=[Event(time=500.0, prices=np.array([0.3, 0.4]),
                                    weights="redesign")])
    assert sorted(map(tuple, p.intra_edges[p.dg_subgrid[p.intra_edges[:, 0]] == 1])) == \
        [(3, 4), (4, 3)]
    np.testing.assert_array_equal(p.load, [90, 0, 0, 120, 0])
    np.testing.assert_array_equal(p.p_max, [np.inf, 30, np.inf, np.inf, np.inf])
    assert p.flexible.tolist() == [0, 4] and p.pinned.tolist() == [False, True]
    assert p.diagnose() == ()
    write_problem(p, tmp_path / "demo.toml")
    assert_identical(p, load_problem(tmp_path / "demo.toml"))


def test_build_reports_every_bad_name():
    cl = {"S1": nx.DiGraph([("a", "b"), ("b", "a")]), "S2": nx.DiGraph([("c", "d"), ("d", "c")])}
    with pytest.raises(ProblemError) as info:
        Problem.build("bad", clusters=cl, flexible={"S1": "a", "S2": "a"}, alpha=np.ones(4),
                      beta=np.ones(4), prices={"U1": 0.2, "U2": 0.3}, W=np.full((2, 2), 0.5),
                      flexible_graph=nx.DiGraph([("S1", "S9"), ("S2", "S1")]),
                      ug_graph=nx.DiGraph([("U1", "U2"), ("U2", "U1")]),
                      pinned=["S3"], ug_pinned=["U1"], load={"zz": 1.0})
    msg = str(info.value)
    assert "flexible['S2']: 'a' is not a DG of subgrid 'S2'" in msg
    assert "flexible_graph: edge 'S1' -> 'S9' names unknown subgrid 'S9'" in msg
    assert "pinned: unknown name 'S3'" in msg and "load: unknown name 'zz'" in msg


def test_infinite_limits_accepted_and_nan_rejected(write):
    case1_text = (ROOT / "problems" / "limits" / "case1-limited.toml").read_text()
    p = load_problem(write(case1_text.replace("p_max = 120.0", "p_max = inf").replace(
        "p_min = 0.0", "p_min = -inf")))
    assert np.all(p.p_max == np.inf) and np.all(p.p_min == -np.inf) and not p.has_dg_limits
    for bad, rule in (("p_max = -inf", "p_max: must be finite or inf, found -inf"),
                      ("p_min = inf", "p_min: must be finite or -inf, found inf"),
                      ("p_max = nan", "p_max: must be finite or inf, found nan")):
        field, val = bad.split(" = ")
        old = "p_max = 120.0" if field == "p_max" else "p_min = 0.0"
        with pytest.raises(ProblemError, match=rule.replace("(", r"\(")):
            load_problem(write(case1_text.replace(old, bad, 1)))
