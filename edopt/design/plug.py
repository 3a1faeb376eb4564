"""Plug and play in the plan: a subgrid joins or leaves while the scheme runs.

**State layout.**  edopt keeps the state vector at its fixed maximal size (every subgrid
that is ever in the scheme, :mod:`edopt.model.plug`) and masks the subgrids out of the
scheme in each segment: their W row and loads are 0 in force, no link of 𝒜 touches them,
and the execution models freeze their states (λ, χ, P_M stay where they were).  So a
segment, a trajectory and every check keep one layout; the plan designs, certifies and
solves each segment with a subgrid out on the problem of the active subgrids alone
(:func:`edopt.model.subset.restrict`) and embeds the result (zeros for the inactive).

**The conserved quantity and the hand-over** (Theorem TH21).  The estimator conserves, per
subgrid j, c_j = 𝒬_jᵀ(χ − ΔP) + P_M,j (its proof: 𝒬ᵀ(χ̇ − ΔṖ) + Ṗ_M = −K2 𝒬ᵀLχ = 0
when 1ᵀL_j = 0); with the practical initial conditions c_j = 0, so the mismatch states
sum to the total deficit, Σ_j P_M,j + Σ_i χ_i = Σ_i ΔP_i, and P_M,j → the deficit of j.
The invariant is one term per subgrid, and χ and P_M,j never cross a subgrid's border
(eqs. (pm1), (ER1)), so:

- a *leaving* subgrid takes its whole term with it (its DGs, loads, χ and P_M leave
  together).  The sum over the new set is the sum of the remaining terms, each unchanged:
  **no mismatch needs handing over to a neighbour**, and the correction of every
  remaining subgrid is zero.  (A hand-over to a neighbour would be needed only if the
  leaver's loads stayed on the neighbour's buses; that is a load event there, which
  edopt's local injection already handles, :mod:`edopt.run.continuous`.)
- a *joining* subgrid brings a term that must be 0 for P_M,j to converge to its deficit.
  The ``conserve`` hand-over sets P_M,j := 𝒬_jᵀ(d − P(λ)) − 𝒬_jᵀχ at the join, from its
  own agents' values (λ, χ as they are: frozen since it left, or its initial state for a
  new subgrid), so c_j = 0.  The ``naive`` hand-over restarts the joiner's estimator from
  zero (P_M,j = 0, χ_j = 0, what a freshly started agent holds): c_j = −𝒬_jᵀΔP, and in the
  steady state P_M,j settles off the deficit by exactly that, so the UGs miss it
  (VF03/VF04/VF06 fail by that amount, and VF16 names it).

The weight rules at a membership event are those of :mod:`edopt.design.events`:
``redesign`` (central, on the graph in force among the active subgrids) and ``local``
(the receivers whose in-edges changed, the leaver's and joiner's neighbours, re-solve
their own row of eq. (sle) with the design's constant; every UG agent re-solves its row of
R for the new targets Wᵀ P_M*), certified on the active subgraph.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp

from ..model.subset import restrict
from ..model.problem import Problem, Segment
from ..optimum.analytic import analytic_optimum
from ..optimum.result import DispatchResult
from ..optimum.solve import solve_centralized
from .certificate import Certificate, certify
from .weights import GraphDesign, design_weights

__all__ = ["Handover", "handover_of", "reachable", "segment_optimum", "certify_active",
           "design_partial", "conserved"]


@dataclass(frozen=True)
class Handover:
    """The estimator state correction at a membership event (module docstring).

    ``joined``/``left`` are subgrid indices, ``rule`` is ``conserve`` or ``naive``.
    """

    time: float
    joined: tuple[int, ...]
    left: tuple[int, ...]
    rule: str

    def apply(self, p: Problem, x: np.ndarray, loads: np.ndarray) -> np.ndarray:
        """The state just after the event from the state ``x`` (N,) just before it and the
        loads in force after it [kW].  A leaver's states are left as they are (frozen)."""
        x = np.array(x, float, copy=True)
        n, m = p.n, p.m
        lam, chi, PM = x[:n], x[n:2 * n], x[2 * n:2 * n + m]
        P = p.output(lam)
        for j in self.joined:
            dgs = p.dg_subgrid == j
            if self.rule == "naive":
                chi[dgs] = 0.0
                PM[j] = 0.0
            else:  # conserve: c_j = 𝒬_jᵀ(χ − ΔP) + P_M,j = 0
                PM[j] = float(np.sum(loads[dgs] - P[dgs]) - np.sum(chi[dgs]))
        return x

    def to_dict(self) -> dict:
        return {"time": self.time, "joined": list(self.joined), "left": list(self.left),
                "rule": self.rule}


def handover_of(seg: Segment) -> Handover | None:
    """The hand-over at a segment's start (None when no subgrid joined or left)."""
    if not seg.membership_changed:
        return None
    return Handover(seg.t_start, tuple(seg.joined), tuple(seg.left), seg.handover)


def conserved(p: Problem, x: np.ndarray, loads: np.ndarray) -> np.ndarray:
    """Each subgrid's term c_j = 𝒬_jᵀ(χ − ΔP) + P_M,j of the invariant [kW] at state x (N,)."""
    n, m = p.n, p.m
    lam, chi, PM = x[:n], x[n:2 * n], x[2 * n:2 * n + m]
    return p.subgrid_sum(chi - (loads - p.output(lam))) + PM


def _embed_result(p: Problem, seg: Segment, res: DispatchResult, sg, dg) -> DispatchResult:
    """A result of the active subgrids' problem in ``p``'s layout (inactive entries 0:
    their loads and W row are 0 in force, so P = 0, P_M = 0 balance them)."""
    def full(x, size, idx):
        out = np.zeros(size)
        out[idx] = x
        return out
    nu = {k: full(v, p.m, sg) if k.startswith("pm") else np.asarray(v)
          for k, v in (res.nu or {}).items()}
    return replace(res, problem=p, t=seg.t_start, P=full(res.P, p.n, dg),
                   P_M=full(res.P_M, p.m, sg), gamma=full(res.gamma, p.m, sg),
                   mu_lo=full(res.mu_lo, p.n, dg), mu_hi=full(res.mu_hi, p.n, dg), nu=nu)


def reachable(p: Problem, seg: Segment) -> DispatchResult:
    """The analytic optimum without coupled limits of the data in force in ``seg``."""
    if not seg.partial:
        return analytic_optimum(p, t=seg.t_start, ignore_coupled=True)
    sub, sg, dg = restrict(p, seg)
    return _embed_result(p, seg, analytic_optimum(sub, t=0.0, ignore_coupled=True), sg, dg)


def segment_optimum(p: Problem, seg: Segment, solver: str) -> DispatchResult:
    """The centralized ground truth of ``seg`` (of its active subgrids when one is out)."""
    if not seg.partial:
        return solve_centralized(p, t=seg.t_start, solver=solver)
    sub, sg, dg = restrict(p, seg)
    return _embed_result(p, seg, solve_centralized(sub, t=0.0, solver=solver), sg, dg)


def _sub(M, idx):
    return sp.csr_array(sp.csr_array(M, dtype=float)[idx][:, idx])


def certify_active(seg: Segment, A, weights, v, rho, pinned, *, K, eig_check,
                   graph: str = "omega") -> Certificate:
    """:func:`certify` on the subgraph of the agents in the scheme (𝒜 among the active
    subgrids; G is never masked)."""
    if graph != "omega" or not seg.partial:
        return certify(A, weights, v, rho, pinned, K=K, eig_check=eig_check)
    idx = np.flatnonzero(seg.active)
    return certify(_sub(A, idx), _sub(weights, idx), np.asarray(v)[idx], rho,
                   np.asarray(pinned)[idx], K=K, eig_check=eig_check)


def _embed_design(gd: GraphDesign, idx, m: int) -> GraphDesign:
    W = sp.csr_array(gd.weights)
    r, c = W.nonzero()
    vals = np.asarray(W[r, c]).ravel()
    full = sp.csr_array((vals, (idx[r], idx[c])), shape=(m, m))
    v = np.zeros(m)
    v[idx] = gd.v
    return replace(gd, weights=full, v=v,
                   notes=gd.notes + ("designed on the subgrids in the scheme",))


def design_partial(p: Problem, seg: Segment, *, objective: str, eig_check: bool,
                   ug_target) -> tuple[GraphDesign, GraphDesign]:
    """Ω and R designed on the active subgrids' problem of ``seg`` (``redesign`` and the
    first segment when a subgrid is absent at t = 0), Ω embedded in ``p``'s layout."""
    sub, sg, _ = restrict(p, seg)
    d = design_weights(sub, t=0.0, objective=objective, eig_check=eig_check,
                       ug_target=ug_target)
    return _embed_design(d.omega, sg, p.m), d.R
