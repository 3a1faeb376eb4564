"""Rendering of the day report of issue 27 (``edopt day FILE --report DIR``): ``report.md``,
``day.json``, ``intervals.csv`` and the figures ``fig_day.png`` (loads, prices, MCs against
their targets), ``fig_cost.png`` (running cost of distribution and MC error per rule), each
with its data in ``fig_day.csv`` / ``fig_cost.csv``.

It renders a :class:`edopt.studies.day.DayStudy` (typed loosely here: the report stage does
not import the studies); :func:`edopt.studies.day.day_study` computes every number.
"""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from ..model.io import write_atomic

__all__ = ["render_day_report", "interval_rows", "FLOOR"]

#: Values below this magnitude are printed as "< floor" in the text.
FLOOR = 1e-9


def _g(x: float, digits: int = 3) -> str:
    x = float(x)
    if not np.isfinite(x):
        return str(x)
    return f"< {FLOOR:g}" if abs(x) < FLOOR else f"{x:.{digits}g}"


def _csv(header, rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow([f"{v:.6g}" if isinstance(v, (float, np.floating)) else v for v in r])
    return buf.getvalue()


def interval_rows(st) -> tuple[list, list]:
    """(header, rows) of intervals.csv: one row per interval and rule."""
    head = ["interval", "t_start_s", "kind", "rule", "cost_gap_usd", "central_cost_usd",
            "imbalance_kwh", "mc_err_end", "pm_err_end_kw", "ug_err_end_kw", "mc_err_int",
            "pm_err_int_kwh", "ug_err_int_kwh", "settled", "messages", "slowest_rate_per_s"]
    rows = []
    for r in st.runs:
        for k in range(len(st.t_start)):
            rows.append([k, float(st.t_start[k]), st.kind[k], r.rule, r.cost_gap[k],
                         r.central_cost[k], r.imbalance_kwh[k], r.mc_end[k], r.pm_end[k],
                         r.ug_end[k], r.mc_int[k], r.pm_int[k], r.ug_int[k], int(r.settled[k]),
                         int(r.messages[k]), r.slowest[k]])
    return head, rows


def _figures(st, out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = st.t_start / 3600.0
    fig, ax = plt.subplots(3, 1, figsize=(7.0, 7.5), sharex=True)
    ax[0].step(h, st.load_total, where="post")
    ax[0].set_ylabel("total load [kW]")
    for k in range(st.prices.shape[1]):
        ax[1].step(h, st.prices[:, k], where="post", label=f"UG{k + 1}")
    ax[1].set_ylabel("price [$/kWh]")
    ax[1].legend(fontsize=8)
    best = st.runs[[r.rule for r in st.runs].index("redesign")] if any(
        r.rule == "redesign" for r in st.runs) else st.runs[0]
    th = st.time / 3600.0
    for j in range(min(st.target_mc.shape[1], 8)):
        line, = ax[2].plot(th, best.mc_series[j], lw=0.8)
        ax[2].step(h, st.target_mc[:, j], where="post", ls=":", color=line.get_color())
    ax[2].set_ylabel(f"MC [$/kWh] ({best.rule})")
    ax[2].set_xlabel("hour of the day")
    fig.tight_layout()
    fig.savefig(out / "fig_day.png", dpi=110, metadata={"Software": None})
    plt.close(fig)
    fig, ax = plt.subplots(2, 1, figsize=(7.0, 5.5), sharex=True)
    for r in st.runs:
        ax[0].plot(st.t_end / 3600.0, np.cumsum(r.cost_gap), label=r.rule)
        ax[1].semilogy(st.t_end / 3600.0, np.maximum(r.mc_end, FLOOR), label=r.rule)
    ax[0].set_ylabel("running cost of distribution [$]")
    ax[0].legend(fontsize=8)
    ax[1].set_ylabel("MC error at interval end [$/kWh]")
    ax[1].set_xlabel("hour of the day")
    fig.tight_layout()
    fig.savefig(out / "fig_cost.png", dpi=110, metadata={"Software": None})
    plt.close(fig)


def _fig_data(st) -> tuple[str, str]:
    mu, m = st.prices.shape[1], st.target_mc.shape[1]
    head = ["t_start_s", "load_total_kw"] + [f"price_UG{k + 1}" for k in range(mu)] + \
        [f"target_mc_{j}" for j in range(m)]
    rows = [[float(st.t_start[k]), st.load_total[k], *st.prices[k], *st.target_mc[k]]
            for k in range(len(st.t_start))]
    head2 = ["t_end_s"] + [f"{r.rule}_{q}" for r in st.runs for q in ("running_cost_usd", "mc_err_end")]
    rows2 = [[float(st.t_end[k])] + [v for r in st.runs
                                     for v in (float(np.cumsum(r.cost_gap)[k]), r.mc_end[k])]
             for k in range(len(st.t_end))]
    return _csv(head, rows), _csv(head2, rows2)


def _verdicts(st) -> list[str]:
    lines = ["| rule | interval class | intervals | settled within the interval | slowest time constant [s] |",
             "|---|---|---|---|---|"]
    for r in st.runs:
        for cls in ("first", "load", "tariff"):
            idx = [k for k, c in enumerate(st.kind) if c == cls]
            if not idx:
                continue
            n_ok = int(r.settled[idx].sum())
            rate = np.nanmin(r.slowest[idx]) if np.any(np.isfinite(r.slowest[idx])) else np.nan
            tau = _g(1.0 / rate) if np.isfinite(rate) and rate > 0 else "not computed"
            fast = np.isfinite(rate) and rate > 0 and 5.0 / rate < np.min(st.t_end[idx] - st.t_start[idx])
            miss = "settles off target" if fast else "does not settle"
            verdict = "settles on target" if n_ok == len(idx) else (miss if n_ok == 0 else
                                                                    f"{n_ok} of {len(idx)} on target")
            lines.append(f"| {r.rule} | {cls} | {len(idx)} | {verdict} | {tau} |")
    return lines


def render_day_report(st, out) -> list[Path]:
    """Write the day report of ``st`` into folder ``out``; returns the files written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    K = len(st.t_start)
    central = st.runs[0].central_cost.sum()
    md = [f"# A day of operation: {st.problem_name}", "",
          f"{K} intervals of {_g(st.t_end[0] - st.t_start[0])} s; {st.model_words}, output "
          f"step {_g(st.dt)} s; cost of distribution = ∫ (C(t) − C*) dt with C(t) the "
          "distributed dispatch's DG costs plus UG purchases at ρ (docs/how-to/day.md).", "",
          f"Centralized cost of the day: {_g(central, 6)} $.", "",
          "| rule | cost of distribution [$/day] | share of the centralized cost | "
          "imbalance [kWh/day] | intervals settled | design messages |",
          "|---|---|---|---|---|---|"]
    for r in st.runs:
        gap = r.cost_gap.sum()
        md.append(f"| {r.rule} | {_g(gap)} | {_g(gap / central)} | {_g(r.imbalance_kwh.sum())} | "
                  f"{int(r.settled.sum())} of {K} | {int(r.messages.sum())} |")
    for r in st.runs:
        if r.diverged_at is not None:
            md += ["", f"**{r.rule}: the sampled run diverged at t = {_g(r.diverged_at, 6)} s**; "
                   "its intervals from that one on have no numbers (NaN), so its day totals "
                   "cover only the intervals before."]
    md += ["", "On target: every tracking error at the interval's end below 1e-3 of its "
           "scale. Off target: the interval is longer than 5 slowest time constants, so the loop "
           "has settled, but on the point its weights define, not on the interval's optimum. "
           "Interval classes: `first` (from the file's initial state), `load` (loads "
           "change), `tariff` (prices change too).", "", *_verdicts(st), "",
           "![loads, prices, MCs](fig_day.png)", "", "![cost of distribution](fig_cost.png)", "",
           "Data: `day.json` (totals), `intervals.csv` (per interval and rule), `fig_day.csv`, "
           "`fig_cost.csv`.", ""]
    files = {"report.md": "\n".join(md),
             "day.json": json.dumps(_round(st.to_dict()), indent=2, sort_keys=True) + "\n",
             "intervals.csv": _csv(*interval_rows(st))}
    files["fig_day.csv"], files["fig_cost.csv"] = _fig_data(st)
    for name, text in files.items():
        write_atomic(out / name, text)
    _figures(st, out)
    return [out / n for n in (*files, "fig_day.png", "fig_cost.png")]


def _round(obj):
    if isinstance(obj, float):
        return float(f"{obj:.6g}")
    if isinstance(obj, dict):
        return {k: _round(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_round(v) for v in obj]
    return obj
