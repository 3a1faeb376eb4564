"""The data of the report figures (a)–(g): what each figure plots, as columns over time.

:func:`figure_data` is the pure data step: ``{key: FigureData}``, one column per curve (a
DG's MC, a subgrid's P_M, …) and one per dashed or dotted line (targets W_jρ, the price
interval, limits, the optimum, the 1 % band) as its value at each output time.  The
renderers of :mod:`edopt.report.figures` only draw these columns, and
:meth:`FigureData.csv_text` writes them beside the figure as ``fig_X.csv`` (header: each
column's name and unit).  The freshness test compares the CSV, not the pixels.  To keep
the committed data small, at most :data:`MAX_ROWS` output times are kept (every k-th, and
the times around each event); the figure draws exactly those.

Precision (the rule of :mod:`edopt.report.numbers`): every value is written with
:data:`~edopt.report.numbers.SIGNIFICANT` = 6 significant digits, and a value whose
magnitude is below its figure's floor (an exact 0 included) as that floor ("< 1e-07"):

- prices (a): 1e-9 $/kWh, VF01's noise floor (NOISE_FACTOR × its tolerance 1e-6);
- powers (b)–(f): 1e-7 kW, the noise floor of VF02–VF07 (NOISE_FACTOR × 1e-4 kW);
- relative errors (g): :data:`ERROR_FLOOR` (what the figure draws as its floor).

Why that is above the noise: the run is a deterministic integration whose results agree
between OpenBLAS thread counts (1 and 2) to the last bit here; the ground truth (cvxpy)
is polished to a KKT residual ~1e-13 of its scale, so the optimum, the targets and the
errors move by ~1e-12 of their scale between solver versions, four orders of magnitude
below a 6th significant digit of the plotted prices (~0.1–1 $/kWh) and powers (~1–1000
kW), and the floors cut off what is pure noise (balances and χ at ~1e-12 kW, errors at
~1e-13).  A value on a rounding boundary may still differ in its last digit; the
freshness test allows one unit there.
"""
from __future__ import annotations

import csv
import io
from dataclasses import dataclass

import numpy as np

from .numbers import data_text

__all__ = ["Series", "FigureData", "figure_data", "MAX_SUBGRIDS_PLOTTED", "ERROR_FLOOR",
           "PRICE_FLOOR", "POWER_FLOOR", "FLOORS", "ERROR_LABELS", "MAX_ROWS"]

MAX_SUBGRIDS_PLOTTED = 12
#: At most about this many output times are plotted and written (the figures are ~600
#: pixels wide; the report's trajectories have ~2400 times): one in k, plus every event's.
MAX_ROWS = 800
#: Floor of figure (g): relative errors below it are drawn at it (and written as it).
ERROR_FLOOR = 1e-10
#: Floor of the price figure (a) [$/kWh]: VF01's noise floor.
PRICE_FLOOR = 1e-9
#: Floor of the power figures (b)–(f) [kW]: the noise floor of VF02–VF07.
POWER_FLOOR = 1e-7
#: Each figure's floor (its CSV's values below it are written as it, and none finer than a
#: hundredth of it: :func:`~edopt.report.numbers.data_digits`).
FLOORS = {"fig_a_mc": PRICE_FLOOR, "fig_b_power": POWER_FLOOR, "fig_c_chi": POWER_FLOOR,
          "fig_d_pm": POWER_FLOOR, "fig_e_balance": POWER_FLOOR, "fig_f_ug": POWER_FLOOR,
          "fig_g_error": ERROR_FLOOR}
#: The curves of figure (g).
ERROR_LABELS = ("MC max|λ − γ|", "P_M max|P_M − P_M*|", "P_UG max|P_UG − P_UG*|",
                "balance max|ΣP + P_M − D|")


@dataclass(frozen=True, eq=False)
class Series:
    """One column of a figure: ``values`` at each output time.

    ``role`` says how it is drawn: ``curve`` (a solid line, ``color`` an index into the
    figure's palette, ``style`` into the line styles), ``target`` (dashed, per segment),
    ``interval`` (dotted grey), ``limit`` (dashed), ``optimum`` (dotted), ``band``.
    """

    name: str
    unit: str
    values: np.ndarray
    role: str = "curve"
    color: int = 0
    style: int = 0


@dataclass(frozen=True, eq=False)
class FigureData:
    """What one figure plots: the time column and its series, with the figure's floor."""

    key: str
    time: np.ndarray
    series: tuple
    floor: float
    events: tuple = ()
    subgrids: tuple = ()  # the names of the plotted subgrids (the colours' legend)
    dropped: int = 0  # subgrids not plotted (beyond MAX_SUBGRIDS_PLOTTED)

    def of(self, role: str) -> list[Series]:
        """The series of one role, in column order."""
        return [s for s in self.series if s.role == role]

    def csv_text(self) -> str:
        """The CSV beside the figure: ``t [s]`` then one column per series, ``name [unit]``;
        every value at the stated precision (:func:`~edopt.report.numbers.data_text`)."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["t [s]"] + [f"{s.name} [{s.unit}]" if s.unit else s.name for s in self.series])
        cols = [s.values for s in self.series]
        for k, t in enumerate(self.time):
            w.writerow([data_text(t)] + [data_text(c[k], self.floor) for c in cols])
        return buf.getvalue()


def _rows(t, seg_of) -> np.ndarray:
    """The output times plotted and written: every k-th so that at most :data:`MAX_ROWS`
    remain, plus each segment's first and last time (the columns around every event)."""
    T = len(t)
    k = max(1, -(-T // MAX_ROWS))
    keep = np.zeros(T, bool)
    keep[::k] = True
    edge = np.flatnonzero(np.diff(seg_of) != 0)
    keep[edge], keep[np.minimum(edge + 1, T - 1)], keep[-1] = True, True, True
    return np.flatnonzero(keep)


def _per_column(segs, seg_of, value) -> np.ndarray:
    """A piecewise-constant column: ``value(segment_plan)`` at every output time."""
    v = np.array([float(value(s)) for s in segs])
    return v[seg_of]


def _dg_curves(p, X, unit, rows, pos) -> list[Series]:
    return [Series(p.dg_names[i], unit, np.asarray(X[i], float), color=int(p.dg_subgrid[i]),
                   style=int(min(pos[i], 3))) for i in rows]


def _errors(ver, seg_of) -> np.ndarray:
    """(4, T) relative errors of figure (g): MCs, P_M, P_UG, balance over the optimum's scale."""
    p, tr = ver.problem, ver.trajectory
    err = np.zeros((4, len(tr.time)))
    for s in ver.segments:
        cols = np.flatnonzero(seg_of == s.index)
        o = s.optimum
        g = o.gamma[p.dg_subgrid]
        sc = [max(float(np.max(np.abs(x))), 1e-12) for x in (g, o.P_M, o.P_UG)]
        err[0, cols] = np.max(np.abs(tr.lam[:, cols] - g[:, None]), axis=0) / sc[0]
        err[1, cols] = np.max(np.abs(tr.P_M[:, cols] - o.P_M[:, None]), axis=0) / sc[1]
        err[2, cols] = np.max(np.abs(tr.P_UG[:, cols] - o.P_UG[:, None]), axis=0) / sc[2]
        err[3, cols] = np.max(np.abs(tr.balance[:, cols]), axis=0) / sc[1]
    return err


def _limits(names, lo, hi, what, unit, T, colors=None) -> list[Series]:
    out = []
    for k, name in enumerate(names):
        for lim, side in ((lo[k], "min"), (hi[k], "max")):
            if np.isfinite(lim):
                out.append(Series(f"{what} {side} {name}", unit, np.full(T, float(lim)), "limit",
                                  color=k if colors is None else colors))
    return out


def figure_data(ver) -> dict:
    """The plotted data of figures (a)–(g) of a Verification: ``{key: FigureData}``."""
    p, tr = ver.problem, ver.trajectory
    t, T = np.asarray(tr.time, float), len(tr.time)
    m_plot = min(p.m, MAX_SUBGRIDS_PLOTTED)
    segs, seg_of = ver.plan.segments, tr.segment_of_column()
    pos = np.zeros(p.n, int)
    for j in range(p.m):
        idx = np.flatnonzero(p.dg_subgrid == j)
        pos[idx] = np.arange(len(idx))
    rows = np.flatnonzero(p.dg_subgrid < m_plot)
    sub = tuple(p.subgrid_names[:m_plot])
    common = dict(events=tuple(float(e.time) for e in p.events), subgrids=sub, dropped=p.m - m_plot)

    keep = _rows(t, seg_of)

    def fig(key, series, floor, **kw):
        series = tuple(Series(x.name, x.unit, np.asarray(x.values, float)[keep], x.role, x.color, x.style)
                       for x in series)
        return FigureData(key, t[keep], series, floor, **{**common, **kw})

    a = _dg_curves(p, tr.lam, "$/kWh", rows, pos)
    a += [Series(f"target W_jρ {sub[j]}", "$/kWh", _per_column(segs, seg_of, lambda s, j=j: s.target_prices[j]),
                 "target", color=j) for j in range(m_plot)]
    a += [Series(f"{name} ρ", "$/kWh", _per_column(segs, seg_of, lambda s, f=f: f(s.segment.prices)), "interval")
          for name, f in (("min", np.min), ("max", np.max))]
    lims = sorted({float(x) for x in np.concatenate([p.p_min[rows], p.p_max[rows]]) if np.isfinite(x)})
    b = _dg_curves(p, tr.P, "kW", rows, pos)
    b += [Series(f"DG limit {x:g}", "kW", np.full(T, x), "limit") for x in lims]
    d = [Series(sub[j], "kW", tr.P_M[j], color=j) for j in range(m_plot)]
    d += [Series(f"P_M* {sub[j]}", "kW", _per_column(segs, seg_of, lambda s, j=j: s.optimum.P_M[j]),
                 "optimum", color=j) for j in range(m_plot)]
    d += _limits(sub, p.pm_min, p.pm_max, "P_M", "kW", T)
    f = [Series(p.ug_names[k], "kW", tr.P_UG[k], color=k) for k in range(p.mu)]
    f += [Series(f"P_UG* {p.ug_names[k]}", "kW", _per_column(segs, seg_of, lambda s, k=k: s.optimum.P_UG[k]),
                 "optimum", color=k) for k in range(p.mu)]
    f += _limits(p.ug_names, p.ug_min, p.ug_max, "P_UG", "kW", T)
    err = _errors(ver, seg_of)
    g = [Series(ERROR_LABELS[k], "", err[k], color=k) for k in range(4)]
    g.append(Series("1 % band (VF08)", "", np.full(T, 0.01), "band"))
    return {
        "fig_a_mc": fig("fig_a_mc", a, FLOORS["fig_a_mc"]),
        "fig_b_power": fig("fig_b_power", b, FLOORS["fig_b_power"]),
        "fig_c_chi": fig("fig_c_chi", _dg_curves(p, tr.chi, "kW", rows, pos), FLOORS["fig_c_chi"]),
        "fig_d_pm": fig("fig_d_pm", d, FLOORS["fig_d_pm"]),
        "fig_e_balance": fig("fig_e_balance", [Series(sub[j], "kW", tr.balance[j], color=j)
                                               for j in range(m_plot)], FLOORS["fig_e_balance"]),
        "fig_f_ug": fig("fig_f_ug", f, FLOORS["fig_f_ug"], dropped=0),
        "fig_g_error": fig("fig_g_error", g, FLOORS["fig_g_error"], dropped=0),
    }
