"""Benchmark groups of ``edopt bench`` beside :mod:`edopt.studies.bench`: the network-aware
objectives' design time, a day of 96 intervals, the clipped loop with DG limits and the
sampled model per step (each against a baseline run in the same process)."""
from __future__ import annotations

import numpy as np

from .benchcore import PROBLEMS_DIR, Row, bench_graph, timed, timed_together

__all__ = ["bench_robust", "bench_day", "bench_saturated", "bench_sampled", "SAMPLED_H",
           "RK45_SATURATED_MAX", "DAY_GOALS", "RK45_DAY_ALL_RULES"]

#: Largest state count at which the saturated benchmark runs RK45 on the clipped loop.
RK45_SATURATED_MAX = 20_000


def bench_robust(sizes, repeat, rows, log):
    """The network-aware objectives' design time (edopt.design.robust) against the closed-form
    min-norm design on the same graph.  Up to ROBUST_MAX agents the dense pattern search;
    above, the scalable route (edopt.design.robustscale): robust-step from candidate designs
    and sparse modes, fastest-sampled at d = 0 (h K max D <= 1: certified by ``fastest``),
    timed once (a robust-step design at 10^4 takes ~20 s)."""
    from ..design.robust import ROBUST_MAX
    from ..design.weights import design_graph

    for m in sizes.get("robust", []):
        A = bench_graph(m)
        v = np.random.default_rng(m).uniform(0.1, 1.0, m)
        pinned = np.zeros(m, bool)
        pinned[0] = True
        tb, nb, _ = timed(lambda: design_graph(A, v, pinned=pinned, eig_check=False), repeat)
        rows.append(Row("weights: network-aware objectives", m, "min-norm closed form", tb, nb,
                        f"|E| = {A.nnz}", note="baseline"))
        log(rows[-1])
        big = m > ROBUST_MAX
        for obj, kw in (("robust-step", {}),
                        ("fastest-sampled", {"sample": 0.4, "delay": 0 if big else 1})):
            t, n, d = timed(lambda: design_graph(A, v, objective=obj, pinned=pinned,
                                                 eig_check=False if big else None, **kw),
                            1 if big else min(repeat, 3))
            c = d.certificate
            acc = f"value {c.design_value:.4g}" + (
                "" if c.design_bound is None else f", bound {c.design_bound:.4g}") + (
                "" if c.design_lower is None else f", certified >= {c.design_lower:.4g}")
            rows.append(Row("weights: network-aware objectives", m, f"edopt {obj}", t, n, acc))
            log(rows[-1])


#: The speed goals of issue 27: simulation beyond set-up [s] per day file.
DAY_GOALS = {"paper-day": 1.0, "synth100-day": 30.0}
#: Largest state count at which the day benchmark runs RK45 for every rule (above: ``fixed``).
RK45_DAY_ALL_RULES = 200


def bench_day(sizes, repeat, rows, log):
    """A day of 96 intervals (problems/profiles/), per weight rule of ``edopt day``: the
    time of the exact simulation beyond set-up, i.e. ``simulate_piecewise`` exactly as
    :func:`edopt.studies.day.run_rule` calls it (output every DAY_DT s plus the refined
    times, the exact cost integral).  The set-up (the plan: 96 intervals' optimum, designs
    and certificates) is built first and not timed; its time is in the row.  Beside it,
    solve_ivp RK45 on the same piecewise system (the rule's plan, segment by segment from
    the same injected states, rtol = atol = 1e-8) in the same process: for every rule up to
    RK45_DAY_ALL_RULES states, else for ``fixed`` (the other rules' ratios are against it,
    said in the row).  The goal of issue 27 (DAY_GOALS) is in each row's note."""
    import statistics
    import time

    from ..design.plan import plan
    from ..model.io import load_problem
    from ..run.continuous import inject_loads
    from ..run.ivp import integrate_ivp
    from ..run.loop import closed_loop, in_power_coordinates, power_coordinates
    from ..run.piecewise import simulate_piecewise
    from .day import DAY_RULES, refined_times, with_rule

    dt = 5.0  # edopt day's default output step
    for name in sizes.get("day", ()):
        f = PROBLEMS_DIR / "profiles" / f"{name}.toml"
        if not f.exists():
            continue
        p = load_problem(f)
        N = 2 * p.n + p.m + p.mu
        goal = DAY_GOALS.get(name)
        group = "a day of 96 intervals"  # the name edopt.studies.benchgoals reads
        base_t = base_rule = None
        for rule in sizes.get("day_rules", DAY_RULES):
            q = with_rule(p, rule)
            t0 = time.perf_counter()
            pl = plan(q, ground_truth=False)
            t_plan = time.perf_counter() - t0
            times = refined_times(q, dt)
            cpu = []

            def sim():
                c0 = time.process_time()
                out = simulate_piecewise(q, pl, dt=dt, times=times, cost=True)
                cpu.append(time.process_time() - c0)
                return out
            te, ne, tr = timed(sim, repeat)
            acc = (f"{name}, rule {rule}; set-up (plan) {t_plan:.3g} s, not timed; CPU "
                   f"{statistics.median(cpu[1:] or cpu):.3g} s (of the process: the wall time "
                   "above grows with the machine's load)")
            if rule == "fixed" or N <= RK45_DAY_ALL_RULES:
                scale, shift = power_coordinates(q)
                loops = [in_power_coordinates(*closed_loop(q, s.segment, s.omega, s.R), scale, shift)
                         for s in pl.segments]

                def rk45():
                    x, err = np.concatenate([q.initial.lam, q.initial.chi, q.initial.P_M, q.initial.P_UG]), 0.0
                    for s, (Mp, gp), run in zip(pl.segments, loops, tr.segments):
                        seg = s.segment
                        x = inject_loads(q, x, seg)
                        Y = integrate_ivp(Mp, gp, scale * (x - shift), [0.0, seg.t_end - seg.t_start],
                                          method="RK45", rtol=1e-8, atol=1e-8)
                        x = Y[:, -1] / scale + shift
                        err = max(err, float(np.abs(x - run.state_end).max()))
                    return err
                base_t, nb, err = timed(rk45, 1)
                base_rule = rule
                r = Row(group, N, f"solve_ivp RK45 (rtol = atol = 1e-8), rule {rule}", base_t, nb,
                        f"{name}; max |Δ| at the interval ends vs piecewise {err:.1e} kW",
                        note="baseline")
                rows.append(r)
                log(r)
            if base_rule != rule:
                acc += f"; speed-up against RK45 on rule {base_rule}"
            note = "" if goal is None else (
                f"goal (issue 27) < {goal:g} s: {'met' if te < goal else 'not met'} here")
            r = Row(group, N, f"edopt piecewise exact, rule {rule} (dt {dt:g} s, cost)", te, ne,
                    acc, ratio=None if base_t is None else base_t / te, note=note)
            rows.append(r)
            log(r)


def bench_saturated(sizes, repeat, rows, log):
    """Simulation with DG limits (issue 12): edopt's exact clipped-loop propagation
    (:func:`edopt.run.clipped.propagate_clipped`) beside ``solve_ivp`` RK45 on the same
    clipped loop (rtol = atol = 1e-6, the ratio's baseline of issue 30), same output grid
    (horizon/240), same run.  Paper Case 1 (unless sizes["paper"] is false, as in --quick) with its limits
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

    root = PROBLEMS_DIR
    cases = [("paper case 1 with limits (p_min 0, p_max 120 kW)",
              root / "limits" / "case1-limited.toml"),
             ("case 1, p_max 60 kW", root / "limits" / "case1-pmax60.toml")]
    cases = [(label, load_problem(f)) for label, f in cases
             if f.exists() and sizes.get("paper", True)]  # the paper's cases: not in --quick
    big = sizes.get("saturated", [1000, 10_000] if sizes.get("full", False) else [])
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
        if N > RK45_SATURATED_MAX:
            te, ne, (X, sw) = timed(lambda: propagate_clipped(p, Mp, gp, x0, rel), repeat)
        else:  # the ratio's two routes timed in turns (benchcore.timed_together)
            (te, ne, (X, sw)), (tr, nr, Y) = timed_together(
                [lambda: propagate_clipped(p, Mp, gp, x0, rel),
                 lambda: integrate_ivp(Mp, gp, x0, rel, method="RK45", rtol=1e-6, atol=1e-6,
                                       saturation=p)], repeat)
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
        err = float(np.abs(Y - X).max())
        size = float(np.abs(X).max())
        if N <= 1000:
            Z = integrate_ivp(Mp, gp, x0, rel, method="DOP853", rtol=1e-12, atol=1e-12,
                              saturation=p)
            acc += f"; max |Δ| vs DOP853 (1e-12) {float(np.abs(Z - X).max()):.1e} kW"
        new = [Row("simulation with DG limits (clipped loop)", N,
                   "solve_ivp RK45 (rtol = atol = 1e-6)", tr, nr,
                   f"{label}; max error vs exact {err:.1e} kW (states up to {size:.3g} kW)",
                   note="baseline"),
               Row("simulation with DG limits (clipped loop)", N,
                   "edopt exact (saturate: switches on exact P̂)", te, ne, acc, tr / te)]
        for r in new:
            rows.append(r)
            log(r)


#: Steps of the sampled-model benchmark: the paper-sized problem over its horizon, the large
#: one over a tenth of it (h = SAMPLED_H).
SAMPLED_H = 0.1


def bench_sampled(sizes, repeat, rows, log):
    """The sampled execution model per step (edopt.run.sampled, d = 0, no loss, no DG
    limits) against the bare loop it must equal: forward Euler x ← (I + hM)x + hg on the
    same closed loop, one sparse product per step (the floor), in the same process.  The
    accuracy column is the largest difference of the two trajectories.  Sizes: m subgrids
    × 4 DGs of ``random_problem`` (8: the paper's size; ``sizes["sampled"]``, default
    [8, 10 000] in full mode, [8] in quick mode)."""
    from dataclasses import replace

    import scipy.sparse as sp

    from ..design.plan import plan
    from ..model.synth import random_problem
    from ..run.loop import closed_loop
    from ..run.sampled import simulate_sampled

    h = SAMPLED_H
    for m in sizes.get("sampled", [8, 10_000] if sizes.get("full", False) else [8]):
        p = random_problem(m, seed=3, n_pinned=max(1, m // 10))
        if m > 100:
            p = replace(p, horizon=p.horizon / 10)
        steps = int(round(p.horizon / h))
        pl = plan(p, ground_truth=False)
        sp0 = pl.segments[0]
        M, g = closed_loop(p, p.segments[0], sp0.omega, sp0.R)
        N = M.shape[0]
        F = sp.csr_array(sp.identity(N, format="csr") + h * M)
        c = h * np.asarray(g, float)
        x0 = np.concatenate([p.initial.lam, p.initial.chi, p.initial.P_M, p.initial.P_UG])

        def bare():
            x = x0.copy()
            for _ in range(steps):
                x = F @ x + c
            return x

        (tb, nb, xb), (te, ne, tr) = timed_together(  # in turns, as every ratio
            [bare, lambda: simulate_sampled(p, pl, sample=h, dt=p.horizon / 10)], min(repeat, 3))
        xe = np.concatenate([tr.lam[:, -1], tr.chi[:, -1], tr.P_M[:, -1], tr.P_UG[:, -1]])
        err = float(np.abs(xe - xb).max())
        grp = "sampled model (d = 0, h = 0.1 s)"
        for r in (Row(grp, N, "bare loop x ← (I + hM)x + hg, one sparse product per step", tb,
                      nb, f"{m} subgrids × 4 DGs, {steps} steps: {tb / steps * 1e6:.3g} µs per "
                      "step", note="baseline"),
                  Row(grp, N, "edopt simulate_sampled", te, ne,
                      f"{te / steps * 1e6:.3g} µs per step; max |Δ| vs the bare loop at "
                      f"the end {err:.1e}", tb / te)):
            rows.append(r)
            log(r)
