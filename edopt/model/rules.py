"""The structural rules a :class:`~edopt.model.problem.Problem` must obey, as functions.

Each rule takes a problem and returns its findings as :class:`~edopt.errors.Issue`
records (code, field, message; the codes are listed in :data:`edopt.errors.ISSUE_CODES`).
:data:`RULES` gathers them in the order they run and :func:`check` runs them all, so that
``Problem.__post_init__`` raises every issue at once in one
:class:`~edopt.errors.ProblemError` (PyPSA's consistency checks as functions).  The data in
force at each design point is judged later, by :mod:`edopt.model.diagnose`.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse.csgraph import connected_components

from .graphs import adjacency, cut_off, listed, strong_connectivity
from .plug import check_membership
from .timeline import LINK_GRAPHS, WEIGHT_RULES
from ..errors import Issue

__all__ = ["RULES", "W_ROW_TOL", "EVENT_GAP_REL", "MAGNITUDE_RANGE", "check_magnitudes",
           "OBJECTIVE_NAMES", "check", "check_names", "duplicate_names", "check_shapes",
           "check_dgs", "check_subgrids", "check_clusters_strong", "check_utility_grids",
           "check_vpp", "check_graphs", "check_gains", "check_events", "check_links",
           "check_weights", "check_W", "check_matrices", "finite", "check_limits",
           "check_edges"]

#: Tolerance on each row sum of W (= 1).
W_ROW_TOL = 1e-9
#: Shortest segment, relative to the horizon: events closer than this (to each other, to
#: t = 0 or to the horizon) leave a segment the verification cannot judge (no settling).
EVENT_GAP_REL = 1e-6
#: Nonzero magnitudes of the data (costs, loads, limits, prices, gains, horizon) must lie in
#: this range: outside it the closed loop's matrices (N = diag(1/2α), K1, K2) and the KKT
#: scales over- or underflow double precision or lose every digit.  Rescale the units
#: (kW → MW, $ → k$) to bring the data inside.
MAGNITUDE_RANGE = (1e-12, 1e12)
#: Names of the weight-design objectives (edopt.design.weights.REGISTRY holds their forms;
#: a test keeps the two in step, so the model need not import the design code).
OBJECTIVE_NAMES = ("min-norm", "lp", "min-total", "min-max", "prior", "max-min", "fastest",
                   "robust-step", "robust-delay", "fastest-sampled")
#: The objectives that design for a sampling step h (``[weights] sample``).
SAMPLED_OBJECTIVES = ("robust-delay", "fastest-sampled")
#: The objectives that need lo > 0 (every design keeps 𝒜's strongly connected support).
LO_OBJECTIVES = ("fastest", "robust-step", "robust-delay", "fastest-sampled")


def finite(arr, label) -> list[Issue]:
    """The first NaN or infinite entry of ``arr``, if any."""
    bad = np.flatnonzero(~np.isfinite(np.asarray(arr, float).ravel()))
    return [Issue("value.finite", label, f"{label}: NaN or infinite value at index "
                  f"{int(bad[0])}")] if len(bad) else []


def _infinite_side(lo, hi, lo_f, hi_f, names, label) -> list[Issue]:
    """A lower limit of +inf or an upper one of -inf: no value meets it (the loader's
    schema refuses both; a Problem built in code is checked here)."""
    out = []
    for f, arr, bad in ((lo_f, lo, np.inf), (hi_f, hi, -np.inf)):
        for k in np.flatnonzero(np.asarray(arr, float) == bad):
            out.append(Issue("limits.infinite", f"{label} {names[k]!r}",
                             f"{label} {names[k]!r}: {f} {bad!r} (a lower limit must be finite "
                             "or -inf, an upper one finite or +inf)"))
    return out


def check_limits(lo, hi, lo_f, hi_f, names, label) -> list[Issue]:
    """A pair of limit vectors: shape (one per name), no NaN, no +inf lower or -inf upper
    limit, lo <= hi."""
    field = f"{lo_f}/{hi_f}"
    if np.shape(lo) != (len(names),) or np.shape(hi) != (len(names),):
        return [Issue("limits.shape", field, f"{field}: expected shape ({len(names)},)")]
    out = [Issue("value.nan", field, f"{field}: NaN value")] \
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) else []
    out += _infinite_side(lo, hi, lo_f, hi_f, names, label)
    for k in np.flatnonzero(lo > hi):
        out.append(Issue("limits.order", f"{label} {names[k]!r}", f"{label} {names[k]!r}: "
                         f"{lo_f} {float(lo[k])!r} > {hi_f} {float(hi[k])!r}"))
    return out


def check_edges(edges, size, names, label) -> list[Issue]:
    """(receiver, sender) pairs among ``size`` agents: in range, no self-loop, no
    duplicate."""
    e = np.asarray(edges)
    if e.size == 0:
        return []
    if e.ndim != 2 or e.shape[1] != 2:
        return [Issue("edges.shape", label, f"{label}: expected pairs (receiver, sender), "
                      f"found shape {e.shape}")]
    out = []
    if np.any((e < 0) | (e >= size)):
        return [Issue("edges.range", label, f"{label}: index out of range")]
    for r, s in e[e[:, 0] == e[:, 1]]:
        out.append(Issue("edges.self_loop", label,
                         f"{label} ({names[r]!r}, {names[s]!r}): self-loop"))
    keys = e[:, 0].astype(np.int64) * size + e[:, 1]
    u, c = np.unique(keys, return_counts=True)
    for k in u[c > 1][:10]:
        out.append(Issue("edges.duplicate", label, f"{label} ({names[k // size]!r}, "
                         f"{names[k % size]!r}): duplicate edge"))
    return out


def check_names(p) -> list[Issue]:
    """No two DGs, subgrids or UGs share a name."""
    return duplicate_names(p.dg_names, p.subgrid_names, p.ug_names)


def duplicate_names(dg_names, subgrid_names, ug_names) -> list[Issue]:
    """A name used twice among the DGs, the subgrids or the UGs (the file reader checks
    it before it builds the problem)."""
    out = []
    for label, names in (("dg", dg_names), ("subgrid", subgrid_names),
                         ("utility_grid", ug_names)):
        seen: set[str] = set()
        for nm in names:
            if nm in seen:
                out.append(Issue("names.duplicate", f"{label} name {nm!r}",
                                 f"{label} name {nm!r}: duplicate name"))
            seen.add(nm)
    return out


def check_shapes(p) -> list[Issue]:
    """Every array has the shape its names say (the later rules rely on it)."""
    n, m, mu = len(p.dg_names), len(p.subgrid_names), len(p.ug_names)
    shapes = {"alpha": (p.alpha, (n,)), "beta": (p.beta, (n,)),
              "p_min": (p.p_min, (n,)), "p_max": (p.p_max, (n,)),
              "load": (p.load, (n,)), "dg_subgrid": (p.dg_subgrid, (n,)),
              "flexible": (p.flexible, (m,)), "prices": (p.prices, (mu,)),
              "W": (p.W, (m, mu)), "pinned": (p.pinned, (m,)),
              "ug_pinned": (p.ug_pinned, (mu,))}
    return [Issue("shape", fname, f"{fname}: expected shape {shape}, found {np.shape(arr)}")
            for fname, (arr, shape) in shapes.items() if np.shape(arr) != shape]


def check_dgs(p) -> list[Issue]:
    """DG data: finite costs and loads, alpha > 0, no +inf p_min or -inf p_max, p_min <= p_max."""
    out = []
    for fname in ("alpha", "beta", "load"):
        out += finite(getattr(p, fname), fname)
    for fname in ("p_min", "p_max"):
        if np.any(np.isnan(getattr(p, fname))):
            out.append(Issue("value.nan", fname, f"{fname}: NaN value"))
    out += _infinite_side(p.p_min, p.p_max, "p_min", "p_max", p.dg_names, "dg")
    for i in np.flatnonzero(~(p.alpha > 0)):
        out.append(Issue("dg.alpha", f"dg {p.dg_names[i]!r}", f"dg {p.dg_names[i]!r}: alpha "
                         f"must be > 0 [$/kW^2h], found {float(p.alpha[i])!r}"))
    for i in np.flatnonzero(p.p_min > p.p_max):
        out.append(Issue("limits.order", f"dg {p.dg_names[i]!r}",
                         f"dg {p.dg_names[i]!r}: p_min {float(p.p_min[i])!r} > "
                         f"p_max {float(p.p_max[i])!r}"))
    return out


def check_subgrids(p) -> list[Issue]:
    """Subgrids: at least one, none empty, DGs grouped, the flexible agent a member, the
    intra-cluster edges inside one subgrid, each cluster strongly connected."""
    n, m = p.n, p.m
    out = [] if m else [Issue("subgrid.none", "subgrid",
                              "subgrid: at least one subgrid is required")]
    out += check_limits(p.pm_min, p.pm_max, "pm_min", "pm_max", p.subgrid_names, "subgrid")
    in_range = not n or bool(np.all((p.dg_subgrid >= 0) & (p.dg_subgrid < m)))
    if not in_range:
        return out + [Issue("subgrid.index", "dg_subgrid",
                            f"dg_subgrid: subgrid index out of range [0, {m})")]
    counts = np.bincount(p.dg_subgrid, minlength=m) if n else np.zeros(m, int)
    for j in np.flatnonzero(counts == 0):
        out.append(Issue("subgrid.empty", f"subgrid {p.subgrid_names[j]!r}",
                         f"subgrid {p.subgrid_names[j]!r}: empty subgrid (no DG)"))
    if n and not np.all(np.diff(p.dg_subgrid) >= 0):
        out.append(Issue("subgrid.order", "dg_subgrid",
                         "dg_subgrid: DGs must be grouped by subgrid in subgrid order"))
    for j in range(m):
        f = int(p.flexible[j])
        if not (0 <= f < n) or p.dg_subgrid[f] != j:
            out.append(Issue("subgrid.flexible", f"subgrid {p.subgrid_names[j]!r}",
                             f"subgrid {p.subgrid_names[j]!r}: flexible agent must be one of "
                             "its own DGs"))
    edge_issues = check_edges(p.intra_edges, n, p.dg_names, "intra-cluster edge")
    out += edge_issues
    if not edge_issues and len(p.intra_edges):
        r, s = p.intra_edges[:, 0], p.intra_edges[:, 1]
        for k in np.flatnonzero(p.dg_subgrid[r] != p.dg_subgrid[s]):
            out.append(Issue("edges.cross", "intra-cluster edge",
                             f"intra-cluster edge ({p.dg_names[r[k]]!r}, "
                             f"{p.dg_names[s[k]]!r}): joins two subgrids (inter-cluster "
                             "links go between flexible agents only)"))
    if not out:
        out += check_clusters_strong(p)
    return out


def check_clusters_strong(p) -> list[Issue]:
    """Each cluster's digraph is strongly connected (Assumption assu0): its followers
    hear the flexible agent's MC and it hears their mismatch (eqs. (lam0), (ER1))."""
    n, m = p.n, p.m
    if n <= m:  # one DG per subgrid at most: nothing to connect
        return []
    _, lab = connected_components(adjacency(p.intra_edges, n), directed=True,
                                  connection="strong")
    # number of strong components inside each subgrid (no edge joins two subgrids)
    per = np.zeros(m, np.int64)
    order = np.lexsort((lab, p.dg_subgrid))
    sub, lab_s = p.dg_subgrid[order], lab[order]
    first = np.r_[True, (np.diff(sub) != 0) | (np.diff(lab_s) != 0)]
    np.add.at(per, sub[first], 1)
    out = []
    for j in np.flatnonzero(per > 1)[:10]:
        members = np.flatnonzero(p.dg_subgrid == j)
        e = p.intra_edges[np.isin(p.intra_edges[:, 0], members)]
        f = int(p.flexible[j])
        unheard, deaf = cut_off(adjacency(e, n), f, members)
        parts = [f"{listed(p.dg_names, unheard)} cannot hear the flexible agent "
                 f"{p.dg_names[f]!r}"] if len(unheard) else []
        parts += [f"the flexible agent cannot hear {listed(p.dg_names, deaf)}"] \
            if len(deaf) else []
        where = f"subgrid {p.subgrid_names[j]!r}"
        out.append(Issue("graph.strong", where, f"{where}: intra-cluster digraph is not "
                         f"strongly connected ({int(per[j])} strong components; Assumption "
                         f"assu0): " + "; ".join(parts)))
    if np.count_nonzero(per > 1) > 10:
        out.append(Issue("graph.strong", "subgrid",
                         f"... and {int(np.count_nonzero(per > 1)) - 10} more subgrids whose "
                         "intra-cluster digraph is not strongly connected"))
    return out


def check_utility_grids(p) -> list[Issue]:
    """Utility grids: at least one, finite prices, ordered limits."""
    out = [] if p.mu else [Issue("ug.none", "utility_grid",
                                 "utility_grid: at least one utility grid is required")]
    out += finite(p.prices, "prices")
    out += check_limits(p.ug_min, p.ug_max, "ug_min", "ug_max", p.ug_names, "utility_grid")
    return out


def check_vpp(p) -> list[Issue]:
    """The VPP: W finite, >= 0, rows summing to 1; B and ℋ not empty."""
    out = finite(p.W, "W") + check_W(p, p.W, "vpp.W")
    if p.m and not np.any(p.pinned):
        out.append(Issue("vpp.pinned", "pinned", "pinned: at least one subgrid must be pinned "
                         "by the VPP (B != 0)"))
    if p.mu and not np.any(p.ug_pinned):
        out.append(Issue("vpp.ug_pinned", "ug_pinned", "ug_pinned: at least one UG must be "
                         "pinned by the VPP (H != 0)"))
    return out


def check_graphs(p) -> list[Issue]:
    """𝒜 and G: valid edges, and strongly connected (Assumption assu0; the Lemma needs
    an irreducible adjacency for its Perron vector, Theorem THPF)."""
    out = []
    for edges, size, names, label, sym in (
            (p.flex_edges, p.m, p.subgrid_names, "flexible_edges", "𝒜"),
            (p.ug_edges, p.mu, p.ug_names, "ug_edges", "G")):
        field = f"communication.{label}"
        bad = check_edges(edges, size, names, label)
        out += bad or [Issue("graph.strong", field, msg) for msg in strong_connectivity(
            adjacency(edges, size), names, f"digraph {sym}", field=field)]
    return out


def check_gains(p) -> list[Issue]:
    """K1, K2 and the horizon: finite and > 0."""
    out = []
    for g in ("K1", "K2", "horizon"):
        v = getattr(p, g)
        if not (np.isfinite(v) and v > 0):
            out.append(Issue("gains.value", g, f"{g}: must be a finite number > 0, found {v!r}"))
    return out


def check_events(p) -> list[Issue]:
    """Each event: its time, rule, data of the right sizes, explicit matrices, links."""
    n, m, mu = p.n, p.m, p.mu
    out: list[Issue] = []
    last = 0.0
    down: dict[str, set] = {"flexible": set(), "ug": set()}
    for k, ev in enumerate(p.events):
        where = f"event[{k}] (t = {ev.time!r})"
        at = f"event[{k}]"
        if not (np.isfinite(ev.time) and 0 < ev.time < p.horizon):
            out.append(Issue("event.time", f"{at}.time", f"{where}: time must lie in "
                             f"(0, horizon = {p.horizon!r})"))
        elif ev.time <= last:
            out.append(Issue("event.time", f"{at}.time",
                             f"{where}: event times must be strictly increasing"))
        else:
            gap = EVENT_GAP_REL * p.horizon
            before = "t = 0" if k == 0 else f"event[{k - 1}]"
            if ev.time - last < gap:
                out.append(Issue("event.gap", f"{at}.time", f"{where}: {ev.time - last:.3g} s after "
                                 f"{before}; segments must last at least {EVENT_GAP_REL:g} of the "
                                 f"horizon ({gap:.3g} s)"))
            elif p.horizon - ev.time < gap:
                out.append(Issue("event.gap", f"{at}.time", f"{where}: {p.horizon - ev.time:.3g} s "
                                 f"before the horizon; segments must last at least "
                                 f"{EVENT_GAP_REL:g} of the horizon ({gap:.3g} s)"))
            last = ev.time
        if ev.weights not in WEIGHT_RULES:
            out.append(Issue("event.rule", f"{at}.weights", f"{where}: weights must be one of "
                             f"{WEIGHT_RULES}, found {ev.weights!r}"))
        if ev.prices is not None and (np.shape(ev.prices) != (mu,)
                                      or not np.all(np.isfinite(ev.prices))):
            out.append(Issue("event.prices", f"{at}.prices", f"{where}: prices must be {mu} "
                             f"finite numbers, found {np.shape(ev.prices)}"))
        if ev.loads is not None and (np.shape(ev.loads) != (n,)
                                     or not np.all(np.isfinite(ev.loads))):
            out.append(Issue("event.loads", f"{at}.loads",
                             f"{where}: loads must be {n} finite numbers"))
        if ev.W is not None:
            if np.shape(ev.W) != (m, mu):
                out.append(Issue("shape", f"{at}.W", f"{where}: W: expected shape {(m, mu)}, "
                                 f"found {np.shape(ev.W)}"))
            else:
                out += check_W(p, ev.W, f"{where}: W")
        if ev.weights == "explicit" and ev.omega is None and ev.R is None:
            out.append(Issue("event.explicit", f"{at}.weights",
                             f"{where}: weights = 'explicit' needs omega and/or R"))
        out += check_matrices(p, ev.omega, ev.R, where)
        out += check_links(p, ev, where, down)
    return out


def _link_issue(code, where, fname, msg) -> Issue:
    return Issue(code, f"{where.split(' ', 1)[0]}.{fname}", f"{where}: {msg}")


def check_links(p, ev, where: str, down: dict) -> list[Issue]:
    """``link_down``/``link_up`` of one event, against the links down before it
    (``down`` is updated in place, in time order)."""
    out: list[Issue] = []
    graphs = {"flexible": (p.flex_edges, p.subgrid_names, "flexible_edges", "𝒜"),
              "ug": (p.ug_edges, p.ug_names, "ug_edges", "G")}
    for fname, items, going_down in (("link_down", ev.link_down, True),
                                     ("link_up", ev.link_up, False)):
        seen = set()
        for item in items:
            try:
                g, r, s_ = item
                r, s_ = int(r), int(s_)
            except (TypeError, ValueError):
                out.append(_link_issue("link.form", where, fname, f"{fname}: expected "
                                       f"(graph, receiver, sender), found {item!r}"))
                continue
            if g not in graphs:
                out.append(_link_issue("link.form", where, fname, f"{fname}: graph must be "
                                       f"one of {LINK_GRAPHS}, found {g!r}"))
                continue
            edges, names, label, sym = graphs[g]
            if not (0 <= r < len(names) and 0 <= s_ < len(names)):
                out.append(_link_issue("link.range", where, fname,
                                       f"{fname}: index out of range in {item!r}"))
                continue
            pair = f"[{names[r]!r}, {names[s_]!r}]"
            if not np.any((edges[:, 0] == r) & (edges[:, 1] == s_)):
                out.append(_link_issue("link.not_edge", where, fname, f"{fname} {pair}: not "
                                       f"an edge of {sym} (communication.{label})"))
            elif (g, r, s_) in seen:
                out.append(_link_issue("link.twice", where, fname,
                                       f"{fname} {pair}: listed twice"))
            elif going_down and (r, s_) in down[g]:
                out.append(_link_issue("link.already_down", where, fname,
                                       f"{fname} {pair}: the link is already down"))
            elif not going_down and (r, s_) not in down[g]:
                out.append(_link_issue("link.not_down", where, fname, f"{fname} {pair}: the "
                                       "link is not down (link_up repairs a link taken down "
                                       "by an earlier event)"))
            seen.add((g, r, s_))
    both = {(g, r, s_) for g, r, s_ in ev.link_down} & {(g, r, s_) for g, r, s_ in ev.link_up}
    for g, r, s_ in sorted(both):
        names = graphs[g][1] if g in graphs else None
        if names is not None and 0 <= r < len(names) and 0 <= s_ < len(names):
            out.append(_link_issue("link.both", where, "link_down", "link_down and link_up "
                                   f"both name [{names[r]!r}, {names[s_]!r}]"))
    if not out:
        for g, r, s_ in ev.link_down:
            down[g].add((r, s_))
        for g, r, s_ in ev.link_up:
            down[g].discard((r, s_))
    return out


def check_weights(p) -> list[Issue]:
    """The ``[weights]`` table: a known objective, its data, explicit matrices."""
    w = p.weights
    out = []
    if w.objective not in OBJECTIVE_NAMES:
        out.append(Issue("weights.objective", "weights.objective", "weights.objective: unknown "
                         f"objective {w.objective!r}; choose one of {', '.join(OBJECTIVE_NAMES)}"))
    k = len(p.flex_edges)
    if w.f is not None and (np.shape(w.f) != (k,) or not np.all(np.isfinite(w.f))):
        out.append(Issue("weights.f", "weights.f", f"weights.f: expected {k} finite costs, one "
                         f"per flexible_edges entry, found shape {np.shape(w.f)}"))
    elif w.f is None and w.objective == "lp" and (
            w.omega is None or any(e.weights == "redesign" for e in p.events)):
        out.append(Issue("weights.f", "weights.f", "weights.f: objective 'lp' needs a cost "
                         "vector f (one entry per flexible_edges entry)"))
    lo = 0.0 if w.lo is None else w.lo
    if not (np.isfinite(lo) and lo >= 0):
        out.append(Issue("weights.lo", "weights.lo", "weights.lo: must be a finite number >= 0 "
                         f"(the Lemma needs Ω >= 0), found {w.lo!r}"))
    elif w.objective in LO_OBJECTIVES and w.lo is not None and not lo > 0:
        out.append(Issue("weights.lo", "weights.lo", f"weights.lo: objective {w.objective!r} "
                         "needs lo > 0 (a row vertex with ω = 0 can break strong connectivity), "
                         f"found {w.lo!r}; omit lo for the default"))
    elif w.hi is not None and not (w.hi >= lo):
        out.append(Issue("weights.hi", "weights.hi", f"weights.hi: {w.hi!r} < lo {lo!r}"))
    if w.sample is not None and not (isinstance(w.sample, (int, float)) and np.isfinite(w.sample)
                                     and w.sample > 0):
        out.append(Issue("weights.sample", "weights.sample", "weights.sample: must be a "
                         f"sampling step > 0 [s], found {w.sample!r}"))
    elif w.sample is None and w.objective in SAMPLED_OBJECTIVES:
        out.append(Issue("weights.sample", "weights.sample", f"weights.sample: objective "
                         f"{w.objective!r} designs for a sampling step h; give sample = h [s]"))
    if w.delay is not None and (isinstance(w.delay, bool) or not float(w.delay).is_integer()
                                or w.delay < 0):
        out.append(Issue("weights.delay", "weights.delay", "weights.delay: must be a whole "
                         f"number of steps >= 0, found {w.delay!r}"))
    return out + check_matrices(p, w.omega, w.R, "weights")


def check_W(p, W, label) -> list[Issue]:
    """An aggregation matrix W (m × μ, finite): entries >= 0, rows summing to 1."""
    out = []
    if not np.all(np.isfinite(W)):
        return out  # reported elsewhere
    for j, k in zip(*np.nonzero(W < 0)):
        out.append(Issue("W.negative", label, f"{label}: subgrid {p.subgrid_names[j]!r}, UG "
                         f"{p.ug_names[k]!r}: entry {float(W[j, k])!r} is negative "
                         "(W must be >= 0)"))
    s = W.sum(axis=1)
    for j in np.flatnonzero(np.abs(s - 1) > W_ROW_TOL):
        out.append(Issue("W.row_sum", label, f"{label}: subgrid {p.subgrid_names[j]!r}: W row "
                         f"sums to {s[j]:.12g}, expected 1 (±{W_ROW_TOL:g})"))
    return out


def check_matrices(p, omega, R, where) -> list[Issue]:
    """Explicit Ω (m × m) and R (μ × μ), when given: shapes, finite entries >= 0."""
    out = []
    for nm, M, size in (("omega", omega, p.m), ("R", R, p.mu)):
        if M is None:
            continue
        field = f"{where.split(' ', 1)[0]}.{nm}"
        if np.shape(M) != (size, size):
            out.append(Issue("matrix.shape", field, f"{where}: {nm}: expected shape "
                             f"{(size, size)}, found {np.shape(M)}"))
        elif not np.all(np.isfinite(M)) or np.any(np.asarray(M) < 0):
            out.append(Issue("matrix.entries", field,
                             f"{where}: {nm}: entries must be finite and >= 0"))
    return out


def check_magnitudes(p) -> list[Issue]:
    """Every nonzero finite magnitude of the data lies in :data:`MAGNITUDE_RANGE` (one
    issue per field, naming the worst value and its place)."""
    lo, hi = MAGNITUDE_RANGE
    fields = [("alpha", p.alpha, p.dg_names), ("beta", p.beta, p.dg_names),
              ("load", p.load, p.dg_names), ("p_min", p.p_min, p.dg_names),
              ("p_max", p.p_max, p.dg_names), ("prices", p.prices, p.ug_names),
              ("ug_min", p.ug_min, p.ug_names), ("ug_max", p.ug_max, p.ug_names),
              ("pm_min", p.pm_min, p.subgrid_names), ("pm_max", p.pm_max, p.subgrid_names),
              ("K1", np.array([p.K1]), ["K1"]), ("K2", np.array([p.K2]), ["K2"]),
              ("horizon", np.array([p.horizon]), ["horizon"])]
    for k, ev in enumerate(p.events):
        for name, val, names in (("loads", ev.loads, p.dg_names), ("prices", ev.prices, p.ug_names)):
            if val is not None:
                fields.append((f"event[{k}].{name}", val, names))
    out = []
    for label, val, names in fields:
        a = np.abs(np.asarray(val, float).ravel())
        bad = np.isfinite(a) & (a != 0) & ((a < lo) | (a > hi))
        if np.any(bad):
            i = int(np.flatnonzero(bad)[np.argmax(np.abs(np.log10(a[bad])))])
            out.append(Issue("value.range", label, f"{label}: {int(bad.sum())} value(s) outside "
                             f"[{lo:g}, {hi:g}] in magnitude, e.g. {a[i]:.3g} at {names[i]!r}; edopt's "
                             "numerics are not sound there: rescale the units (kW → MW, $ → k$)"))
    return out


#: The rules in the order they run; the rules after :func:`check_shapes` run only when
#: every array has its expected shape (they index the arrays by the names).
RULES = (check_names, check_shapes, check_dgs, check_subgrids, check_utility_grids,
         check_vpp, check_graphs, check_gains, check_magnitudes, check_events, check_weights,
         check_membership)


def check(p) -> list[Issue]:
    """Every rule of :data:`RULES` on problem ``p``, their issues gathered (empty if
    valid)."""
    out: list[Issue] = []
    for rule in RULES:
        found = rule(p)
        out += found
        if rule is check_shapes and found:
            break
    return out
