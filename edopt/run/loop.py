"""The closed loop of the scheme: its matrices, state layout, coordinates and invariant.

State x = [λ (n), χ (n), P_M (m), P_UG (μ)], DGs in file order.  With
S = (𝒜∘Ω)/ρ(𝒜) − I − B on the flexible agents (E selects them), N = diag(1/2α),
b̄ the flexible indicator and c = Wρ:

- MCs, eqs. (MC), (ci1) / (lam1), (ci) for flexible agents and (MC0) / (lam0) for the
  followers:  λ̇ = Λλ + K1·E B c,  Λ = K1 (E S Eᵀ − L̃);
- DG outputs P = clip(N(λ − β), p_min, p_max); while a DG is saturated its Ṗ_i = 0
  in the estimator and in P_M (see :mod:`edopt.run.clipped`);
- estimator, eq. (pm2):  χ̇ = −K2 L̃ χ + (1 − b̄)∘ΔṖ,
- exchange power, eq. (ER1):  Ṗ_M = −K2 𝒬ᵀ B̃ χ + 𝒬ᵀ(b̄∘ΔṖ),
  with the local mismatch rate ΔṖ = ḋ − Ṗ = ḋ − N λ̇ (the paper's −(1/2α)∘λ̇ when the
  loads are constant);
- UG allocation, eqs. (agg), (ci2):  Ṗ_UG = K2((G∘R)/ρ(G) − I − ℋ) P_UG + K2 ℋ Wᵀ P_M.

𝒜 and G are the graphs *in force* in the segment (:meth:`Problem.adjacency`: the file's
without the links an event took down), and each graph is normalised by its weights' own ρ
(``GraphDesign.rho``): the design's constant c of eq. (sle), which the ``local`` rule keeps
after a link failure (not ρ of the reduced graph).

Between events this is ẋ = M x + g, linear and time invariant; :mod:`edopt.run.propagate`
chooses the route that propagates it.  Load steps are applied by the execution model
(:mod:`edopt.run.continuous`).  Imports only :mod:`edopt.model`.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp

from ..model.problem import Problem, Segment

if TYPE_CHECKING:  # annotations only: the dynamics take any object with .weights, .rho
    from ..design.weights import GraphDesign

__all__ = ["closed_loop", "ug_allocation", "frozen_mask", "step_membership", "invariant",
           "mode_matrices", "power_coordinates", "in_power_coordinates", "split_state"]


def power_coordinates(p: Problem) -> tuple[np.ndarray, np.ndarray]:
    """(scale, shift) with x_p = scale·(x − shift): the MC states become the unclipped
    outputs P̂ = (λ − β)/2α [kW], every other state is already in kW.

    Propagating in these coordinates shrinks ‖M‖₁ about 50× (1/2α ~ 150 couples λ into χ
    and P_M) and so the work of every route.
    """
    N = 2 * p.n + p.m + p.mu
    scale = np.concatenate([1.0 / (2 * p.alpha), np.ones(N - p.n)])
    shift = np.concatenate([p.beta, np.zeros(N - p.n)])
    return scale, shift


def in_power_coordinates(M: sp.csr_array, g: np.ndarray, scale: np.ndarray,
                         shift: np.ndarray) -> tuple[sp.csr_array, np.ndarray]:
    """The loop ẋ = Mx + g in the coordinates x_p = scale·(x − shift) of
    :func:`power_coordinates`: (D M D⁻¹, D (M·shift + g)) with D = diag(scale)."""
    Mp = (sp.diags_array(scale) @ M @ sp.diags_array(1.0 / scale)).tocsr()
    return Mp, scale * (M @ shift + g)


def mode_matrices(p: Problem, Mp: sp.csr_array, gp: np.ndarray):
    """``mats(active)``: the closed loop (power coordinates) with the saturated DGs' Ṗ
    removed from (pm2) and (ER1), for a fixed set ``active`` of DGs inside their limits.

    Used by the clipped loop's switch-free tail (:mod:`edopt.run.clipped`) and by the tests'
    mode-switching reference (``tests/reference/switched.py``); equals
    ``closed_loop(..., active)`` transformed (a test checks it), at the cost of two sparse
    row scalings."""
    N = Mp.shape[0]
    fol = (~p.is_flexible).astype(float)
    Qflx = (p.Q.T @ sp.diags_array(p.is_flexible.astype(float))).tocsr()
    top, gtop = Mp[:p.n], gp[:p.n]  # dP̂/dt = top @ x + gtop, in every mode

    def mats(active):
        sat = (~active).astype(float)
        rows_chi = sp.diags_array(fol * sat) @ top
        rows_pm = Qflx @ sp.diags_array(sat) @ top
        C = sp.vstack([sp.csr_array((p.n, N)), rows_chi, rows_pm, sp.csr_array((p.mu, N))])
        cg = np.concatenate([np.zeros(p.n), fol * sat * gtop, Qflx @ (sat * gtop), np.zeros(p.mu)])
        return (Mp + C).tocsr(), gp + cg
    return mats


def split_state(p: Problem, x):
    """(λ, χ, P_M, P_UG) views of a stacked state (N,) or (N, T)."""
    n, m = p.n, p.m
    return x[:n], x[n:2 * n], x[2 * n:2 * n + m], x[2 * n + m:]


def ug_allocation(p: Problem, G_seg, R: GraphDesign) -> sp.csr_array:
    """The UG block K2((G∘R)/ρ(G) − I − ℋ) of eq. (agg) on the UG graph in force ``G_seg``."""
    GR = sp.csr_array(G_seg.multiply(R.weights)) / R.rho
    H = sp.diags_array(p.ug_pinned.astype(float))
    return sp.csr_array(p.K2 * (GR - sp.eye_array(p.mu) - H))


def closed_loop(problem: Problem, seg: Segment, omega: GraphDesign, R: GraphDesign,
                active: np.ndarray | None = None):
    """The affine closed loop ẋ = M x + g of one segment (sparse M, dense g).

    See the module docstring for the blocks; eqs. (lam1), (ci), (lam0), (pm2), (ER1),
    (agg), (ci2).  ``active`` (n,) bool marks the DGs inside their limits: a saturated DG's
    output does not change, so its Ṗ_i = 0 in (pm2)/(ER1) instead of λ̇_i/(2α_i).
    """
    p = problem
    n, m, mu = p.n, p.m, p.mu
    K1, K2 = p.K1, p.K2
    E = sp.csr_array((np.ones(m), (p.flexible, np.arange(m))), shape=(n, m))
    # the adjacency in force in this segment (links down removed), normalised by the
    # weights' own ρ (GraphDesign.rho: the design's constant c, eq. (MC)), not by ρ of it
    A_seg, G_seg = p.adjacency(seg)
    S = (sp.csr_array(A_seg.multiply(omega.weights)) / omega.rho - sp.eye_array(m)
         - sp.diags_array(p.pinned.astype(float)))
    Lam = K1 * (E @ S @ E.T - p.L_tilde)
    g_lam = K1 * (E @ (p.pinned * seg.target_prices))
    act = np.ones(n) if active is None else np.asarray(active, float)
    Nd = sp.diags_array(act / (2 * p.alpha))
    fol = sp.diags_array((~p.is_flexible).astype(float))
    flx = sp.diags_array(p.is_flexible.astype(float))
    chi_lam = -(fol @ Nd @ Lam)
    PM_lam = -(p.Q.T @ flx @ Nd @ Lam)
    UG = ug_allocation(p, G_seg, R)
    H = sp.diags_array(p.ug_pinned.astype(float))
    UG_PM = K2 * (H @ sp.csr_array(seg.W.T))
    Z = None
    M = sp.block_array([
        [Lam, Z, Z, Z],
        [chi_lam, -K2 * p.L_tilde, Z, Z],
        [PM_lam, -K2 * (p.Q.T @ p.B_tilde), Z, Z],
        [sp.csr_array((mu, n)), Z, UG_PM, UG],
    ], format="csr")
    g = np.concatenate([g_lam, -(fol @ Nd) @ g_lam, -(p.Q.T @ flx @ Nd) @ g_lam, np.zeros(mu)])
    if seg.partial:  # a subgrid out of the scheme: its states are frozen (edopt.design.plug)
        keep = frozen_mask(p, seg)
        M = (sp.diags_array((~keep).astype(float)) @ M).tocsr()
        g = np.where(keep, 0.0, g)
    return M, g


def frozen_mask(p: Problem, seg: Segment) -> np.ndarray:
    """(N,) bool: the states frozen in ``seg``, λ, χ and P_M of the subgrids out of the
    scheme (all False when every subgrid is in)."""
    if not seg.partial:
        return np.zeros(2 * p.n + p.m + p.mu, bool)
    off_dg = ~np.asarray(seg.active, bool)[p.dg_subgrid]
    return np.concatenate([off_dg, off_dg, ~np.asarray(seg.active, bool), np.zeros(p.mu, bool)])


def step_membership(p: Problem, prev: Segment, seg: Segment, handover, x) -> np.ndarray:
    """The state at an event from the state ``x`` just before it: the load steps of the
    subgrids in the scheme on both sides by edopt's local injection (a follower adds Δd_i to
    χ_i, the flexible agent its Δd_f to P_M,j; :mod:`edopt.run.continuous`), then the plan's
    hand-over at a join (:class:`edopt.design.plug.Handover`; None: no join or leave)."""
    x = np.array(x, float, copy=True)
    if seg.loads is not prev.loads:
        dd = seg.loads - prev.loads
        on = np.ones(p.m, bool)
        for s in (prev, seg):
            if s.active is not None:
                on &= np.asarray(s.active, bool)
        dd = np.where(on[p.dg_subgrid], dd, 0.0)
        x[p.n:2 * p.n] += np.where(p.is_flexible, 0.0, dd)
        x[2 * p.n:2 * p.n + p.m] += p.subgrid_sum(np.where(p.is_flexible, dd, 0.0))
    return x if handover is None else handover.apply(p, x, seg.loads)


def invariant(problem: Problem, lam, chi, P_M, loads) -> np.ndarray:
    """Theorem TH21's invariant 𝒬ᵀ(χ − ΔP) + P_M with ΔP = d − P (per subgrid) [kW],
    P the actual (clipped) outputs.  Works on (n,) or (n, T) columns (loads (n,), (n, 1)
    broadcast, or (n, T)).

    Without DG limits P = (λ − β)/(2α) is affine, so 𝒬ᵀP = Sλ − 𝒬ᵀ(β/(2α)) with
    S = 𝒬ᵀ diag(1/(2α)): three sparse products and no (n, T) temporaries (at 10^4 × 4 DGs
    and 241 columns the clipped form's temporaries were a third of ``simulate``).
    """
    p = problem
    if not p.has_dg_limits:
        S, c = _affine_output_sum(p)
        QT = p.Q.T
        lam = np.asarray(lam, float)
        ql = QT @ np.asarray(loads, float)  # (m,), (m, 1) or (m, T): broadcast as lam's
        ql = ql.reshape(-1) if lam.ndim == 1 else ql.reshape(ql.shape[0], -1)
        base = ql + c.reshape((-1,) + (1,) * (lam.ndim - 1))
        return QT @ np.asarray(chi, float) + S @ lam - base + P_M
    return p.Q.T @ (chi - (loads - p.output(lam))) + P_M


def _affine_output_sum(p: Problem):
    """(S, c) with 𝒬ᵀP = Sλ − c for unclipped outputs P = (λ − β)/(2α)."""
    inv = 1.0 / (2.0 * p.alpha)
    S = sp.csr_array((inv, (p.dg_subgrid, np.arange(p.n))), shape=(p.m, p.n))
    return S, p.subgrid_sum(p.beta * inv)
