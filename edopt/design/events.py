"""The event weight rules: how Ω and R follow an event, one registry :data:`RULES`.

A rule is one entry, name → function: it takes the segment's :class:`RuleContext` (the
problem, the segment, the graphs in force now and before, the weights in force, each
edge's remembered weight) and returns a :class:`RuleResult` (the new Ω and R designs, a
:class:`Decision` with its reason for each, and warnings).  :func:`edopt.design.plan.plan`
looks the rule up by the event's name (:func:`rule_for`); the first segment's weights come
from :func:`initial`.

**One source of truth for the names.**  The names are
:data:`edopt.model.timeline.WEIGHT_RULES`: the model (a lower stage, which cannot import this
one) validates ``[[event]] weights`` against them.  :data:`RULES` is checked against that
tuple when this module is imported (:func:`edopt.design.objectives.check_registry`): a rule
the model does not name, or a name without a rule, fails at import with both lists.

Weight rules at an event (``Event.weights``):

- ``fixed``: Ω and R stay as they were (edopt's first reading of the paper's Cases 2 and 3);
- ``keep-omega``: Ω stays as with ``fixed``, R is designed anew for the segment's UG
  targets Wᵀ P_M* as with ``redesign`` (kept, with a warning, when a UG target is <= 0):
  the second reading of Cases 2 and 3, where the paper keeps “the communication weights
  between clusters” (Ω) and says nothing of R;
- ``redesign``: Ω and R are designed anew for the segment's targets; when a UG's target
  Wᵀ P_M* is <= 0 the Lemma cannot give R (a Perron vector is positive), so Ω is
  redesigned and R is *kept*, a recorded decision with its reason and a warning;
- ``explicit``: the matrices given with the event (a missing one is kept), normalised by
  ρ of the graph in force, as explicit matrices at t = 0 are.

Link failures and repairs (``Event.link_down``/``link_up``; the graph in force is
:meth:`Problem.adjacency`).  Each edge remembers the last weight it had while up
(:func:`remember`); the rules then read:

- ``fixed``: the weights in force stay, a failed edge's weight simply disappears (a
  repaired edge gets its remembered weight back); no row is re-solved, so (sle) fails in
  every row that lost an in-edge;
- ``renormalize``: each receiver whose in-edges changed rescales its weights in force to
  keep its row sum (what general-purpose consensus libraries do).  That keeps Σ_j ω_ij,
  not Σ_j ω_ij v_j = c v_i, so (sle) generally fails;
- ``local``: each receiver whose in-edges changed re-solves its own row of eq. (sle),
  Σ_{j∈N_i'} ω_ij v_j = c v_i, on its remaining in-neighbours' targets only, by the
  min-norm row (eq. (opti1) by rows; the design's bounds lo/hi by water-filling,
  :func:`edopt.design.rows.waterfill`).  The constant c stays the design's ρ
  (GraphDesign.rho), *not* ρ of the reduced graph: the dynamics normalise by the weights'
  own rho (eq. (MC)), so (𝒜'∘Ω')v = c v keeps v an eigenvector of (𝒜'∘Ω')/c with
  eigenvalue 1 and the consensus values W_jρ unchanged, with no central redesign.  The
  other rows are kept (as ``fixed``), so with new prices as well they fail;
- ``redesign``: central, on the graph in force (its ρ is that graph's).

New targets without a link change (a price or load event, e.g. a day of 15-minute
intervals, ``edopt day``): ``local`` re-solves, at each receiver whose row of eq. (sle)
fails on the new targets, its min-norm row with c = ρ (for the min-norm objective without
bounds this is the central redesign's row, computed locally); ``warm`` is the redesign
warm-started from the weights in force: the failing rows only, each by the least change
from its weights (ω = clip(ω⁰ + τ v)).

A receiver with no in-edge left, or a graph in force that is no longer strongly
connected, has no solution of (sle) with v > 0: with ``redesign`` that is a validation
error (:meth:`Problem.diagnose`); with the other rules the plan warns, the weights'
certificate fails, and verification reports the segment unreachable (VF09/VF10).
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp

from ..errors import OptionError
from ..model.problem import Problem
from ..model.timeline import WEIGHT_RULES, Segment
from .certificate import carry_rho, certify
from .objectives import check_registry
from .plug import design_partial
from .rows import edges_of, waterfill
from .weights import (GraphDesign, design_graph, design_weights, f_in_force, file_order_to_csr,
                      given_design, graph_rho)

__all__ = ["Decision", "RuleContext", "RuleResult", "RULES", "rule_for", "initial", "remember"]


@dataclass(frozen=True)
class Decision:
    """A choice the plan made for one graph (``omega`` or ``R``) at a segment's start.

    ``action`` is ``designed``, ``kept``, ``given`` (explicit matrices) or ``initial``;
    ``reason`` says why, in one sentence.
    """

    graph: str
    action: str
    reason: str

    def to_dict(self) -> dict:
        return {"graph": self.graph, "action": self.action, "reason": self.reason}


@dataclass(frozen=True, eq=False)
class RuleContext:
    """What a weight rule may read at a segment's start.

    Attributes
    ----------
    problem : Problem
    segment : Segment
        The segment starting at the event (its rule is ``segment.weights``).
    objective : str
        The design objective for a redesign.
    eig_check : bool or None
        Whether Ω's certificates run the dense eigen checks (None: by size, see
        :func:`edopt.design.certificate.eig_check_at`; R's always do).
    ug_target : (mu,)
        The UG targets Wᵀ P_M* of the segment's reachable point (R's Perron vector).
    A, G : csr_array
        The graphs in force in this segment; ``A_prev``, ``G_prev`` those of the one before.
    omega, R : GraphDesign or None
        The weights in force before the event (None for the first segment).
    mem_omega, mem_R : csr_array or None
        Each edge's last weight while up (None for the first segment).
    """

    problem: Problem
    segment: Segment
    objective: str
    eig_check: bool | None
    ug_target: np.ndarray
    A: sp.csr_array
    G: sp.csr_array
    A_prev: sp.csr_array
    G_prev: sp.csr_array
    omega: GraphDesign | None = None
    R: GraphDesign | None = None
    mem_omega: sp.csr_array | None = None
    mem_R: sp.csr_array | None = None

    def stamp(self, message: str) -> str:
        """A warning prefixed with the segment's start time, as the plan records them."""
        return f"t = {self.segment.t_start:g} s: {message}"


@dataclass(frozen=True, eq=False)
class RuleResult:
    """What a weight rule decided: Ω and R in force from the event on, the decisions with
    their reasons, and the warnings (already stamped with the segment's time)."""

    omega: GraphDesign
    R: GraphDesign
    decisions: tuple[Decision, ...]
    warnings: tuple[str, ...] = ()


# ------------------------------------------------------------------ the first segment
def initial(ctx: RuleContext) -> RuleResult:
    """The first segment: the weights given in the file, or designed by the objective."""
    if ctx.segment.partial:  # a subgrid absent until it joins: design on those in the scheme
        om, R = design_partial(ctx.problem, ctx.segment, objective=ctx.objective,
                               eig_check=ctx.eig_check, ug_target=ctx.ug_target)
        why = f"the initial weights ({ctx.objective}) on the subgrids in the scheme"
        return RuleResult(om, R, (Decision("omega", "designed", why), Decision("R", "designed", why)))
    d = design_weights(ctx.problem, t=0.0, objective=ctx.objective, eig_check=ctx.eig_check,
                       ug_target=ctx.ug_target)
    decisions = tuple(Decision(g, "given" if gd.method == "given" else "designed",
                               "the initial weights" + (" given in the file" if gd.method == "given"
                                                        else f" ({gd.objective})"))
                      for g, gd in (("omega", d.omega), ("R", d.R)))
    return RuleResult(d.omega, d.R, decisions)


# ------------------------------------------------------------------ fixed | renormalize | local
def remember(mem: sp.csr_array, adj: sp.csr_array, weights) -> sp.csr_array:
    """Each edge's last weight while up: the weights in force on the edges in force, the
    remembered ones on the edges that are down."""
    mem = sp.csr_array(mem, dtype=float)
    now = sp.csr_array(adj.multiply(sp.csr_array(weights, dtype=float)))
    return sp.csr_array(mem - mem.multiply(adj) + now)


def _changed_rows(before: sp.csr_array, after: sp.csr_array) -> np.ndarray:
    """Receivers whose set of in-edges differs between two binary adjacencies."""
    diff = sp.csr_array(abs(sp.csr_array(after, dtype=float) - sp.csr_array(before, dtype=float)))
    diff.eliminate_zeros()
    return np.flatnonzero(np.diff(diff.indptr) > 0)


@dataclass(frozen=True, eq=False)
class _LinkChange:
    """One graph after a link event, as a row rule sees it: the edges in force
    (``r``, ``c``, CSR order), their remembered weights ``w``, the receivers whose in-edges
    changed (``rows``, ``act`` per edge, ``listed`` for messages)."""

    prev: GraphDesign
    adj: sp.csr_array
    v: np.ndarray
    r: np.ndarray
    c: np.ndarray
    w: np.ndarray
    act: np.ndarray
    rows: np.ndarray
    listed: str
    names: object
    graph: str


def _keep_rows(e: _LinkChange):
    """``fixed``: every edge in force keeps its (remembered) weight."""
    reason = (f"event rule `fixed`: the weights in force are kept; receiver(s) {e.listed} "
              "lost or regained in-edges without re-solving their row of eq. (sle)")
    return e.w, "kept", reason, []


def _rescale_rows(e: _LinkChange):
    """``renormalize``: a changed receiver rescales its weights to keep its row sum."""
    m = e.adj.shape[0]
    before = np.asarray(sp.csr_array(e.prev.weights).sum(axis=1)).ravel()
    now = np.bincount(e.r, weights=e.w, minlength=m)
    scale = np.divide(before, now, out=np.zeros(m), where=now > 0)
    w = np.where(e.act, e.w * scale[e.r], e.w)
    reason = (f"event rule `renormalize`: receiver(s) {e.listed} rescaled their remaining "
              "weights to keep their row sums (this keeps Σω, not eq. (sle))")
    return w, "renormalized", reason, []


def _resolve_rows(e: _LinkChange):
    """``local``: a changed receiver re-solves its own min-norm row of eq. (sle) with the
    design's constant c = ρ."""
    m, prev, v = e.adj.shape[0], e.prev, e.v
    deg = np.diff(sp.csr_array(e.adj).indptr)
    warns = []  # a receiver with no in-edge left: Problem.diagnose_links says it
    c = prev.rho * v
    lo = float(prev.lo or 0.0)
    hi = float(np.inf if prev.hi is None else prev.hi)
    ra, va = e.r[e.act], v[e.c[e.act]]
    w = e.w
    if len(ra):
        w_loc = waterfill(ra, m, np.zeros(len(ra)), va, va, c, lo, hi)
        w = w.copy()
        w[e.act] = w_loc
        sv = np.bincount(ra, weights=va, minlength=m)
        bad = [i for i in e.rows if deg[i] and not (lo * sv[i] <= c[i] * (1 + 1e-12)
                                                   and c[i] <= hi * sv[i] * (1 + 1e-12))]
        if bad:
            warns.append(f"{e.graph}: rule `local`: the row of eq. (sle) of receiver(s) "
                         + ", ".join(repr(e.names[i]) for i in bad[:10]) +
                         f" has no solution within the bounds [{lo:g}, {hi:g}] on its "
                         "remaining in-edges (certificate fails)")
    reason = (f"event rule `local`: receiver(s) {e.listed} re-solved their own row of "
              f"eq. (sle) on their remaining in-neighbours' targets with the design's "
              f"constant c = ρ = {prev.rho:.12g} (min-norm row); no central redesign")
    return w, "re-solved rows", reason, warns


def _follow_links(rule: str, rows_rule: Callable, adj_before, adj, prev: GraphDesign, mem, v,
                  pinned, K, eig_check, names, graph: str, rows=None):
    """The weights on the graph in force after a link event, by ``rule`` (module doc).

    Returns (GraphDesign, Decision, warnings).  Only the receivers whose in-edges changed
    act (``rows_rule`` says how); ``prev.rho`` (the design's constant c of eq. (sle)) is kept.
    """
    v = np.asarray(v, float)
    base = sp.csr_array(adj.multiply(mem))  # fixed: every edge in force keeps its weight
    rows = _changed_rows(adj_before, adj) if rows is None else np.asarray(rows, np.int64)
    if not len(rows):
        return prev, Decision(graph, "kept", f"event rule `{rule}`: no link of this graph "
                              "changed"), []
    listed = ", ".join(repr(names[i]) for i in rows[:10]) + (" ..." if len(rows) > 10 else "")
    r_all, c_all = edges_of(sp.csr_array(adj, dtype=float))
    w = np.asarray(base[r_all, c_all]).ravel() if len(r_all) else np.zeros(0)
    change = _LinkChange(prev, adj, v, r_all, c_all, w, np.isin(r_all, rows), rows, listed,
                         names, graph)
    w, action, reason, warns = rows_rule(change)
    m = adj.shape[0]
    Wm = sp.csr_array((w, (r_all, c_all)), shape=(m, m))
    cert = carry_rho(certify(adj, Wm, v, prev.rho, pinned, K=K, eig_check=eig_check),
                     prev.certificate)
    gd = GraphDesign(prev.objective, prev.method, Wm, v, prev.rho, cert, 0.0,
                     lo=prev.lo, hi=prev.hi, notes=prev.notes + (f"link event: rule {rule}",))
    return gd, Decision(graph, action, reason), warns


def _retarget(prev: GraphDesign, adj, v, pinned, K, eig_check, names, graph: str, warm: bool):
    """``local``/``warm`` after new targets v on an unchanged graph: each receiver whose row
    of eq. (sle), Σ_j ω_ij v_j = c v_i with c = ``prev.rho``, fails on the new targets
    re-solves it from its in-neighbours' targets, by the min-norm row (``local``) or by the
    least change from its weights in force (``warm``: ω = clip(ω⁰ + τ v), eq. (opti1)'s
    prior form), within the design's bounds (water-filling).

    Returns (GraphDesign, Decision, warnings); the design of ``prev`` when no row fails."""
    v = np.asarray(v, float)
    W = sp.csr_array(sp.csr_array(adj, dtype=float).multiply(prev.weights))
    r, c = edges_of(sp.csr_array(adj, dtype=float))
    w0 = np.asarray(W[r, c]).ravel() if len(r) else np.zeros(0)
    m = adj.shape[0]
    res = np.abs(np.bincount(r, weights=w0 * v[c], minlength=m) - prev.rho * v)
    bad = np.flatnonzero(res > 1e-12 * prev.rho * np.abs(v))
    rule = "warm" if warm else "local"
    if not len(bad):
        return prev, Decision(graph, "kept", f"event rule `{rule}`: every row of eq. (sle) holds "
                              "on the new targets"), []
    act = np.isin(r, bad)
    lo = float(prev.lo or 0.0)
    hi = float(np.inf if prev.hi is None else prev.hi)
    a = w0[act] if warm else np.zeros(int(act.sum()))
    w = w0.copy()
    w[act] = waterfill(r[act], m, a, v[c[act]], v[c[act]], prev.rho * v, lo, hi)
    Wm = sp.csr_array((w, (r, c)), shape=(m, m))
    cert = certify(adj, Wm, v, prev.rho, pinned, K=K, eig_check=eig_check)
    gd = GraphDesign(prev.objective, prev.method, Wm, v, prev.rho, cert, 0.0, lo=prev.lo,
                     hi=prev.hi, notes=prev.notes + (f"target change: rule {rule}",))
    how = "least change from its weights in force" if warm else "min-norm row"
    reason = (f"event rule `{rule}`: {len(bad)} receiver(s) re-solved their row of eq. (sle) on "
              f"the new targets with c = ρ = {prev.rho:.12g} ({how})")
    warns = [] if cert.ok else [f"{graph}: rule `{rule}`: the re-solved rows fail their "
                                "certificate (a row without a solution within the bounds)"]
    return gd, Decision(graph, "re-solved rows", reason), warns


def _on_targets(ctx: RuleContext, warm: bool) -> RuleResult:
    """``local`` without a link change, or ``warm``: the rows that fail on the new targets
    (Wρ for Ω, Wᵀ P_M* for R) are re-solved (:func:`_retarget`)."""
    p, seg = ctx.problem, ctx.segment
    om, d_om, w_om = _retarget(ctx.omega, ctx.A, seg.target_prices, p.pinned, p.K1,
                               ctx.eig_check, p.subgrid_names, "omega", warm)
    if _first_bad_ug(ctx.ug_target) is None:
        R, d_R, w_R = _retarget(ctx.R, ctx.G, ctx.ug_target, p.ug_pinned, p.K2, True,
                                p.ug_names, "R", warm)
    else:
        R, w_R = ctx.R, ["R: a UG target is not positive; R is kept"]
        d_R = Decision("R", "kept", "a UG target is not positive (no positive row solution)")
    return RuleResult(om, R, (d_om, d_R), tuple(ctx.stamp(w) for w in w_om + w_R))


def _on_links(ctx: RuleContext, rule: str, rows_rule: Callable) -> RuleResult:
    """``fixed``, ``renormalize`` or ``local``: without a link change the weights are kept
    (``local``: the rows that fail on new targets are re-solved); after one, each graph's
    changed receivers act by ``rows_rule``."""
    p, seg = ctx.problem, ctx.segment
    if not (seg.links_changed or seg.membership_changed) and rule == "local" \
            and not seg.graph_in_force_differs:
        return _on_targets(ctx, warm=False)
    if not (seg.links_changed or seg.membership_changed):
        why = "event rule `fixed`" if rule == "fixed" else \
            f"event rule `{rule}`: no link changed, so no row to re-solve"
        return RuleResult(ctx.omega, ctx.R, (Decision("omega", "kept", why), Decision("R", "kept", why)))
    om, d_om, w_om = _follow_links(rule, rows_rule, ctx.A_prev, ctx.A, ctx.omega, ctx.mem_omega,
                                   seg.target_prices, p.pinned, p.K1, ctx.eig_check,
                                   p.subgrid_names, "omega")
    # a subgrid joining or leaving moves every UG target Wᵀ P_M*: each UG agent re-solves
    # its own row of R for the VPP's new targets (with `local`; `fixed` keeps R)
    ug_rows = np.arange(p.mu) if seg.membership_changed and rule == "local" else None
    R, d_R, w_R = _follow_links(rule, rows_rule, ctx.G_prev, ctx.G, ctx.R, ctx.mem_R, ctx.ug_target,
                                p.ug_pinned, p.K2, True, p.ug_names, "R", rows=ug_rows)
    return RuleResult(om, R, (d_om, d_R), tuple(ctx.stamp(w) for w in w_om + w_R))


def fixed(ctx: RuleContext) -> RuleResult:
    """``fixed``: the weights in force stay (a failed edge's weight disappears)."""
    return _on_links(ctx, "fixed", _keep_rows)


def renormalize(ctx: RuleContext) -> RuleResult:
    """``renormalize``: changed receivers keep their row sums."""
    return _on_links(ctx, "renormalize", _rescale_rows)


def local(ctx: RuleContext) -> RuleResult:
    """``local``: changed receivers re-solve their own row of eq. (sle)."""
    return _on_links(ctx, "local", _resolve_rows)


def warm(ctx: RuleContext) -> RuleResult:
    """``warm``: a redesign warm-started from the weights in force: only the rows of eq. (sle)
    that fail on the new targets are re-solved, each by the least change from its weights
    (on the file's graphs; after a link event it is ``redesign``)."""
    if ctx.segment.links_changed or ctx.segment.graph_in_force_differs:
        return redesign(ctx)
    return _on_targets(ctx, warm=True)


# ------------------------------------------------------------------ redesign
def _first_bad_ug(ug_target) -> int | None:
    bad = np.flatnonzero(~(ug_target > 0))
    return int(bad[0]) if len(bad) else None


def redesign(ctx: RuleContext) -> RuleResult:
    """``redesign``: Ω and R designed anew for the segment's targets (on the graphs in force
    after a link event); R is kept when a UG target is not positive."""
    p, seg, ug_target = ctx.problem, ctx.segment, ctx.ug_target
    if seg.partial and _first_bad_ug(ug_target) is None:
        # a subgrid out of the scheme: central redesign on the active subgrids' graph in force
        om, R = design_partial(p, seg, objective=ctx.objective, eig_check=ctx.eig_check,
                               ug_target=ug_target)
        why = "event rule `redesign` on the subgrids in the scheme (graph in force)"
        return RuleResult(om, R, (Decision("omega", "designed", why), Decision("R", "designed", why)))
    if seg.links_changed or seg.graph_in_force_differs:
        # on the graphs in force: after a link failure, a later redesign too
        return _redesign_on(ctx)
    k = _first_bad_ug(ug_target)
    if k is not None:
        why = (f"R: desired output of UG {p.ug_names[k]!r} is {ug_target[k]:.6g} kW; the "
               "Lemma needs a positive target (a UG that exports or idles at the optimum "
               "cannot be a Perron vector entry)")
        d = design_weights(p, t=seg.t_start, objective=ctx.objective, eig_check=ctx.eig_check,
                           ug_target=ctx.R.v)
        return RuleResult(d.omega, ctx.R, (Decision("omega", "designed", "event rule `redesign`"),
                                           Decision("R", "kept", why)),
                          (ctx.stamp(f"{why}; R is kept from the previous segment, so the UG "
                                     "allocation cannot follow the new targets"),))
    d = design_weights(p, t=seg.t_start, objective=ctx.objective, eig_check=ctx.eig_check,
                       ug_target=ug_target)
    return RuleResult(d.omega, d.R, (Decision("omega", "designed", "event rule `redesign`"),
                                     Decision("R", "designed", "event rule `redesign`")))


def _redesign_on(ctx: RuleContext) -> RuleResult:
    """``redesign`` on the graphs in force after a link event (their own ρ)."""
    p, seg, objective, ug_target = ctx.problem, ctx.segment, ctx.objective, ctx.ug_target
    spec = p.weights
    f = None
    if spec.f is not None and objective == "lp":
        # f is per flexible_edges entry; keep the entries of the edges in force (CSR order)
        f = f_in_force(p, file_order_to_csr(p, spec.f), ctx.A)
    om = design_graph(ctx.A, seg.target_prices, objective=objective, lo=spec.lo, hi=spec.hi,
                      f=f, names=p.subgrid_names, pinned=p.pinned, K=p.K1, what="omega",
                      eig_check=ctx.eig_check)
    decs = [Decision("omega", "designed", "event rule `redesign` on the graph in force "
                     f"(ρ(𝒜') = {om.rho:.12g})")]
    ws: list[str] = []
    k = _first_bad_ug(ug_target)
    if k is not None:
        why = (f"R: desired output of UG {p.ug_names[k]!r} is {ug_target[k]:.6g} kW; the "
               "Lemma needs a positive target")
        R, _, _ = _follow_links("fixed", _keep_rows, ctx.G_prev, ctx.G, ctx.R, ctx.mem_R,
                                ctx.R.v, p.ug_pinned, p.K2, True, p.ug_names, "R")
        decs.append(Decision("R", "kept", why))
        ws.append(ctx.stamp(f"{why}; R is kept from the previous segment"))
    else:
        R = design_graph(ctx.G, ug_target, objective=objective if objective != "lp" else
                         "min-norm", lo=spec.lo, hi=spec.hi, names=p.ug_names,
                         pinned=p.ug_pinned, K=p.K2, what="R", eig_check=True)
        decs.append(Decision("R", "designed", "event rule `redesign` on the graph in force "
                             f"(ρ(G') = {R.rho:.12g})"))
    return RuleResult(om, R, tuple(decs), tuple(ws))


# ------------------------------------------------------------------ keep-omega
def keep_omega(ctx: RuleContext) -> RuleResult:
    """``keep-omega``: Ω kept as ``fixed`` keeps it (a failed edge's weight disappears),
    R designed anew by the Lemma for the segment's UG targets Wᵀ P_M* on the graph G in
    force, as ``redesign`` designs it; R is kept when a UG target is not positive."""
    p, ug_target = ctx.problem, ctx.ug_target
    kept = fixed(ctx)
    d_om = Decision("omega", kept.decisions[0].action, kept.decisions[0].reason.replace(
        "event rule `fixed`", "event rule `keep-omega` (Ω as `fixed`)"))
    k = _first_bad_ug(ug_target)
    if k is not None:
        why = (f"R: desired output of UG {p.ug_names[k]!r} is {ug_target[k]:.6g} kW; the "
               "Lemma needs a positive target")
        return RuleResult(kept.omega, kept.R, (d_om, Decision("R", "kept", why)),
                          kept.warnings + (ctx.stamp(f"{why}; R is kept from the previous "
                                                     "segment"),))
    spec = p.weights
    R = design_graph(ctx.G, ug_target, objective=ctx.objective if ctx.objective != "lp" else
                     "min-norm", lo=spec.lo, hi=spec.hi, names=p.ug_names, pinned=p.ug_pinned,
                     K=p.K2, what="R", eig_check=True)
    return RuleResult(kept.omega, R, (d_om, Decision("R", "designed", "event rule `keep-omega`: "
                                                      "R designed for this segment's Wᵀ P_M*")),
                      kept.warnings)


# ------------------------------------------------------------------ explicit
def _in_force(given, adj, names) -> tuple[sp.csr_array, str]:
    """The given matrix on the graph in force (entries elsewhere set to 0), and the
    dropped nonzero entries in words ("'SG3'←'SG4' (0.5814)", ...; '' when none)."""
    W = sp.csr_array(np.asarray(given.toarray() if sp.issparse(given) else given, float))
    kept = sp.csr_array(sp.csr_array(adj, dtype=float).astype(bool).multiply(W), dtype=float)
    off = sp.csr_array(W - kept)
    off.eliminate_zeros()
    r, c = off.nonzero()
    vals = np.asarray(off[r, c]).ravel() if len(r) else np.zeros(0)
    listed = ", ".join(f"{names[i]!r}←{names[j]!r} ({x:.6g})"
                       for i, j, x in list(zip(r, c, vals))[:10]) + (" ..." if len(r) > 10 else "")
    return kept, listed


def explicit(ctx: RuleContext) -> RuleResult:
    """``explicit``: the event's matrices, certified not designed (a missing one is kept).

    The matrices hold the weights *on the graphs in force* in the segment
    (:meth:`Problem.adjacency`): a weight the event gives on a link that is down (at this
    event or since an earlier one) is set to 0 before the matrix is normalised and
    certified, and the decision's reason names each such weight.  So the plan's Ω and R,
    the certificate, the report, ``edopt margins`` and the sampled model all see the one
    matrix the dynamics use; the event is not refused (a down link simply carries
    nothing).  A kept matrix is restricted to the graph in force too, and re-certified
    there when a link changed at this event.
    """
    p, seg = ctx.problem, ctx.segment
    om, R = ctx.omega, ctx.R
    decs = []
    # explicit matrices are normalised by ρ of the graph in force (eq. (MC)), as at
    # t = 0; only the `local` rule keeps the design's constant on purpose
    for graph, given in (("omega", seg.omega), ("R", seg.R)):
        if given is None:
            decs.append(Decision(graph, "kept", f"event rule `explicit` without {graph}"))
            continue
        adj, names = (ctx.A, p.subgrid_names) if graph == "omega" else (ctx.G, p.ug_names)
        W, dropped = _in_force(given, adj, names)
        why = "event rule `explicit`" + (
            f"; the given weight(s) on link(s) not in force set to 0: {dropped}" if dropped else "")
        if graph == "omega":
            om = given_design(ctx.A, W.toarray(), seg.target_prices, graph_rho(ctx.A, "omega"),
                              p.pinned, K=p.K1, eig_check=ctx.eig_check)
        else:
            R = given_design(ctx.G, W.toarray(), ctx.ug_target, graph_rho(ctx.G, "R"), p.ug_pinned,
                             K=p.K2, eig_check=True)
        decs.append(Decision(graph, "given", why))
    if seg.links_changed:
        # a kept matrix: only the edges in force count, certified on the graph in force
        if seg.omega is None:
            om = _kept_in_force(om, ctx.A, p.pinned, p.K1, ctx.eig_check)
        if seg.R is None:
            R = _kept_in_force(R, ctx.G, p.ug_pinned, p.K2, True)
    return RuleResult(om, R, tuple(decs))


def _kept_in_force(gd: GraphDesign, adj, pinned, K, eig_check) -> GraphDesign:
    """A kept design restricted to the graph in force, with its certificate there."""
    Wm = sp.csr_array(sp.csr_array(adj, dtype=float).astype(bool).multiply(gd.weights), dtype=float)
    return replace(gd, weights=Wm, certificate=carry_rho(
        certify(adj, Wm, gd.v, gd.rho, pinned, K=K, eig_check=eig_check), gd.certificate))


#: Every event weight rule, name -> function(RuleContext) -> RuleResult.  A new rule is
#: one entry here, its name in :data:`edopt.model.timeline.WEIGHT_RULES`, and its tests.
RULES: dict[str, Callable[[RuleContext], RuleResult]] = {
    "fixed": fixed,
    "redesign": redesign,
    "explicit": explicit,
    "renormalize": renormalize,
    "local": local,
    "keep-omega": keep_omega,
    "warm": warm,
}
check_registry(RULES, WEIGHT_RULES, what="weight rule", source="edopt.model.timeline.WEIGHT_RULES")


def rule_for(segment: Segment) -> Callable[[RuleContext], RuleResult]:
    """The rule that sets a segment's weights: :func:`initial` for the first, else the
    event's rule from :data:`RULES`."""
    if segment.index == 0:
        return initial
    rule = RULES.get(segment.weights)
    if rule is None:  # pragma: no cover - Problem.check rejects other rules
        raise OptionError(f"event at t = {segment.t_start:g} s: unknown weight rule {segment.weights!r}")
    return rule
