"""The report figures (a)–(g), rendered by matplotlib (Agg) as PNG, SVG or PDF bytes.

(a) MCs with the targets W_jρ dashed and the price interval [min ρ, max ρ] dotted,
(b) DG outputs with their limits, (c) χ, (d) P_M with the optimum and the P_M limits,
(e) balance, (f) UG outputs with the optimum and the UG limits, (g) the relative error to
the optimum (log scale) with VF08's 1 % band.  Legends sit outside the axes.  No dates or
versions are written (``metadata``) and SVG ids are salted with a constant, so the same
data give the same bytes.
"""
from __future__ import annotations

import io

import numpy as np

from ..errors import OptionError

__all__ = ["FIGURES", "FORMATS", "MAX_SUBGRIDS_PLOTTED", "ERROR_FLOOR", "figures", "figure_notes"]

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
MAX_SUBGRIDS_PLOTTED = 12
#: Floor of figure (g): relative errors below it are drawn at it.
ERROR_FLOOR = 1e-10
_STYLES = ["-", "--", ":", "-."]
_SAVE_META = {"png": {"Software": None},
              "svg": {"Date": None, "Creator": None, "Format": None, "Type": None},
              "pdf": {"Creator": None, "Producer": None, "CreationDate": None}}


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


def figures(ver, fmt: str = "png") -> dict[str, bytes]:
    """Render figures (a)–(g) as ``fmt`` bytes: {stem: bytes}."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    if fmt not in FORMATS:
        raise OptionError(f"figure format {fmt!r}: expected one of {', '.join(FORMATS)}")
    p, tr = ver.problem, ver.trajectory
    t = tr.time
    m_plot = min(p.m, MAX_SUBGRIDS_PLOTTED)
    cmap = plt.get_cmap("tab20" if m_plot > 10 else "tab10")
    colors = [cmap(j % cmap.N) for j in range(m_plot)]
    events = [e.time for e in p.events]
    segs = ver.plan.segments
    pos_in_sub = np.zeros(p.n, int)
    for j in range(p.m):
        idx = np.flatnonzero(p.dg_subgrid == j)
        pos_in_sub[idx] = np.arange(len(idx))
    out = {}
    rc = {"svg.hashsalt": "edopt", "svg.fonttype": "path", "pdf.compression": 6,
          "path.simplify": True}

    def finish(fig, ax, ylabel, key, handles=None, labels=None):
        for te in events:
            ax.axvline(te, color="0.4", lw=0.8, ls="-.")
        ax.set_xlabel("time t [s]")
        ax.set_ylabel(ylabel)
        ax.set_xlim(t[0], t[-1])
        ax.grid(alpha=0.3)
        title = FIGURES[key]
        if p.m > m_plot and key not in ("fig_f_ug", "fig_g_error"):
            title += f" — first {m_plot} of {p.m} subgrids"
        ax.set_title(title, fontsize=10)
        # legends outside the axes, so they never cover the data
        if handles is not None:
            ax.legend(handles, labels, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                      borderaxespad=0.0, frameon=False)
        else:
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                      borderaxespad=0.0, frameon=False)
        buf = io.BytesIO()
        fig.savefig(buf, format=fmt, dpi=110, bbox_inches="tight", metadata=_SAVE_META[fmt])
        plt.close(fig)
        out[key] = buf.getvalue()

    def dg_legend(extra=()):
        h = [Line2D([], [], color=colors[j], lw=2) for j in range(m_plot)]
        lab = list(p.subgrid_names[:m_plot])
        kmax = min(int(pos_in_sub.max()) + 1, 4)
        h += [Line2D([], [], color="k", ls=_STYLES[k]) for k in range(kmax)]
        lab += [f"DG {k + 1} of a subgrid" + (" (flexible)" if k == 0 else "") for k in range(kmax)]
        for hh, ll in extra:
            h.append(hh)
            lab.append(ll)
        return h, lab

    def seg_lines(ax, values, color, ls, lw=1.0):
        for s in segs:
            ax.hlines(values(s), s.segment.t_start, s.segment.t_end, color=color, ls=ls, lw=lw)

    with matplotlib.rc_context(rc):
        P = tr.P
        dg_rows = np.flatnonzero(p.dg_subgrid < m_plot)
        # (a) MCs, the targets W_jρ dashed, the containment interval dotted
        fig, ax = plt.subplots(figsize=(7.5, 4.2))
        for i in dg_rows:
            ax.plot(t, tr.lam[i], color=colors[p.dg_subgrid[i]], ls=_STYLES[min(pos_in_sub[i], 3)], lw=1.1)
        for j in range(m_plot):
            seg_lines(ax, lambda s, j=j: s.target_prices[j], colors[j], (0, (5, 3)), 1.4)
        seg_lines(ax, lambda s: float(np.min(s.segment.prices)), "0.3", ":", 1.2)
        seg_lines(ax, lambda s: float(np.max(s.segment.prices)), "0.3", ":", 1.2)
        h, lab = dg_legend([(Line2D([], [], color="k", ls=(0, (5, 3)), lw=1.4), "target W_jρ (dashed)"),
                            (Line2D([], [], color="0.3", ls=":", lw=1.2), "min ρ, max ρ (containment)")])
        finish(fig, ax, "λ [$/kWh]", "fig_a_mc", h, lab)
        # (b) DG outputs, their limits dashed
        fig, ax = plt.subplots(figsize=(7.5, 4.2))
        for i in dg_rows:
            ax.plot(t, P[i], color=colors[p.dg_subgrid[i]], ls=_STYLES[min(pos_in_sub[i], 3)], lw=1.1)
        extra = []
        lims = sorted({float(x) for x in np.concatenate([p.p_min[dg_rows], p.p_max[dg_rows]])
                       if np.isfinite(x)})
        for x in lims:  # long dashes, so they differ from DG 2's dashed curves
            ax.axhline(x, color="0.35", ls=(0, (9, 3)), lw=1.8)
        if lims:
            extra.append((Line2D([], [], color="0.35", ls=(0, (9, 3)), lw=1.8),
                          "DG limits p_min, p_max (long dashes)"))
        finish(fig, ax, "P [kW]", "fig_b_power", *dg_legend(extra))
        # (c) χ
        fig, ax = plt.subplots(figsize=(7.5, 4.2))
        for i in dg_rows:
            ax.plot(t, tr.chi[i], color=colors[p.dg_subgrid[i]], ls=_STYLES[min(pos_in_sub[i], 3)], lw=1.1)
        finish(fig, ax, "χ [kW]", "fig_c_chi", *dg_legend())
        # (d) P_M, the optimum dotted, the limits dashed
        fig, ax = plt.subplots(figsize=(7.5, 4.2))
        for j in range(m_plot):
            ax.plot(t, tr.P_M[j], color=colors[j], lw=1.2, label=p.subgrid_names[j])
            seg_lines(ax, lambda s, j=j: s.optimum.P_M[j], colors[j], ":", 1.0)
            for lim in (p.pm_min[j], p.pm_max[j]):
                if np.isfinite(lim):
                    ax.axhline(lim, color=colors[j], ls="--", lw=1.2)
        ax.plot([], [], color="k", ls=":", label="centralized optimum P_M*")
        if np.any(np.isfinite(p.pm_min[:m_plot])) or np.any(np.isfinite(p.pm_max[:m_plot])):
            ax.plot([], [], color="k", ls="--", label="limit on P_M,j")
        finish(fig, ax, "P_M [kW]", "fig_d_pm")
        # (e) balance
        fig, ax = plt.subplots(figsize=(7.5, 4.2))
        for j in range(m_plot):
            ax.plot(t, tr.balance[j], color=colors[j], lw=1.2, label=p.subgrid_names[j])
        finish(fig, ax, "Σ P_i + P_M,j − D_j [kW]", "fig_e_balance")
        # (f) UG outputs, the optimum dotted, the limits dashed
        fig, ax = plt.subplots(figsize=(7.5, 4.2))
        ucm = plt.get_cmap("Dark2")
        for k in range(p.mu):
            ax.plot(t, tr.P_UG[k], color=ucm(k % 8), lw=1.4, label=p.ug_names[k])
            seg_lines(ax, lambda s, k=k: s.optimum.P_UG[k], ucm(k % 8), ":", 1.0)
            for lim in (p.ug_min[k], p.ug_max[k]):
                if np.isfinite(lim):
                    ax.axhline(lim, color=ucm(k % 8), ls="--", lw=1.2)
        ax.plot([], [], color="k", ls=":", label="centralized optimum P_UG*")
        if np.any(np.isfinite(p.ug_min)) or np.any(np.isfinite(p.ug_max)):
            ax.plot([], [], color="k", ls="--", label="limit on P_UG,k")
        finish(fig, ax, "P_UG [kW]", "fig_f_ug")
        # (g) relative errors (VF08's scale), the 1 % settling band dashed
        seg_of = tr.segment_of_column()
        labels = ["MC max|λ − γ|", "P_M max|P_M − P_M*|", "P_UG max|P_UG − P_UG*|",
                  "balance max|ΣP + P_M − D|"]
        err = np.zeros((4, len(t)))
        for s in ver.segments:
            cols = np.flatnonzero(seg_of == s.index)
            o = s.optimum
            g = o.gamma[p.dg_subgrid]
            sc = [max(float(np.max(np.abs(x))), 1e-12) for x in (g, o.P_M, o.P_UG)]
            err[0, cols] = np.max(np.abs(tr.lam[:, cols] - g[:, None]), axis=0) / sc[0]
            err[1, cols] = np.max(np.abs(tr.P_M[:, cols] - o.P_M[:, None]), axis=0) / sc[1]
            err[2, cols] = np.max(np.abs(tr.P_UG[:, cols] - o.P_UG[:, None]), axis=0) / sc[2]
            err[3, cols] = np.max(np.abs(tr.balance[:, cols]), axis=0) / sc[1]
        fig, ax = plt.subplots(figsize=(7.5, 4.2))
        for k in range(4):
            ax.semilogy(t, np.maximum(err[k], ERROR_FLOOR), lw=1.3, label=labels[k],
                        color=plt.get_cmap("Set1")(k))
        ax.axhline(0.01, color="0.2", ls="--", lw=1.0, label="1 % band (VF08)")
        ax.set_ylim(ERROR_FLOOR / 3, None)
        finish(fig, ax, f"error / optimum's scale (floored at {ERROR_FLOOR:.0e})", "fig_g_error")
    return out
