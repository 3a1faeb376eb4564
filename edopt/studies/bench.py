"""``edopt bench``: side-by-side timings against baselines run in the same process.

Every figure is the median of ``repeat`` (default 5) timed runs after one untimed warm-up,
and every speed ratio compares two routes on the same input in the same run.  Accuracy
is printed beside each time (a fast wrong answer does not count).  No test asserts a
time: the tests run ``--quick`` with one repetition and check the output's structure.
"""
from __future__ import annotations

import os
import time
import tracemalloc
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from .bench_more import bench_day, bench_robust, bench_sampled, bench_saturated
from .benchgoals import goals_markdown
from .benchcore import PROBLEMS_DIR, SLOW_SINGLE_RUN, Row, bench_graph, machine, timed, timed_together

__all__ = ["Row", "run_bench", "write_markdown", "SIZES", "machine"]


#: Problem sizes per mode.  ``paper``: also simulate the paper's Case 1 (its clipped loop
#: takes LSODA ~2 s a run; left out of ``--quick``, which must stay near half a minute).
SIZES = {
    "quick": {"pinv": [8, 100], "design": [10_000], "objectives": [200],
              "centralized": [32, 1000], "simulate": [20], "paper": False,
              "fastest": [1000], "fastest_slsqp": [20], "robust": [8], "day": ()},
    "full": {"pinv": [8, 100, 500, 1000], "design": [10_000, 100_000, 1_000_000],
             "objectives": [1000, 10_000], "centralized": [32, 1000, 10_000, 100_000],
             "simulate": [1000, 10_000], "paper": True,
             "fastest": [100_000, 1_000_000], "fastest_slsqp": [50],  # 10^6: ~90 s CPU (issue 30)
             # the dense search at 200 agents takes ~6 min (robust-step) and more (fastest-sampled)
             "robust": [20, 100, 1000, 10_000], "day": ("paper-day", "synth100-day")},
}


def _bench_weights(sizes, repeat, rows, log):
    from ..design.lemma import min_norm_pinv
    from ..design.spectra import RHO_TOL
    from ..design.weights import design_graph, min_norm, spectral_radius

    for m in sizes["pinv"]:
        A = bench_graph(m)
        v = np.random.default_rng(m).uniform(0.1, 1.0, m)
        rho = spectral_radius(A).rho
        Ad = A.toarray()
        tracemalloc.start()
        W_dense = min_norm_pinv(Ad, v, rho)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        td, nd, W_dense = timed(lambda: min_norm_pinv(Ad, v, rho), repeat)
        tc, nc, W = timed(lambda: min_norm(A, v, rho), repeat)
        ts, ns, d = timed(lambda: design_graph(A, v, rho=rho, eig_check=False), repeat)
        diff = float(np.abs(W.toarray() - W_dense).max())
        new = [Row("weights: min-norm Ω", m, "paper pinv (eq. Wm, dense)", td, nd,
                   f"peak {peak / 2**20:.1f} MiB", note="baseline"),
               Row("weights: min-norm Ω", m, "edopt closed form (sparse)", tc, nc,
                   f"max |Δω| vs pinv {diff:.1e}", td / tc),
               Row("weights: min-norm Ω", m, "edopt closed form + checks + certificate", ts, ns,
                   f"residual {d.certificate.residual:.1e}", td / ts)]
        for r in new:
            rows.append(r)
            log(r)
    for m in sizes["design"]:
        A = bench_graph(m)
        v = np.random.default_rng(m).uniform(0.1, 1.0, m)
        x1 = np.ones(m)
        tm, nm, _ = timed(lambda: A @ x1, max(repeat, 10))
        tb, nb, (bare_rho, bare_it) = timed(lambda: _bare_power(A, RHO_TOL), min(repeat, 3))
        tr, nr, root = timed(lambda: spectral_radius(A), min(repeat, 3))
        tm2, nm2, _ = timed(lambda: A @ x1, max(repeat, 10))  # the unit on both sides of
        tm, nm = 0.5 * (tm + tm2), nm + nm2  # the routes: a load change moves all three
        rho = root.rho
        ts, ns, d = timed(lambda: design_graph(A, v, rho=rho, eig_check=False), repeat)
        ta, na, da = timed(lambda: design_graph(A, v), min(repeat, 3))
        c = d.certificate
        rows.append(Row("weights: ρ(𝒜) (power iteration, CW bracket)", m, "one sparse mat-vec",
                        tm, nm, f"|E| = {A.nnz}",
                        note="baseline: the floor's unit (timed before and after the routes)"))
        rows.append(Row("weights: ρ(𝒜) (power iteration, CW bracket)", m,
                        "bare power iteration (numpy, same stopping rule)", tb, nb,
                        f"ρ = {bare_rho:.6f}, {bare_it} mat-vecs = {tb / tm:.0f} mat-vecs' worth",
                        note="baseline"))
        rows.append(Row("weights: ρ(𝒜) (power iteration, CW bracket)", m, "edopt", tr, nr,
                        f"ρ = {rho:.6f}, width {root.width:.1e}, converged {root.converged}, "
                        f"{root.matvecs} mat-vecs = {tr / tm:.0f} mat-vecs' worth", tb / tr,
                        note=f"products on a 32-bit-index copy; the unit stays A @ x on A as "
                             f"given ({A.indices.dtype} indices)"))
        rows.append(Row("weights: min-norm design + certificate", m, "edopt", ts, ns,
                        f"residual {c.residual:.1e}, min ω {c.min_weight:.2e}, strongly connected {c.irreducible}"))
        rows.append(Row("weights: design + certificate + ρ (defaults)", m, "edopt", ta, na,
                        f"ρ converged {da.certificate.rho_converged}, Hurwitz "
                        f"{da.certificate.hurwitz} ({da.certificate.hurwitz_route}), dense check "
                        f"{da.certificate.abscissa is not None}"))
        for r in rows[-5:]:
            log(r)


def _bare_power(A, tol):
    """Plain power iteration x ← Ax/max, stopped by the Collatz–Wielandt bracket at every
    step (an independent ten lines: the floor edopt's route is measured against)."""
    x = np.ones(A.shape[0])
    for it in range(1, 10_000):
        y = A @ x
        r = y / x
        lo, hi = r.min(), r.max()
        if hi - lo <= tol * hi:
            return 0.5 * (lo + hi), it
        x = y / y.max()
    return 0.5 * (lo + hi), it


def _bench_objectives(sizes, repeat, rows, log):
    from ..design.weights import OBJECTIVES, design_graph, spectral_radius

    for m in sizes["objectives"]:
        A = bench_graph(m)
        v = np.random.default_rng(m).uniform(0.1, 1.0, m)
        rho = spectral_radius(A).rho
        f = np.random.default_rng(0).uniform(0.5, 2.0, A.nnz)
        for obj, kind in OBJECTIVES.items():
            kw = dict(objective=obj, rho=rho, f=f if obj == "lp" else None, lo=0.01, eig_check=False)
            tc, nc, dc = timed(lambda: design_graph(A, v, **kw), repeat)
            solvers = ["CLARABEL", "OSQP" if kind == "QP" else "HIGHS"]
            base = None
            for solver in solvers:
                tv, nv, dv = timed(lambda: design_graph(A, v, method="cvxpy", solver=solver, **kw), repeat)
                rows.append(Row(f"objective {obj} ({kind})", m, f"cvxpy + {solver}", tv, nv,
                                f"residual {dv.certificate.residual:.1e}, "
                                f"Σω {dv.certificate.total_weight:.6g}", note="baseline"))
                log(rows[-1])
                base = tv if base is None else base
            rows.append(Row(f"objective {obj} ({kind})", m, "edopt closed form", tc, nc,
                            f"residual {dc.certificate.residual:.1e}, Σω {dc.certificate.total_weight:.6g}",
                            base / tc))
            log(rows[-1])


#: Wall-clock budget of the SLSQP baseline of ``fastest`` [s]: it stops there (or at its
#: iteration limit) and its rate so far is reported.
SLSQP_BUDGET = 30.0


def _fastest_case(m):
    """The ``fastest`` benchmark input: random strongly connected digraph (~3 in-edges per
    row), v ~ U(0.1, 1), about 5 % of the agents pinned (agent 0 always)."""
    from ..design.weights import spectral_radius

    A = bench_graph(m)
    rng = np.random.default_rng(m)
    v = rng.uniform(0.1, 1.0, m)
    pinned = rng.random(m) < 0.05
    pinned[0] = True
    return A, v, spectral_radius(A).rho, pinned


def _slsqp_fastest(A, v, rho, pinned, lo, w0, *, budget=SLSQP_BUDGET, maxiter=500):
    """Generic local baseline for ``fastest``: SLSQP minimising the spectral abscissa of
    S(ω) = (𝒜∘Ω)/ρ − I − B (dense LAPACK, analytic gradient u_i x_j / (ρ u·x) from the
    left/right eigenvectors of the rightmost eigenvalue) under (sle) (𝒜∘Ω)v = ρv and
    ω >= lo, from the same start as the greedy.  Returns (rate, iterations, status)."""
    import scipy.linalg as sla
    from scipy.optimize import minimize

    m = A.shape[0]
    rows, cols = A.nonzero()
    o = np.lexsort((cols, rows))
    rows, cols = rows[o], cols[o]  # CSR order, as w0
    base = -np.eye(m) - np.diag(np.asarray(pinned, float))

    def f(w):
        S = base.copy()
        S[rows, cols] += w / rho
        lam, U, X = sla.eig(S, left=True, right=True)
        k = int(np.argmax(lam.real))
        u, x = U[:, k].real, X[:, k].real
        return float(lam[k].real), u[rows] * x[cols] / (rho * float(u @ x))

    Mhat = np.zeros((m, len(rows)))
    Mhat[rows, np.arange(len(rows))] = v[cols]
    t0 = time.perf_counter()
    nit = [0]

    def stop(_):
        nit[0] += 1
        if time.perf_counter() - t0 > budget:
            raise StopIteration

    r = minimize(f, w0, jac=True, method="SLSQP", bounds=[(lo, None)] * len(rows),
                 constraints=[{"type": "eq", "fun": lambda w: Mhat @ w - rho * v,
                               "jac": lambda w: Mhat}],
                 callback=stop, options={"maxiter": maxiter, "ftol": 1e-12})
    res = float(np.abs(Mhat @ r.x - rho * v).max())
    status = r.message if time.perf_counter() - t0 <= budget else f"stopped at {budget:g} s"
    return -f(r.x)[0], nit[0], f"{status}; (sle) residual {res:.1e}, min ω − lo {r.x.min() - lo:.1e}"


def _bench_fastest(sizes, repeat, rows, log):
    """``fastest`` (issue 17) at scale, and against SLSQP on the eigenvalue at the largest
    m SLSQP finishes in about :data:`SLSQP_BUDGET` s (one run each: the ratio is
    SLSQP's time over the greedy's on the same input, in the same run)."""
    from ..design.weights import design_graph

    def run(A, v, rho, pinned):
        return design_graph(A, v, rho=rho, objective="fastest", pinned=pinned, eig_check=False)

    for m in sizes.get("fastest", []):
        A, v, rho, pinned = _fastest_case(m)
        T = (A / rho + sp.eye_array(m)).tocsr()  # T's pattern and size (eq. (lame) + 2I)
        x1 = np.ones(m)
        tm, nm, _ = timed(lambda: T @ x1, max(repeat, 10))
        rows.append(Row("fastest (selective greedy)", m, "one sparse mat-vec with T", tm, nm,
                        f"{T.nnz} nonzeros", note="baseline: the floor's unit"))
        log(rows[-1])
        t, n, d = timed(lambda: run(A, v, rho, pinned), repeat)
        c = d.certificate
        mv = d.info.matvecs
        rows.append(Row("fastest (selective greedy)", m, "edopt fastest + certificate", t, n,
                        f"{A.nnz} edges; rate {c.rate:.6g}, bound {c.rate_bound:.6g}, gap "
                        f"{c.optimality_gap:.1e}, {c.iterations} iterations, optimal {c.optimal}; "
                        f"{mv} mat-vecs ({mv / max(c.iterations, 1):.0f} per Perron solve, warm "
                        f"starts) = {t / tm:.0f} mat-vecs' worth"))
        log(rows[-1])
    for m in sizes.get("fastest_slsqp", []):
        A, v, rho, pinned = _fastest_case(m)
        t, n, d = timed(lambda: run(A, v, rho, pinned), repeat)
        w0 = design_graph(A, v, rho=rho, objective="min-norm", lo=d.lo, pinned=pinned,
                          eig_check=False).weights.data  # the greedy's start (CSR order)
        t0 = time.perf_counter()
        rate, nit, status = _slsqp_fastest(A, v, rho, pinned, d.lo, w0)
        ts = time.perf_counter() - t0
        rows.append(Row("fastest vs SLSQP", m, "scipy SLSQP on the abscissa", ts, 1,
                        f"rate {rate:.6g} after {nit} iterations ({status})", note="baseline"))
        log(rows[-1])
        c = d.certificate
        rows.append(Row("fastest vs SLSQP", m, "edopt fastest", t, n,
                        f"rate {c.rate:.6g} (bound {c.rate_bound:.6g}), {c.iterations} "
                        "iterations", ts / t))
        log(rows[-1])


def _plain_cvxpy(p, solver="CLARABEL"):
    """Baseline for the ground truth, written without edopt's model: the centralized problem
    of the data at t = 0 posed directly in cvxpy (diagonal quadratic cost, the balance,
    the DG limits, any coupled limits) and solved at the solver's default settings, no
    polish.  Returns P."""
    import cvxpy as cp

    seg = p.segments[0]
    P, PM = cp.Variable(p.n), cp.Variable(p.m)
    c = seg.W @ seg.prices
    D = np.bincount(p.dg_subgrid, weights=seg.loads, minlength=p.m)
    Q = sp.csr_array((np.ones(p.n), (p.dg_subgrid, np.arange(p.n))), shape=(p.m, p.n))
    cons = [Q @ P + PM == D]
    for lim, expr, lo in ((p.p_min, P, True), (p.p_max, P, False), (p.pm_min, PM, True),
                          (p.pm_max, PM, False)):
        k = np.flatnonzero(np.isfinite(lim))
        if len(k):
            cons.append(expr[k] >= lim[k] if lo else expr[k] <= lim[k])
    for lim, lo in ((p.ug_min, True), (p.ug_max, False)):
        k = np.flatnonzero(np.isfinite(lim))
        if len(k):
            cons.append(seg.W.T[k] @ PM >= lim[k] if lo else seg.W.T[k] @ PM <= lim[k])
    cp.Problem(cp.Minimize(p.alpha @ cp.square(P) + p.beta @ P + c @ PM), cons).solve(solver=solver)
    return np.asarray(P.value, float)


def _numpy_closed_form(p):
    """Baseline for the analytic optimum: eq. (MCc) in bare numpy, no residuals."""
    seg = p.segments[0]
    g = (seg.W @ seg.prices)[p.dg_subgrid]
    P = np.clip((g - p.beta) / (2 * p.alpha), p.p_min, p.p_max)
    P_M = np.bincount(p.dg_subgrid, weights=seg.loads - P, minlength=p.m)
    return P, P_M


def _bench_centralized(sizes, repeat, rows, log):
    """The ground truth against plain cvxpy + Clarabel on the same problem (its default
    route, which accepts the closed form on edopt's residuals when no coupled limit is
    present, and the route with Clarabel named), and the analytic optimum with its KKT
    certificate against a bare numpy closed form (issue 30)."""
    from ..optimum.analytic import analytic_optimum
    from ..optimum.solve import solve_centralized
    from ..model.io import load_problem
    from ..model.synth import random_problem

    here = PROBLEMS_DIR / "paper" / "case1.toml"
    group = "centralized ED"

    def add(r):
        rows.append(r)
        log(r)
    for n in sizes["centralized"]:
        p = load_problem(here) if n == 32 and here.exists() else random_problem(max(n // 4, 2), seed=7,
                                                                                 limits=True)
        # each ratio's two routes timed in turns (benchcore.timed_together)
        (ta, na, a), (tb, nb, (Pb, _)) = timed_together(
            [lambda: analytic_optimum(p), lambda: _numpy_closed_form(p)], repeat)
        (tc, nc, Pc), (td, nd, d) = timed_together(
            [lambda: _plain_cvxpy(p), lambda: solve_centralized(p)], repeat)
        add(Row(group, p.n, "plain cvxpy + CLARABEL (default settings)", tc, nc,
                f"max|P − P*| {float(np.abs(Pc - a.P).max()):.1e} kW", note="baseline"))
        add(Row(group, p.n, "edopt solve_centralized() default route", td, nd,
                f"route {d.route}; KKT {d.kkt.worst:.1e}, max|P − P*| "
                f"{float(np.abs(d.P - a.P).max()):.1e} kW", tc / td))
        for solver in ("CLARABEL", "OSQP"):
            tt, nt, r = timed(lambda: solve_centralized(p, solver=solver), repeat)
            add(Row(group, p.n, f"cvxpy + {solver}", tt, nt,
                    f"edopt {r.route}; KKT {r.kkt.worst:.1e}, max|P − P*| "
                    f"{float(np.abs(r.P - a.P).max()):.1e} kW; build {r.build_time:.3g} s + "
                    f"solve {r.solve_time:.3g} s + polish {r.polish_time:.3g} s", tc / tt))
        add(Row(group, p.n, "bare numpy closed form (eq. MCc, no residuals)", tb, nb,
                f"max|P − P*| {float(np.abs(Pb - a.P).max()):.1e} kW", note="baseline"))
        add(Row(group, p.n, "edopt analytic (eq. MCc)", ta, na,
                f"with its KKT certificate: KKT {a.kkt.worst:.1e}", tb / ta))


def _bench_simulate(sizes, repeat, rows, log):
    from ..run.ivp import integrate_ivp
    from ..run.linear import propagate_linear
    from ..run.loop import closed_loop, in_power_coordinates, power_coordinates
    from ..model.io import load_problem
    from ..design.plan import plan
    from ..run.continuous import simulate
    from ..model.synth import random_problem

    here = PROBLEMS_DIR / "paper" / "case1.toml"
    paper = sizes.get("paper", True) and here.exists()
    cases = ([("paper case 1", load_problem(here))] if paper else []) + \
        [(f"{m} subgrids × 4 DGs", random_problem(m, seed=3, n_pinned=max(1, m // 10))) for m in sizes["simulate"]]
    for label, p in cases:
        N = 2 * p.n + p.m + p.mu
        # end to end: the plan (weights, certificates; no ground truth) and the run
        def end_to_end():
            return simulate(p, plan(p, ground_truth=False), dt=p.horizon / 240)
        tr = end_to_end()
        sp0 = tr.plan.segments[0]
        M, g = closed_loop(p, p.segments[0], sp0.omega, sp0.R)
        # the same system in the same (power) coordinates as edopt's propagation
        scale, shift = power_coordinates(p)
        Mp, gp = in_power_coordinates(M, g, scale, shift)
        x0 = scale * (np.concatenate([p.initial.lam, p.initial.chi, p.initial.P_M, p.initial.P_UG]) - shift)
        t_eval = tr.time
        X_exact = np.vstack([tr.lam, tr.chi, tr.P_M, tr.P_UG])
        X_exact = scale[:, None] * (X_exact - shift[:, None])
        sat = p if p.has_dg_limits else None  # the paper's cases saturate at p_min = 0
        rows_new = []
        meth = "dense" if tr.method == "dense" else "krylov"
        rel = t_eval - t_eval[0]
        # the end-to-end run, the propagation and RK45 (the ratios' baseline) in turns
        routes = [end_to_end, lambda: integrate_ivp(Mp, gp, x0, t_eval, method="RK45",
                                                    rtol=1e-6, atol=1e-6, saturation=sat)]
        if sat is None:
            routes.append(lambda: propagate_linear(Mp, gp, x0, rel, meth))
        together = timed_together(routes, repeat)
        (te, ne, tr), rk45 = together[0], together[1]
        if sat is None:
            tp, npr, Xp = together[2]
            errp = float(np.abs(Xp - X_exact).max())
            ours = Row("simulation over the horizon", N, f"edopt exact propagation ({meth})", tp, npr,
                       f"{label}; max |Δ| vs simulate() {errp:.1e} kW")
        else:
            ours, tp = None, None
        whole = Row("simulation over the horizon", N, "edopt simulate() end to end", te, ne,
                    f"{label}; with weight design, certificates, invariant (drift "
                    f"{tr.invariant_drift:.1e} kW)" + (f", {tr.switches} saturation switches"
                                                        if sat is not None else ""))
        # RK45 at 1e-6 is the ratio's baseline (issue 30); LSODA at 1e-8 beside it
        for method, tol in (("RK45", 1e-6), ("LSODA", 1e-8)):
            if method == "LSODA" and N > 3000:
                base = Row("simulation over the horizon", N, "solve_ivp LSODA", float("nan"), 0,
                           "not run: LSODA factorises a dense N × N Jacobian", note="baseline")
            else:
                tt, nt, Y = rk45 if method == "RK45" else \
                    timed(lambda: integrate_ivp(Mp, gp, x0, t_eval, method=method, rtol=tol,
                                                atol=tol, saturation=sat), repeat)
                err = float(np.abs(Y - X_exact).max())
                base = Row("simulation over the horizon", N, f"solve_ivp {method} (rtol = atol = {tol:g})"
                           + (", clipped loop" if sat is not None else ""),
                           tt, nt, f"{label}; max error vs exact {err:.1e} kW", note="baseline")
                if method == "RK45":
                    whole.ratio = tt / te
                    if ours is not None:
                        ours.ratio = tt / tp
            rows_new.append(base)
        rows_new += [r for r in (ours, whole) if r is not None]
        for r in rows_new:
            rows.append(r)
            log(r)


def run_bench(*, quick: bool = False, repeat: int = 5, sizes: dict | None = None, log=print) -> list[Row]:
    """Run every benchmark group; returns the rows (also passed to ``log`` as they come)."""
    sz = sizes or SIZES["quick" if quick else "full"]
    rows: list[Row] = []

    def show(r: Row):
        if log:
            ratio = f"{r.ratio:8.1f}×" if r.ratio else " " * 9
            log(f"{r.group[:42]:<42} {r.size:>9} {r.method[:38]:<38} {r.seconds:>10.4g} s "
                f"({r.runs}) {ratio}  {r.accuracy}")
    for fn in (_bench_weights, _bench_objectives, _bench_fastest, _bench_centralized, _bench_simulate):
        fn(sz, repeat, rows, show)
    for fn in (bench_saturated, bench_robust, bench_day, bench_sampled):  # full: the default full sizes only
        fn(sz | {"full": not quick and sizes is None}, repeat, rows, show)
    return rows


def write_markdown(rows: list[Row], path, *, quick: bool, repeat: int, note: str = "",
                   other_runs=()) -> None:
    """Write the table, the machine and a log-log plot (PNG beside the Markdown file);
    ``note``: a sentence on how the run was made, when not by one ``edopt bench --out``;
    ``other_runs``: earlier full runs' rows, whose figures join the Goals table's median
    (:func:`~edopt.studies.benchgoals.goals_markdown`)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..report.export import write_file as write_atomic  # an OSError becomes "cannot write FILE"

    path = Path(path)
    mach = machine()
    lines = ["# edopt benchmarks", "",
             f"Generated by `edopt bench{' --quick' if quick else ''}` on {time.strftime('%Y-%m-%d')}. "
             f"Each time is the median of {repeat} runs after a warm-up (a run over "
             f"{SLOW_SINGLE_RUN:g} s is timed once: runs = 1); ratios compare routes on the same input "
             "in the same process; accuracy is beside every time." + (" " + note if note else ""), "",
             "Machine: " + ", ".join(f"{k} {v}" for k, v in mach.items() if v)
             + (f"; load average {os.getloadavg()[0]:.1f} (1 min) when the run ended (the machine "
                "may be shared: ratios within a run are the figures to compare)"
                if hasattr(os, "getloadavg") else ""), "",
             "| group | size | method | time [s] | runs | speed-up | accuracy / notes |",
             "|---|---:|---|---:|---:|---:|---|"]
    for r in rows:
        t = "n/a" if not np.isfinite(r.seconds) else f"{r.seconds:.4g}"
        ratio = f"{r.ratio:.1f}×" if r.ratio else ""
        acc = "; ".join(x for x in (r.accuracy, r.note if r.note != "baseline" else "baseline") if x)
        lines.append(f"| {r.group} | {r.size} | {r.method} | {t} | {r.runs} | {ratio} | {acc} |")
    png = path.with_suffix(".png")
    lines += ["", "Size is m (flexible agents) for weights, n (DGs) for the centralized problem, "
              "the state dimension N = 2n + m + μ for the simulation.", ""]
    lines += goals_markdown(rows, other_runs) + [f"![time against size]({png.name})", ""]
    groups = {}
    for r in rows:
        if np.isfinite(r.seconds):
            key = (r.group.split(":")[0].split(" (")[0], r.method)
            groups.setdefault(key, []).append((r.size, r.seconds))
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    panels = {"weights": axes[0], "centralized ED": axes[1], "simulation over the horizon": axes[2]}
    for (g, meth), pts in groups.items():
        ax = next((a for k, a in panels.items() if g.startswith(k)), None)
        if ax is None or len(pts) < 1:
            continue
        pts.sort()
        x, y = zip(*pts)
        base = "pinv" in meth or "cvxpy" in meth or "solve_ivp" in meth
        ax.loglog(x, y, ("--" if base else "-") + "o", ms=4, label=f"{g.split('weights')[-1]} {meth}"[:60])
    for k, ax in panels.items():
        ax.set_title(k)
        ax.set_xlabel("size")
        ax.set_ylabel("time [s]")
        ax.grid(alpha=0.3, which="both")
        if ax.get_legend_handles_labels()[0]:  # a panel with no row (e.g. --quick) has none
            ax.legend(fontsize=6)
    fig.tight_layout()
    import io as _io
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    write_atomic(png, buf.getvalue())
    write_atomic(path, "\n".join(lines) + "\n")
