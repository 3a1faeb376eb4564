"""The plan: everything decided before the scheme runs, once, per segment between events.

``plan(problem)`` walks the problem's segments and, for each, records the data in force,
the centralized optimum (cvxpy ground truth, with the coupled limits), the point the
scheme can reach (the optimum *without* the limits on P_M and on the UG outputs, which
the scheme cannot see), the targets Wρ (eq. (MCc)) and Wᵀ P_M*, the communication
weights Ω and R chosen by the event's weight rule, their certificates against this
segment's own targets, and every decision with its reason.  Every execution model
(the continuous loop of :mod:`edopt.simulate`, later sampled or message-passing agents)
runs *the same* plan; verification reads its optimum; nothing downstream re-solves or
re-designs.

Weight rules at an event (``Event.weights``):

- ``fixed``: Ω and R stay as they were (the paper's Cases 2 and 3);
- ``redesign``: Ω and R are designed anew for the segment's targets; when a UG's target
  Wᵀ P_M* is <= 0 the Lemma cannot give R (a Perron vector is positive), so Ω is
  redesigned and R is *kept*, a recorded decision with its reason and a warning;
- ``explicit``: the matrices given with the event (a missing one is kept), normalised by
  ρ of the graph in force, as explicit matrices at t = 0 are.

Link failures and repairs (``Event.link_down``/``link_up``; the graph in force is
:meth:`Problem.adjacency`).  Each edge remembers the last weight it had while up; the
rules then read:

- ``fixed``: the weights in force stay, a failed edge's weight simply disappears (a
  repaired edge gets its remembered weight back); no row is re-solved, so (sle) fails in
  every row that lost an in-edge;
- ``renormalize``: each receiver whose in-edges changed rescales its weights in force to
  keep its row sum (what general-purpose consensus libraries do).  That keeps Σ_j ω_ij,
  not Σ_j ω_ij v_j = c v_i, so (sle) generally fails;
- ``local``: each receiver whose in-edges changed re-solves its own row of eq. (sle),
  Σ_{j∈N_i'} ω_ij v_j = c v_i, on its remaining in-neighbours' targets only, by the
  min-norm row (eq. (opti1) by rows; the design's bounds lo/hi by water-filling,
  :func:`edopt.rows.waterfill`).  The constant c stays the design's ρ (GraphDesign.rho),
  *not* ρ of the reduced graph: the dynamics normalise by the weights' own rho
  (eq. (MC)), so (𝒜'∘Ω')v = c v keeps v an eigenvector of (𝒜'∘Ω')/c with eigenvalue 1 and
  the consensus values W_jρ unchanged, with no central redesign.  The other rows are
  kept (as ``fixed``), so with new prices as well they fail;
- ``redesign``: central, on the graph in force (its ρ is that graph's).

A receiver with no in-edge left, or a graph in force that is no longer strongly
connected, has no solution of (sle) with v > 0: with ``redesign`` that is a validation
error (:meth:`Problem.diagnose`); with the other rules the plan warns, the weights'
certificate fails, and verification reports the segment unreachable (VF09/VF10).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp

from ..optimum.analytic import analytic_optimum
from ..optimum.result import DispatchResult
from ..optimum.solve import solve_centralized
from ..optimum.solvers import DEFAULT_SOLVER  # the ground truth's default solver (re-exported)
from ..errors import DesignError, OptionError
from ..model.problem import Problem, Segment
from .rows import waterfill
from .weights import (Certificate, GraphDesign, certify, design_graph, design_weights,
                      file_order_to_csr, spectral_radius)

__all__ = ["Plan", "SegmentPlan", "Decision", "plan", "with_ground_truth", "EIG_CHECK_MAX_PLAN", "DEFAULT_SOLVER"]

#: Largest m for which the plan's certificates run the dense eigen checks (spectral
#: abscissa, Perron vector); above it the certificate relies on irreducibility and
#: reachability and says ``hurwitz = None``.  ``edopt weights`` checks up to 2000.
EIG_CHECK_MAX_PLAN = 300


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
class SegmentPlan:
    """The plan of one segment ``[t_start, t_end)``.

    Attributes
    ----------
    segment : Segment
        The data in force (prices, loads, W, the event's weight rule).
    optimum : DispatchResult or None
        The centralized ground truth (cvxpy) with every limit; None when the plan was
        built with ``ground_truth=False``.
    reachable : DispatchResult
        The analytic optimum without the coupled limits: the point the scheme is built to
        reach (its MC targets are W_jρ by construction, eq. (ci)).
    omega, R : GraphDesign
        The weights in force on 𝒜 and G.
    cert_omega, cert_R : Certificate
        Their certificates against *this* segment's targets Wρ and Wᵀ P_M* (a ``fixed``
        weight after a price change fails here).
    decisions : tuple of Decision
    warnings : tuple of str
    """

    segment: Segment
    optimum: DispatchResult | None = field(repr=False)
    reachable: DispatchResult = field(repr=False)
    omega: GraphDesign = field(repr=False)
    R: GraphDesign = field(repr=False)
    cert_omega: Certificate = field(repr=False)
    cert_R: Certificate = field(repr=False)
    decisions: tuple[Decision, ...] = ()
    warnings: tuple[str, ...] = ()

    @property
    def index(self) -> int:
        return self.segment.index

    @property
    def target_prices(self) -> np.ndarray:
        """The MC targets W ρ [$/kWh] (eq. (MCc))."""
        return self.segment.target_prices

    @property
    def ug_target(self) -> np.ndarray:
        """The UG targets Wᵀ P_M* [kW] of the reachable point (R's Perron vector)."""
        return self.reachable.P_UG

    @property
    def unreachable(self) -> dict | None:
        """Where coupled limits bind at the optimum: how far it is from what the scheme can
        reach (None when none bind or there is no ground truth)."""
        o, free = self.optimum, self.reachable
        p = free.problem
        if o is None or not p.has_coupled_limits or not o.ok:
            return None
        dg = np.abs(o.gamma - free.gamma)
        j = int(np.argmax(dg))
        if dg[j] <= 1e-9:
            return None
        binding = []
        for lims, vals, names, what in ((("pm_min", "pm_max"), o.P_M, p.subgrid_names, "P_M of"),
                                        (("ug_min", "ug_max"), o.P_UG, p.ug_names, "output of UG")):
            for lim_name in lims:
                lim = getattr(p, lim_name)
                for k in np.flatnonzero(np.isclose(vals, lim, rtol=0.0, atol=1e-6)):
                    binding.append(f"{what} {names[k]!r} at {lim[k]:g} kW")
        return {"t_start": self.segment.t_start, "t_end": self.segment.t_end,
                "binding": binding, "gamma_gap": float(dg[j]),
                "gamma_gap_at": p.subgrid_names[j], "gamma": float(o.gamma[j]),
                "W_rho": float(free.gamma[j]), "cost_optimum": o.objective,
                "cost_scheme_target": free.objective,
                "P_M_gap": float(np.max(np.abs(o.P_M - free.P_M)))}

    def to_dict(self) -> dict:
        s = self.segment
        return {"index": s.index, "t_start": s.t_start, "t_end": s.t_end, "weights": s.weights,
                "target_prices": s.target_prices, "ug_target": self.ug_target,
                "omega": {"objective": self.omega.objective, "method": self.omega.method,
                          "rho": self.omega.rho, "certificate": self.cert_omega.to_dict()},
                "R": {"objective": self.R.objective, "method": self.R.method,
                      "rho": self.R.rho, "certificate": self.cert_R.to_dict()},
                "optimum": None if self.optimum is None else
                {"status": self.optimum.status, "solver": self.optimum.solver,
                 "objective": self.optimum.objective, "kkt_worst": self.optimum.kkt.worst},
                "decisions": [d.to_dict() for d in self.decisions],
                "warnings": list(self.warnings), "unreachable": self.unreachable}


@dataclass(frozen=True, eq=False)
class Plan:
    """The designed scheme for a problem: one :class:`SegmentPlan` per segment."""

    problem: Problem = field(repr=False)
    segments: tuple[SegmentPlan, ...]
    objective: str
    solver: str | None
    warnings: tuple[str, ...]
    build_time: float = 0.0

    @property
    def unreachable(self) -> list[dict]:
        return [u for u in (s.unreachable for s in self.segments) if u is not None]

    @property
    def has_ground_truth(self) -> bool:
        return all(s.optimum is not None for s in self.segments)

    def segment(self, index: int) -> SegmentPlan:
        return self.segments[index]

    def to_dict(self) -> dict:
        return {"problem": self.problem.name, "objective": self.objective,
                "solver": self.solver, "warnings": list(self.warnings),
                "segments": [s.to_dict() for s in self.segments]}


def _given(A, W, v, rho, pinned, K, eig_check) -> GraphDesign:
    """Explicit weights: certified, not designed."""
    Wm = sp.csr_array(np.asarray(W, float))
    return GraphDesign("explicit", "given", Wm, np.asarray(v, float), rho,
                       certify(A, Wm, v, rho, pinned, K=K, eig_check=eig_check), 0.0)


def _unbalanced_warning(p: Problem) -> str | None:
    if p.cluster_balanced.all():
        return None
    bad = [p.subgrid_names[j] for j in np.flatnonzero(~p.cluster_balanced)]
    return ("intra-cluster digraph not balanced (1ᵀL_j != 0) in subgrid(s) "
            + ", ".join(map(repr, bad[:10])) + ": the estimator's invariant "
            "𝒬ᵀ(χ − ΔP) + P_M is not conserved, so P_M need not converge to the "
            "power mismatch and the subgrid need not balance")


def plan(problem: Problem, *, objective: str | None = None, solver: str | None = None,
         ground_truth: bool = True) -> Plan:
    """Design the scheme for every segment of ``problem`` (see the module docstring).

    Parameters
    ----------
    problem : Problem
    objective : str, optional
        Weight-design objective for the initial design and every ``redesign`` (default:
        the file's ``[weights] objective``).
    solver : str, optional
        The ground truth's cvxpy solver (default :data:`DEFAULT_SOLVER`).
    ground_truth : bool
        Solve the centralized optimum of each segment (needed by verification; a
        simulation alone does not need it).

    Returns
    -------
    Plan

    Raises
    ------
    DesignError
        The initial weights cannot be designed (graph not strongly connected, a UG target
        <= 0 at t = 0, infeasible bounds).
    OptionError
        Unknown objective or solver.
    """
    t0 = time.perf_counter()
    p = problem
    # the same gate as `edopt validate`: what cannot be designed fails here, named
    errors = [str(d) for d in p.diagnose() if d.severity == "error"]
    if errors:
        raise DesignError("; ".join(errors))
    solver = solver or DEFAULT_SOLVER
    objective = objective or p.weights.objective
    eig = p.m <= EIG_CHECK_MAX_PLAN
    warnings: list[str] = []
    w = _unbalanced_warning(p)
    if w:
        warnings.append(w)
    segs: list[SegmentPlan] = []
    om = R = None
    A_prev, G_prev = p.A, p.G
    mem_om = mem_R = None  # each edge's last weight while up (set by the first segment)
    for seg in p.segments:
        reach = analytic_optimum(p, t=seg.t_start, ignore_coupled=True)
        ug_target = reach.P_UG
        decisions: list[Decision] = []
        seg_warn: list[str] = []
        A_seg, G_seg = p.adjacency(seg)
        if seg.links_changed:
            seg_warn += [f"t = {seg.t_start:g} s: {d.message}" for d in p._diagnose_links(seg)
                         if d.severity == "warning"]
        if seg.links_changed and seg.weights in ("fixed", "renormalize", "local"):
            om, d_om, w_om = _follow_links(seg.weights, A_prev, A_seg, om, mem_om,
                                           seg.target_prices, p.pinned, p.K1, eig,
                                           p.subgrid_names, "omega")
            R, d_R, w_R = _follow_links(seg.weights, G_prev, G_seg, R, mem_R, ug_target,
                                        p.ug_pinned, p.K2, True, p.ug_names, "R")
            decisions += [d_om, d_R]
            seg_warn += [f"t = {seg.t_start:g} s: {w}" for w in w_om + w_R]
        elif seg.weights == "redesign" and (seg.links_changed or seg.graph_in_force_differs):
            # on the graphs in force: after a link failure, a later redesign too
            om, R, decs, ws = _redesign_on(p, seg, A_seg, G_seg, objective, eig, ug_target,
                                           R, G_prev, mem_R)
            decisions += decs
            seg_warn += ws
        elif seg.index == 0:
            d = design_weights(p, t=0.0, objective=objective, eig_check=eig, ug_target=ug_target)
            om, R = d.omega, d.R
            for g, gd in (("omega", om), ("R", R)):
                decisions.append(Decision(g, "given" if gd.method == "given" else "designed",
                                          "the initial weights" + (" given in the file" if gd.method == "given"
                                                                   else f" ({gd.objective})")))
        elif seg.weights in ("fixed", "renormalize", "local"):
            why = "event rule `fixed`" if seg.weights == "fixed" else \
                f"event rule `{seg.weights}`: no link changed, so no row to re-solve"
            decisions += [Decision("omega", "kept", why), Decision("R", "kept", why)]
        elif seg.weights == "redesign":
            bad = np.flatnonzero(~(ug_target > 0))
            if len(bad):
                k = int(bad[0])
                why = (f"R: desired output of UG {p.ug_names[k]!r} is {ug_target[k]:.6g} kW; the "
                       "Lemma needs a positive target (a UG that exports or idles at the optimum "
                       "cannot be a Perron vector entry)")
                d = design_weights(p, t=seg.t_start, objective=objective, eig_check=eig,
                                   ug_target=R.v)
                om = d.omega
                decisions += [Decision("omega", "designed", "event rule `redesign`"),
                              Decision("R", "kept", why)]
                seg_warn.append(f"t = {seg.t_start:g} s: {why}; R is kept from the previous "
                                "segment, so the UG allocation cannot follow the new targets")
            else:
                d = design_weights(p, t=seg.t_start, objective=objective, eig_check=eig,
                                   ug_target=ug_target)
                om, R = d.omega, d.R
                decisions += [Decision("omega", "designed", "event rule `redesign`"),
                              Decision("R", "designed", "event rule `redesign`")]
        elif seg.weights == "explicit":
            # explicit matrices are normalised by ρ of the graph in force (eq. (MC)), as at
            # t = 0; only the `local` rule keeps the design's constant on purpose
            if seg.omega is not None:
                om = _given(A_seg, seg.omega, seg.target_prices, spectral_radius(A_seg)[0],
                            p.pinned, p.K1, eig)
                decisions.append(Decision("omega", "given", "event rule `explicit`"))
            else:
                decisions.append(Decision("omega", "kept", "event rule `explicit` without omega"))
            if seg.R is not None:
                R = _given(G_seg, seg.R, ug_target, spectral_radius(G_seg)[0], p.ug_pinned, p.K2,
                           True)
                decisions.append(Decision("R", "given", "event rule `explicit`"))
            else:
                decisions.append(Decision("R", "kept", "event rule `explicit` without R"))
        else:  # pragma: no cover - Problem.check rejects other rules
            raise OptionError(f"event at t = {seg.t_start:g} s: unknown weight rule {seg.weights!r}")
        if seg.links_changed and seg.weights == "explicit":
            # explicit matrices given on the full graph: only the edges in force count
            om = replace(om, weights=sp.csr_array(A_seg.multiply(om.weights)))
            R = replace(R, weights=sp.csr_array(G_seg.multiply(R.weights)))
        if seg.index == 0:
            mem_om, mem_R = sp.csr_array(om.weights), sp.csr_array(R.weights)
        mem_om, mem_R = _remember(mem_om, A_seg, om.weights), _remember(mem_R, G_seg, R.weights)
        A_prev, G_prev = A_seg, G_seg
        cert_om = certify(A_seg, om.weights, seg.target_prices, om.rho, p.pinned, K=p.K1,
                          eig_check=eig)
        cert_R = certify(G_seg, R.weights, ug_target, R.rho, p.ug_pinned, K=p.K2)
        opt = solve_centralized(p, t=seg.t_start, solver=solver) if ground_truth else None
        warnings += seg_warn
        segs.append(SegmentPlan(seg, opt, reach, om, R, cert_om, cert_R, tuple(decisions),
                                tuple(seg_warn)))
    return Plan(p, tuple(segs), objective, solver.upper() if ground_truth else None, tuple(warnings),
                time.perf_counter() - t0)



def _remember(mem: sp.csr_array, adj: sp.csr_array, weights) -> sp.csr_array:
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


def _follow_links(rule: str, adj_before, adj, prev: GraphDesign, mem, v, pinned, K,
                  eig_check, names, graph: str):
    """The weights on the graph in force after a link event, by ``rule`` (module doc).

    Returns (GraphDesign, Decision, warnings).  Only the receivers whose in-edges changed
    act; ``prev.rho`` (the design's constant c of eq. (sle)) is kept.
    """
    v = np.asarray(v, float)
    base = sp.csr_array(adj.multiply(mem))  # fixed: every edge in force keeps its weight
    rows = _changed_rows(adj_before, adj)
    if not len(rows):
        return prev, Decision(graph, "kept", f"event rule `{rule}`: no link of this graph "
                              "changed"), []
    listed = ", ".join(repr(names[i]) for i in rows[:10]) + (" ..." if len(rows) > 10 else "")
    deg = np.diff(sp.csr_array(adj).indptr)
    warns = []  # a receiver with no in-edge left: Problem._diagnose_links says it
    A_csr = sp.csr_array(adj, dtype=float)
    A_csr.sum_duplicates()
    r_all = np.repeat(np.arange(adj.shape[0]), np.diff(A_csr.indptr))
    c_all = A_csr.indices.astype(np.int64)
    w = np.asarray(base[r_all, c_all]).ravel() if len(r_all) else np.zeros(0)
    act = np.isin(r_all, rows)
    m = adj.shape[0]
    if rule == "fixed":
        reason = (f"event rule `fixed`: the weights in force are kept; receiver(s) {listed} "
                  "lost or regained in-edges without re-solving their row of eq. (sle)")
        action = "kept"
    elif rule == "renormalize":
        before = np.asarray(sp.csr_array(prev.weights).sum(axis=1)).ravel()
        now = np.bincount(r_all, weights=w, minlength=m)
        scale = np.divide(before, now, out=np.zeros(m), where=now > 0)
        w = np.where(act, w * scale[r_all], w)
        reason = (f"event rule `renormalize`: receiver(s) {listed} rescaled their remaining "
                  "weights to keep their row sums (this keeps Σω, not eq. (sle))")
        action = "renormalized"
    else:  # local
        c = prev.rho * v
        lo = float(prev.lo or 0.0)
        hi = float(np.inf if prev.hi is None else prev.hi)
        ra, va = r_all[act], v[c_all[act]]
        if len(ra):
            w_loc = waterfill(ra, m, np.zeros(len(ra)), va, va, c, lo, hi)
            w = w.copy()
            w[act] = w_loc
            sv = np.bincount(ra, weights=va, minlength=m)
            bad = [i for i in rows if deg[i] and not (lo * sv[i] <= c[i] * (1 + 1e-12)
                                                     and c[i] <= hi * sv[i] * (1 + 1e-12))]
            if bad:
                warns.append(f"{graph}: rule `local`: the row of eq. (sle) of receiver(s) "
                             + ", ".join(repr(names[i]) for i in bad[:10]) +
                             f" has no solution within the bounds [{lo:g}, {hi:g}] on its "
                             "remaining in-edges (certificate fails)")
        reason = (f"event rule `local`: receiver(s) {listed} re-solved their own row of "
                  f"eq. (sle) on their remaining in-neighbours' targets with the design's "
                  f"constant c = ρ = {prev.rho:.12g} (min-norm row); no central redesign")
        action = "re-solved rows"
    Wm = sp.csr_array((w, (r_all, c_all)), shape=(m, m))
    cert = certify(adj, Wm, v, prev.rho, pinned, K=K, eig_check=eig_check)
    gd = GraphDesign(prev.objective, prev.method, Wm, v, prev.rho, cert, 0.0,
                     lo=prev.lo, hi=prev.hi, notes=prev.notes + (f"link event: rule {rule}",))
    return gd, Decision(graph, action, reason), warns


def _redesign_on(p: Problem, seg, A_seg, G_seg, objective, eig, ug_target, R_prev, G_prev,
                 mem_R):
    """``redesign`` on the graphs in force after a link event (their own ρ)."""
    spec = p.weights
    f = None
    if spec.f is not None and objective == "lp":
        # f is per flexible_edges entry; keep the entries of the edges in force (CSR order)
        f_csr = file_order_to_csr(p, spec.f)
        full = sp.csr_array(p.A, dtype=float)
        r = np.repeat(np.arange(p.m), np.diff(full.indptr))
        up = np.asarray(sp.csr_array(A_seg)[r, full.indices]).ravel() > 0
        f = f_csr[up]
    om = design_graph(A_seg, seg.target_prices, objective=objective, lo=spec.lo, hi=spec.hi,
                      f=f, names=p.subgrid_names, pinned=p.pinned, K=p.K1, what="omega",
                      eig_check=eig)
    decs = [Decision("omega", "designed", "event rule `redesign` on the graph in force "
                     f"(ρ(𝒜') = {om.rho:.12g})")]
    ws: list[str] = []
    bad = np.flatnonzero(~(ug_target > 0))
    if len(bad):
        k = int(bad[0])
        why = (f"R: desired output of UG {p.ug_names[k]!r} is {ug_target[k]:.6g} kW; the "
               "Lemma needs a positive target")
        R, _, _ = _follow_links("fixed", G_prev, G_seg, R_prev, mem_R, R_prev.v, p.ug_pinned,
                                p.K2, True, p.ug_names, "R")
        decs.append(Decision("R", "kept", why))
        ws.append(f"t = {seg.t_start:g} s: {why}; R is kept from the previous segment")
    else:
        R = design_graph(G_seg, ug_target, objective=objective if objective != "lp" else
                         "min-norm", lo=spec.lo, hi=spec.hi, names=p.ug_names,
                         pinned=p.ug_pinned, K=p.K2, what="R", eig_check=True)
        decs.append(Decision("R", "designed", "event rule `redesign` on the graph in force "
                             f"(ρ(G') = {R.rho:.12g})"))
    return om, R, decs, ws


def with_ground_truth(pl: Plan, *, solver: str | None = None) -> Plan:
    """The same plan (same weights, decisions, certificates) with each segment's
    centralized optimum solved by ``solver`` (default :data:`DEFAULT_SOLVER`)."""
    solver = solver or DEFAULT_SOLVER
    p = pl.problem
    segs = tuple(replace(s, optimum=solve_centralized(p, t=s.segment.t_start, solver=solver))
                 for s in pl.segments)
    return replace(pl, segments=segs, solver=solver.upper())
