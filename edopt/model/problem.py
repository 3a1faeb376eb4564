"""The validated, immutable problem model: :class:`Problem` itself.

A :class:`Problem` holds everything the centralized solver, the weight design and the
simulator need: DGs with quadratic costs, subgrids (clusters of agents) with their
intra-cluster digraphs, utility grids (UGs) with prices, the VPP's aggregation matrix W,
the inter-cluster digraph among flexible agents (the paper's 𝒜) with its pinned set (B),
the UG agents' digraph (G) with its pinned set (ℋ), the gains, the horizon, the initial
state and a schedule of events.

Everything is keyed by name and stored as read-only numpy arrays in file order, so that
problems with 10^5–10^6 agents stay cheap to build.  Graph edges are ``(receiver, sender)``
pairs, the paper's convention: edge (v_i1, v_i2) means information flows from i2 to i1,
and a_{i1 i2} = 1.

This module holds the fields, :meth:`Problem.build` and the derived matrices; the rules
live in :mod:`edopt.model.rules`, the timeline (events, segments, graphs in force) in
:mod:`edopt.model.timeline`, the design-time diagnostics in :mod:`edopt.model.diagnose`.
``Event`` and ``Segment`` are imported here too, as every stage reads them with
:class:`Problem`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from . import diagnose as diagnostics
from . import rules, timeline
from .graphs import adjacency, keep_rows, laplacian
from .rules import OBJECTIVE_NAMES
from .timeline import Event, Segment, readonly
from ..errors import Issue, ProblemError

__all__ = ["Problem", "WeightSpec", "InitialState", "Event", "Segment", "OBJECTIVE_NAMES"]


@dataclass(frozen=True)
class WeightSpec:
    """How the communication weights Ω (inter-cluster) and R (UG) are obtained.

    Parameters
    ----------
    objective : str
        Name of a design objective (see :mod:`edopt.design.weights`), default ``"min-norm"``
        (eq. (opti1)).
    lo, hi : float or None
        Per-edge bounds lo <= ω <= hi on the designed weights.
    f : ndarray or None
        Cost vector of the ``lp`` objective, one entry per edge of 𝒜 in edge order.
    omega, R : ndarray or None
        Explicit matrices (m × m, μ × μ); when given they are used instead of a design.
    sample, delay : float or None, int or None
        The sampling step h [s] and link delay d [steps] that the network-aware objectives
        (``robust-delay``, ``fastest-sampled``: :mod:`edopt.design.robust`) design for.
    """

    objective: str = "min-norm"
    lo: float | None = None
    hi: float | None = None
    f: np.ndarray | None = None
    omega: np.ndarray | None = None
    R: np.ndarray | None = None
    sample: float | None = None
    delay: int | None = None


@dataclass(frozen=True)
class InitialState:
    """Initial state of the closed loop (per DG λ, χ; per subgrid P_M; per UG P_UG)."""

    lam: np.ndarray
    chi: np.ndarray
    P_M: np.ndarray
    P_UG: np.ndarray


@dataclass(frozen=True, eq=False)
class Problem:
    """A cluster ED problem with its communication structure (validated on construction).

    Arrays are in file order: DGs grouped by subgrid, subgrids, UGs.  Construct through
    :func:`edopt.load_problem`, :func:`edopt.model.synth.random_problem`, or the constructor
    itself, which validates every field and raises one :class:`ProblemError` listing all.
    """

    name: str
    dg_names: tuple[str, ...]
    dg_subgrid: np.ndarray  # (n,) int, subgrid index of each DG
    alpha: np.ndarray  # (n,) [$/kW^2 h]
    beta: np.ndarray  # (n,) [$/kWh]
    p_min: np.ndarray  # (n,) [kW], -inf when absent
    p_max: np.ndarray  # (n,) [kW], +inf when absent
    load: np.ndarray  # (n,) bus load [kW] at t = 0
    subgrid_names: tuple[str, ...]
    flexible: np.ndarray  # (m,) int, DG index of each subgrid's flexible agent
    intra_edges: np.ndarray  # (e, 2) int DG indices (receiver, sender)
    ug_names: tuple[str, ...]
    prices: np.ndarray  # (μ,) [$/kWh] at t = 0
    W: np.ndarray  # (m, μ) at t = 0
    flex_edges: np.ndarray  # (k, 2) int subgrid indices (receiver, sender): 𝒜
    pinned: np.ndarray  # (m,) bool: B
    ug_edges: np.ndarray  # (g, 2) int UG indices (receiver, sender): G
    ug_pinned: np.ndarray  # (μ,) bool: ℋ
    K1: float = 1.0
    K2: float = 1.0
    horizon: float = 1200.0
    initial: InitialState | None = None
    weights: WeightSpec = field(default_factory=WeightSpec)
    events: tuple[Event, ...] = ()
    description: str = ""
    pm_min: np.ndarray | None = None  # (m,) limits on each subgrid's exchange P_M,j [kW]
    pm_max: np.ndarray | None = None
    ug_min: np.ndarray | None = None  # (μ,) limits on each UG's output P_UG,k [kW]
    ug_max: np.ndarray | None = None
    absent: np.ndarray | None = None  # (m,) bool: subgrids out of the scheme until a join

    def __post_init__(self):
        for f_, dt in (("dg_subgrid", np.int64), ("alpha", float), ("beta", float),
                       ("p_min", float), ("p_max", float), ("load", float),
                       ("flexible", np.int64), ("prices", float), ("W", float),
                       ("pinned", bool), ("ug_pinned", bool)):
            object.__setattr__(self, f_, readonly(getattr(self, f_), dt))
        for f_, size, fill in (("pm_min", len(self.subgrid_names), -np.inf),
                               ("pm_max", len(self.subgrid_names), np.inf),
                               ("ug_min", len(self.ug_names), -np.inf),
                               ("ug_max", len(self.ug_names), np.inf)):
            val = getattr(self, f_)
            object.__setattr__(self, f_, readonly(np.full(size, fill) if val is None else val, float))
        for f_ in ("intra_edges", "flex_edges", "ug_edges"):
            edges = np.asarray(getattr(self, f_), np.int64).reshape(-1, 2)
            object.__setattr__(self, f_, readonly(edges, np.int64))
        if self.absent is not None:
            object.__setattr__(self, "absent", readonly(self.absent, bool))
        issues = self.check()
        if issues:
            raise ProblemError(issues)
        if self.initial is None:
            object.__setattr__(self, "initial", self.default_initial())

    # ------------------------------------------------------------ construction
    @classmethod
    def build(cls, name: str, *, clusters, flexible, alpha, beta, prices, W, flexible_graph,
              ug_graph, pinned, ug_pinned, load=None, p_min=None, p_max=None, pm_min=None,
              pm_max=None, ug_min=None, ug_max=None, K1: float = 1.0, K2: float = 1.0,
              horizon: float = 1200.0, weights: WeightSpec | None = None,
              events=(), description: str = "", initial: InitialState | None = None
              ) -> Problem:
        """Build a problem from Python data: names, numpy arrays and networkx digraphs.

        Parameters
        ----------
        name : str
            Problem name.
        clusters : mapping subgrid name -> networkx.DiGraph
            The subgrids in order, each with its intra-cluster digraph whose nodes are the
            subgrid's DG names (in node order: this fixes the DG order).  An undirected
            ``networkx.Graph`` counts as both directions of each edge.
        flexible : mapping subgrid name -> DG name
            Each subgrid's flexible agent (Definition de1).
        alpha, beta : array (n,) or mapping DG name -> value
            Costs C_i = α_i P_i² + β_i P_i [$/kW²h], [$/kWh]; arrays in DG order.
        prices : mapping UG name -> price
            The UGs in order, with ρ_k at t = 0 [$/kWh].
        W : array (m, μ)
            Aggregation matrix (rows: subgrids in ``clusters`` order, columns: UGs in
            ``prices`` order).
        flexible_graph, ug_graph : networkx.DiGraph
            𝒜 (nodes: subgrid names) and G (nodes: UG names).
        pinned, ug_pinned : iterable of names
            B (subgrids whose flexible agent hears the VPP) and ℋ (UGs that hear it).
        load, p_min, p_max : array (n,) or mapping DG name -> value, optional
            Bus loads [kW] (default 0) and output limits [kW] (default ∓∞).
        pm_min, pm_max : array (m,) or mapping subgrid name -> value, optional
        ug_min, ug_max : array (μ,) or mapping UG name -> value, optional
            Coupled limits (centralized model only), default ∓∞.
        K1, K2, horizon, weights, events, description, initial
            As the fields of :class:`Problem`; ``events`` hold full vectors in force.

        Returns
        -------
        Problem

        Raises
        ------
        ProblemError
            Every issue at once: unknown names in a graph, a mapping or a pinned set,
            shapes, and every rule of :meth:`check`.

        Notes
        -----
        Edge direction: a networkx edge ``u -> v`` means *u sends to v* (v hears u).  edopt
        stores edges as ``(receiver, sender)`` pairs, the paper's convention (a_{vu} = 1),
        so ``u -> v`` becomes ``(v, u)``.  Node and edge attributes are ignored.

        Examples
        --------
        >>> import networkx as nx, numpy as np
        >>> cl = {"S1": nx.complete_graph(["a", "b"], nx.DiGraph),
        ...       "S2": nx.complete_graph(["c", "d"], nx.DiGraph)}
        >>> p = Problem.build("demo", clusters=cl, flexible={"S1": "a", "S2": "c"},
        ...     alpha=np.full(4, 0.004), beta=np.full(4, 0.1), load=np.full(4, 80.0),
        ...     prices={"U1": 0.2, "U2": 0.5}, W=[[0.5, 0.5], [0.2, 0.8]],
        ...     flexible_graph=nx.DiGraph([("S1", "S2"), ("S2", "S1")]),
        ...     ug_graph=nx.DiGraph([("U1", "U2"), ("U2", "U1")]),
        ...     pinned=["S1"], ug_pinned=["U1"])
        >>> p.n, p.m, p.mu
        (4, 2, 2)
        """
        issues: list[Issue] = []
        sg_names = tuple(clusters)
        graphs = [clusters[s] for s in sg_names]
        dg_names = tuple(d for g in graphs for d in g.nodes)
        dg_index = {d: i for i, d in enumerate(dg_names)}
        sg_index = {s: j for j, s in enumerate(sg_names)}
        ug_names = tuple(prices)
        ug_index = {u: k for k, u in enumerate(ug_names)}
        dg_sub = np.repeat(np.arange(len(sg_names)), [g.number_of_nodes() for g in graphs])
        intra = []
        for s, g in zip(sg_names, graphs):
            intra += _graph_edges(g, dg_index, f"clusters[{s!r}]", "DG", issues)
        flex = []
        for j, s in enumerate(sg_names):
            d = flexible.get(s) if hasattr(flexible, "get") else None
            if d not in dg_index or dg_sub[dg_index[d]] != j:
                issues.append(Issue("subgrid.flexible", f"flexible[{s!r}]",
                                    f"flexible[{s!r}]: {d!r} is not a DG of subgrid {s!r}"))
                flex.append(int(np.flatnonzero(dg_sub == j)[0]) if np.any(dg_sub == j) else 0)
            else:
                flex.append(dg_index[d])

        args = dict(
            name=name, description=description, dg_names=dg_names, dg_subgrid=dg_sub,
            alpha=_per(alpha, dg_names, dg_index, "alpha", issues, np.nan),
            beta=_per(beta, dg_names, dg_index, "beta", issues, np.nan),
            p_min=_per(p_min, dg_names, dg_index, "p_min", issues, -np.inf),
            p_max=_per(p_max, dg_names, dg_index, "p_max", issues, np.inf),
            load=_per(load, dg_names, dg_index, "load", issues, 0.0),
            subgrid_names=sg_names, flexible=np.array(flex, np.int64),
            intra_edges=np.array(intra, np.int64).reshape(-1, 2), ug_names=ug_names,
            prices=np.array([prices[u] for u in ug_names], float), W=np.asarray(W, float),
            flex_edges=np.array(_graph_edges(flexible_graph, sg_index, "flexible_graph",
                                             "subgrid", issues), np.int64).reshape(-1, 2),
            pinned=_mask(pinned, sg_index, "pinned", issues),
            ug_edges=np.array(_graph_edges(ug_graph, ug_index, "ug_graph", "UG", issues),
                              np.int64).reshape(-1, 2),
            ug_pinned=_mask(ug_pinned, ug_index, "ug_pinned", issues),
            K1=float(K1), K2=float(K2), horizon=float(horizon),
            weights=weights if weights is not None else WeightSpec(), events=tuple(events),
            initial=initial,
            pm_min=_per(pm_min, sg_names, sg_index, "pm_min", issues, -np.inf),
            pm_max=_per(pm_max, sg_names, sg_index, "pm_max", issues, np.inf),
            ug_min=_per(ug_min, ug_names, ug_index, "ug_min", issues, -np.inf),
            ug_max=_per(ug_max, ug_names, ug_index, "ug_max", issues, np.inf))
        if issues:
            raise ProblemError(issues)
        return cls(**args)

    # ------------------------------------------------------------------ sizes
    @property
    def n(self) -> int:
        """Number of DGs (agents)."""
        return len(self.dg_names)

    @property
    def m(self) -> int:
        """Number of subgrids (clusters)."""
        return len(self.subgrid_names)

    @property
    def mu(self) -> int:
        """Number of utility grids."""
        return len(self.ug_names)

    # ------------------------------------------------------------ validation
    def check(self) -> list[Issue]:
        """Every rule the model must obey (:data:`edopt.model.rules.RULES`), as
        :class:`~edopt.errors.Issue` records naming the field (empty if valid).

        The rules are gathered by section (names, shapes, DGs, subgrids, utility grids,
        VPP, graphs, gains, events, weights) and all reported at once; the sections after
        the shapes run only when every array has its expected shape.
        """
        return rules.check(self)

    # ------------------------------------------------------------ derived data
    def default_initial(self) -> InitialState:
        """The paper's practical initial conditions (Theorem TH21).

        λ_i(0) = β_i (so P_i(0) = clip(0, p_min, p_max)), χ(0) = 0,
        P_M(0) = D_j − Σ_{i∈j} P_i(0) (that is,
        P_M(0) − 𝒬ᵀΔP(0) = 0) and P_UG(0) = Wᵀ P_M(0).
        """
        return self.initial_from(self.beta.copy())

    def initial_from(self, lam, chi=None, P_M=None, P_UG=None) -> InitialState:
        """Fill the missing parts of an initial state consistently with the paper's rule."""
        lam = np.asarray(lam, float)
        chi = np.zeros(self.n) if chi is None else np.asarray(chi, float)
        if P_M is None:
            P_M = self.subgrid_sum(self.load - self.output(lam))
        P_M = np.asarray(P_M, float)
        W0 = self.W if self.absent is None else self.W * ~self.absent[:, None]
        P_UG = W0.T @ P_M if P_UG is None else np.asarray(P_UG, float)
        return InitialState(readonly(lam), readonly(chi), readonly(P_M), readonly(P_UG))

    @property
    def has_dg_limits(self) -> bool:
        return bool(np.any(np.isfinite(self.p_min)) or np.any(np.isfinite(self.p_max)))

    @cached_property
    def has_coupled_limits(self) -> bool:
        """Limits on P_M,j or on P_UG,k: they break the W-weighted price structure."""
        return bool(any(np.any(np.isfinite(getattr(self, f)))
                        for f in ("pm_min", "pm_max", "ug_min", "ug_max")))

    def output(self, lam) -> np.ndarray:
        """DG outputs for MCs λ: P_i = clip((λ_i − β_i)/(2α_i), p_min, p_max) [kW].

        Works on (n,) or (n, T) arrays.
        """
        lam = np.asarray(lam, float)
        shape = (-1,) + (1,) * (lam.ndim - 1)
        a, b = self.alpha.reshape(shape), self.beta.reshape(shape)
        return np.clip((lam - b) / (2 * a), self.p_min.reshape(shape), self.p_max.reshape(shape))

    def subgrid_sum(self, x) -> np.ndarray:
        """Σ over each subgrid's DGs of a per-DG vector x, i.e. 𝒬ᵀx (Definition defq).

        One CSR product with 𝒬ᵀ (cached): each row adds its DGs in index order, as
        ``np.bincount`` would (the same sums to the last bit), in about a third of its time.
        """
        return self._QT @ np.asarray(x, float)

    @cached_property
    def alpha_twice(self) -> np.ndarray:
        """2α_i (read-only): λ_i = 2α_iP_i + β_i and the clip (γ_j − β_i)/(2α_i) of eq. (MCc)."""
        return readonly(2 * self.alpha, float)

    def subgrid_loads(self, seg: Segment) -> np.ndarray:
        """D_j = Σ_{i∈j} d_i [kW] of segment ``seg``'s loads (read-only), computed once per
        segment (a small cache keyed by the segment object)."""
        cache = self.__dict__.setdefault("_subgrid_loads_cache", {})
        hit = cache.get(id(seg))
        if hit is None or hit[0] is not seg:
            if len(cache) >= 512:
                cache.clear()
            D = self.subgrid_sum(seg.loads)
            D.setflags(write=False)
            cache[id(seg)] = hit = (seg, D)
        return hit[1]

    @cached_property
    def _QT(self) -> sp.csr_array:
        """𝒬ᵀ (m × n) in CSR form, for :meth:`subgrid_sum`."""
        return sp.csr_array((np.ones(self.n), (self.dg_subgrid, np.arange(self.n))),
                            shape=(self.m, self.n))

    @cached_property
    def Q(self) -> sp.csr_array:
        """The n × m cluster indicator matrix 𝒬 (Definition defq)."""
        return sp.csr_array((np.ones(self.n), (np.arange(self.n), self.dg_subgrid)),
                            shape=(self.n, self.m))

    @cached_property
    def L(self) -> sp.csr_array:
        """Block-diagonal intra-cluster Laplacian L = D − Ã (in-degree, receivers' rows)."""
        return laplacian(self.intra_edges, self.n)

    @cached_property
    def is_flexible(self) -> np.ndarray:
        """(n,) bool: the diagonal of the paper's B̄ in eq. (pm2)."""
        b = np.zeros(self.n, bool)
        b[self.flexible] = True
        b.setflags(write=False)
        return b

    @cached_property
    def L_tilde(self) -> sp.csr_array:
        """L̃: L with each flexible agent's row set to zero (eqs. (lam0), (pm2), (matr))."""
        return keep_rows(self.L, ~self.is_flexible)

    @cached_property
    def B_tilde(self) -> sp.csr_array:
        """B̃: the flexible agents' rows of L alone, so L̃ + B̃ = L (eqs. (ER1), (matr))."""
        return keep_rows(self.L, self.is_flexible)

    @cached_property
    def A(self) -> sp.csr_array:
        """Binary adjacency 𝒜 among flexible agents (m × m), a_{j1 j2} = 1 if j1 hears j2."""
        return adjacency(self.flex_edges, self.m)

    @cached_property
    def G(self) -> sp.csr_array:
        """Binary adjacency G among UG agents (μ × μ)."""
        return adjacency(self.ug_edges, self.mu)

    @cached_property
    def cluster_balanced(self) -> np.ndarray:
        """(m,) bool: 1ᵀ L_j = 0, the condition for the estimator's invariant (Thm TH21)."""
        col = np.asarray(self.L.sum(axis=0)).ravel()
        bad = np.abs(col) > 1e-12
        unbalanced = np.bincount(self.dg_subgrid, weights=bad.astype(float), minlength=self.m)
        return ~unbalanced.astype(bool)

    # -------------------------------------------------------------- time data
    @cached_property
    def segments(self) -> tuple[Segment, ...]:
        """The data in force between events, in time order."""
        return timeline.segments(self)

    @cached_property
    def segment_adjacencies(self) -> tuple:
        """The adjacencies (𝒜, G) in force in each segment, in segment order."""
        return timeline.segment_adjacencies(self)

    def adjacency(self, seg: Segment) -> tuple[sp.csr_array, sp.csr_array]:
        """The binary adjacencies (𝒜, G) in force in segment ``seg`` (links down removed).

        :attr:`A` and :attr:`G` stay the graphs at t = 0 (the file's); every stage that
        runs or certifies a segment reads this instead.  Returns the very objects
        :attr:`A`/:attr:`G` when no link of that graph is down.
        """
        return timeline.adjacency_in_force(self, seg)

    def segment_at(self, t: float) -> Segment:
        """The segment whose data is in force at time t (an event at t is in force at t)."""
        return timeline.segment_at(self, t)

    def ug_target(self, t: float = 0.0) -> np.ndarray:
        """The UG agents' target Wᵀ P_M* [kW] for the data in force at t (eq. (agg)).

        P_M* is the analytic optimum *without* coupled limits (the point the scheme can
        reach): γ_j = W_j ρ (eq. (MCc)), P_i = clip((γ_j − β_i)/(2α_i), p_min, p_max),
        P_M,j = D_j − Σ_{i∈j} P_i.
        """
        return timeline.ug_target(self, self.segment_at(t))

    # ------------------------------------------------------------ diagnostics
    def diagnose(self) -> tuple[diagnostics.Diagnostic, ...]:
        """What the weight design will meet, for the data in force (validate-time checks;
        see :func:`edopt.model.diagnose.diagnose`).

        Returns
        -------
        tuple of Diagnostic
            Errors and warnings in time order (empty: nothing to report).
        """
        return diagnostics.diagnose(self)

    def diagnose_links(self, seg: Segment) -> list[diagnostics.Diagnostic]:
        """The graphs in force after a link event: what the event's weight rule meets
        (see :func:`edopt.model.diagnose.diagnose_links`)."""
        return diagnostics.diagnose_links(self, seg)

    def index_of(self, kind: str, name: str) -> int:
        """Index of a named DG, subgrid or UG (kind ∈ {'dg', 'subgrid', 'ug'})."""
        names = {"dg": self.dg_names, "subgrid": self.subgrid_names, "ug": self.ug_names}[kind]
        try:
            return names.index(name)
        except ValueError:
            raise ProblemError(Issue("names.unknown", kind,
                                     f"unknown {kind} name {name!r}")) from None


def _graph_edges(g, index, label, kind, issues) -> list[tuple[int, int]]:
    """(receiver, sender) index pairs of a networkx graph: edge u -> v means v hears u."""
    edges = list(g.edges())
    if not g.is_directed():
        edges += [(v, u) for u, v in edges]
    out = []
    for u, v in edges:
        bad = [x for x in (u, v) if x not in index]
        if bad:
            issues.append(Issue("names.unknown", label, f"{label}: edge {u!r} -> {v!r} "
                                f"names unknown {kind} {bad[0]!r}"))
        else:
            out.append((index[v], index[u]))
    for x in g.nodes:
        if x not in index:
            issues.append(Issue("names.unknown", label,
                                f"{label}: node {x!r} is not a known {kind}"))
    return out


def _per(x, names, index, label, issues, default) -> np.ndarray:
    """A per-name vector from an array, a mapping name -> value (unknown names recorded in
    ``issues``) or None (every entry ``default``)."""
    if x is None:
        return np.full(len(names), default)
    if hasattr(x, "items"):
        out = np.full(len(names), default)
        for key, v in x.items():
            if key not in index:
                issues.append(Issue("names.unknown", label, f"{label}: unknown name {key!r}"))
            else:
                out[index[key]] = v
        return out
    return np.asarray(x, float)


def _mask(xs, index, label, issues) -> np.ndarray:
    """A boolean mask of the names ``xs`` (unknown names recorded in ``issues``)."""
    out = np.zeros(len(index), bool)
    for x in xs:
        if x not in index:
            issues.append(Issue("names.unknown", label, f"{label}: unknown name {x!r}"))
        else:
            out[index[x]] = True
    return out
