"""The report of a scenario sweep: ``report.md``, a self-contained ``report.html`` and
PNG figures beside them (matplotlib, Agg).  It renders the rows :mod:`edopt.studies.sweep`
computed (results.csv's rows, the base problems' rows, the summary); it solves nothing.

Figures: the verdict share per problem; for each axis, the MC error (VF01) and the UG
output error to the optimum (VF06) of every scenario against the axis value; the share of
scenarios whose verdict differs from the base problem's, per problem and axis value.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from .verdicts import verdict
from .blocks import Figure, Heading, HtmlStyle, Para, Table, to_html, to_markdown
from ..model.io import write_atomic
from ..verify.checks import DEFAULT_TOLERANCES

__all__ = ["write_sweep_report", "ERROR_CODES", "FLOOR"]

#: The errors plotted and tabulated per axis: code -> (label, unit).
ERROR_CODES = {"VF01": ("MC error max|λ_i − γ_j|", "$/kWh"),
               "VF03": ("exchange power error max|P_M,j − P_M,j*|", "kW"),
               "VF06": ("UG output error max|P_UG,k − P_UG,k*|", "kW")}
#: Values at or below this are drawn at it on the log-scale figures (exact zeros).
FLOOR = 1e-16


def _num(x):
    """A cell as a number: ``"<1e-09"`` (a value below its noise floor, written as the
    floor) is the floor; what is not a number is NaN."""
    if isinstance(x, str) and x.startswith("<"):
        x = x[1:]
    try:
        return float(x)
    except (TypeError, ValueError):
        return np.nan


def _g(x, d=3) -> str:
    if isinstance(x, str) and x.startswith("<"):
        return "< " + _g(x[1:], d)
    x = _num(x)
    if not np.isfinite(x):
        return "–" if np.isnan(x) else ("∞" if x > 0 else "−∞")
    if x == 0:
        return "0"
    return f"{x:.{d}g}"


def _stats(cells) -> list[str]:
    """The smallest, the (lower) median and the largest of ``cells``, each an actual cell
    (so a floored one keeps its "< floor")."""
    if not cells:
        return ["–"] * 3
    order = sorted(cells, key=lambda c: (_num(c), not str(c).startswith("<")))
    return [_g(order[0]), _g(order[(len(order) - 1) // 2]), _g(order[-1])]


def _label(v) -> str:
    if isinstance(v, (list, tuple)):
        if all(isinstance(s, str) for s in v):
            return "+".join(v)
        return "per subgrid"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _categorical(rows, axis, spec=None) -> bool:
    """Drawn by category: names and strings, and the values of a grid axis; a random
    numeric axis is continuous (scatter, tercile table)."""
    vals = [r.get(axis) for r in rows]
    if any(isinstance(v, str) or (isinstance(v, (list, tuple)) and v and isinstance(v[0], str))
           for v in vals):
        return True
    if spec is not None and axis in dict(spec.random):
        return dict(dict(spec.random)[axis]).get("distribution") == "choice"
    return not any(isinstance(v, (list, tuple)) for v in vals)


def _x(v) -> float:
    """A numeric position for a numeric axis value (per-subgrid factors: their mean)."""
    if isinstance(v, (list, tuple)):
        return float(np.mean(v))
    return _num(v)


# ------------------------------------------------------------------ figures
def _png(plt, fig) -> bytes:
    """A figure as PNG bytes (no metadata), closed."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight",
                metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def _axis_figure(plt, spec, rows, axis, colors) -> tuple[bytes, str]:
    """VF01 and VF06 of every scenario against one axis (by category or by value)."""
    problems = [p[0] for p in spec.problems]
    cat = _categorical(rows, axis, spec)
    labels = sorted({_label(r.get(axis)) for r in rows if axis in r},
                    key=lambda s: (_num(s) if np.isfinite(_num(s)) else np.inf, s))
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, code in zip(axs, ("VF01", "VF06")):
        for k, p in enumerate(problems):
            rs = [r for r in rows if r["problem"] == p and not r.get("error")]
            if not rs:
                continue
            y = np.maximum([_num(r.get(code)) for r in rs], FLOOR)
            if cat:
                x = np.array([labels.index(_label(r.get(axis))) for r in rs], float)
                x += (k - (len(problems) - 1) / 2) * 0.6 / max(len(problems), 1)
            else:
                x = np.array([_x(r.get(axis)) for r in rs])
            ax.scatter(x, y, s=12, color=colors[p], label=p, alpha=0.8)
        tol = dict(spec.tolerances).get(code, DEFAULT_TOLERANCES.get(code))
        if tol:
            ax.axhline(tol, color="0.3", lw=0.8, ls="--")
            ax.annotate(f"tolerance {tol:g}", (0.01, tol), xycoords=("axes fraction", "data"),
                        fontsize=7, va="bottom", color="0.3")
        ax.set_yscale("log")
        if cat:
            ax.set_xticks(range(len(labels)), labels, rotation=30 if len(labels) > 4 else 0,
                          fontsize=8)
        ax.set_xlabel(axis + (" (mean over subgrids)" if any(
            isinstance(r.get(axis), (list, tuple)) and r.get(axis) and
            not isinstance(r.get(axis)[0], str) for r in rows) else ""))
        label, unit = ERROR_CODES[code]
        ax.set_ylabel(f"{code} [{unit}]")
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
    axs[1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5), frameon=False)
    return (_png(plt, fig), f"MC error (VF01) and UG output error (VF06) of "
                            f"every scenario against `{axis}` (values <= {FLOOR:g} "
                            f"drawn at {FLOOR:g}; dashed: the tolerance)")


def _figures(spec, rows, base, summary) -> dict[str, tuple[bytes, str]]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    problems = [p[0] for p in spec.problems]
    colors = {p: plt.get_cmap("tab10")(k % 10) for k, p in enumerate(problems)}
    base_v = {r["problem"]: verdict(r) for r in base}
    out = {}

    # verdict share per problem
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(problems) + 1.2))
    left = np.zeros(len(problems))
    for v, col in (("passed", "tab:green"), ("failed", "tab:red"), ("error", "0.6")):
        share = np.array([sum(verdict(r) == v for r in rows if r["problem"] == p)
                          / max(1, sum(r["problem"] == p for r in rows)) for p in problems])
        ax.barh(problems, share, left=left, color=col, label=v)
        left += share
    for k, p in enumerate(problems):
        ax.text(1.01, k, f"base: {base_v.get(p, '–')}", va="center", fontsize=8)
    ax.set_xlim(0, 1)
    ax.invert_yaxis()
    ax.set_xlabel("share of scenarios")
    ax.legend(loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=3, fontsize=8, frameon=False)
    out["fig_verdicts"] = (_png(plt, fig), "Verdict share per problem (the base problem's "
                                           "verdict at the right)")

    # errors per axis value
    for axis in spec.axes:
        out[f"fig_axis_{axis}"] = _axis_figure(plt, spec, rows, axis, colors)

    # flips relative to the base verdict
    flips = [(r, base_v.get(r["problem"])) for r in rows if not r.get("error")]
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(problems) + 1.2))
    share = [sum(verdict(r) != b for r, b in flips if r["problem"] == p)
             / max(1, sum(r["problem"] == p for r, _ in flips)) for p in problems]
    ax.barh(problems, share, color="tab:purple")
    for k, s in enumerate(share):
        ax.text(s + 0.01, k, f"{s:.0%}", va="center", fontsize=8)
    ax.set_xlim(0, 1.1)
    ax.invert_yaxis()
    ax.set_xlabel("share of scenarios whose verdict differs from the base problem's")
    out["fig_flips"] = (_png(plt, fig), "Scenarios that flip the verdict, per problem")
    return out


# ------------------------------------------------------------------ content
#: The sweep report's HTML look.
STYLE = HtmlStyle("body{font-family:sans-serif;max-width:1100px;margin:2em auto;}"
                  "table{border-collapse:collapse;font-size:0.85em;margin:1em 0}"
                  "td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}"
                  "td:first-child,th:first-child{text-align:left}img{max-width:100%}",
                  sep="", markup=False)


def _fig(stem, captions) -> list:
    """The figure ``stem`` if it was drawn."""
    return [Figure(f"{stem}.png", captions[stem])] if stem in captions else []


def _verdict_blocks(spec, rows, base_v, summary, captions) -> list:
    """Title, what ran, and the verdicts per problem."""
    problems = [p[0] for p in spec.problems]
    n = len(rows)
    b: list = [Heading(f"Scenario sweep `{spec.name}`")]
    done = "complete" if summary["complete"] else f"PARTIAL: {n} of {summary['scenarios']}"
    b.append(Para(f"{n} scenarios ({done}) over {len(problems)} problem(s); axes: "
                  + (", ".join(f"`{a}`" for a in spec.axes) or "none") + f"; seed {spec.seed}, "
                  f"{spec.samples} random draw(s) per grid point; spec `{spec.source}`. Executor: "
                  f"{summary['executor']}. A verdict is the verification's: every check of every "
                  "segment within its tolerance."))
    head = ["problem", "base verdict", "base worst", "scenarios", "passed", "failed", "error",
            "flips"]
    tab = []
    for p in problems:
        d = summary["problems"].get(p, {})
        br = base_v.get(p, {})
        tab.append([p, verdict(br) if br else "–",
                    f"{br.get('worst_code', '')} {_g(br.get('worst_value'))}" if br else "–",
                    str(sum(d.get(k, 0) for k in ("passed", "failed", "error"))),
                    str(d.get("passed", 0)), str(d.get("failed", 0)), str(d.get("error", 0)),
                    str(d.get("flipped", 0))])
    return b + [Heading("Verdicts", 2), Table(head, tab)] + _fig("fig_verdicts", captions)


def _range_blocks(problems, rows, base_v) -> list:
    """The smallest, median and largest value of each error per problem."""
    b = [Heading("How far the errors move", 2),
         Para("Over every scenario of each problem (error rows left out): the smallest, "
              "the (lower) median and the largest value of each error, beside the base problem's; "
              "\"< x\" is a value below its noise floor x (1e-3 × the check's tolerance), "
              "as in the verification reports.")]
    head = ["problem", "error", "base", "min", "median", "max"]
    tab = []
    for p in problems:
        rs = [r for r in rows if r["problem"] == p and not r.get("error")]
        for code, (label, unit) in ERROR_CODES.items():
            tab.append([p, f"{code} [{unit}]", _g(base_v.get(p, {}).get(code)),
                        *_stats([r.get(code) for r in rs])])
    return b + [Table(head, tab)]


def _axis_blocks(spec, rows, problems, axis, captions) -> list:
    """One axis: the median errors per value (or per third of the values drawn)."""
    b = [Heading(f"Axis `{axis}`", 2)]
    cat = _categorical(rows, axis, spec)
    if not cat:  # continuous: three bins of equal count over the values drawn
        xs = np.array([_x(r.get(axis)) for r in rows])
        edges = np.nanquantile(xs, [0, 1 / 3, 2 / 3, 1]) if np.any(np.isfinite(xs)) \
            else np.zeros(4)
        binlab = [f"{edges[k]:.3g}–{edges[k + 1]:.3g}" for k in range(3)]
        for r, x in zip(rows, xs):
            r["_bin"] = "–" if not np.isfinite(x) else \
                binlab[min(max(int(np.searchsorted(edges, x, side="right")) - 1, 0), 2)]
    key = (lambda r: _label(r.get(axis))) if cat else (lambda r: r["_bin"])
    labels = sorted({_label(r.get(axis)) for r in rows},
                    key=lambda s: (_num(s) if np.isfinite(_num(s)) else np.inf, s)) \
        if cat else binlab
    head = ["problem", "error"] + [f"{axis} = {lab}" if cat else f"{axis} in {lab}"
                                   for lab in labels]
    tab = []
    for p in problems:
        for code in ("VF01", "VF06"):
            cells = []
            for lab in labels:
                v = [r.get(code) for r in rows if r["problem"] == p
                     and not r.get("error") and key(r) == lab]
                ok = sum(verdict(r) == "passed" for r in rows if r["problem"] == p
                         and key(r) == lab)
                tot = sum(key(r) == lab for r in rows if r["problem"] == p)
                cells.append(f"{_stats(v)[1]} ({ok}/{tot} pass)" if v else "–")
            tab.append([p, f"{code} median", *cells])
    b += [Para("Median error per value, and how many scenarios pass." if cat else
               "Median error per third of the values drawn (equal counts; per-subgrid "
               "factors by their mean), and how many scenarios pass."),
          Table(head, tab)]
    for r in rows:
        r.pop("_bin", None)
    return b + _fig(f"fig_axis_{axis}", captions)


def _flip_blocks(spec, rows, base_v, summary, captions) -> list:
    """The scenarios that flip the verdict, those that raised, and the timing."""
    n = len(rows)
    b = [Heading("Scenarios that flip the verdict", 2)]
    flips = [r for r in rows if not r.get("error") and r["problem"] in base_v
             and verdict(r) != verdict(base_v[r["problem"]])]
    b.append(Para(f"{len(flips)} of {n} scenarios reach another verdict than their base "
                  "problem" + (" (the first 40 below)." if len(flips) > 40 else ".")))
    if flips:
        head = ["scenario", "problem", *spec.axes, "verdict", "worst"]
        b.append(Table(head, [[str(r["scenario"]), r["problem"],
                               *[_label(r.get(a)) for a in spec.axes], verdict(r),
                               f"{r.get('worst_code')} {_g(r.get('worst_value'))}"]
                              for r in flips[:40]]))
    b += _fig("fig_flips", captions)
    errs = [r for r in rows if r.get("error")]
    if errs:
        b += [Heading("Scenarios that raised", 2),
              Para(f"{len(errs)} scenario(s) ended with an error (the first 20 below)."),
              Table(["scenario", "problem", "error"],
                    [[str(r["scenario"]), r["problem"], r["error"]] for r in errs[:20]])]
    t = summary["timing"]
    b.append(Para(f"Timing (not in results.csv): {t['tasks_run']} task(s) run in "
                  f"{t['wall_s']:.1f} s, {t['tasks_from_journal']} from the journal."))
    return b


def _blocks(spec, rows, base, summary, captions) -> list:
    """The report as blocks (:mod:`edopt.report.blocks`); ``captions`` holds the figures
    drawn (stem -> caption)."""
    problems = [p[0] for p in spec.problems]
    base_v = {r["problem"]: r for r in base}
    b = _verdict_blocks(spec, rows, base_v, summary, captions) + _range_blocks(problems, rows, base_v)
    for axis in spec.axes:
        b += _axis_blocks(spec, rows, problems, axis, captions)
    return b + _flip_blocks(spec, rows, base_v, summary, captions)


def write_sweep_report(out, spec, rows: list[dict], base: list[dict], summary: dict) -> None:
    """Write ``report.md``, ``report.html`` and the figures (PNG) into folder ``out``.

    Parameters
    ----------
    out : path
    spec : edopt.studies.sweep.SweepSpec
    rows, base : list of dict
        The scenarios' rows and the base problems' rows (as :func:`edopt.studies.sweep.run_task`
        returns them).
    summary : dict
        As written to ``summary.json``.
    """
    out = Path(out)
    figs = _figures(spec, rows, base, summary) if rows else {}
    captions = {k: cap for k, (_, cap) in figs.items()}
    blocks = _blocks(spec, rows, base, summary, captions)
    for stem, (data, _) in figs.items():
        write_atomic(out / f"{stem}.png", data)
    write_atomic(out / "report.md", to_markdown(blocks))
    write_atomic(out / "report.html", to_html(blocks, f"Sweep {spec.name}", STYLE,
                                              images={k: d for k, (d, _) in figs.items()}))
