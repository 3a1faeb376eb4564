"""``edopt bench``: side-by-side timings against baselines run in the same process.

Every figure is the median of ``repeat`` (default 5) timed runs after one untimed warm-up,
and every speed ratio compares two routes on the same input in the same run.  Accuracy
is printed beside each time (a fast wrong answer does not count).  No test asserts a
time: the tests run ``--quick`` with one repetition and check the output's structure.
"""
from __future__ import annotations

import os
import platform
import statistics
import time
import tracemalloc
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

__all__ = ["Row", "run_bench", "write_markdown", "SIZES"]

#: Largest state count at which the saturated benchmark runs RK45 on the clipped loop.
RK45_SATURATED_MAX = 20_000

#: The repository's problems/ folder (src layout: two levels above this file), when the
#: package runs from a clone; absent in a plain install, where the paper rows are skipped.
_PROBLEMS = Path(__file__).resolve().parents[2] / "problems"

#: Problem sizes per mode.  ``paper``: also simulate the paper's Case 1 (its clipped loop
#: takes LSODA ~2 s a run; left out of ``--quick``, which must stay near half a minute).
SIZES = {
    "quick": {"pinv": [8, 100], "design": [10_000], "objectives": [200],
              "centralized": [32, 1000], "simulate": [20], "paper": False,
              "fastest": [1000], "fastest_slsqp": [20], "day": ()},
    "full": {"pinv": [8, 100, 500, 1000], "design": [10_000, 100_000, 1_000_000],
             "objectives": [1000, 10_000], "centralized": [32, 1000, 10_000, 100_000],
             "simulate": [1000, 10_000], "paper": True,
             "fastest": [100_000], "fastest_slsqp": [50],  # 10^6: > 14 min, see README
             "day": ("paper-day", "synth100-day")},
}
#: A route whose single (warm-up) run takes longer than this is timed once, and said so
#: (runs = 1 in the table): it keeps the full run near 8 minutes on 2 cores.
SLOW_SINGLE_RUN = 10.0


@dataclass
class Row:
    group: str
    size: int
    method: str
    seconds: float
    runs: int
    accuracy: str = ""
    ratio: float | None = None  # baseline time / this time (for the edopt route)
    note: str = ""
    extra: dict = field(default_factory=dict)


def _time(fn, repeat: int):
    """(median seconds, runs, last result); one warm-up call first (not timed)."""
    from ..util.console import solver_output_off

    with solver_output_off():  # HiGHS's banner must not reach the table (or --json)
        t0 = time.perf_counter()
        out = fn()
        first = time.perf_counter() - t0
        if first > SLOW_SINGLE_RUN:
            return first, 1, out
        ts = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            out = fn()
            ts.append(time.perf_counter() - t0)
    return statistics.median(ts), len(ts), out


def _graph(m, seed=1):
    from ..model.synth import random_strong_digraph
    e = random_strong_digraph(m, 3.0, seed=seed)
    return sp.csr_array((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m, m))


def _bench_weights(sizes, repeat, rows, log):
    from ..design.lemma import min_norm_pinv
    from ..design.weights import design_graph, min_norm, spectral_radius

    for m in sizes["pinv"]:
        A = _graph(m)
        v = np.random.default_rng(m).uniform(0.1, 1.0, m)
        rho = spectral_radius(A)[0]
        Ad = A.toarray()
        tracemalloc.start()
        W_dense = min_norm_pinv(Ad, v, rho)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        td, nd, W_dense = _time(lambda: min_norm_pinv(Ad, v, rho), repeat)
        tc, nc, W = _time(lambda: min_norm(A, v, rho), repeat)
        ts, ns, d = _time(lambda: design_graph(A, v, rho=rho, eig_check=False), repeat)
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
        A = _graph(m)
        v = np.random.default_rng(m).uniform(0.1, 1.0, m)
        tr, nr, (rho, _) = _time(lambda: spectral_radius(A), min(repeat, 3))
        ts, ns, d = _time(lambda: design_graph(A, v, rho=rho, eig_check=False), repeat)
        c = d.certificate
        rows.append(Row("weights: ρ(𝒜) (power iteration, CW bracket)", m, "edopt", tr, nr,
                        f"ρ = {rho:.6f}, |E| = {A.nnz}"))
        rows.append(Row("weights: min-norm design + certificate", m, "edopt", ts, ns,
                        f"residual {c.residual:.1e}, min ω {c.min_weight:.2e}, strongly connected {c.irreducible}"))
        log(rows[-2]), log(rows[-1])


def _bench_objectives(sizes, repeat, rows, log):
    from ..design.weights import OBJECTIVES, design_graph, spectral_radius

    for m in sizes["objectives"]:
        A = _graph(m)
        v = np.random.default_rng(m).uniform(0.1, 1.0, m)
        rho = spectral_radius(A)[0]
        f = np.random.default_rng(0).uniform(0.5, 2.0, A.nnz)
        for obj, kind in OBJECTIVES.items():
            kw = dict(objective=obj, rho=rho, f=f if obj == "lp" else None, lo=0.01, eig_check=False)
            tc, nc, dc = _time(lambda: design_graph(A, v, **kw), repeat)
            solvers = ["CLARABEL", "OSQP" if kind == "QP" else "HIGHS"]
            base = None
            for solver in solvers:
                tv, nv, dv = _time(lambda: design_graph(A, v, method="cvxpy", solver=solver, **kw), repeat)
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

    A = _graph(m)
    rng = np.random.default_rng(m)
    v = rng.uniform(0.1, 1.0, m)
    pinned = rng.random(m) < 0.05
    pinned[0] = True
    return A, v, spectral_radius(A)[0], pinned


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
        t, n, d = _time(lambda: run(A, v, rho, pinned), repeat)
        c = d.certificate
        rows.append(Row("fastest (selective greedy)", m, "edopt fastest", t, n,
                        f"{A.nnz} edges; rate {c.rate:.6g}, bound {c.rate_bound:.6g}, gap "
                        f"{c.optimality_gap:.1e}, {c.iterations} iterations, optimal {c.optimal}"))
        log(rows[-1])
    for m in sizes.get("fastest_slsqp", []):
        A, v, rho, pinned = _fastest_case(m)
        t, n, d = _time(lambda: run(A, v, rho, pinned), repeat)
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


def _bench_centralized(sizes, repeat, rows, log):
    from ..optimum.analytic import analytic_optimum
    from ..optimum.solve import solve_centralized
    from ..model.io import load_problem
    from ..model.synth import random_problem

    here = _PROBLEMS / "paper" / "case1.toml"
    for n in sizes["centralized"]:
        p = load_problem(here) if n == 32 and here.exists() else random_problem(max(n // 4, 2), seed=7,
                                                                                 limits=True)
        ta, na, a = _time(lambda: analytic_optimum(p), repeat)
        base = None
        for solver in ("CLARABEL", "OSQP"):
            tt, nt, r = _time(lambda: solve_centralized(p, solver=solver), repeat)
            err = float(np.abs(r.P - a.P).max())
            rows.append(Row("centralized ED", p.n, f"cvxpy + {solver}", tt, nt,
                            f"KKT {r.kkt.worst:.1e}, max|P − P*| {err:.1e} kW",
                            note="baseline", extra={"build": r.build_time, "solve": r.solve_time}))
            rows[-1].note = f"build {r.build_time:.3g} s + solve {r.solve_time:.3g} s"
            log(rows[-1])
            base = tt if base is None else base
        rows.append(Row("centralized ED", p.n, "edopt analytic (eq. MCc)", ta, na,
                        f"KKT {a.kkt.worst:.1e}", base / ta))
        log(rows[-1])


def _bench_simulate(sizes, repeat, rows, log):
    from ..run.ivp import integrate_ivp
    from ..run.linear import propagate_linear
    from ..run.loop import closed_loop, in_power_coordinates, power_coordinates
    from ..model.io import load_problem
    from ..design.plan import plan
    from ..run.continuous import simulate
    from ..model.synth import random_problem

    here = _PROBLEMS / "paper" / "case1.toml"
    paper = sizes.get("paper", True) and here.exists()
    cases = ([("paper case 1", load_problem(here))] if paper else []) + \
        [(f"{m} subgrids × 4 DGs", random_problem(m, seed=3, n_pinned=max(1, m // 10))) for m in sizes["simulate"]]
    for label, p in cases:
        N = 2 * p.n + p.m + p.mu
        # end to end: the plan (weights, certificates; no ground truth) and the run
        te, ne, tr = _time(lambda: simulate(p, plan(p, ground_truth=False), dt=p.horizon / 240),
                           repeat)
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
        if sat is None:
            meth = "dense" if tr.method == "dense" else "krylov"
            rel = t_eval - t_eval[0]
            tp, npr, Xp = _time(lambda: propagate_linear(Mp, gp, x0, rel, meth), repeat)
            errp = float(np.abs(Xp - X_exact).max())
            ours = Row("simulation over the horizon", N, f"edopt exact propagation ({meth})", tp, npr,
                       f"{label}; max |Δ| vs simulate() {errp:.1e} kW")
        else:
            ours, tp = None, None
        whole = Row("simulation over the horizon", N, "edopt simulate() end to end", te, ne,
                    f"{label}; with weight design, certificates, invariant (drift "
                    f"{tr.invariant_drift:.1e} kW)" + (f", {tr.switches} saturation switches"
                                                        if sat is not None else ""))
        for method in ("RK45", "LSODA"):
            if method == "LSODA" and N > 3000:
                base = Row("simulation over the horizon", N, "solve_ivp LSODA", float("nan"), 0,
                           "not run: LSODA factorises a dense N × N Jacobian", note="baseline")
            else:
                tt, nt, Y = _time(lambda: integrate_ivp(Mp, gp, x0, t_eval, method=method, rtol=1e-8,
                                                        atol=1e-8, saturation=sat), repeat)
                err = float(np.abs(Y - X_exact).max())
                base = Row("simulation over the horizon", N, f"solve_ivp {method} (rtol = atol = 1e-8)"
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
    _bench_saturated(sz, repeat, rows, show)
    _bench_day(sz, repeat, rows, show)
    return rows


def _bench_day(sizes, repeat, rows, log):
    """A day of 96 intervals (problems/profiles/): the piecewise exact route (output every
    10 s, the plan not timed) beside solve_ivp RK45 on the same piecewise system, segment by
    segment from the same injected states (rtol = atol = 1e-8)."""
    from ..design.plan import plan
    from ..model.io import load_problem
    from ..run.continuous import inject_loads
    from ..run.ivp import integrate_ivp
    from ..run.loop import closed_loop, in_power_coordinates, power_coordinates
    from ..run.piecewise import simulate_piecewise

    for name in sizes.get("day", ()):
        f = _PROBLEMS / "profiles" / f"{name}.toml"
        if not f.exists():
            continue
        p = load_problem(f)
        pl = plan(p, ground_truth=False)
        N = 2 * p.n + p.m + p.mu
        te, ne, tr = _time(lambda: simulate_piecewise(p, pl, dt=10.0), repeat)
        scale, shift = power_coordinates(p)
        loops = [in_power_coordinates(*closed_loop(p, s.segment, s.omega, s.R), scale, shift)
                 for s in pl.segments]

        def rk45():
            x, err = np.concatenate([p.initial.lam, p.initial.chi, p.initial.P_M, p.initial.P_UG]), 0.0
            for s, (Mp, gp), run in zip(pl.segments, loops, tr.segments):
                seg = s.segment
                x = inject_loads(p, x, seg)
                Y = integrate_ivp(Mp, gp, scale * (x - shift), [0.0, seg.t_end - seg.t_start],
                                  method="RK45", rtol=1e-8, atol=1e-8)
                x = Y[:, -1] / scale + shift
                err = max(err, float(np.abs(x - run.state_end).max()))
            return err
        tb, nb, err = _time(rk45, 1)
        base = Row("a day of 96 intervals", N, "solve_ivp RK45 (rtol = atol = 1e-8)", tb, nb,
                   f"{name}; max |Δ| at the interval ends vs piecewise {err:.1e} kW", note="baseline")
        ours = Row("a day of 96 intervals", N, "edopt piecewise exact (dt 10 s)", te, ne,
                   f"{name}; plan not timed", ratio=tb / te)
        for r in (base, ours):
            rows.append(r)
            log(r)


def machine() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    blas = "unknown"
    try:
        cfg = np.show_config(mode="dicts")
        b = cfg.get("Build Dependencies", {}).get("blas", {})
        blas = f"{b.get('name', '?')} {b.get('version', '')}".strip()
    except Exception:  # pragma: no cover - old numpy
        pass
    import cvxpy
    import scipy
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "scipy": scipy.__version__, "cvxpy": cvxpy.__version__,
            "blas": blas, "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE", "")}


def write_markdown(rows: list[Row], path, *, quick: bool, repeat: int) -> None:
    """Write the table, the machine and a log-log plot (PNG beside the Markdown file)."""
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
             "in the same process; accuracy is beside every time.", "",
             "Machine: " + ", ".join(f"{k} {v}" for k, v in mach.items() if v), "",
             "| group | size | method | time [s] | runs | speed-up | accuracy / notes |",
             "|---|---:|---|---:|---:|---:|---|"]
    for r in rows:
        t = "n/a" if not np.isfinite(r.seconds) else f"{r.seconds:.4g}"
        ratio = f"{r.ratio:.1f}×" if r.ratio else ""
        acc = "; ".join(x for x in (r.accuracy, r.note if r.note != "baseline" else "baseline") if x)
        lines.append(f"| {r.group} | {r.size} | {r.method} | {t} | {r.runs} | {ratio} | {acc} |")
    png = path.with_suffix(".png")
    lines += ["", "Size is m (flexible agents) for weights, n (DGs) for the centralized problem, "
              "the state dimension N = 2n + m + μ for the simulation.", "",
              f"![time against size]({png.name})", ""]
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
        ax.legend(fontsize=6)
    fig.tight_layout()
    import io as _io
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    write_atomic(png, buf.getvalue())
    write_atomic(path, "\n".join(lines) + "\n")


def _bench_saturated(sizes, repeat, rows, log):
    """Simulation with DG limits (issue 12): edopt's exact clipped-loop propagation
    (:func:`edopt.run.clipped.propagate_clipped`) beside ``solve_ivp`` RK45 on the same
    clipped loop, same output grid (horizon/240), same run.  Paper Case 1 with its limits
    (p_min = 0, p_max = 120 kW) and with p_max = 60 kW; in full mode also m subgrids × 4 DGs
    of ``random_problem`` with p_max = 30 kW (about 40 % of the DGs at p_max at the optimum,
    every DG at p_min at the start).  Accuracy: RK45's max error against the exact route;
    on Case 1 also the exact route against DOP853 at rtol = atol = 1e-12.  Sizes: ``sizes
    ["saturated"]`` if given, else [1000, 10 000] in full mode and none in quick mode."""
    from dataclasses import replace

    from ..run.ivp import integrate_ivp
    from ..run.loop import closed_loop, in_power_coordinates, power_coordinates
    from ..model.io import load_problem
    from ..design.plan import plan
    from ..run.clipped import propagate_clipped
    from ..model.synth import random_problem

    root = _PROBLEMS
    cases = [("paper case 1 with limits (p_min 0, p_max 120 kW)",
              root / "limits" / "case1-limited.toml"),
             ("case 1, p_max 60 kW", root / "limits" / "case1-pmax60.toml")]
    cases = [(label, load_problem(f)) for label, f in cases if f.exists()]
    big = sizes.get("saturated", [1000, 10_000] if sizes is SIZES["full"] else [])
    for m in big:
        q = random_problem(m, seed=3, n_pinned=max(1, m // 10), limits=True)
        cases.append((f"{m} subgrids × 4 DGs, p_max 30 kW",
                      replace(q, p_max=np.full(q.n, 30.0), name=f"{q.name}-pmax30")))
    for label, p in cases:
        seg = p.segments[0]
        sp0 = plan(p, ground_truth=False).segments[0]
        M, g = closed_loop(p, seg, sp0.omega, sp0.R)
        scale, shift = power_coordinates(p)
        Mp, gp = in_power_coordinates(M, g, scale, shift)
        x0 = scale * (np.concatenate([p.initial.lam, p.initial.chi, p.initial.P_M,
                                      p.initial.P_UG]) - shift)
        span = seg.t_end - seg.t_start
        rel = np.linspace(0.0, span, 241)
        N = len(x0)
        te, ne, (X, sw) = _time(lambda: propagate_clipped(p, Mp, gp, x0, rel), repeat)
        acc = f"{label}; {sw.count} switches"
        if N > RK45_SATURATED_MAX:  # RK45 on the clipped loop: ~850 s for the first 60 s alone
            new = [Row("simulation with DG limits (clipped loop)", N, "solve_ivp RK45 (rtol = atol = 1e-8)",
                       float("nan"), 0, f"{label}; not run: measured once at about 850 s for the "
                       "first 60 s of the 1200 s horizon (0.15 kW off there)", note="baseline"),
                   Row("simulation with DG limits (clipped loop)", N,
                       "edopt exact (saturate: switches on exact P̂)", te, ne, acc)]
            for r in new:
                rows.append(r)
                log(r)
            continue
        tr, nr, Y = _time(lambda: integrate_ivp(Mp, gp, x0, rel, method="RK45", rtol=1e-8,
                                                atol=1e-8, saturation=p), repeat)
        err = float(np.abs(Y - X).max())
        size = float(np.abs(X).max())
        if N <= 1000:
            Z = integrate_ivp(Mp, gp, x0, rel, method="DOP853", rtol=1e-12, atol=1e-12,
                              saturation=p)
            acc += f"; max |Δ| vs DOP853 (1e-12) {float(np.abs(Z - X).max()):.1e} kW"
        new = [Row("simulation with DG limits (clipped loop)", N,
                   "solve_ivp RK45 (rtol = atol = 1e-8)", tr, nr,
                   f"{label}; max error vs exact {err:.1e} kW (states up to {size:.3g} kW)",
                   note="baseline"),
               Row("simulation with DG limits (clipped loop)", N,
                   "edopt exact (saturate: switches on exact P̂)", te, ne, acc, tr / te)]
        for r in new:
            rows.append(r)
            log(r)
