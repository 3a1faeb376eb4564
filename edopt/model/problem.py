"""The validated, immutable problem model.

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
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Literal

import numpy as np
import scipy.sparse as sp

from .graphs import adjacency, cut_off, keep_rows, laplacian, listed, strong_connectivity
from ..errors import ProblemError

__all__ = [
    "Problem",
    "Event",
    "Segment",
    "WeightSpec",
    "InitialState",
    "Diagnostic",
    "WEIGHT_RULES",
    "LINK_GRAPHS",
    "W_ROW_TOL",
    "OBJECTIVE_NAMES",
]

#: How communication weights follow an event: the names (edopt.design.events.RULES holds
#: the rules and is checked against this tuple when it is imported).
WEIGHT_RULES = ("fixed", "redesign", "explicit", "renormalize", "local")
#: The two graphs a link event may name: 𝒜 (``flexible_edges``, subgrid names) and G
#: (``ug_edges``, UG names).
LINK_GRAPHS = ("flexible", "ug")
#: Tolerance on each row sum of W (= 1).
W_ROW_TOL = 1e-9
#: Names of the weight-design objectives, the one list (edopt.design.objectives.REGISTRY
#: holds their forms and is checked against it when imported; problem.py imports no design).
OBJECTIVE_NAMES = ("min-norm", "lp", "min-total", "min-max", "prior", "max-min", "fastest")


def _ro(a, dtype=float) -> np.ndarray:
    a = np.array(a, dtype=dtype, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class WeightSpec:
    """How the communication weights Ω (inter-cluster) and R (UG) are obtained.

    Parameters
    ----------
    objective : str
        Name of a design objective (see :mod:`edopt.weights`), default ``"min-norm"``
        (eq. (opti1)).
    lo, hi : float or None
        Per-edge bounds lo <= ω <= hi on the designed weights.
    f : ndarray or None
        Cost vector of the ``lp`` objective, one entry per edge of 𝒜 in edge order.
    omega, R : ndarray or None
        Explicit matrices (m × m, μ × μ); when given they are used instead of a design.
    """

    objective: str = "min-norm"
    lo: float | None = None
    hi: float | None = None
    f: np.ndarray | None = None
    omega: np.ndarray | None = None
    R: np.ndarray | None = None


@dataclass(frozen=True)
class Event:
    """A change of data at ``time`` [s], and how the weights follow it.

    ``prices`` (μ,), ``loads`` (n,) and ``W`` (m, μ) are the *new values in force*, or None
    when unchanged.  A file's ``load_scale``/``loads`` are already resolved here against the
    loads in force just before the event (the file's loads as changed by earlier events),
    so an event changes only what it names.
    ``weights`` is one of :data:`WEIGHT_RULES`; with ``"explicit"``, ``omega``/``R`` hold
    the matrices (a missing one is kept fixed).

    ``link_down`` and ``link_up`` are tuples of ``(graph, receiver, sender)`` triples:
    ``graph`` is ``"flexible"`` (an edge of 𝒜, subgrid indices) or ``"ug"`` (an edge of G,
    UG indices).  A link taken down must be an edge of the file's graph that is up just
    before the event; a link brought up must be down.  How the weights follow is the
    event's rule (``fixed``, ``renormalize``, ``local``, ``redesign``; see
    :mod:`edopt.plan`).
    """

    time: float
    prices: np.ndarray | None = None
    loads: np.ndarray | None = None
    W: np.ndarray | None = None
    weights: Literal["fixed", "redesign", "explicit", "renormalize", "local"] = "fixed"
    omega: np.ndarray | None = None
    R: np.ndarray | None = None
    link_down: tuple[tuple[str, int, int], ...] = ()
    link_up: tuple[tuple[str, int, int], ...] = ()


@dataclass(frozen=True)
class Segment:
    """The data in force on ``[t_start, t_end)`` (the last segment ends at the horizon).

    ``flex_edges`` and ``ug_edges`` are the edges *in force* ((receiver, sender) index
    pairs: the file's 𝒜 and G without the links that are down); None means the file's
    graphs.  :meth:`Problem.adjacency` gives the adjacencies in force.  ``link_down`` and
    ``link_up`` are the link changes at the segment's start (the event's triples).
    """

    index: int
    t_start: float
    t_end: float
    prices: np.ndarray
    loads: np.ndarray
    W: np.ndarray
    weights: str  # rule at the segment's start: "initial" for the first segment
    omega: np.ndarray | None = None
    R: np.ndarray | None = None
    flex_edges: np.ndarray | None = field(default=None, repr=False)
    ug_edges: np.ndarray | None = field(default=None, repr=False)
    link_down: tuple[tuple[str, int, int], ...] = ()
    link_up: tuple[tuple[str, int, int], ...] = ()

    @property
    def links_changed(self) -> bool:
        """Whether links went down or came up at this segment's start."""
        return bool(self.link_down or self.link_up)

    @property
    def graph_in_force_differs(self) -> bool:
        """Whether some link is down (or was down earlier): the graphs in force are not the
        file's, so a ``redesign`` here must design on them."""
        return self.flex_edges is not None or self.ug_edges is not None

    @property
    def target_prices(self) -> np.ndarray:
        """The subgrids' blended prices W ρ [$/kWh] (eq. (MCc))."""
        return self.W @ self.prices


@dataclass(frozen=True)
class Diagnostic:
    """One finding of :meth:`Problem.diagnose`: what a later stage would meet.

    ``severity`` is ``"error"`` (a design that edopt would be asked for cannot be made, so
    ``edopt validate`` rejects the problem) or ``"warning"`` (edopt carries on with a stated
    fallback).  ``where`` names the field or the event, ``message`` the rule and the numbers.
    """

    severity: Literal["error", "warning"]
    where: str
    message: str

    def __str__(self) -> str:
        return f"{self.where}: {self.message}"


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
    :func:`edopt.load_problem`, :func:`edopt.synth.random_problem`, or the constructor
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

    def __post_init__(self):
        for f_, dt in (("dg_subgrid", np.int64), ("alpha", float), ("beta", float),
                       ("p_min", float), ("p_max", float), ("load", float),
                       ("flexible", np.int64), ("prices", float), ("W", float),
                       ("pinned", bool), ("ug_pinned", bool)):
            object.__setattr__(self, f_, _ro(getattr(self, f_), dt))
        for f_, size, fill in (("pm_min", len(self.subgrid_names), -np.inf),
                               ("pm_max", len(self.subgrid_names), np.inf),
                               ("ug_min", len(self.ug_names), -np.inf),
                               ("ug_max", len(self.ug_names), np.inf)):
            val = getattr(self, f_)
            object.__setattr__(self, f_, _ro(np.full(size, fill) if val is None else val, float))
        for f_ in ("intra_edges", "flex_edges", "ug_edges"):
            object.__setattr__(self, f_, _ro(np.asarray(getattr(self, f_), np.int64).reshape(-1, 2),
                                             np.int64))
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
        issues: list[str] = []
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
                issues.append(f"flexible[{s!r}]: {d!r} is not a DG of subgrid {s!r}")
                flex.append(int(np.flatnonzero(dg_sub == j)[0]) if np.any(dg_sub == j) else 0)
            else:
                flex.append(dg_index[d])

        def per(x, names, index, label, default):
            if x is None:
                return np.full(len(names), default)
            if hasattr(x, "items"):
                out = np.full(len(names), default)
                for key, v in x.items():
                    if key not in index:
                        issues.append(f"{label}: unknown name {key!r}")
                    else:
                        out[index[key]] = v
                return out
            return np.asarray(x, float)

        def mask(xs, index, label):
            out = np.zeros(len(index), bool)
            for x in xs:
                if x not in index:
                    issues.append(f"{label}: unknown name {x!r}")
                else:
                    out[index[x]] = True
            return out

        args = dict(
            name=name, description=description, dg_names=dg_names, dg_subgrid=dg_sub,
            alpha=per(alpha, dg_names, dg_index, "alpha", np.nan),
            beta=per(beta, dg_names, dg_index, "beta", np.nan),
            p_min=per(p_min, dg_names, dg_index, "p_min", -np.inf),
            p_max=per(p_max, dg_names, dg_index, "p_max", np.inf),
            load=per(load, dg_names, dg_index, "load", 0.0),
            subgrid_names=sg_names, flexible=np.array(flex, np.int64),
            intra_edges=np.array(intra, np.int64).reshape(-1, 2), ug_names=ug_names,
            prices=np.array([prices[u] for u in ug_names], float), W=np.asarray(W, float),
            flex_edges=np.array(_graph_edges(flexible_graph, sg_index, "flexible_graph",
                                             "subgrid", issues), np.int64).reshape(-1, 2),
            pinned=mask(pinned, sg_index, "pinned"),
            ug_edges=np.array(_graph_edges(ug_graph, ug_index, "ug_graph", "UG", issues),
                              np.int64).reshape(-1, 2),
            ug_pinned=mask(ug_pinned, ug_index, "ug_pinned"),
            K1=float(K1), K2=float(K2), horizon=float(horizon),
            weights=weights if weights is not None else WeightSpec(), events=tuple(events),
            initial=initial,
            pm_min=per(pm_min, sg_names, sg_index, "pm_min", -np.inf),
            pm_max=per(pm_max, sg_names, sg_index, "pm_max", np.inf),
            ug_min=per(ug_min, ug_names, ug_index, "ug_min", -np.inf),
            ug_max=per(ug_max, ug_names, ug_index, "ug_max", np.inf))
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
    def check(self) -> list[str]:
        """Every rule the model must obey, as messages naming the field (empty if valid).

        The rules are gathered by section (names, shapes, DGs, subgrids, utility grids,
        VPP, graphs, gains, events, weights) and all reported at once; the sections after
        the shapes run only when every array has its expected shape.
        """
        out = self._check_names()
        shapes = self._check_shapes()
        if shapes:
            return out + shapes
        for section in (self._check_dgs, self._check_subgrids, self._check_utility_grids,
                        self._check_vpp, self._check_graphs, self._check_gains,
                        self._check_events, self._check_weights):
            out += section()
        return out

    def _check_names(self) -> list[str]:
        out = []
        for label, names in (("dg", self.dg_names), ("subgrid", self.subgrid_names),
                             ("utility_grid", self.ug_names)):
            seen: set[str] = set()
            for nm in names:
                if nm in seen:
                    out.append(f"{label} name {nm!r}: duplicate name")
                seen.add(nm)
        return out

    def _check_shapes(self) -> list[str]:
        n, m, mu = len(self.dg_names), len(self.subgrid_names), len(self.ug_names)
        shapes = {"alpha": (self.alpha, (n,)), "beta": (self.beta, (n,)),
                  "p_min": (self.p_min, (n,)), "p_max": (self.p_max, (n,)),
                  "load": (self.load, (n,)), "dg_subgrid": (self.dg_subgrid, (n,)),
                  "flexible": (self.flexible, (m,)), "prices": (self.prices, (mu,)),
                  "W": (self.W, (m, mu)), "pinned": (self.pinned, (m,)),
                  "ug_pinned": (self.ug_pinned, (mu,))}
        return [f"{fname}: expected shape {shape}, found {np.shape(arr)}"
                for fname, (arr, shape) in shapes.items() if np.shape(arr) != shape]

    def _check_dgs(self) -> list[str]:
        out = []
        for fname in ("alpha", "beta", "load"):
            out += _finite(getattr(self, fname), fname)
        for fname in ("p_min", "p_max"):
            if np.any(np.isnan(getattr(self, fname))):
                out.append(f"{fname}: NaN value")
        for i in np.flatnonzero(~(self.alpha > 0)):
            out.append(f"dg {self.dg_names[i]!r}: alpha must be > 0 [$/kW^2h], "
                       f"found {float(self.alpha[i])!r}")
        for i in np.flatnonzero(self.p_min > self.p_max):
            out.append(f"dg {self.dg_names[i]!r}: p_min {float(self.p_min[i])!r} > "
                       f"p_max {float(self.p_max[i])!r}")
        return out

    def _check_subgrids(self) -> list[str]:
        n, m = self.n, self.m
        out = [] if m else ["subgrid: at least one subgrid is required"]
        out += _check_limits(self.pm_min, self.pm_max, "pm_min", "pm_max",
                             self.subgrid_names, "subgrid")
        in_range = not n or bool(np.all((self.dg_subgrid >= 0) & (self.dg_subgrid < m)))
        if not in_range:
            return out + [f"dg_subgrid: subgrid index out of range [0, {m})"]
        counts = np.bincount(self.dg_subgrid, minlength=m) if n else np.zeros(m, int)
        for j in np.flatnonzero(counts == 0):
            out.append(f"subgrid {self.subgrid_names[j]!r}: empty subgrid (no DG)")
        if n and not np.all(np.diff(self.dg_subgrid) >= 0):
            out.append("dg_subgrid: DGs must be grouped by subgrid in subgrid order")
        for j in range(m):
            f = int(self.flexible[j])
            if not (0 <= f < n) or self.dg_subgrid[f] != j:
                out.append(f"subgrid {self.subgrid_names[j]!r}: flexible agent must be one of "
                           "its own DGs")
        edge_issues = _check_edges(self.intra_edges, n, self.dg_names, "intra-cluster edge")
        out += edge_issues
        if not edge_issues and len(self.intra_edges):
            r, s = self.intra_edges[:, 0], self.intra_edges[:, 1]
            for k in np.flatnonzero(self.dg_subgrid[r] != self.dg_subgrid[s]):
                out.append(f"intra-cluster edge ({self.dg_names[r[k]]!r}, "
                           f"{self.dg_names[s[k]]!r}): joins two subgrids (inter-cluster "
                           "links go between flexible agents only)")
        if not out:
            out += self._check_clusters_strong()
        return out

    def _check_clusters_strong(self) -> list[str]:
        """Each cluster's digraph is strongly connected (Assumption assu0): its followers
        hear the flexible agent's MC and it hears their mismatch (eqs. (lam0), (ER1))."""
        from scipy.sparse.csgraph import connected_components

        n, m = self.n, self.m
        if n <= m:  # one DG per subgrid at most: nothing to connect
            return []
        _, lab = connected_components(adjacency(self.intra_edges, n), directed=True,
                                      connection="strong")
        # number of strong components inside each subgrid (no edge joins two subgrids)
        per = np.zeros(m, np.int64)
        order = np.lexsort((lab, self.dg_subgrid))
        sub, lab_s = self.dg_subgrid[order], lab[order]
        first = np.r_[True, (np.diff(sub) != 0) | (np.diff(lab_s) != 0)]
        np.add.at(per, sub[first], 1)
        out = []
        for j in np.flatnonzero(per > 1)[:10]:
            members = np.flatnonzero(self.dg_subgrid == j)
            e = self.intra_edges[np.isin(self.intra_edges[:, 0], members)]
            f = int(self.flexible[j])
            unheard, deaf = cut_off(adjacency(e, n), f, members)
            parts = [f"{listed(self.dg_names, unheard)} cannot hear the flexible agent "
                     f"{self.dg_names[f]!r}"] if len(unheard) else []
            parts += [f"the flexible agent cannot hear {listed(self.dg_names, deaf)}"] \
                if len(deaf) else []
            out.append(f"subgrid {self.subgrid_names[j]!r}: intra-cluster digraph is not "
                       f"strongly connected ({int(per[j])} strong components; Assumption "
                       f"assu0): " + "; ".join(parts))
        if np.count_nonzero(per > 1) > 10:
            out.append(f"... and {int(np.count_nonzero(per > 1)) - 10} more subgrids whose "
                       "intra-cluster digraph is not strongly connected")
        return out

    def _check_utility_grids(self) -> list[str]:
        out = [] if self.mu else ["utility_grid: at least one utility grid is required"]
        out += _finite(self.prices, "prices")
        out += _check_limits(self.ug_min, self.ug_max, "ug_min", "ug_max", self.ug_names,
                             "utility_grid")
        return out

    def _check_vpp(self) -> list[str]:
        out = _finite(self.W, "W") + self._check_W(self.W, "vpp.W")
        if self.m and not np.any(self.pinned):
            out.append("pinned: at least one subgrid must be pinned by the VPP (B != 0)")
        if self.mu and not np.any(self.ug_pinned):
            out.append("ug_pinned: at least one UG must be pinned by the VPP (H != 0)")
        return out

    def _check_graphs(self) -> list[str]:
        """𝒜 and G: valid edges, and strongly connected (Assumption assu0; the Lemma needs
        an irreducible adjacency for its Perron vector, Theorem THPF)."""
        out = []
        for edges, size, names, label, sym in (
                (self.flex_edges, self.m, self.subgrid_names, "flexible_edges", "𝒜"),
                (self.ug_edges, self.mu, self.ug_names, "ug_edges", "G")):
            bad = _check_edges(edges, size, names, label)
            out += bad or strong_connectivity(adjacency(edges, size), names, f"digraph {sym}",
                                              field=f"communication.{label}")
        return out

    def _check_gains(self) -> list[str]:
        out = []
        for g in ("K1", "K2", "horizon"):
            v = getattr(self, g)
            if not (np.isfinite(v) and v > 0):
                out.append(f"{g}: must be a finite number > 0, found {v!r}")
        return out

    def _check_events(self) -> list[str]:
        n, m, mu = self.n, self.m, self.mu
        out: list[str] = []
        last = 0.0
        down: dict[str, set] = {"flexible": set(), "ug": set()}
        for k, ev in enumerate(self.events):
            where = f"event[{k}] (t = {ev.time!r})"
            if not (np.isfinite(ev.time) and 0 < ev.time < self.horizon):
                out.append(f"{where}: time must lie in (0, horizon = {self.horizon!r})")
            elif ev.time <= last:
                out.append(f"{where}: event times must be strictly increasing")
            else:
                last = ev.time
            if ev.weights not in WEIGHT_RULES:
                out.append(f"{where}: weights must be one of {WEIGHT_RULES}, found {ev.weights!r}")
            if ev.prices is not None and (np.shape(ev.prices) != (mu,)
                                          or not np.all(np.isfinite(ev.prices))):
                out.append(f"{where}: prices must be {mu} finite numbers, "
                           f"found {np.shape(ev.prices)}")
            if ev.loads is not None and (np.shape(ev.loads) != (n,)
                                         or not np.all(np.isfinite(ev.loads))):
                out.append(f"{where}: loads must be {n} finite numbers")
            if ev.W is not None:
                if np.shape(ev.W) != (m, mu):
                    out.append(f"{where}: W: expected shape {(m, mu)}, found {np.shape(ev.W)}")
                else:
                    out += self._check_W(ev.W, f"{where}: W")
            if ev.weights == "explicit" and ev.omega is None and ev.R is None:
                out.append(f"{where}: weights = 'explicit' needs omega and/or R")
            out += self._check_matrices(ev.omega, ev.R, where)
            out += self._check_links(ev, where, down)
        return out

    def _check_links(self, ev: Event, where: str, down: dict) -> list[str]:
        """``link_down``/``link_up`` of one event, against the links down before it
        (``down`` is updated in place, in time order)."""
        out: list[str] = []
        graphs = {"flexible": (self.flex_edges, self.subgrid_names, "flexible_edges", "𝒜"),
                  "ug": (self.ug_edges, self.ug_names, "ug_edges", "G")}
        for fname, items, going_down in (("link_down", ev.link_down, True),
                                         ("link_up", ev.link_up, False)):
            seen = set()
            for item in items:
                try:
                    g, r, s_ = item
                    r, s_ = int(r), int(s_)
                except (TypeError, ValueError):
                    out.append(f"{where}: {fname}: expected (graph, receiver, sender), found "
                               f"{item!r}")
                    continue
                if g not in graphs:
                    out.append(f"{where}: {fname}: graph must be one of {LINK_GRAPHS}, "
                               f"found {g!r}")
                    continue
                edges, names, label, sym = graphs[g]
                if not (0 <= r < len(names) and 0 <= s_ < len(names)):
                    out.append(f"{where}: {fname}: index out of range in {item!r}")
                    continue
                pair = f"[{names[r]!r}, {names[s_]!r}]"
                if not np.any((edges[:, 0] == r) & (edges[:, 1] == s_)):
                    out.append(f"{where}: {fname} {pair}: not an edge of {sym} "
                               f"(communication.{label})")
                elif (g, r, s_) in seen:
                    out.append(f"{where}: {fname} {pair}: listed twice")
                elif going_down and (r, s_) in down[g]:
                    out.append(f"{where}: {fname} {pair}: the link is already down")
                elif not going_down and (r, s_) not in down[g]:
                    out.append(f"{where}: {fname} {pair}: the link is not down (link_up "
                               "repairs a link taken down by an earlier event)")
                seen.add((g, r, s_))
        both = {(g, r, s_) for g, r, s_ in ev.link_down} & {(g, r, s_) for g, r, s_ in ev.link_up}
        for g, r, s_ in sorted(both):
            names = graphs[g][1] if g in graphs else None
            if names is not None and 0 <= r < len(names) and 0 <= s_ < len(names):
                out.append(f"{where}: link_down and link_up both name "
                           f"[{names[r]!r}, {names[s_]!r}]")
        if not out:
            for g, r, s_ in ev.link_down:
                down[g].add((r, s_))
            for g, r, s_ in ev.link_up:
                down[g].discard((r, s_))
        return out

    def _check_weights(self) -> list[str]:
        """The ``[weights]`` table: a known objective, its data, explicit matrices."""
        w = self.weights
        out = []
        if w.objective not in OBJECTIVE_NAMES:
            out.append(f"weights.objective: unknown objective {w.objective!r}; choose one of "
                       f"{', '.join(OBJECTIVE_NAMES)}")
        k = len(self.flex_edges)
        if w.f is not None and (np.shape(w.f) != (k,) or not np.all(np.isfinite(w.f))):
            out.append(f"weights.f: expected {k} finite costs, one per flexible_edges entry, "
                       f"found shape {np.shape(w.f)}")
        elif w.f is None and w.objective == "lp" and (
                w.omega is None or any(e.weights == "redesign" for e in self.events)):
            out.append("weights.f: objective 'lp' needs a cost vector f (one entry per "
                       "flexible_edges entry)")
        lo = 0.0 if w.lo is None else w.lo
        if not (np.isfinite(lo) and lo >= 0):
            out.append(f"weights.lo: must be a finite number >= 0 (the Lemma needs Ω >= 0), "
                       f"found {w.lo!r}")
        elif w.objective == "fastest" and w.lo is not None and not lo > 0:
            out.append(f"weights.lo: objective 'fastest' needs lo > 0 (a row vertex with "
                       f"ω = 0 can break strong connectivity), found {w.lo!r}; omit lo for "
                       "the default")
        elif w.hi is not None and not (w.hi >= lo):
            out.append(f"weights.hi: {w.hi!r} < lo {lo!r}")
        return out + self._check_matrices(w.omega, w.R, "weights")

    def _check_W(self, W, label) -> list[str]:
        out = []
        if not np.all(np.isfinite(W)):
            return out  # reported elsewhere
        for j, k in zip(*np.nonzero(W < 0)):
            out.append(f"{label}: subgrid {self.subgrid_names[j]!r}, UG {self.ug_names[k]!r}: "
                       f"entry {float(W[j, k])!r} is negative (W must be >= 0)")
        s = W.sum(axis=1)
        for j in np.flatnonzero(np.abs(s - 1) > W_ROW_TOL):
            out.append(f"{label}: subgrid {self.subgrid_names[j]!r}: W row sums to {s[j]:.12g}, "
                       f"expected 1 (±{W_ROW_TOL:g})")
        return out

    def _check_matrices(self, omega, R, where) -> list[str]:
        out = []
        for nm, M, size in (("omega", omega, self.m), ("R", R, self.mu)):
            if M is None:
                continue
            if np.shape(M) != (size, size):
                out.append(f"{where}: {nm}: expected shape {(size, size)}, found {np.shape(M)}")
            elif not np.all(np.isfinite(M)) or np.any(np.asarray(M) < 0):
                out.append(f"{where}: {nm}: entries must be finite and >= 0")
        return out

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
        P_UG = self.W.T @ P_M if P_UG is None else np.asarray(P_UG, float)
        return InitialState(_ro(lam), _ro(chi), _ro(P_M), _ro(P_UG))

    @property
    def has_dg_limits(self) -> bool:
        return bool(np.any(np.isfinite(self.p_min)) or np.any(np.isfinite(self.p_max)))

    @property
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
        """Σ over each subgrid's DGs of a per-DG vector x, i.e. 𝒬ᵀx (Definition defq)."""
        return np.bincount(self.dg_subgrid, weights=np.asarray(x, float), minlength=self.m)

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
        segs = []
        prices, loads, W = self.prices, self.load, self.W
        rule, omega, R = "initial", self.weights.omega, self.weights.R
        t0 = 0.0
        A = G = None  # edges in force; None: the file's
        down: dict[str, set] = {"flexible": set(), "ug": set()}
        ld: tuple = ()
        lu: tuple = ()
        for k, ev in enumerate(self.events):
            segs.append(Segment(k, t0, ev.time, prices, loads, W, rule, omega, R, A, G, ld, lu))
            prices = prices if ev.prices is None else _ro(ev.prices)
            loads = loads if ev.loads is None else _ro(ev.loads)
            W = W if ev.W is None else _ro(ev.W)
            rule = ev.weights
            omega, R = (ev.omega, ev.R) if ev.weights == "explicit" else (None, None)
            ld, lu = tuple(ev.link_down), tuple(ev.link_up)
            for g, r, s in ld:
                down[g].add((r, s))
            for g, r, s in lu:
                down[g].discard((r, s))
            if any(t[0] == "flexible" for t in ld + lu):
                A = self._in_force(self.flex_edges, down["flexible"], self.m)
            if any(t[0] == "ug" for t in ld + lu):
                G = self._in_force(self.ug_edges, down["ug"], self.mu)
            t0 = ev.time
        segs.append(Segment(len(self.events), t0, self.horizon, prices, loads, W, rule, omega,
                            R, A, G, ld, lu))
        return tuple(segs)

    @staticmethod
    def _in_force(edges, down, size) -> np.ndarray | None:
        keep = [k for k, (r, s) in enumerate(np.asarray(edges).tolist()) if (r, s) not in down]
        return None if len(keep) == len(edges) else _ro(np.asarray(edges)[keep], np.int64)

    @cached_property
    def _segment_adjacency(self) -> tuple:
        return tuple((self.A if s.flex_edges is None else adjacency(s.flex_edges, self.m),
                      self.G if s.ug_edges is None else adjacency(s.ug_edges, self.mu))
                     for s in self.segments)

    def adjacency(self, seg: Segment) -> tuple[sp.csr_array, sp.csr_array]:
        """The binary adjacencies (𝒜, G) in force in segment ``seg`` (links down removed).

        :attr:`A` and :attr:`G` stay the graphs at t = 0 (the file's); every stage that
        runs or certifies a segment reads this instead.  Returns the very objects
        :attr:`A`/:attr:`G` when no link of that graph is down.
        """
        if seg.flex_edges is None and seg.ug_edges is None:
            return self.A, self.G
        segs = self.segments
        if 0 <= seg.index < len(segs) and segs[seg.index] is seg:
            return self._segment_adjacency[seg.index]
        # a segment built elsewhere: its own edges (the sizes are this problem's)
        return (self.A if seg.flex_edges is None else adjacency(seg.flex_edges, self.m),
                self.G if seg.ug_edges is None else adjacency(seg.ug_edges, self.mu))

    def segment_at(self, t: float) -> Segment:
        """The segment whose data is in force at time t (an event at t is in force at t)."""
        if not (0 <= t <= self.horizon):
            raise ProblemError(f"time t = {t!r} is outside [0, horizon = {self.horizon!r}]")
        seg = self.segments[0]
        for s in self.segments:
            if s.t_start <= t:
                seg = s
        return seg

    def ug_target(self, t: float = 0.0) -> np.ndarray:
        """The UG agents' target Wᵀ P_M* [kW] for the data in force at t (eq. (agg)).

        P_M* is the analytic optimum *without* coupled limits (the point the scheme can
        reach): γ_j = W_j ρ (eq. (MCc)), P_i = clip((γ_j − β_i)/(2α_i), p_min, p_max),
        P_M,j = D_j − Σ_{i∈j} P_i.
        """
        return self._ug_target(self.segment_at(t))

    def _ug_target(self, seg: Segment) -> np.ndarray:
        gamma = seg.target_prices[self.dg_subgrid]
        P = np.clip((gamma - self.beta) / (2 * self.alpha), self.p_min, self.p_max)
        return seg.W.T @ self.subgrid_sum(seg.loads - P)

    def diagnose(self) -> tuple[Diagnostic, ...]:
        """What the weight design will meet, for the data in force (validate-time checks).

        Construction checks only the structure (:meth:`check`); these depend on the data
        in force at each design point, t = 0 and every ``redesign`` event, where the Lemma
        (lemwt) needs at least 2 agents and positive targets (eq. (sle)):

        * Ω: every target price W_j ρ > 0 (eq. (MCc)).  An error: the design fails.
        * R: every UG target Wᵀ P_M* > 0 (:meth:`ug_target`).  An error at t = 0; a
          warning at a ``redesign`` event, where edopt keeps the R in force.
        * A cluster whose digraph is not balanced (1ᵀL_j ≠ 0): a warning, the estimator's
          invariant (Theorem TH21) does not hold there.

        Explicit ``omega``/``R`` at t = 0 are certified, not designed: no check for them.

        Returns
        -------
        tuple of Diagnostic
            Errors and warnings in time order (empty: nothing to report).
        """
        out: list[Diagnostic] = []
        for seg in self.segments:
            if seg.index == 0:
                where, when = "", "at t = 0"
                design_om, design_R = self.weights.omega is None, self.weights.R is None
            elif seg.weights == "redesign":
                where = f"event[{seg.index - 1}] (t = {seg.t_start:g} s): "
                when = f"from t = {seg.t_start:g} s (weights = 'redesign')"
                design_om = design_R = True
            else:
                continue
            if design_om:
                out += self._diagnose_omega(seg, where, when)
            if design_R:
                out += self._diagnose_R(seg, where, when, "error" if seg.index == 0 else
                                        "warning")
        for seg in self.segments:
            # a link event, or a later redesign on a graph that still has links down
            if seg.links_changed or (seg.weights == "redesign" and seg.graph_in_force_differs):
                out += self.diagnose_links(seg)
        for j in np.flatnonzero(~self.cluster_balanced)[:10]:
            out.append(Diagnostic("warning", f"subgrid {self.subgrid_names[j]!r}",
                                  "intra-cluster digraph is not balanced (1ᵀL_j ≠ 0): the "
                                  "estimator's invariant (Theorem TH21) does not hold"))
        return tuple(out)

    def diagnose_links(self, seg: Segment) -> list[Diagnostic]:
        """The graphs in force after a link event: what the event's weight rule meets.

        A receiver with no in-edge left cannot satisfy its row of eq. (sle) (its left side
        is 0, its right side c·v_j > 0), and a graph that is not strongly connected has no
        positive Perron vector for the Lemma: with ``redesign`` the design is impossible
        (an error); with ``fixed``, ``renormalize``, ``local`` or ``explicit`` the plan keeps
        running with weights whose certificate fails (a warning; verification reports the
        segment unreachable).
        """
        out: list[Diagnostic] = []
        where = f"event[{seg.index - 1}] (t = {seg.t_start:g} s)"
        A, G = self.adjacency(seg)
        for adj, edges, names, label, sym, kind in (
                (A, self.flex_edges, self.subgrid_names, "flexible_edges", "𝒜", "subgrid"),
                (G, self.ug_edges, self.ug_names, "ug_edges", "G", "UG")):
            if adj is (self.A if sym == "𝒜" else self.G):
                continue
            orphan = np.flatnonzero(np.diff(adj.indptr) == 0)
            msgs = []  # (message, what follows with a non-redesign rule)
            if len(orphan):
                msgs.append((f"{kind} {listed(names, orphan)} has no in-edge left in {sym}: "
                             "its row of eq. (sle) cannot hold (no in-neighbour's target to "
                             "weigh)", "the scheme cannot reach the optimum until a link "
                             "into it is repaired"))
            msgs += [(m_, "the Lemma's Perron certificate (irreducible support) fails; the "
                      "MCs reach W_jρ only where (sle) holds and every agent still hears a "
                      "pinned one (VF01)")
                     for m_ in strong_connectivity(adj, names, f"digraph {sym}",
                                                   field=f"{label} in force")]
            for m_, then in msgs:
                if seg.weights == "redesign":
                    out.append(Diagnostic("error", where, f"{m_}; weights = 'redesign' cannot "
                                          "design on this graph (the Lemma needs it strongly "
                                          "connected)"))
                else:
                    out.append(Diagnostic("warning", where, f"{m_}; with weights = "
                                          f"{seg.weights!r} the certificate of the weights in "
                                          f"force fails (VF09/VF10) and {then}"))
        return out

    def _diagnose_omega(self, seg: Segment, where: str, when: str) -> list[Diagnostic]:
        fix = "give [weights] omega" if seg.index == 0 else "give explicit omega"
        if self.m < 2:
            return [Diagnostic("error", where + "subgrid", f"Ω: the Lemma needs at least 2 "
                               f"subgrids (one agent has ρ(𝒜) = 0); {fix}")]
        v = seg.target_prices
        bad = np.flatnonzero(~(v > 0))
        if not len(bad):
            return []
        j = int(bad[0])
        return [Diagnostic("error", where + f"subgrid {self.subgrid_names[j]!r}",
                           f"target price W_j ρ is {v[j]:.6g} $/kWh {when} ({len(bad)} "
                           f"subgrid(s) <= 0; from vpp.W and the utility_grid prices): the "
                           f"Lemma needs every W_j ρ > 0 to design Ω; {fix}")]

    def _diagnose_R(self, seg: Segment, where: str, when: str, severity) -> list[Diagnostic]:
        after = ("give [weights] R" if seg.index == 0 else
                 "edopt keeps the R in force (its certificate will fail)")
        if self.mu < 2:
            return [Diagnostic(severity, where + "utility_grid", f"R: the Lemma needs at "
                               f"least 2 utility grids (one agent has ρ(G) = 0); {after}")]
        target = self._ug_target(seg)
        bad = np.flatnonzero(~(target > 0))
        if not len(bad):
            return []
        k = int(bad[0])
        return [Diagnostic(severity, where + f"utility_grid {self.ug_names[k]!r}",
                           f"UG target Wᵀ P_M* is {target[k]:.6g} kW {when} ({len(bad)} UG(s) "
                           f"<= 0: subgrids export at the optimum; from the bus loads, the "
                           f"prices, vpp.W and the DG data): the Lemma needs every target > 0 "
                           f"to design R; {after}")]

    def index_of(self, kind: str, name: str) -> int:
        """Index of a named DG, subgrid or UG (kind ∈ {'dg', 'subgrid', 'ug'})."""
        names = {"dg": self.dg_names, "subgrid": self.subgrid_names, "ug": self.ug_names}[kind]
        try:
            return names.index(name)
        except ValueError:
            raise ProblemError(f"unknown {kind} name {name!r}") from None


def _finite(arr, label) -> list[str]:
    bad = np.flatnonzero(~np.isfinite(np.asarray(arr, float).ravel()))
    return [f"{label}: NaN or infinite value at index {int(bad[0])}"] if len(bad) else []


def _check_limits(lo, hi, lo_f, hi_f, names, label) -> list[str]:
    if np.shape(lo) != (len(names),) or np.shape(hi) != (len(names),):
        return [f"{lo_f}/{hi_f}: expected shape ({len(names)},)"]
    out = [f"{lo_f}/{hi_f}: NaN value"] if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) else []
    for k in np.flatnonzero(lo > hi):
        out.append(f"{label} {names[k]!r}: {lo_f} {float(lo[k])!r} > {hi_f} {float(hi[k])!r}")
    return out


def _check_edges(edges, size, names, label) -> list[str]:
    e = np.asarray(edges)
    if e.size == 0:
        return []
    if e.ndim != 2 or e.shape[1] != 2:
        return [f"{label}: expected pairs (receiver, sender), found shape {e.shape}"]
    out = []
    if np.any((e < 0) | (e >= size)):
        return [f"{label}: index out of range"]
    for r, s in e[e[:, 0] == e[:, 1]]:
        out.append(f"{label} ({names[r]!r}, {names[s]!r}): self-loop")
    keys = e[:, 0].astype(np.int64) * size + e[:, 1]
    u, c = np.unique(keys, return_counts=True)
    for k in u[c > 1][:10]:
        out.append(f"{label} ({names[k // size]!r}, {names[k % size]!r}): duplicate edge")
    return out


def _graph_edges(g, index, label, kind, issues) -> list[tuple[int, int]]:
    """(receiver, sender) index pairs of a networkx graph: edge u -> v means v hears u."""
    edges = list(g.edges())
    if not g.is_directed():
        edges += [(v, u) for u, v in edges]
    out = []
    for u, v in edges:
        bad = [x for x in (u, v) if x not in index]
        if bad:
            issues.append(f"{label}: edge {u!r} -> {v!r} names unknown {kind} {bad[0]!r}")
        else:
            out.append((index[v], index[u]))
    for x in g.nodes:
        if x not in index:
            issues.append(f"{label}: node {x!r} is not a known {kind}")
    return out
