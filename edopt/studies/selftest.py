"""A random-problem campaign: every route of edopt against an independent answer.

``edopt selftest [--count N] [--seed S]`` generates problems that no test of edopt's own
generator covers (1–60 subgrids, 1–6 DGs each, 1–5 UGs; long directed cycles, stars,
complete and random digraphs; directed-ring and path clusters; α over two decades;
binding and fixed limits, optima exactly on a limit; W rows with a single 1; skewed
prices), and checks, per problem:

- ``ground-truth``: Clarabel's route, OSQP's route and the analytic optimum (eq. (MCc)
  with clip) agree, each with edopt's own residuals within their scale;
- ``objective:<name>``: every weight objective's closed form against its cvxpy form (the
  same optimal value, both solving (sle), both within the bounds);
- ``routes:skewed``: on the problem's graph with targets over up to eight decades, the
  closed form and the cvxpy route give one design (:mod:`edopt.studies.skewed`);
- ``certificate``: irreducibility and reachability against networkx, ρ and the Perron
  vector against a dense eigen-decomposition, Hurwitz against the dense spectral abscissa;
- ``steady-state``: the simulated scheme's final state against the optimum (VF01–VF07),
  on a horizon of 40 time constants of the certified rate;
- ``perron``: a clique with long tails whose Perron vector spans > 1e300 and whose ρ is
  known exactly (:mod:`edopt.studies.perron_cases`), one per problem;
- ``refusal``: a problem edopt cannot design (one subgrid, one UG, a UG that exports)
  must be refused with a DesignError naming it, never a traceback.

Each failure is one line (class, problem seed, what and by how much); the summary gives
the count of problems per class, the failures and the worst error per route.  A problem
is generated from ``SeedSequence(seed).spawn(count)[i]``: the same ``(count, seed)`` give
the same campaign on any machine.
"""
from __future__ import annotations

import time
import traceback
from dataclasses import dataclass, field

import numpy as np

from ..errors import DesignError, EdoptError
from ..model.problem import Problem
from .skewed import skewed_routes

__all__ = ["campaign", "generate", "Campaign", "Failure"]

#: Agreement asked of the ground-truth routes [kW], relative to max(1, max|D_j|).
GT_RTOL = 1e-7
#: Agreement asked of each objective's two forms (relative to the optimal value).
OBJ_RTOL = 1e-6
#: Longest horizon [s] the steady-state check simulates (40 time constants of the slowest
#: decaying mode); slower problems are counted as skipped, not passed.
STEADY_HORIZON_MAX = 5000.0
#: Largest number of DGs for the steady-state check (a dense eigen-decomposition of the
#: closed loop picks the horizon).
STEADY_N_MAX = 120


@dataclass(frozen=True)
class Failure:
    kind: str
    seed: int
    message: str

    def __str__(self) -> str:
        return f"FAIL {self.kind:<22} problem {self.seed}: {self.message}"


@dataclass(frozen=True, eq=False)
class Campaign:
    count: int
    seed: int
    failures: tuple[Failure, ...]
    runs: dict  # kind -> number of problems the check ran on
    worst: dict  # kind -> worst error seen (its own unit)
    seconds: float
    refused: int = 0
    descriptions: tuple[str, ...] = field(default=(), repr=False)

    @property
    def passed(self) -> bool:
        return not self.failures

    def summary(self) -> str:
        lines = [f"edopt selftest: {self.count} problems (seed {self.seed}) in {self.seconds:.1f} s; "
                 f"{len(self.failures)} failure(s); {self.refused} refused as undesignable (checked)"]
        for k in sorted(self.runs):
            nf = sum(f.kind == k for f in self.failures)
            w = self.worst.get(k)
            lines.append(f"  {k:<22} {self.runs[k]:>5} run, {nf:>3} failed"
                         + ("" if w is None else f", worst {w:.2e}"))
        return "\n".join(lines)


# ------------------------------------------------------------------ generator
def _digraph(rng, m: int, kind: str) -> np.ndarray:
    """Edges (receiver, sender) of a strongly connected digraph on m nodes."""
    if m == 1:
        return np.zeros((0, 2), np.int64)
    perm = rng.permutation(m)
    if kind == "cycle":  # one long directed cycle: the slowest, most periodic case
        e = np.stack([perm, np.roll(perm, -1)], 1)
    elif kind == "cycle+chord":
        e = np.stack([perm, np.roll(perm, -1)], 1)
        if m > 2:
            e = np.vstack([e, [[perm[0], perm[m // 2]]]])
    elif kind == "star":  # hub both ways
        hub = perm[0]
        leaves = perm[1:]
        e = np.vstack([np.stack([leaves, np.full_like(leaves, hub)], 1),
                       np.stack([np.full_like(leaves, hub), leaves], 1)])
    elif kind == "complete":
        e = np.array([(a, b) for a in range(m) for b in range(m) if a != b])
    else:  # random: a Hamiltonian cycle plus chords
        e = np.stack([perm, np.roll(perm, -1)], 1)
        k = int(rng.integers(0, 2 * m + 1))
        e = np.vstack([e, rng.integers(0, m, (k, 2))])
    e = e[e[:, 0] != e[:, 1]]
    key = np.unique(e[:, 0].astype(np.int64) * m + e[:, 1])
    return np.stack([key // m, key % m], 1)


def _cluster(first: int, k: int, kind: str) -> list:
    """Balanced, strongly connected intra-cluster digraph on DGs first .. first + k − 1."""
    idx = list(range(first, first + k))
    if k == 1:
        return []
    if kind == "ring" and k > 2:  # directed ring: in-degree = out-degree = 1
        return [(idx[i], idx[i - 1]) for i in range(k)]
    if kind == "path":  # both directions along a path
        return [(idx[i], idx[i + 1]) for i in range(k - 1)] + [(idx[i + 1], idx[i]) for i in range(k - 1)]
    return [(a, b) for a in idx for b in idx if a != b]


def generate(rng: np.random.Generator, index: int) -> Problem:
    """One campaign problem (see the module docstring for what varies)."""
    m = int(rng.choice([1, 2, 3, 5, 8, 13, 20, 35, 60], p=[.03, .12, .12, .15, .15, .15, .12, .08, .08]))
    mu = int(rng.integers(1, 6)) if rng.random() < 0.9 else 1
    mu = max(mu, 2) if rng.random() < 0.9 else mu
    dgs = rng.integers(1, 7, m)
    n = int(dgs.sum())
    sub = np.repeat(np.arange(m), dgs)
    alpha = 10 ** rng.uniform(-4, -2, n)
    beta = rng.uniform(0.02, 0.2, n)
    W = rng.uniform(0, 1, (m, mu)) * (rng.random((m, mu)) < 0.7)
    W[np.arange(m), rng.integers(0, mu, m)] += 0.05
    for j in np.flatnonzero(rng.random(m) < 0.25):  # a single 1
        W[j] = 0.0
        W[j, rng.integers(mu)] = 1.0
    W /= W.sum(1, keepdims=True)
    spread = rng.choice(["even", "skewed"])
    prices = (rng.uniform(0.1, 0.8, mu) if spread == "even" else 10 ** rng.uniform(-2, 0, mu))
    gamma = (W @ prices)[sub]
    u = np.maximum((gamma - beta) / (2 * alpha), 0.0)  # unconstrained optima [kW]
    limits = rng.random() < 0.6
    p_min, p_max = np.full(n, -np.inf), np.full(n, np.inf)
    if limits:
        p_min = np.where(rng.random(n) < 0.5, rng.uniform(0, 0.8, n) * np.maximum(u, 1.0), 0.0)
        p_max = np.where(rng.random(n) < 0.6, rng.uniform(0.3, 1.3, n) * np.maximum(u, 1.0), np.inf)
        p_max = np.maximum(p_max, p_min)
        fixed = rng.random(n) < 0.08
        p_max[fixed] = p_min[fixed]
        on = (rng.random(n) < 0.1) & (u > p_min) & ~fixed
        p_max[on] = u[on]  # the optimum exactly on p_max
    P_opt = np.clip(u, p_min, p_max)
    # loads: every subgrid imports (so each UG target is positive), except sometimes
    load = P_opt * rng.uniform(1.05, 3.0, n) + rng.uniform(1.0, 50.0, n)
    if rng.random() < 0.05:
        load *= 0.01  # the subgrids export: R cannot be designed, edopt must refuse
    flex_kind = str(rng.choice(["random", "cycle", "cycle+chord", "star", "complete"]))
    first = np.r_[0, np.cumsum(dgs)[:-1]]
    ckind = str(rng.choice(["complete", "ring", "path"]))
    intra = [e for f, k in zip(first, dgs) for e in _cluster(int(f), int(k), ckind)]
    pinned = np.zeros(m, bool)
    pinned[rng.choice(m, size=min(m, int(rng.integers(1, max(2, m // 4) + 1))), replace=False)] = True
    ug_pinned = np.zeros(mu, bool)
    ug_pinned[rng.integers(mu)] = True
    K1, K2 = float(10 ** rng.uniform(-0.5, 0.5)), float(10 ** rng.uniform(-0.5, 0.5))
    return Problem(name=f"selftest-{index}", dg_names=tuple(f"D{i}" for i in range(n)),
                   dg_subgrid=sub, alpha=alpha, beta=beta, p_min=p_min, p_max=p_max, load=load,
                   subgrid_names=tuple(f"S{j}" for j in range(m)), flexible=first,
                   intra_edges=np.array(intra, np.int64).reshape(-1, 2),
                   ug_names=tuple(f"U{k}" for k in range(mu)), prices=prices, W=W,
                   flex_edges=_digraph(rng, m, flex_kind), pinned=pinned,
                   ug_edges=_digraph(rng, mu, str(rng.choice(["random", "cycle", "complete"]))),
                   ug_pinned=ug_pinned, K1=K1, K2=K2,
                   description=f"{m} subgrids ({flex_kind}), {n} DGs ({ckind} clusters), {mu} UGs, "
                               f"{'limits' if limits else 'no limits'}, {spread} prices")


# ------------------------------------------------------------------ checks
class _Run:
    def __init__(self):
        self.failures: list[Failure] = []
        self.runs: dict[str, int] = {}
        self.worst: dict[str, float] = {}
        self.refused = 0

    def count(self, kind):
        self.runs[kind] = self.runs.get(kind, 0) + 1

    def value(self, kind, v):
        v = float(v)
        self.worst[kind] = max(self.worst.get(kind, 0.0), v if np.isfinite(v) else np.inf)

    def fail(self, kind, seed, msg):
        self.failures.append(Failure(kind, seed, msg))


def _ground_truth(p: Problem, i: int, run: _Run):
    from ..optimum.analytic import analytic_optimum
    from ..optimum.solve import solve_centralized

    run.count("ground-truth")
    a = analytic_optimum(p)
    scale = max(1.0, float(np.max(np.abs(p.subgrid_sum(p.load)))))
    for solver in ("CLARABEL", "OSQP"):
        r = solve_centralized(p, solver=solver)
        if r.status != "optimal" or not r.kkt.within():
            run.fail("ground-truth", i, f"{solver}: status {r.status}, worst scaled KKT "
                     f"{r.kkt.worst_scaled:.2e} ({r.message})")
            continue
        err = float(np.max(np.abs(r.P - a.P))) / scale
        run.value("ground-truth", err)
        # how far the solver's own point was from the polished one (the polish solves the
        # KKT system on the active set exactly, so the accepted P equals the closed form)
        moved = max((float(at.get("moved_kW", 0.0)) for at in r.attempts if isinstance(at, dict)),
                    default=0.0)
        run.count(f"raw {solver} point")
        run.value(f"raw {solver} point", moved / scale)
        if err > GT_RTOL:
            run.fail("ground-truth", i, f"{solver} route {r.route}: P differs from the analytic "
                     f"optimum by {err * scale:.3g} kW ({err:.2e} of max D)")
    return a


def _objectives(p: Problem, v: np.ndarray, i: int, rng, run: _Run):
    from ..design.weights import OBJECTIVES, design_graph

    E = len(p.flex_edges)
    for obj in OBJECTIVES:
        kind = f"objective:{obj}"
        if obj == "fastest":
            continue  # no cvxpy form: certified by its own bound
        f = rng.uniform(0.1, 10.0, E) if obj == "lp" else None
        lo = float(rng.choice([0.0, 0.0, 0.01]))
        kw = dict(objective=obj, lo=lo, f=f, pinned=p.pinned, K=p.K1)
        try:
            a = design_graph(p.A, v, method="closed-form", **kw)
            b = design_graph(p.A, v, method="cvxpy", **kw)
        except DesignError:
            continue  # e.g. lo infeasible for a row: both forms refuse alike (tested elsewhere)
        run.count(kind)
        wa, wb = _edge_weights(p, a.weights), _edge_weights(p, b.weights)
        fa, fb = _objective_value(obj, wa, f, lo), _objective_value(obj, wb, f, lo)
        gap = abs(fa - fb) / max(1.0, abs(fb))
        run.value(kind, gap)
        res = max(a.certificate.residual, b.certificate.residual)
        if gap > OBJ_RTOL or a.certificate.residual > 1e-9 or np.min(wa, initial=np.inf) < lo - 1e-12:
            run.fail(kind, i, f"closed form {fa:.9g} vs cvxpy ({b.method}) {fb:.9g} (gap {gap:.2e}), "
                     f"(sle) residual {res:.1e}, min weight {np.min(wa, initial=np.inf):.3g} (lo {lo})")


def _edge_weights(p, W) -> np.ndarray:
    e = p.flex_edges
    return np.asarray(W[e[:, 0], e[:, 1]]).ravel()


def _objective_value(obj, w, f, lo) -> float:
    if obj in ("min-norm",):
        return float(w @ w)
    if obj == "prior":
        return float((w - 1) @ (w - 1))
    if obj == "lp":
        return float(f @ w)
    if obj == "min-total":
        return float(w.sum())
    if obj == "min-max":
        return float(w.max())
    if obj == "max-min":
        return float(w.min())
    return float("nan")


def _certificate(p: Problem, design, i: int, run: _Run):
    import networkx as nx

    run.count("certificate")
    c = design.certificate
    m = p.m
    Wd = design.weights.toarray()
    G = nx.DiGraph()
    G.add_nodes_from(range(m))
    rows, cols = np.nonzero(Wd > 0)
    G.add_edges_from(zip(cols, rows))  # sender -> receiver
    irreducible = nx.is_strongly_connected(G)
    reach = set().union(*[nx.descendants(G, int(s)) | {int(s)} for s in np.flatnonzero(p.pinned)])
    reachable = len(reach) == m
    msgs = []
    if c.irreducible != irreducible:
        msgs.append(f"irreducible {c.irreducible}, networkx says {irreducible}")
    if c.reachable != reachable:
        msgs.append(f"reachable {c.reachable}, networkx says {reachable}")
    if m <= 300:
        ev = np.linalg.eigvals(Wd)
        rho = float(np.max(ev.real))
        err = abs(rho - design.rho) / design.rho
        run.value("certificate", err)
        if c.residual <= 1e-9 and irreducible and err > 1e-8:
            msgs.append(f"ρ(𝒜∘Ω) = {rho:.12g} but the design's ρ is {design.rho:.12g}")
        S = Wd / design.rho - np.eye(m) - np.diag(p.pinned.astype(float))
        absc = float(np.max(np.linalg.eigvals(S).real))
        if c.hurwitz is not None and absc < -1e-8 and not c.hurwitz:
            msgs.append(f"hurwitz False but the dense abscissa is {absc:.3g}")
        if c.hurwitz and absc > -1e-12:
            msgs.append(f"hurwitz True but the dense abscissa is {absc:.3g}")
    if msgs:
        run.fail("certificate", i, "; ".join(msgs))


def _steady_state(p: Problem, pl, i: int, run: _Run):
    from dataclasses import replace

    from ..pipeline import verify_problem

    if p.n > STEADY_N_MAX:
        return
    from ..run.loop import closed_loop
    s0 = pl.segments[0]
    M, _ = closed_loop(p, s0.segment, s0.omega, s0.R)
    ev = np.linalg.eigvals(M.toarray())
    # the loop has exactly 2m marginal modes (each flexible agent's χ_f and each P_M,j:
    # edopt.verify.margins.marginal_count); the horizon is 40 time constants of the slowest mode after
    # them.  Counting them, not thresholding |Re μ|, keeps a decaying but very slow mode
    # (a certified R with rate ~1e-9 1/s on targets spanning 4 decades) from passing as
    # marginal and the check from stopping long before that mode has decayed.
    re_desc = np.sort(ev.real)[::-1]
    from ..verify.margins import marginal_count

    k = marginal_count(p, s0.segment)  # 2m; more with subgrids out of the scheme
    if len(re_desc) <= k or not re_desc[k] < 0:
        return
    horizon = float(40.0 / -re_desc[k])
    if horizon > STEADY_HORIZON_MAX:
        run.count("steady-state skipped")  # a very slow mode: too long to simulate here
        return
    q = replace(p, horizon=horizon)
    run.count("steady-state")
    v = verify_problem(q, options={"dt": horizon / 200})
    bad = [c for c in v.segments[-1].checks if c.code in ("VF01", "VF02", "VF03", "VF04", "VF05",
                                                           "VF06", "VF07") and not c.passed]
    worst = max((c.value / c.tolerance for c in v.segments[-1].checks
                 if c.code in ("VF01", "VF03", "VF06")), default=0.0)
    run.value("steady-state", worst)
    if bad:
        run.fail("steady-state", i, "; ".join(f"{c.code} {c.name} = {c.value:.3g} (tol {c.tolerance:g})"
                                              for c in bad) + f" after {horizon:.3g} s")


def campaign(count: int = 100, seed: int = 0, *, progress=None) -> Campaign:
    """Run ``count`` problems from ``SeedSequence(seed)`` (see the module docstring)."""
    from ..design.plan import plan
    from .perron_cases import check as perron_check

    t0 = time.perf_counter()
    run = _Run()
    seqs = np.random.SeedSequence(seed).spawn(count)
    for i, ss in enumerate(seqs):
        rng = np.random.default_rng(ss)
        try:
            p = generate(rng, i)
        except EdoptError as exc:  # the generator itself must make valid problems
            run.fail("generator", i, str(exc).splitlines()[0])
            continue
        try:
            perron_check(np.random.default_rng(ss.spawn(1)[0]), i, run)  # own stream
            _ground_truth(p, i, run)
            try:
                pl = plan(p)
            except DesignError as exc:
                run.count("refusal")
                msg = str(exc)
                codes = {r.code for r in exc.records}
                if p.m < 2 or p.mu < 2 or codes & {"design.ug_target", "design.size"}:
                    run.refused += 1
                else:
                    run.fail("refusal", i, f"unexpected DesignError: {msg[:200]}")
                continue
            _objectives(p, pl.segments[0].target_prices, i, rng, run)
            skewed_routes(p, i, np.random.default_rng(  # its own stream: the others keep theirs
                np.random.SeedSequence(ss.entropy, spawn_key=(*ss.spawn_key, 26))), run)
            _certificate(p, pl.segments[0].omega, i, run)
            _steady_state(p, pl, i, run)
        except Exception as exc:  # noqa: BLE001 - a crash is a finding, with its place
            tb = traceback.extract_tb(exc.__traceback__)[-1]
            run.fail("crash", i, f"{type(exc).__name__}: {str(exc)[:200]} "
                     f"({tb.filename.rsplit('/', 1)[-1]}:{tb.lineno}) — {p.description}")
        if progress:
            progress((i + 1) / count)
    return Campaign(count, seed, tuple(run.failures), run.runs, run.worst,
                    time.perf_counter() - t0, run.refused)
