"""A day of operation (issue 27): does the scheme track a moving optimum, and what does the
lag cost?  ``edopt day FILE`` runs a problem whose events are 15-minute intervals (the files
of ``problems/profiles/``) once per weight rule of :data:`DAY_RULES` and measures, per
interval, the distance of the scheme's trajectory from the centralized optimum and the
**cost of distribution**.

Definitions (``docs/how-to/day.md`` restates them for users):

- the centralized dispatch of interval k is the plan's optimum of that interval's data:
  the analytic one (equal marginal cost γ_j = W_jρ in every subgrid, eq. (MCc); exact
  without DG limits), or the cvxpy ground truth when the problem has limits;
- the distributed dispatch at time t is what the scheme's agents set: DG outputs
  P_i(t) = clip((λ_i − β_i)/(2α_i), p_min, p_max) and UG purchases P_UG(t), the UG agents'
  states (eq. (agg)); its cost rate is
  C(t) = Σ_i (α_i P_i² + β_i P_i) + Σ_k ρ_k P_UG,k(t)  [$/h],
  the centralized C*_k = Σ_i (α_i P_i*² + β_i P_i*) + ρᵀ Wᵀ P_M* with the same ρ;
- the cost of distribution of interval k is ∫_k (C(t) − C*_k) dt / 3600 [$], integrated
  exactly (the piecewise route's Gramians, :func:`edopt.run.piecewise.simulate_piecewise`
  with ``cost``; with DG limits by composite Simpson on the trajectory).  The tracking-error
  integrals use composite Simpson on the exact trajectory sampled every ``dt`` s and, after
  each event, at the offsets dt·2⁻ʲ, j = 1..REFINE (the fast modes decay within seconds).  During transients the
  distributed dispatch need not balance the loads (Σ P + Σ P_UG ≠ Σ d): that energy,
  ∫ (Σ P + Σ P_UG − Σ d) dt [kWh], is reported beside the cost (``imbalance_kwh``), not
  priced into it, so a negative cost of distribution can mean power not bought;
- tracking errors at the interval's end and integrated over it: MC (max over DGs of
  |λ_i − γ_j|), P_M and P_UG (max over subgrids/UGs of the distance to the optimum);
- design messages per event (the scheme's running messages are the same for every rule):
  ``fixed`` 0; ``redesign`` 2(m + μ) (each agent sends its target to the designer and gets
  its row back); ``local`` one per in-edge of each receiver that re-solves its row (its
  in-neighbours' new targets); ``warm`` one per agent whose target changed plus one per
  re-solved row (the designer hears the changed targets and sends only the changed rows).

It computes every number; :mod:`edopt.report.day` only renders them.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.integrate import simpson

from ..design import plan as planning
from ..errors import OptionError
from ..pipeline import run_plan
from ..run.continuous import simulate
from ..run.piecewise import simulate_piecewise, spectrum
from ..run.loop import closed_loop, ug_allocation

__all__ = ["DAY_MODELS", "DAY_RULES", "DayRun", "DayStudy", "day_study", "run_rule", "with_rule", "cost_rate",
           "interval_columns", "refined_times", "SETTLE_TOL", "REFINE"]

#: The weight rules compared at the intervals (edopt.design.events.RULES).
DAY_RULES = ("fixed", "redesign", "local", "warm")
#: The execution models a day runs (the agents would take hours: 864 000 rounds at 0.1 s).
DAY_MODELS = ("continuous", "sampled")
#: An interval has settled when every tracking error at its end is below this fraction of
#: its scale (MC: max γ; powers: max |P_M*| and max |P_UG*|).
SETTLE_TOL = 1e-3
#: Geometric refinement of the output grid after each event (:func:`refined_times`).
REFINE = 8
#: Largest state dimension for which the slowest mode is computed (dense eigenvalues).
EIG_MAX = 1000


def cost_rate(p, lam, P_UG, prices) -> np.ndarray:
    """The distributed dispatch's cost rate C(t) [$/h] of states (n, T) and (μ, T) under
    ``prices`` (μ,) (module docstring)."""
    P = p.output(lam)
    a, b = p.alpha[:, None], p.beta[:, None]
    return np.sum(a * P**2 + b * P, axis=0) + prices @ P_UG


def interval_columns(time_: np.ndarray, t0: float, t1: float) -> slice:
    """The trajectory columns of the interval [t0, t1]: from the state just after the
    event at t0 (the later of a repeated t0) to the state just before the event at t1."""
    i0 = int(np.searchsorted(time_, t0, side="right")) - 1
    i1 = int(np.searchsorted(time_, t1, side="left"))
    return slice(i0, i1 + 1)


@dataclass(frozen=True, eq=False)
class DayRun:
    """One weight rule over the day: per-interval arrays (K,)."""

    rule: str
    cost_gap: np.ndarray  # ∫ (C − C*) dt [$]
    central_cost: np.ndarray  # ∫ C* dt [$]
    imbalance_kwh: np.ndarray
    mc_end: np.ndarray  # [$/kWh]
    pm_end: np.ndarray  # [kW]
    ug_end: np.ndarray  # [kW]
    mc_int: np.ndarray  # ∫ MC error dt [$/kWh · h]
    pm_int: np.ndarray  # [kWh]
    ug_int: np.ndarray  # [kWh]
    settled: np.ndarray  # bool
    messages: np.ndarray  # design messages at the interval's start (int)
    slowest: np.ndarray  # slowest decay rate of the interval's loop [1/s] (nan: not computed)
    sim_time: float  # [s] wall time of the exact simulation
    plan_time: float
    mc_series: np.ndarray = field(repr=False)  # (m, T) flexible agents' MCs
    gap_series: np.ndarray = field(repr=False)  # (T,) C − C* [$/h]
    diverged_at: float | None = None  # [s] a sampled run that stopped (None: ran the day)

    def to_dict(self) -> dict:
        d = {"rule": self.rule, "cost_of_distribution_usd": float(self.cost_gap.sum()),
             "imbalance_kwh": float(self.imbalance_kwh.sum()),
             "intervals_settled": int(self.settled.sum()),
             "design_messages": int(self.messages.sum())}
        if self.diverged_at is not None:
            d["diverged_at_s"] = float(self.diverged_at)
        return d


@dataclass(frozen=True, eq=False)
class DayStudy:
    """Every number of the day report (:func:`day_study`), rendered by
    :func:`edopt.report.day.render_day_report`."""

    problem_name: str
    t_start: np.ndarray  # (K,) [s]
    t_end: np.ndarray
    kind: tuple  # per interval: "first", "load", "tariff" (prices change too)
    load_total: np.ndarray  # (K,) Σ d [kW]
    prices: np.ndarray  # (K, μ) [$/kWh]
    target_mc: np.ndarray  # (K, m) W_jρ
    central_rate: np.ndarray  # (K,) C* [$/h]
    runs: tuple  # DayRun per rule
    time: np.ndarray = field(repr=False)  # (T,) the output grid (every run's)
    dt: float = 0.0
    model: str = "continuous"  # execution model (DAY_MODELS)
    model_options: dict = field(default_factory=dict)  # the sampled model's options

    @property
    def model_words(self) -> str:
        """The execution model in words, for the report and the CLI."""
        if self.model == "continuous":
            return "exact continuous model"
        o = self.model_options
        extra = "" if o.get("loss_compensation", "none") == "none" else \
            f", loss compensation {o['loss_compensation']}"
        d = o.get("delay", 0)
        return (f"sampled model (h = {o.get('sample'):g} s, delay {d} step{'' if d == 1 else 's'}, "
                f"loss {o.get('loss', 0.0):g}, seed {o.get('seed')}{extra}; cost summed exactly over "
                "the held samples)")

    def to_dict(self) -> dict:
        d = {"problem": self.problem_name, "intervals": len(self.t_start), "dt_s": self.dt,
             "rules": [r.to_dict() for r in self.runs]}
        if self.model != "continuous":  # the continuous day's file stays as it was
            d["model"] = {"name": self.model, **self.model_options}
        return d


def with_rule(p, rule: str):
    """The problem with every event's weight rule set to ``rule``."""
    evs = tuple(dataclasses.replace(ev, weights=rule) for ev in p.events)
    return dataclasses.replace(p, events=evs)


def _messages(p, pl, rule: str) -> np.ndarray:
    """Design messages at each interval's start (module docstring)."""
    out = np.zeros(len(pl.segments), np.int64)
    if rule == "fixed":
        return out
    for k in range(1, len(pl.segments)):
        if rule == "redesign":
            out[k] = 2 * (p.m + p.mu)
            continue
        for new, old in ((pl.segments[k].omega, pl.segments[k - 1].omega),
                         (pl.segments[k].R, pl.segments[k - 1].R)):
            d = sp.csr_array(abs(sp.csr_array(new.weights) - sp.csr_array(old.weights)))
            d.data[d.data <= 1e-12 * max(float(np.max(np.abs(old.weights.data), initial=1)), 1)] = 0
            d.eliminate_zeros()
            rows = np.flatnonzero(np.diff(d.indptr) > 0)
            if rule == "local":
                out[k] += int(np.diff(sp.csr_array(new.weights).indptr)[rows].sum())
            else:
                out[k] += len(rows) + int(np.sum(~np.isclose(new.v, old.v, rtol=1e-12, atol=0)))
    return out


def _slowest(p, sp_, cache: dict) -> float:
    """The slowest nonzero decay rate −max Re λ(M) of a segment's loop [1/s] (nan above
    EIG_MAX states).  M is block lower triangular (:mod:`edopt.run.piecewise`), so its
    spectrum is that of the (λ, χ, P_M) block, set by Ω (cached in ``cache``), and of the
    small UG block U.  The marginal modes (the estimator's invariants) are excluded."""
    ny = 2 * p.n + p.m
    if ny + p.mu > EIG_MAX:
        return float("nan")
    w = sp_.omega.weights
    key = (w.data.tobytes(), w.indices.tobytes(), sp_.omega.rho, id(p.adjacency(sp_.segment)[0]))
    if key not in cache:
        M, _ = closed_loop(p, sp_.segment, sp_.omega, sp_.R)
        cache[key] = spectrum(M[:ny, :ny]).real  # by strongly connected components
    U = ug_allocation(p, p.adjacency(sp_.segment)[1], sp_.R).toarray()
    ev = np.concatenate([cache[key], np.linalg.eigvals(U).real])
    ev = ev[ev < -1e-9]
    return float(-ev.max()) if len(ev) else float("nan")


def refined_times(p, dt: float) -> list[float]:
    """Extra output times: after each event the offsets dt·2⁻ʲ, j = 1..REFINE, so that the
    quadrature resolves the fast transient (rates up to 4/s) that a step dt would skip."""
    off = dt * 0.5 ** np.arange(1, REFINE + 1)
    return sorted(float(s.t_start + o) for s in p.segments for o in off
                  if s.t_start + o < s.t_end)


def run_rule(p, rule: str, *, dt: float, model: str = "continuous", options=None):
    """Plan and simulate ``p`` with every event's rule set to ``rule``: (plan, trajectory,
    plan time, simulation time).  ``continuous`` (default) is the exact continuous model:
    the piecewise route (:func:`edopt.run.piecewise.simulate_piecewise`) without DG limits,
    else ``simulate``.  ``sampled`` runs :func:`edopt.run.sampled.simulate_sampled` with
    ``options`` (``sample``, ``delay``, ``loss``, ``seed``, ``loss_compensation``) through
    :func:`edopt.pipeline.run_plan`, recording every ``dt`` and at the refined times."""
    if model not in DAY_MODELS:
        raise OptionError(f"model: a day runs one of {', '.join(DAY_MODELS)}, found {model!r}")
    q = with_rule(p, rule)
    t0 = time.perf_counter()
    pl = planning.plan(q, ground_truth=q.has_dg_limits)
    t1 = time.perf_counter()
    times = refined_times(q, dt)
    if model == "sampled":
        tr = run_plan(q, pl, model="sampled", options={**(options or {}), "dt": dt,
                                                        "times": times, "cost": True})
    elif options:
        raise OptionError(f"the continuous day takes no model options, found {sorted(options)}")
    else:
        tr = simulate(q, pl, dt=dt, times=times) if q.has_dg_limits else \
            simulate_piecewise(q, pl, dt=dt, times=times, cost=True)
    return pl, tr, t1 - t0, time.perf_counter() - t1


def _optimum(sp_):
    return sp_.optimum if sp_.optimum is not None else sp_.reachable


def day_study(p, *, rules=DAY_RULES, dt: float = 5.0, progress=None,
              model: str = "continuous", options=None) -> DayStudy:
    """Every number of the day report: each rule of ``rules`` run on ``p`` (output step
    ``dt`` [s]) against each interval's centralized optimum.  ``model``: ``continuous``
    (default: exact) or ``sampled`` with ``options`` (see :func:`run_rule`).  A sampled run
    that diverges stops there: every interval from the one it diverged in on is NaN (not
    settled) and the run's ``diverged_at`` says when."""
    say = progress or (lambda *a: None)
    options = dict(options or {})
    if model == "sampled" and options.get("seed") is None:
        # one seed for every rule (they meet the same losses), drawn here and reported
        options["seed"] = int(np.random.SeedSequence().entropy)
    segs = p.segments
    K = len(segs)
    kind = tuple("first" if s.index == 0 else
                 ("tariff" if s.prices is not segs[s.index - 1].prices else "load") for s in segs)
    runs = []
    T = np.zeros(0)
    central_rate = target = None
    for r_i, rule in enumerate(rules):
        say(r_i, len(rules), f"day: rule {rule}")
        pl, tr, t_plan, t_sim = run_rule(p, rule, dt=dt, model=model, options=options)
        stop = getattr(tr, "diverged_at", None)
        q = tr.problem
        if len(tr.time) > len(T):
            T = tr.time
        opt = [_optimum(s) for s in pl.segments]
        P_UG_opt = np.array([s.segment.W.T @ o.P_M for s, o in zip(pl.segments, opt)])
        central_rate = np.array([float(np.sum(q.alpha * o.P**2 + q.beta * o.P)
                                       + s.segment.prices @ u)
                                 for s, o, u in zip(pl.segments, opt, P_UG_opt)])
        target = np.array([s.segment.target_prices for s in pl.segments])
        arr = {k: np.full(K, np.nan) for k in ("gap", "imb", "mce", "pme", "uge", "mci", "pmi",
                                               "ugi", "slow")}
        arr["cen"] = np.zeros(K)
        settled = np.zeros(K, bool)
        eig_cache: dict = {}
        gap_series = np.full(len(tr.time), np.nan)
        exact, spans = tr.execution.get("cost_integral_usd"), tr.execution.get("cost_span_s")
        for k, s in enumerate(pl.segments):
            seg = s.segment
            arr["cen"][k] = central_rate[k] * (seg.t_end - seg.t_start) / 3600.0
            arr["slow"][k] = _slowest(q, s, eig_cache)
            if stop is not None and seg.t_end > stop - 1e-9:
                continue  # the run stopped in or before this interval: no numbers
            cols = interval_columns(tr.time, seg.t_start, seg.t_end)
            t = tr.time[cols]
            lam, PM, PUG = tr.lam[:, cols], tr.P_M[:, cols], tr.P_UG[:, cols]
            gap = cost_rate(q, lam, PUG, seg.prices) - central_rate[k]
            gap_series[cols] = gap
            hours = t / 3600.0
            # the sampled model's sums cover its sample-aligned span of the interval
            a, b = spans[k] if spans is not None else (seg.t_start, seg.t_end)
            arr["gap"][k] = (exact[k] - central_rate[k] * (b - a) / 3600.0
                             if exact is not None else simpson(gap, x=hours))
            bal = q.output(lam).sum(axis=0) + PUG.sum(axis=0) - seg.loads.sum()
            arr["imb"][k] = simpson(bal, x=hours)
            gam = target[k][q.dg_subgrid]
            e_mc = np.max(np.abs(lam - gam[:, None]), axis=0)
            e_pm = np.max(np.abs(PM - opt[k].P_M[:, None]), axis=0)
            e_ug = np.max(np.abs(PUG - P_UG_opt[k][:, None]), axis=0)
            arr["mce"][k], arr["pme"][k], arr["uge"][k] = e_mc[-1], e_pm[-1], e_ug[-1]
            arr["mci"][k] = simpson(e_mc, x=hours)
            arr["pmi"][k] = simpson(e_pm, x=hours)
            arr["ugi"][k] = simpson(e_ug, x=hours)
            settled[k] = (e_mc[-1] <= SETTLE_TOL * np.max(gam)
                          and e_pm[-1] <= SETTLE_TOL * max(np.max(np.abs(opt[k].P_M)), 1.0)
                          and e_ug[-1] <= SETTLE_TOL * max(np.max(np.abs(P_UG_opt[k])), 1.0))
        runs.append(dict(rule=rule, cost_gap=arr["gap"], central_cost=arr["cen"],
                         imbalance_kwh=arr["imb"], mc_end=arr["mce"], pm_end=arr["pme"],
                         ug_end=arr["uge"], mc_int=arr["mci"], pm_int=arr["pmi"],
                         ug_int=arr["ugi"], settled=settled, messages=_messages(q, pl, rule),
                         slowest=arr["slow"], sim_time=t_sim, plan_time=t_plan,
                         mc_series=tr.lam[p.flexible], gap_series=gap_series, diverged_at=stop))
    say(len(rules), len(rules), "day: done")
    # a diverged run's series stop early: NaN to the common grid (the longest run's)
    for r in runs:
        for key in ("mc_series", "gap_series"):
            x = r[key]
            if x.shape[-1] < len(T):
                pad = np.full(x.shape[:-1] + (len(T) - x.shape[-1],), np.nan)
                r[key] = np.concatenate([x, pad], axis=-1)
    return DayStudy(p.name, np.array([s.t_start for s in segs]), np.array([s.t_end for s in segs]),
                    kind, np.array([s.loads.sum() for s in segs]), np.array([s.prices for s in segs]),
                    target, central_rate, tuple(DayRun(**r) for r in runs), T, dt, model,
                    options)
