"""Rounding analysis of the paper's printed weight matrices: what rounding every weight
to the printed decimals can explain, per segment (:class:`RoundingBounds`).

Computed by :func:`edopt.verify.verify` for the paper's cases run with their printed
matrices (:func:`printed_rounding`) and carried on the
:class:`~edopt.verify.verification.Verification` (``rounding``), so the report only reads
it: a failed check within its bound is at rounding level, one beyond it is structural.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..paper import PRINTED_DECIMALS, paper_case

__all__ = ["RoundingBounds", "rounding_bounds", "printed_rounding", "MAX_DENSE"]

#: The bounds use dense inverses: computed for m and μ up to this size only.
MAX_DENSE = 300


@dataclass(frozen=True)
class RoundingBounds:
    """What rounding every weight to ``decimals`` can explain, for one segment.

    Each field bounds a check's value when the weights in force differ from exact Lemma
    weights by |δω| <= 0.5·10^−decimals on every edge (and nothing else is wrong):
    ``omega_residual`` (VF09), ``mc`` (VF01 [$/kWh]), ``dg`` (VF02 [kW]), ``pm`` (VF03
    [kW]), ``R_residual`` (VF10), ``ug_alloc`` (VF05 [kW]), ``ug`` (VF06 [kW]).
    """

    segment: int
    decimals: int
    delta: float
    omega_residual: float
    mc: float
    dg: float
    pm: float
    R_residual: float
    ug: float
    ug_alloc: float

    def bound(self, code: str) -> float | None:
        return {"VF09": self.omega_residual, "VF01": self.mc, "VF02": self.dg, "VF03": self.pm,
                "VF10": self.R_residual, "VF05": self.ug_alloc, "VF06": self.ug}.get(code)

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _pinned_loop_bounds(A, Wt, v, rho, pinned, delta):
    """Residual and steady-state error bounds of the pinned consensus (𝒜∘Ω)/ρ − I − B.

    With exact weights Ω*, (𝒜∘Ω*)v = ρv; the weights in force are Ω̃ = Ω* + δΩ.  Then
    (𝒜∘Ω̃)v − ρv = (𝒜∘δΩ)v, so the certificate residual is at most
    δ·max_i Σ_j a_ij v_j / ‖ρv‖∞.  The loop's equilibrium x solves F x = B v with
    F = I + B − (𝒜∘Ω̃)/ρ (a nonsingular M-matrix when the loop is Hurwitz, so F⁻¹ >= 0),
    hence F(x − v) = (𝒜∘δΩ)v/ρ and |x − v| <= δ F⁻¹ 𝒜 v / ρ elementwise (Theorem TH1's
    error dynamics (lame) at rest).  Returns (residual bound, per-agent error bound, F⁻¹).
    """
    A = np.asarray(A, float)
    Av = A @ np.abs(v)
    scale = max(float(np.max(np.abs(rho * v))), 1e-300)
    F = np.eye(len(v)) + np.diag(np.asarray(pinned, float)) - A * np.asarray(Wt, float) / rho
    Fi = np.linalg.inv(F)
    return delta * float(np.max(Av)) / scale, delta * (Fi @ Av) / rho, Fi


def rounding_bounds(problem, seg_plan, decimals: int = PRINTED_DECIMALS) -> RoundingBounds:
    """The size of every deviation that rounding the weights in force to ``decimals`` can
    explain, in one segment (see :class:`RoundingBounds` and :func:`_pinned_loop_bounds`).

    DG outputs: |δP_i| <= |δλ_j|/(2α_i) (the clip is 1-Lipschitz); exchange power:
    |δP_M,j| <= |δλ_j| Σ_{i∈j} 1/(2α_i) (P_M,j = D_j − Σ P_i at rest); UG outputs, with
    F_R = I + ℋ − (G∘R̃)/ρ(G) and u* = Wᵀ P_M*: F_R(P_UG − u*) = ℋ Wᵀ δP_M + (G∘δR)u*/ρ(G),
    so |P_UG − u*| <= F_R⁻¹(ℋ Wᵀ|δP_M| + δ G u*/ρ(G)) (VF06), and VF05 adds Wᵀ|δP_M|.
    For m, μ up to a few hundred (dense inverses).
    """
    p, s = problem, seg_plan
    delta = 0.5 * 10.0 ** (-decimals)
    v = np.asarray(s.target_prices, float)
    r_om, e_flex, _ = _pinned_loop_bounds(p.A.toarray(), s.omega.weights.toarray(), v,
                                          s.omega.rho, p.pinned, delta)
    inv2a = 1.0 / (2.0 * np.asarray(p.alpha, float))
    dg = e_flex[p.dg_subgrid] * inv2a
    pm = e_flex * p.subgrid_sum(inv2a)
    u = np.asarray(s.ug_target, float)
    r_R, e_R, FRi = _pinned_loop_bounds(p.G.toarray(), s.R.weights.toarray(), u, s.R.rho,
                                        p.ug_pinned, delta)
    WtdPM = np.abs(np.asarray(s.segment.W, float)).T @ pm
    ug = FRi @ (np.asarray(p.ug_pinned, float) * WtdPM) + e_R
    return RoundingBounds(s.index, decimals, delta, r_om, float(np.max(e_flex)),
                          float(np.max(dg)), float(np.max(pm)), r_R, float(np.max(ug)),
                          float(np.max(ug + WtdPM)))


def printed_rounding(plan) -> tuple[RoundingBounds, ...] | None:
    """The :func:`rounding_bounds` of every segment of ``plan`` when its problem is one of
    the paper's cases run with the printed matrices (:attr:`edopt.paper.PaperCase.printed`)
    and m, μ <= :data:`MAX_DENSE`; None otherwise."""
    p = plan.problem
    case = paper_case(p.name)
    if case is None or not case.printed or p.m > MAX_DENSE or p.mu > MAX_DENSE:
        return None
    return tuple(rounding_bounds(p, s) for s in plan.segments)
