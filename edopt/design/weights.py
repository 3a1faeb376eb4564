"""Communication-weight design (Lemma lemwt, eqs. (sle), (opti), (opti1)) on one graph and for a problem.

Given a strongly connected digraph with binary adjacency 𝒜 (edges (i, j): i hears j) and
a positive target v, find weights ω >= 0 on 𝒜's edges with (𝒜∘Ω) v = ρ(𝒜) v.  Then v is
the Perron vector of 𝒜∘Ω with eigenvalue ρ(𝒜) (Theorem THPF), and the LFCC error dynamics
(lame) drive λ_F to v's scaling fixed by the pinned agents: λ_F → Wρ when v = Wρ.

**The scalable route.** Row i of (sle) involves only row i's edges:
Σ_{j∈N_i} ω_ij v_j = ρ v_i.  Every objective below is separable by rows (min-max and
max-min up to a tie-break, see :data:`REGISTRY`), so the design is a vectorised
per-row closed form over the edge list, O(|E|) time and memory; the m × m² Kronecker
matrix of the paper (kept in :mod:`edopt.design.lemma`) is never formed.

Per row, with c_i = ρ v_i and scalar bounds lo <= ω <= hi (lo >= 0 always: the paper's
LP (opti) states no sign constraint, but the Lemma needs ω >= 0):

- ``min-norm`` (opti1): ω_ij = clip(τ_i v_j, lo, hi); without bounds
  ω_ij = ρ v_i v_j / Σ_{k∈N_i} v_k², which equals the paper's M̂⁺ρv (eq. (Wm)).
- ``prior``: the nearest weights to ω⁰ (default all ones): ω_ij = clip(ω⁰_ij + τ_i v_j, lo, hi).
- ``min-max`` / ``max-min``: the uniform row ω_ij = clip(τ_i, lo, hi) (= c_i / Σ v_j
  without bounds), which attains both the global smallest largest weight
  max_i c_i/Σ_{N_i}v and the global largest smallest weight min_i c_i/Σ_{N_i}v.
- ``lp`` (opti) with cost f, ``min-total`` (f = 1): a continuous knapsack per row, solved
  greedily by the ratio f_ij / v_j: every edge at lo, the cheapest raised first.  An LP
  optimum may leave edges at 0 and so break strong connectivity: the certificate says so.

- ``fastest``: the rate K·(−abscissa) of (𝒜∘Ω)/ρ − I − B itself, maximised over the
  product of the rows' polytopes by a selective greedy of row knapsacks, with a
  Collatz–Wielandt bound on every feasible design's rate (:mod:`edopt.design.fastest`).

τ_i is found by bisection on the monotone row equation, then made exact by solving the
row equation on the free edges (kernels in :mod:`edopt.design.rows`).  Each convex objective is
also posed in cvxpy (:data:`DEFAULT_SOLVER` Clarabel; OSQP for the QPs, HiGHS for the LPs)
with ``method="cvxpy"``, scaled and polished to the exact optimum on its active set
(:mod:`edopt.design.cvxroute`, :mod:`edopt.design.polish`).  The objectives live in one registry,
:data:`edopt.design.objectives.REGISTRY` (name → kind, closed form, cvxpy form,
description); :data:`~edopt.design.objectives.OBJECTIVES` is its convex part as name →
"LP"/"QP".  The certificate is :mod:`edopt.design.certificate`'s.

This module owns the design itself: :func:`design_graph` (one graph, checked, solved by
the objective's closed form or by cvxpy, certified), :func:`design_weights` (Ω and R for a
problem at t), :class:`GraphDesign`, :class:`WeightDesign`, :func:`given_design` (explicit
weights, certified not designed) and :func:`file_order_to_csr`.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp

from ..model.graphs import strong_connectivity
from ..errors import DesignError, OptionError, SolverError
from ..model.problem import Problem
from .certificate import EIG_CHECK_MAX, Certificate, certify, certify_edges  # noqa: F401  (re-exported)
from .objectives import OBJECTIVES, REGISTRY, Objective  # noqa: F401  (re-exported)
from .rows import RowProblem, edges_of, min_norm_edges
from ..optimum.solvers import DEFAULT_SOLVER  # the cvxpy solver used when none is named (re-exported)
from .spectra import DENSE_RHO_MAX, PerronRoot, spectral_radius  # noqa: F401  (re-exported)

__all__ = ["DEFAULT_SOLVER", "WeightDesign", "GraphDesign", "design_graph", "design_weights",
           "given_design", "file_order_to_csr", "f_in_force", "min_norm", "graph_rho", "rho_notes",
           # re-exported from their homes (objectives, certificate, spectra)
           "OBJECTIVES", "REGISTRY", "Objective", "Certificate", "certify", "spectral_radius",
           "EIG_CHECK_MAX"]


@dataclass(frozen=True, eq=False)
class GraphDesign:
    """Weights designed on one graph: Ω (csr, 𝒜's pattern), its target, ρ, certificate."""

    objective: str
    method: str  # "closed-form" or the cvxpy solver's name
    weights: sp.csr_array
    v: np.ndarray
    rho: float
    certificate: Certificate
    solve_time: float
    status: str = "optimal"
    lo: float = 0.0  # the bounds in force (lo as defaulted, e.g. for ``fastest``)
    hi: float = np.inf
    notes: tuple[str, ...] = ()  # what edopt chose for the user (a defaulted lo)
    info: object = None  # the objective's own result (``fastest``: FastestResult)


class _IndexNames:
    """Agent names for messages when none are given: the index itself (no O(m) list)."""

    def __getitem__(self, i):
        return str(int(i))


def _check_graph(A: sp.csr_array, v: np.ndarray, names, what: str) -> None:
    m = A.shape[0]
    issues = []
    if m < 2:
        raise DesignError(f"{what}: the Lemma needs at least 2 agents (a single agent has "
                          "ρ(𝒜) = 0, so (𝒜∘Ω)v = ρ(𝒜)v cannot hold for v > 0)", code="design.size",
                          field=what)
    if A.shape != (m, m) or v.shape != (m,):
        raise DesignError(f"{what}: adjacency {A.shape} and target {v.shape} do not match",
                          code="design.shape", field=what)
    d = A.diagonal()
    for i in np.flatnonzero(d):
        issues.append(f"{what}: self-loop at {names[i]!r}")
    for i in np.flatnonzero(~(v > 0)):
        issues.append(f"{what}: target of {names[i]!r} is {v[i]:.6g}; the Lemma needs a positive "
                      "Perron vector (every entry > 0)")
    if not _strongly_connected(A):  # the message (components, who cannot hear whom)
        issues += strong_connectivity(A, names, f"{what}: the graph")
    if issues:
        raise DesignError("; ".join(issues), code="design.graph", field=what)


def _strongly_connected(A: sp.csr_array) -> bool:
    """Node 0 reaches every node and every node reaches node 0: two BFS in C, about half
    the cost of scipy's strong components at m = 10⁶ (the only search the design and its
    certificate run on a strongly connected graph)."""
    from scipy.sparse.csgraph import breadth_first_order

    m = A.shape[0]
    return bool(len(breadth_first_order(A, 0, directed=True, return_predecessors=False)) == m
                and len(breadth_first_order(A.T.tocsr(), 0, directed=True,
                                            return_predecessors=False)) == m)


def _row_bounds(rows, m, lo, hi, v_cols, c, names, what):
    """Feasibility of each row Σ ω_j v_j = c_i under lo <= ω <= hi (lo >= 0)."""
    low = np.bincount(rows, weights=lo * v_cols, minlength=m)
    high = np.bincount(rows, weights=hi * v_cols, minlength=m) if np.isfinite(hi) else np.full(m, np.inf)
    bad_lo = np.flatnonzero(low > c * (1 + 1e-12))
    bad_hi = np.flatnonzero(high < c * (1 - 1e-12))
    issues = [f"{what}: row {names[i]!r} infeasible: lo·Σ_j v_j = {low[i]:.6g} > ρ·v_i = {c[i]:.6g}"
              for i in bad_lo[:10]]
    issues += [f"{what}: row {names[i]!r} infeasible: hi·Σ_j v_j = {high[i]:.6g} < ρ·v_i = {c[i]:.6g}"
               for i in bad_hi[:10]]
    if issues:
        raise DesignError("; ".join(issues), code="design.bounds", field=what)


def min_norm(A, v, rho: float) -> sp.csr_array:
    """The min-norm Ω of eq. (opti1) in closed form, O(|E|), without checks or certificate.

    Equals the paper's M̂⁺ρv (eq. (Wm)); :func:`design_graph` is the checked, certified
    entry point.  For timing against :func:`edopt.design.lemma.min_norm_pinv`.
    """
    A = sp.csr_array(A, dtype=float)
    rows, cols = edges_of(A)
    v = np.asarray(v, float)
    w = min_norm_edges(rows, A.shape[0], v[cols], rho * v)
    return sp.csr_array((w, (rows, cols)), shape=A.shape)




def design_graph(A, v, *, rho: float | None = None, objective: str = "min-norm",
                 lo: float | None = None, hi: float | None = None, f=None, prior=None,
                 method: str = "closed-form", solver: str | None = None, names=None,
                 pinned=None, K: float = 1.0, what: str = "omega",
                 eig_check: bool | None = None, sample: float | None = None,
                 delay: int = 0) -> GraphDesign:
    """Design weights on one graph (𝒜 for Ω, or G for R) for target v.

    Parameters
    ----------
    A : (m, m) sparse or dense binary adjacency; edge (i, j) means i hears j.
    v : (m,) positive target.
    rho : ρ(𝒜); computed by :func:`spectral_radius` when None (then its bracket and
        ``converged`` flag go into the certificate, and a ρ that did not converge fails it
        with a note).
    objective : a name in :data:`REGISTRY`.
    lo, hi : per-edge bounds (lo defaults to 0: Ω >= 0 is always enforced; for
        ``fastest`` lo must be > 0 and defaults to :func:`edopt.design.fastest.default_lo`).
    f : cost per edge for ``lp`` (edge order: row-major, as ``A``'s CSR pattern).
    prior : (m, m) or per-edge weights for ``prior`` (default all ones).
    method : ``closed-form`` (default, O(|E|)) or ``cvxpy`` (convex objectives only).
    solver : cvxpy solver for ``method="cvxpy"`` (default :data:`DEFAULT_SOLVER`).
    pinned : (m,) bool pinned set for the certificate (default: agent 0).
    K : the gain for the rate (and the ``fastest`` objective).
    eig_check : dense eigenvalue checks in the certificate: True (on request), False, or
        None (default: up to :data:`edopt.design.certificate.EIG_AUTO_MAX` agents).
    sample, delay : the sampling step h [s] and delay d [steps] that ``robust-delay`` and
        ``fastest-sampled`` design for (:mod:`edopt.design.robust`).

    Notes
    -----
    The steps: the objective and method (:func:`_entry`), the graph and target
    (:func:`_check_graph`), the bounds (:func:`_bounds`, :func:`_row_bounds`), the
    objective's data f and ω⁰ (:func:`_costs`), the solve (:func:`_solve`) and the
    certificate (:func:`_certificate`).
    """
    entry = _entry(objective, method)
    A = sp.csr_array(A, dtype=float)
    A.sum_duplicates()
    A.sort_indices()
    m = A.shape[0]
    v = np.asarray(v, float)
    names = names if names is not None else _IndexNames()
    _check_graph(A, v, names, what)
    hi_ = np.inf if hi is None else float(hi)
    _check_lo(entry, objective, lo)
    root = None
    if rho is None:
        root = graph_rho(A, what)
        rho = root.rho
        notes = rho_notes(root, what)
    else:
        notes = ()
    rows, cols = edges_of(A)
    if pinned is None:
        pinned = np.zeros(m, bool)
        pinned[0] = True
    pinned = np.asarray(pinned, bool)
    lo_, lo_notes = _bounds(entry, objective, lo, hi_, (rows, cols, m, v, float(rho)), what)
    notes = lo_notes + notes
    _row_bounds(rows, m, lo_, hi_, v[cols], rho * v, names, what)
    f, w0 = _costs(entry, objective, f, prior, rows, cols)
    rp = RowProblem(rows, cols, m, v, float(rho), lo_, hi_, f=f, w0=w0, pinned=pinned,
                    K=float(K), sample=None if sample is None else float(sample),
                    delay=int(delay or 0))
    t0 = time.perf_counter()
    w, status, used, info, solve_notes = _solve(entry, rp, method, solver)
    dt = time.perf_counter() - t0
    Om = sp.csr_array((w, (rows, cols)), shape=(m, m))
    cert = _certificate(rp, w, info, eig_check)
    if root is not None:
        cert = replace(cert, rho_lower=root.lower, rho_upper=root.upper,
                       rho_converged=root.converged)
    return GraphDesign(objective, used, Om, v, float(rho), cert, dt, status, lo=lo_, hi=hi_,
                       notes=notes + solve_notes, info=info)


def _entry(objective: str, method: str) -> Objective:
    """The registry entry of ``objective``, checked against ``method``."""
    entry = REGISTRY.get(objective)
    if entry is None:
        raise OptionError(f"--objective: unknown objective {objective!r}; "
                          f"choose one of {', '.join(REGISTRY)}")
    if method not in ("closed-form", "cvxpy"):
        raise OptionError(f"method must be 'closed-form' or 'cvxpy', found {method!r}")
    if method == "cvxpy" and entry.cvxpy_form is None:
        raise OptionError(f"--method cvxpy: objective {objective!r} is not a convex program "
                          f"({entry.kind}) and has no cvxpy form; use --method closed-form")
    return entry


def _check_lo(entry: Objective, objective: str, lo) -> None:
    """A given lo: >= 0 always, > 0 for an objective that needs it."""
    if lo is not None and float(lo) < 0:
        raise OptionError(f"--lo: must be >= 0 (the Lemma needs Ω >= 0), found {float(lo)!r}")
    if lo is not None and entry.needs_lo and not float(lo) > 0:
        raise OptionError(f"--lo: objective {objective!r} needs lo > 0, found {float(lo)!r} "
                          "(a row vertex with ω = 0 can break strong connectivity); omit "
                          "--lo for the default")


def _bounds(entry: Objective, objective: str, lo, hi_: float, graph: tuple, what: str):
    """lo in force (defaulted for an objective that needs lo > 0) and the notes saying so.

    ``graph`` is (rows, cols, m, v, ρ): the row problem with lo = 0 that
    :func:`edopt.design.fastest.default_lo` reads.
    """
    notes: tuple[str, ...] = ()
    if lo is None and entry.needs_lo:
        from .fastest import LO_FRACTION, default_lo
        lo_ = default_lo(RowProblem(*graph, 0.0, hi_))
        notes = (f"{what}: lo defaulted to {lo_:.6g} = {LO_FRACTION} × min_i ρ·v_i/Σ_(j∈N_i) v_j "
                 f"(objective {objective!r} needs lo > 0)",)
    else:
        lo_ = 0.0 if lo is None else float(lo)
    if hi_ < lo_:
        raise OptionError(f"--hi {hi_!r} < --lo {lo_!r}")
    return lo_, notes


def _costs(entry: Objective, objective: str, f, prior, rows, cols):
    """The objective's per-edge data in CSR order: the cost f (``lp``) and the prior ω⁰.

    f is checked when given and kept only for an objective that needs it (``lp``): any
    other objective gets f = None (``min-total`` is eq. (opti) with f = 1).
    """
    if f is not None:
        f = np.asarray(f, float)
        if f.shape != (len(rows),):
            raise OptionError(f"f: expected one cost per edge ({len(rows)}), found shape {f.shape}")
        bad = np.flatnonzero(~np.isfinite(f))
        if len(bad):  # a NaN ratio f/v would leave its row's equation unmet (rows.knapsack)
            raise OptionError(f"f: every cost must be finite; entry {int(bad[0])} (CSR edge "
                              f"order) is {float(f[bad[0]])!r}" + (f" and {len(bad) - 1} more" if len(bad) > 1 else ""))
    elif entry.needs_f:
        raise OptionError(f"objective {objective!r} needs a cost vector f (one entry per edge)")
    if not entry.needs_f:
        f = None  # only lp reads f; min-total is f = 1 (README), never the file's f
    w0 = None
    if objective == "prior":
        if prior is None:
            w0 = np.ones(len(rows))
        else:
            pr = np.asarray(prior.toarray() if sp.issparse(prior) else prior, float)
            w0 = pr[rows, cols] if pr.ndim == 2 else pr
            if w0.shape != (len(rows),):
                raise OptionError(f"prior: expected (m, m) or one weight per edge, found {pr.shape}")
    return f, w0


def _solve(entry: Objective, rp: RowProblem, method: str, solver):
    """(weights per edge, status, method used, the objective's own result or None, notes).

    ``cvxpy``: the scaled, polished route of :mod:`edopt.design.cvxroute`.
    """
    if method != "closed-form":
        from .cvxroute import design

        w, status, used, notes = design(entry, rp, solver)
        return w, status, used, None, notes
    out = entry.closed_form(rp)
    if isinstance(out, np.ndarray):
        return out, "optimal", "closed-form", None, ()
    return out.weights, "optimal", "closed-form", out, ()


def _certificate(rp: RowProblem, w, info, eig_check: bool | None) -> Certificate:
    """The certificate of the designed edges, with the objective's own facts (``fastest``).

    The graph was found strongly connected once (:func:`_check_graph`): the certificate
    reuses that verdict where the support is the whole graph.
    """
    cert = certify_edges(rp.m, rp.rows, rp.cols, w, rp.v, rp.rho, rp.pinned, K=rp.K,
                         residual_tol=1e-9, eig_check=eig_check, graph_strong=True)
    if info is not None:
        extra = info.certificate_fields()
        if cert.hurwitz is False:
            extra.pop("rate", None)  # structurally not Hurwitz: the exact rate is 0
        elif cert.abscissa is None and "rate" in extra:
            extra["abscissa"] = -extra["rate"] / rp.K
        cert = replace(cert, **extra)
    return cert


@dataclass(frozen=True, eq=False)
class WeightDesign:
    """Ω on 𝒜 and R on G for the data in force at ``t`` (Lemma lemwt for both)."""

    t: float
    omega: GraphDesign
    R: GraphDesign
    problem: Problem = field(repr=False)

    @property
    def objective(self) -> str:
        return self.omega.objective

    def to_dict(self) -> dict:
        return {
            "t": self.t, "objective": self.omega.objective, "method": self.omega.method,
            "subgrids": list(self.problem.subgrid_names), "utility_grids": list(self.problem.ug_names),
            "omega": self.omega.weights.toarray() if self.problem.m <= 5000 else None,
            "R": self.R.weights.toarray(),
            "spectral_radius": self.omega.rho, "spectral_radius_G": self.R.rho,
            "spectral_radius_bracket": _bracket_of(self.omega.certificate),
            "spectral_radius_G_bracket": _bracket_of(self.R.certificate),
            "target": self.omega.v, "target_R": self.R.v,
            "certificate": self.omega.certificate.to_dict(),
            "certificate_R": self.R.certificate.to_dict(),
            "solve_time": self.omega.solve_time, "solve_time_R": self.R.solve_time,
        }


def _bracket_of(c: Certificate):
    """[lower, upper] of an edopt-computed ρ, None when the caller gave ρ."""
    return None if c.rho_lower is None else [c.rho_lower, c.rho_upper]


def design_weights(problem: Problem, *, t: float = 0.0, objective: str | None = None,
                   lo: float | None = None, hi: float | None = None, f=None, prior=None,
                   method: str = "closed-form", solver: str | None = None,
                   ug_target=None, eig_check: bool | None = None, sample: float | None = None,
                   delay: int | None = None) -> WeightDesign:
    """Design Ω (target Wρ on 𝒜, pinned B, gain K1) and R (target Wᵀ P_M* on G, pinned ℋ,
    gain K2) for the data in force at t.

    P_M* is the centralized optimum of that data (:func:`~edopt.optimum.analytic.analytic_optimum`)
    unless ``ug_target`` is given.  ``f`` (cost of ``lp``) has one entry per
    ``flexible_edges`` entry in the file's order, as ``[weights] f``; it is mapped to 𝒜's
    CSR edge order here (:func:`design_graph` takes CSR order).  Options left as None come
    from the problem's ``[weights]`` table.  Explicit ``omega``/``R`` in the problem (or the segment's event)
    are certified, not designed.  ``sample``/``delay`` (default: ``[weights] sample``/``delay``)
    are the (h, d) the network-aware objectives design for (:mod:`edopt.design.robust`).
    """
    from ..optimum.analytic import analytic_optimum

    seg = problem.segment_at(t)
    spec = problem.weights
    objective = objective or spec.objective
    lo = spec.lo if lo is None else lo
    hi = spec.hi if hi is None else hi
    f = spec.f if f is None else f
    sample = spec.sample if sample is None else sample
    delay = int((spec.delay if delay is None else delay) or 0)
    A, G = problem.adjacency(seg)  # the graphs in force at t (links down removed)
    if f is not None:
        f = f_in_force(problem, file_order_to_csr(problem, f), A)
    v = seg.target_prices
    if ug_target is None:
        # the scheme's own target: the optimum without P_M/UG limits, which it cannot see
        ug_target = analytic_optimum(problem, t=t, ignore_coupled=True).P_UG
    ug_target = np.asarray(ug_target, float)
    for k in np.flatnonzero(~(ug_target > 0)):
        raise DesignError(f"R: desired output of UG {problem.ug_names[k]!r} is {ug_target[k]:.6g} kW; "
                          "the Lemma needs a positive target (a UG that exports or idles at the "
                          "optimum cannot be a Perron vector entry)", code="design.ug_target",
                          field=f"utility_grid {problem.ug_names[k]!r}")
    explicit_om = seg.omega if seg.omega is not None else (spec.omega if seg.index == 0 else None)
    explicit_R = seg.R if seg.R is not None else (spec.R if seg.index == 0 else None)
    om = _given_or_designed(A, v, explicit_om, objective, lo, hi, f, prior, method,
                            solver, problem.subgrid_names, problem.pinned, problem.K1, "omega",
                            eig_check, sample, delay)
    R = _given_or_designed(G, ug_target, explicit_R, objective if objective != "lp" else "min-norm",
                           lo, hi, None, None, method, solver, problem.ug_names,
                           problem.ug_pinned, problem.K2, "R", True, sample, delay)
    return WeightDesign(t, om, R, problem)


def f_in_force(problem: Problem, f_csr, A) -> np.ndarray:
    """The entries of ``f_csr`` (one per edge of the file's 𝒜, CSR order) on the edges of
    ``A`` (the graph in force, a subgraph of 𝒜), in ``A``'s CSR order."""
    if A is problem.A:
        return f_csr
    full = sp.csr_array(problem.A, dtype=float)
    r = np.repeat(np.arange(problem.m), np.diff(full.indptr))
    up = np.asarray(sp.csr_array(A)[r, full.indices]).ravel() > 0
    return np.asarray(f_csr)[up]


def file_order_to_csr(problem: Problem, f) -> np.ndarray:
    """Cost vector f from ``flexible_edges`` order (the file's) to 𝒜's CSR edge order.

    :func:`design_graph` works on 𝒜's CSR pattern (row-major: by receiver, then sender);
    the file lists edges in any order.  Edges are unique (validated at load), so sorting
    the file's (receiver, sender) keys gives the CSR order.
    """
    e = np.asarray(problem.flex_edges, np.int64).reshape(-1, 2)
    f = np.asarray(f, float)
    if f.shape != (len(e),):
        raise OptionError(f"f: expected one cost per edge ({len(e)}), one per flexible_edges "
                          f"entry in the file's order; found shape {f.shape}")
    return f[np.argsort(e[:, 0] * problem.m + e[:, 1], kind="stable")]


def given_design(A, W, v, rho: float | PerronRoot, pinned, *, K: float = 1.0,
                 eig_check: bool | None = None) -> GraphDesign:
    """Explicit weights W on graph A: certified against target v, not designed.

    ``rho`` is the normalisation ρ of the graph in force (eq. (MC)), as for explicit
    matrices at t = 0: a number, or edopt's :class:`PerronRoot` of it (then its bracket
    and ``converged`` flag go into the certificate).
    """
    Wm = sp.csr_array(np.asarray(W, float))
    root = rho if isinstance(rho, PerronRoot) else None
    r = root.rho if root is not None else float(rho)
    cert = certify(A, Wm, v, r, pinned, K=K, eig_check=eig_check)
    notes = ()
    if root is not None:
        cert = replace(cert, rho_lower=root.lower, rho_upper=root.upper,
                       rho_converged=root.converged)
        notes = rho_notes(root, "explicit weights")
    return GraphDesign("explicit", "given", Wm, np.asarray(v, float), r, cert, 0.0,
                       notes=notes)


def graph_rho(A, what: str) -> PerronRoot:
    """ρ of a design graph (:func:`spectral_radius`); a non-finite answer is a solver
    failure (it cannot normalise eq. (MC)), raised with the bracket reached."""
    root = spectral_radius(A)
    if not np.isfinite(root.rho):
        raise SolverError(f"{what}: ρ of the graph could not be computed (Collatz–Wielandt "
                          f"bracket [{root.lower:.6g}, {root.upper:.6g}], route {root.route})")
    return root


def rho_notes(root: PerronRoot, what: str) -> tuple[str, ...]:
    """The note a design carries when its ρ did not converge (the certificate fails)."""
    if root.converged:
        return ()
    return (f"{what}: ρ did not converge: Collatz–Wielandt bracket [{root.lower:.10g}, "
            f"{root.upper:.10g}] (relative width {root.width:.1e}, route {root.route}, "
            f"{root.iterations} iterations); the design uses ρ = {root.rho:.10g} and its "
            "certificate fails (rho_converged false)",)


def _given_or_designed(A, v, given, objective, lo, hi, f, prior, method, solver, names, pinned,
                       K, what, eig_check, sample=None, delay=0) -> GraphDesign:
    if given is None:
        return design_graph(A, v, objective=objective, lo=lo, hi=hi, f=f, prior=prior,
                            method=method, solver=solver, names=names, pinned=pinned, K=K,
                            what=what, eig_check=eig_check, sample=sample, delay=delay)
    return given_design(A, given, v, graph_rho(A, what), pinned, K=K, eig_check=eig_check)
