"""The report figures (a)–(g), rendered by matplotlib (Agg) as PNG, SVG or PDF bytes.

(a) MCs with the targets W_jρ dashed and the price interval [min ρ, max ρ] dotted,
(b) DG outputs with their limits, (c) χ, (d) P_M with the optimum and the P_M limits,
(e) balance, (f) UG outputs with the optimum and the UG limits, (g) the relative error to
the optimum (log scale) with VF08's 1 % band.  Legends sit outside the axes.

Each figure is drawn by its own renderer from the data of :func:`edopt.report.figdata.figure_data`
alone (the same data are written beside it as ``fig_X.csv``; those, not the pixels, are
what the freshness test compares).  No dates or versions are written (``metadata``; the
PNG ``Software`` chunk is dropped) and SVG ids are salted with a constant, so the same
data with the same matplotlib and FreeType give the same bytes.
"""
from __future__ import annotations

import io

import numpy as np

from .figdata import ERROR_FLOOR, MAX_SUBGRIDS_PLOTTED, FigureData, figure_data
from ..errors import OptionError

__all__ = ["FIGURES", "FORMATS", "MAX_SUBGRIDS_PLOTTED", "ERROR_FLOOR", "figures", "figure_notes",
           "render", "RENDERERS"]

#: file stem -> caption title
FIGURES = {
    "fig_a_mc": "(a) Marginal cost λ_i of every DG [$/kWh]",
    "fig_b_power": "(b) DG outputs P_i [kW]",
    "fig_c_chi": "(c) Estimated power mismatch χ_i [kW]",
    "fig_d_pm": "(d) Exchange power P_M,j per subgrid [kW]",
    "fig_e_balance": "(e) Supply–demand balance Σ P_i + P_M,j − D_j per subgrid [kW]",
    "fig_f_ug": "(f) UG outputs P_UG,k [kW]",
    "fig_g_error": "(g) Relative error to the centralized optimum (log scale)",
}
#: Figure formats of ``--format`` (PNG is the default and what HTML embeds, except SVG,
#: which HTML inlines).
FORMATS = ("png", "svg", "pdf")
_STYLES = ["-", "--", ":", "-."]
_SAVE_META = {"png": {"Software": None},
              "svg": {"Date": None, "Creator": None, "Format": None, "Type": None},
              "pdf": {"Creator": None, "Producer": None, "CreationDate": None}}
_RC = {"svg.hashsalt": "edopt", "svg.fonttype": "path", "pdf.compression": 6, "path.simplify": True}
_TARGET = (0, (5, 3))
_LIMIT = (0, (9, 3))  # long dashes, so they differ from DG 2's dashed curves


def _coincide(series: np.ndarray, names, scale: float) -> list[list[str]]:
    """Groups of rows of ``series`` (k, T) equal to within 1e-6 × scale at every time."""
    left = list(range(series.shape[0]))
    groups = []
    tol = 1e-6 * max(scale, 1e-12)
    while left:
        i = left.pop(0)
        g = [j for j in left if np.max(np.abs(series[j] - series[i])) <= tol]
        left = [j for j in left if j not in g]
        if g:
            groups.append([names[i]] + [names[j] for j in g])
    return groups


def _same_targets(ver, data: bool = False) -> str:
    """Subgrids sharing a target W_jρ in every segment (their MCs overlap at rest); with
    ``data`` also identical DGs (α, β, limits) and loads (their outputs and P_M overlap)."""
    p = ver.problem
    keys = []
    for j in range(p.m):
        k = tuple(round(float(s.target_prices[j]), 9) for s in ver.plan.segments)
        if data:
            ix = np.flatnonzero(p.dg_subgrid == j)
            k += tuple(tuple(np.round(np.asarray(x, float)[ix], 9).tolist())
                       for x in (p.alpha, p.beta, p.p_min, p.p_max))
            k += tuple(tuple(np.round(np.asarray(s.segment.loads, float)[ix], 9).tolist())
                       for s in ver.plan.segments)
        keys.append(k)
    groups = {}
    for j, k in enumerate(keys):
        groups.setdefault(k, []).append(p.subgrid_names[j])
    same = [g for g in groups.values() if len(g) > 1]
    if not same:
        return ""
    what = "targets W_jρ, DGs and loads" if data else "targets W_jρ"
    return ("; ".join(" = ".join(g) for g in same[:8]) + f" share their {what}"
            + (" in every segment" if len(ver.segments) > 1 else ""))


def figure_notes(ver) -> dict[str, str]:
    """Per figure: which curves coincide (said in the caption, since they hide each other)."""
    p, tr = ver.problem, ver.trajectory
    m_plot = min(p.m, MAX_SUBGRIDS_PLOTTED)
    sub_dg = [np.flatnonzero(p.dg_subgrid == j) for j in range(m_plot)]
    notes = {}
    same_t, same_d = _same_targets(ver), _same_targets(ver, data=True)
    for key, X in (("fig_a_mc", tr.lam), ("fig_b_power", tr.P), ("fig_c_chi", tr.chi)):
        scale = float(np.max(np.abs(X))) if X.size else 1.0
        # subgrids whose DGs' curves all coincide (same sizes)
        sizes = {len(ix) for ix in sub_dg}
        txt = []
        if len(sizes) == 1:
            stacked = np.stack([X[ix].ravel() for ix in sub_dg])
            g = _coincide(stacked, p.subgrid_names[:m_plot], scale)
            if g:
                txt.append("the curves of " + "; ".join(" = ".join(x) for x in g)
                           + " coincide throughout")
        same = same_t if key == "fig_a_mc" else (same_d if key == "fig_b_power" else "")
        if same:
            txt.append(f"after convergence the curves of these subgrids overlap: {same}")
        notes[key] = "; ".join(txt)
    for key, X in (("fig_d_pm", tr.P_M[:m_plot]), ("fig_e_balance", tr.balance[:m_plot]),
                   ("fig_f_ug", tr.P_UG)):
        names = p.ug_names if key == "fig_f_ug" else p.subgrid_names[:m_plot]
        scale = float(np.max(np.abs(X))) if X.size else 1.0
        if key == "fig_e_balance":
            scale = max(float(np.max(np.abs(tr.P_M))), 1.0)
        g = _coincide(X, names, scale)
        txt = ["the curves of " + "; ".join(" = ".join(x) for x in g) + " coincide throughout"] if g else []
        if key == "fig_d_pm" and same_d:
            txt.append(f"after convergence the curves of these subgrids overlap: {same_d}")
        notes[key] = "; ".join(txt)
    notes["fig_g_error"] = ""
    return notes


def _palette(plt, n):
    cmap = plt.get_cmap("tab20" if n > 10 else "tab10")
    return [cmap(j % cmap.N) for j in range(max(n, 1))]


def _finish(plt, fig, ax, d: FigureData, ylabel, fmt, handles=None, labels=None) -> bytes:
    """Event lines, labels, title, the legend outside the axes; the figure's bytes."""
    for te in d.events:
        ax.axvline(te, color="0.4", lw=0.8, ls="-.")
    ax.set_xlabel("time t [s]")
    ax.set_ylabel(ylabel)
    ax.set_xlim(d.time[0], d.time[-1])
    ax.grid(alpha=0.3)
    title = FIGURES[d.key]
    if d.dropped:
        title += f" — first {len(d.subgrids)} of {len(d.subgrids) + d.dropped} subgrids"
    ax.set_title(title, fontsize=10)
    args = (handles, labels) if handles is not None else ()
    ax.legend(*args, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0),
              borderaxespad=0.0, frameon=False)
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=110, bbox_inches="tight", metadata=_SAVE_META[fmt])
    plt.close(fig)
    return buf.getvalue()


def _dg_axes(plt, d: FigureData, extra=()):
    """A figure with every DG curve of ``d`` (colour: subgrid, style: place in it) and the
    legend handles (subgrids, DG places, then ``extra`` (handle, label) pairs)."""
    from matplotlib.lines import Line2D
    colors = _palette(plt, len(d.subgrids))
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    curves = d.of("curve")
    for c in curves:
        ax.plot(d.time, c.values, color=colors[c.color], ls=_STYLES[c.style], lw=1.1)
    h = [Line2D([], [], color=colors[j], lw=2) for j in range(len(d.subgrids))]
    lab = list(d.subgrids)
    kmax = min(max((c.style for c in curves), default=0) + 1, 4)
    h += [Line2D([], [], color="k", ls=_STYLES[k]) for k in range(kmax)]
    lab += [f"DG {k + 1} of a subgrid" + (" (flexible)" if k == 0 else "") for k in range(kmax)]
    for hh, ll in extra:
        h.append(hh)
        lab.append(ll)
    return fig, ax, colors, h, lab


def _render_mc(plt, d: FigureData, fmt) -> bytes:
    """(a) MCs, the targets W_jρ dashed, the containment interval dotted."""
    from matplotlib.lines import Line2D
    extra = [(Line2D([], [], color="k", ls=_TARGET, lw=1.4), "target W_jρ (dashed)"),
             (Line2D([], [], color="0.3", ls=":", lw=1.2), "min ρ, max ρ (containment)")]
    fig, ax, colors, h, lab = _dg_axes(plt, d, extra)
    for s in d.of("target"):
        ax.plot(d.time, s.values, color=colors[s.color], ls=_TARGET, lw=1.4)
    for s in d.of("interval"):
        ax.plot(d.time, s.values, color="0.3", ls=":", lw=1.2)
    return _finish(plt, fig, ax, d, "λ [$/kWh]", fmt, h, lab)


def _render_power(plt, d: FigureData, fmt) -> bytes:
    """(b) DG outputs, their limits in long dashes."""
    from matplotlib.lines import Line2D
    lims = d.of("limit")
    extra = [(Line2D([], [], color="0.35", ls=_LIMIT, lw=1.8), "DG limits p_min, p_max (long dashes)")]
    fig, ax, _, h, lab = _dg_axes(plt, d, extra if lims else ())
    for s in lims:
        ax.axhline(float(s.values[0]), color="0.35", ls=_LIMIT, lw=1.8)
    return _finish(plt, fig, ax, d, "P [kW]", fmt, h, lab)


def _render_chi(plt, d: FigureData, fmt) -> bytes:
    """(c) χ."""
    fig, ax, _, h, lab = _dg_axes(plt, d)
    return _finish(plt, fig, ax, d, "χ [kW]", fmt, h, lab)


def _render_lines(plt, d: FigureData, fmt, colors, what) -> bytes:
    """(d), (f): one curve per subgrid or UG, the optimum dotted, the limits dashed."""
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    lw = 1.4 if what == "UG" else 1.2
    for s in d.of("curve"):
        ax.plot(d.time, s.values, color=colors[s.color], lw=lw, label=s.name)
    for s in d.of("optimum"):
        ax.plot(d.time, s.values, color=colors[s.color], ls=":", lw=1.0)
    for s in d.of("limit"):
        ax.axhline(float(s.values[0]), color=colors[s.color], ls="--", lw=1.2)
    sym = "P_UG" if what == "UG" else "P_M"
    ax.plot([], [], color="k", ls=":", label=f"centralized optimum {sym}*")
    if d.of("limit"):
        ax.plot([], [], color="k", ls="--", label="limit on P_UG,k" if what == "UG" else "limit on P_M,j")
    return _finish(plt, fig, ax, d, f"{sym} [kW]", fmt)


def _render_pm(plt, d: FigureData, fmt) -> bytes:
    """(d) P_M, the optimum dotted, the limits dashed."""
    return _render_lines(plt, d, fmt, _palette(plt, len(d.subgrids)), "subgrid")


def _render_ug(plt, d: FigureData, fmt) -> bytes:
    """(f) UG outputs, the optimum dotted, the limits dashed."""
    ucm = plt.get_cmap("Dark2")
    n = len(d.of("curve"))
    return _render_lines(plt, d, fmt, [ucm(k % 8) for k in range(max(n, 1))], "UG")


def _render_balance(plt, d: FigureData, fmt) -> bytes:
    """(e) balance."""
    colors = _palette(plt, len(d.subgrids))
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for s in d.of("curve"):
        ax.plot(d.time, s.values, color=colors[s.color], lw=1.2, label=s.name)
    return _finish(plt, fig, ax, d, "Σ P_i + P_M,j − D_j [kW]", fmt)


def _render_error(plt, d: FigureData, fmt) -> bytes:
    """(g) relative errors (VF08's scale, floored at ERROR_FLOOR), the 1 % band dashed."""
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for s in d.of("curve"):
        ax.semilogy(d.time, np.maximum(s.values, d.floor), lw=1.3, label=s.name, color=plt.get_cmap("Set1")(s.color))
    for s in d.of("band"):
        ax.axhline(float(s.values[0]), color="0.2", ls="--", lw=1.0, label=s.name)
    ax.set_ylim(ERROR_FLOOR / 3, None)
    return _finish(plt, fig, ax, d, f"error / optimum's scale (floored at {ERROR_FLOOR:.0e})", fmt)


#: figure key -> renderer ``(pyplot, FigureData, fmt) -> bytes``
RENDERERS = {"fig_a_mc": _render_mc, "fig_b_power": _render_power, "fig_c_chi": _render_chi,
             "fig_d_pm": _render_pm, "fig_e_balance": _render_balance, "fig_f_ug": _render_ug,
             "fig_g_error": _render_error}


def render(data: dict, fmt: str = "png") -> dict[str, bytes]:
    """Draw ``{key: FigureData}`` (:func:`~edopt.report.figdata.figure_data`) as ``fmt``
    bytes: ``{key: bytes}``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if fmt not in FORMATS:
        raise OptionError(f"figure format {fmt!r}: expected one of {', '.join(FORMATS)}")
    with matplotlib.rc_context(_RC):
        return {key: RENDERERS[key](plt, d, fmt) for key, d in data.items()}


def figures(ver, fmt: str = "png") -> dict[str, bytes]:
    """Render figures (a)–(g) of a Verification as ``fmt`` bytes: {stem: bytes}."""
    return render(figure_data(ver), fmt)
