"""What the paper prints and claims, as data: its weight matrices (eqs. (Wt1), (Wt2),
(Wt3)), its claim for each case quoted, what edopt ran for it and the report notes.

Keyed by the shipped problems' names (``[problem] name`` in problems/paper/*.toml and
problems/limits/*.toml); :func:`paper_case` is the only lookup.  Reports render these; no
report code tests names.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["WT1", "WT2", "WT3", "R_WT1", "PaperCase", "ClaimPart", "paper_case", "printed_omega",
           "printed_R", "perron_ratio", "PRINTED_DECIMALS", "PAPER_FIGURE_PANELS"]

#: The paper prints its matrices to 4 decimals: a deviation up to half a unit of the last
#: place (5e-5) is rounding.
PRINTED_DECIMALS = 4

WT1 = np.array([[0, 0, 0.4651, 0, 0, 0, 0, 0], [0.1395, 0, 0, 0.4186, 0, 0, 0, 0],
                [0, 0, 0, 0.9660, 0, 0, 0.6440, 0], [0, 0, 0, 0, 0, 0, 0, 2.0930],
                [5.5813, 0, 0, 0, 0, 0, 0, 0], [0, 0.3283, 0, 0, 1.3133, 0, 0, 0],
                [0, 0, 0, 0, 0.5581, 0, 0, 0.2791], [0, 0, 0, 0, 0, 0.6977, 0, 0]])
WT2 = np.array([[0, 0, 0.5833, 0, 0, 0, 0, 0], [0.1698, 0, 0, 0.421, 0, 0, 0, 0],
                [0, 0, 0, 0.9323, 0, 0, 0.6214, 0], [0, 0, 0, 0, 0, 0, 0, 2.0393],
                [2.5486, 0, 0, 0, 0, 0, 0, 0], [0, 0.6059, 0, 0, 1.2728, 0, 0, 0],
                [0, 0, 0, 0, 0.6778, 0, 0, 0.6294], [0, 0, 0, 0, 0, 1.158, 0, 0]])
WT3 = np.array([[0, 0, 1.3953, 0, 0, 0, 0, 0], [0.6977, 0, 0, 0.6977, 0, 0, 0, 0],
                [0, 0, 0, 0.6977, 0, 0, 0.6977, 0], [0, 0, 0, 0, 0, 0, 0, 1.3953],
                [1.3953, 0, 0, 0, 0, 0, 0, 0], [0, 0.6977, 0, 0, 0.6977, 0, 0, 0],
                [0, 0, 0, 0, 0.6977, 0, 0, 0.6977], [0, 0, 0, 0, 0, 1.3953, 0, 0]])
R_WT1 = np.array([[0, 0.6, 0], [0, 0, 2.5], [0.6667, 0, 0]])

#: edopt's figure -> the panel of the paper's figure pair (first, second) it mirrors.  The
#: second figure's panels follow the paper's Case 4 text: (a) χ, (b) P_M, (c) UG outputs,
#: (d) balance.  (g) has no counterpart.
PAPER_FIGURE_PANELS = {"fig_a_mc": (0, "a"), "fig_b_power": (0, "b"), "fig_c_chi": (1, "a"),
                       "fig_d_pm": (1, "b"), "fig_f_ug": (1, "c"), "fig_e_balance": (1, "d")}


@dataclass(frozen=True)
class ClaimPart:
    """One assertion of the paper for a case, and the checks that decide it."""

    text: str
    codes: tuple[str, ...]


#: The assertions every case makes (Problem 1, Problem 2, Table I's containment).
PARTS = (
    ClaimPart("MCs reach the multi-consensus W_jρ (Problem 1, (P1.1))", ("VF01",)),
    ClaimPart("each MC is a convex combination of the UG prices (Table I, 'containment "
              "control'; Conclusion)", ("VF14",)),
    ClaimPart("DG outputs settle at the optimum", ("VF02",)),
    ClaimPart("the estimated mismatch χ converges to 0 (Theorem 3)", ("VF07",)),
    ClaimPart("P_M converges to each subgrid's power mismatch (Problem 1, (P1.2))", ("VF03",)),
    ClaimPart("supply and demand balance in every subgrid", ("VF04",)),
    ClaimPart("the UGs supply P_M in the predetermined ratio W (Problem 2)", ("VF05", "VF06")),
)

DEFAULTS_NOTE = ("Data the paper does not publish are edopt's documented defaults (README, "
                 "'Where the paper is silent'): DG costs, bus loads, K1 = K2 = 1, ℋ pins UG 1 "
                 "only, Case 3's load steps, the initial state. Which checks pass depends on them "
                 "only through magnitudes, with one exception stated where it applies: the MC "
                 "failure of `fixed` weights after a price change does not depend on them at "
                 "all (λ's steady state involves only 𝒜, Ω, B and Wρ), while the sizes of the "
                 "P_M and UG errors do (they scale with the DG data and the loads).")
LIMIT_FREE_NOTE = ("Generator limits: none, as in the paper's model (p_min = −∞, p_max = +∞); "
                   "the same case with edopt's limits p_min = 0, p_max = 120 kW is in "
                   "problems/limits/ with its own report.")
R_NOTE = ("The paper's R makes (G∘R)'s Perron vector the ratio 3 : 5 : 2 (W's last row, SG8), "
          "not Wᵀ P_M* at this segment's optimum; edopt designs R from Wᵀ P_M*.")
R_EDOPT = ("R is edopt's: designed by the Lemma for the UG targets Wᵀ P_M* of the optimum "
           "(the paper prints one R, eq. (Wt1), which cannot come from these targets: it fixes "
           "the ratio 3 : 5 : 2; the run with the printed R is `case1-printed`).")

_FIG = {1: ("Fig. 8", "Fig. 9"), 2: ("Fig. 10", "Fig. 11"), 3: ("Fig. 12", "Fig. 13"),
        4: ("Fig. 14", "Fig. 15")}

_CLAIM1 = ("“MCs of each group of DGs can converge to the desired value as shown in Fig. 8(a), "
           "resulting in stable output power as shown in Fig. 8(b) … the estimated values of the "
           "average power mismatch for each group ultimately converge to 0 … The communication "
           "weights calculated by Lemma 5 can result in the precise allocation of VPP power to "
           "UGs and ensure a balance between supply and demand of power in each subgrid” "
           "(Section V, Case 1; Ω and R of eq. (Wt1)).")
_CLAIM2 = ("“At this point, the communication weights between clusters are the same as in Case 1 … "
           "under the same communication weight, MC can converge to a tiered electricity price as "
           "shown in Fig. 10(a), resulting in stable output power … Meanwhile, the power mismatch "
           "can be estimated well and allocated among UGs as expected, ensuring a balance between "
           "supply and demand of power for each subgrid” (Section V, Case 2).")
_CLAIM3 = ("“Based on Case 1 … the consensus states of MCs … as well as the stability of the output "
           "power of each DG … are not be affected by the change in load power … The power deficit "
           "in each subgrid can still be well estimated … and successfully allocated to all UGs "
           "according to the predetermined ratio …, ensuring a balance between power supply and "
           "demand in each subgrid” (Section V, Case 3).")
_CLAIM4 = ("“By Lemma 5, the communication weight matrices used for each time period are shown in "
           "(Wt1) (0 ≤ t < 400 s), (Wt2) (400 s ≤ t < 800 s), and (Wt3) (800 s ≤ t ≤ 1200 s) … all "
           "MCs of DGs can achieve the expected leader-follower cluster consensus … the power "
           "deficit of each subgrid is evenly distributed among UGs according to a predetermined "
           "ratio … the supply and demand balance of power in each subgrid can be maintained well” "
           "(Section V, Case 4).")


@dataclass(frozen=True, eq=False)
class PaperCase:
    """One of the paper's cases as edopt runs it.

    Attributes
    ----------
    omega, R : tuple
        The printed Ω / R per segment (None where none is printed for that segment).
    claim : str
        The paper's claim for this case, quoted.
    ran : str
        What edopt ran, in one paragraph (where it differs from the paper, why).
    figures : tuple of str
        The paper's figures for this case (first: MC and DG outputs; second: χ, P_M, UG
        outputs, balance); see :data:`PAPER_FIGURE_PANELS`.
    printed : bool
        The matrices in force are the printed ones (rounded to :data:`PRINTED_DECIMALS`):
        the report separates rounding-level deviations from structural ones.
    refuted_note : str
        Why the claim fails where it does (rendered with the verdict when a part fails).
    """

    omega: tuple
    R: tuple = (R_WT1,)
    claim: str = ""
    ran: str = ""
    figures: tuple[str, ...] = ()
    printed: bool = False
    refuted_note: str = ""
    notes: tuple[str, ...] = (DEFAULTS_NOTE,)
    R_note: str = R_NOTE
    parts: tuple[ClaimPart, ...] = PARTS

    def printed_omega(self, segment: int):
        return self.omega[segment] if segment < len(self.omega) else None

    def printed_R(self, segment: int):
        return self.R[segment] if segment < len(self.R) else None


_FIXED2 = ("With Case 1's Ω kept, λ_F's steady state solves (I + B − (𝒜∘Ω)/ρ(𝒜))λ = B Wρ: "
           "only SG1 is pinned, so every MC follows Case 1's Perron direction scaled by SG1's new "
           "target, not the new W_jρ. The UG allocation fails twice over: R was designed for "
           "Case 1's targets, and P_M itself is wrong.")
_FIXED3 = ("The MCs and P_M are right (the prices did not change, so Case 1's Ω still has the "
           "right Perron vector); R was designed for Case 1's UG targets Wᵀ P_M*, which the load "
           "step changes (every P_M,j grows by the same step, so Wᵀ P_M* changes direction).")
_KEEP_OMEGA2 = ("With Case 1's Ω kept the MCs and P_M fail exactly as in `case2` (λ's steady "
                "state involves only 𝒜, Ω, B and Wρ, not R); R is designed for this period's "
                "Wᵀ P_M*, so the UG error left is what the wrong P_M carries into the UG "
                "references.")
_H_NOTE = ("The paper never gives ℋ (the UG pinning matrix of eq. (ci2)); the failure remains, "
           "its size depends on ℋ (see the index's errata).")
_PRINTED = ("The printed matrices are rounded to 4 decimals: each deviation below is set "
            "against the size that rounding can explain (|δω| <= 5e-5 on every edge); what "
            "exceeds it is structural.")

_CASES = {
    "paper-case1": PaperCase(
        (WT1,), claim=_CLAIM1, figures=_FIG[1],
        ran="Case 1 as printed (𝒜, G, B, W of eq. (W1), ρ = [0.1, 0.4, 0.8]) with Ω designed by "
            "the Lemma with eq. (Wm) (it reproduces eq. (Wt1) to its 4 printed decimals). " + R_EDOPT
            + " So 'Case 1 reaches the optimum' below holds with edopt's R, not the paper's."),
    "paper-case1-printed": PaperCase(
        (WT1,), claim=_CLAIM1, figures=_FIG[1], printed=True,
        ran="Case 1 run as printed: Ω and R of eq. (Wt1), exactly as printed (explicit in the "
            "file), nothing designed by edopt. " + _PRINTED,
        refuted_note="The printed R fixes the UG ratio 3 : 5 : 2, not Wᵀ P_M*: UG 1 (pinned) "
                     "follows its reference and UGs 2 and 3 follow it in that ratio, so the UGs "
                     "do not supply what the subgrids draw. That is not rounding."),
    "paper-case1-printed-pin-all": PaperCase(
        (WT1,), claim=_CLAIM1, figures=_FIG[1], printed=True,
        ran="Case 1 run as printed (Ω and R of eq. (Wt1), explicit in the file) with every UG "
            "pinned (ℋ = I) instead of edopt's default (ℋ pins UG 1 only, `case1-printed`). "
            + _H_NOTE + " " + _PRINTED,
        refuted_note="The printed R fixes the UG ratio 3 : 5 : 2, not Wᵀ P_M*; with every UG "
                     "pinned each UG is also pulled towards its own reference Wᵀ_k P_M, so the "
                     "UG error is smaller than with UG 1 pinned alone, but it does not vanish. "
                     "That is not rounding."),
    "paper-case1-fastest": PaperCase(
        (WT1,), claim=_CLAIM1, figures=_FIG[1],
        ran="Not the paper's design: Case 1 with Ω and R by edopt's objective `fastest` (issue "
            "17), the largest rate K1·(−abscissa) of (𝒜∘Ω)/ρ − I − B over every Ω with "
            "(𝒜∘Ω)v = ρv and 0.03 <= ω (edopt.design.fastest, certified optimal by its Collatz–Wielandt "
            "bound), to show how much faster the same scheme settles than with the min-norm "
            "weights of eq. (Wm) (`case1`). The paper's printed Ω is shown beside it for "
            "comparison, not as a target. " + R_EDOPT),
    "paper-case2": PaperCase(
        (WT1, WT1, WT1), claim=_CLAIM2, figures=_FIG[2], refuted_note=_FIXED2,
        ran="Case 2: the tiered prices at 400 s and 800 s with Case 1's weights kept (event rule "
            "`fixed`; Ω of eq. (Wt1), R edopt's for Case 1's targets). The paper states that the "
            "weights between clusters (Ω) are those of Case 1 and says nothing of R: keeping R "
            "as well is edopt's first reading; the second (`case2-redesign-R`) keeps Ω and "
            "redesigns R for each period's targets. The `case2-redesign` variant redesigns both "
            "at each price change."),
    "paper-case2-redesign-R": PaperCase(
        (WT1, WT1, WT1), claim=_CLAIM2, figures=_FIG[2], refuted_note=_KEEP_OMEGA2,
        ran="Case 2, edopt's second reading: the tiered prices at 400 s and 800 s with Case 1's Ω "
            "of eq. (Wt1) kept, as the paper states (“the communication weights between clusters "
            "are the same as in Case 1”), and R redesigned by the Lemma for each period's UG "
            "targets Wᵀ P_M* (event rule `keep-omega`), since the paper says nothing of R. The "
            "first reading, R kept as well, is `case2`."),
    "paper-case2-redesign": PaperCase(
        (WT1, None, None), claim=_CLAIM2, figures=_FIG[2],
        ran="Not the paper's setting: Case 2's prices with Ω and R redesigned by the Lemma at "
            "each price change (event rule `redesign`), to show what the claim needs."),
    "paper-case3": PaperCase(
        (WT1, WT1, WT1), claim=_CLAIM3, figures=_FIG[3], refuted_note=_FIXED3,
        ran="Case 3 'based on Case 1': every bus load ×1.2 at 400 s and ×0.9 of the original "
            "from 800 s (the paper gives no sizes: edopt's choice), Case 1's Ω and R kept "
            "(rule `fixed`). The paper says only “based on Case 1”: keeping Ω and R is edopt's "
            "first reading; the second (`case3-redesign-R`) keeps Ω and redesigns R. The "
            "failure below is on the UG allocation only, which R decides: with Case "
            "1's Ω the MCs and P_M are right (`case3-redesign` redesigns both and passes). A load "
            "step reaches the estimator by edopt's local injection."),
    "paper-case3-redesign-R": PaperCase(
        (WT1, WT1, WT1), claim=_CLAIM3, figures=_FIG[3],
        ran="Case 3, edopt's second reading of “based on Case 1”: the load steps of `case3` with "
            "Case 1's Ω kept and R redesigned by the Lemma for each step's UG targets Wᵀ P_M* "
            "(event rule `keep-omega`). The prices do not change, so the kept Ω is the one a "
            "redesign gives: whether Case 3 passes depends on R alone (the first reading, R kept "
            "as well, is `case3`)."),
    "paper-case3-pin-all": PaperCase(
        (WT1, WT1, WT1), claim=_CLAIM3, figures=_FIG[3], refuted_note=_FIXED3,
        ran="Case 3, edopt's first reading (Case 1's Ω and R kept, rule `fixed`), with every UG "
            "pinned (ℋ = I) instead of edopt's default (ℋ pins UG 1 only, `case3`). " + _H_NOTE),
    "paper-case3-redesign": PaperCase(
        (WT1, None, None), claim=_CLAIM3, figures=_FIG[3],
        ran="Not the paper's setting: Case 3's load steps with Ω and R redesigned at each step "
            "(rule `redesign`)."),
    "paper-case4": PaperCase(
        (WT1, WT2, WT3), claim=_CLAIM4, figures=_FIG[4],
        ran="Case 4: W of eq. (WW) at 0, 400 and 800 s, Ω redesigned by the Lemma for each "
            "period (reproducing eqs. (Wt1) and (Wt3) to their printed decimals, (Wt2) not: see "
            "the Ω tables). R is edopt's interpretation: the paper prints no R for 400–1200 s, "
            "so edopt redesigns R for each period's Wᵀ P_M* as well (rule `redesign`)."),
    "paper-case4-printed": PaperCase(
        (WT1, WT2, WT3), claim=_CLAIM4, figures=_FIG[4], printed=True,
        ran="Case 4 run as printed: Ω of eqs. (Wt1), (Wt2), (Wt3) at 0, 400 and 800 s (events "
            "with rule `explicit`) and the printed R of eq. (Wt1) throughout, as the paper prints "
            "no other R. " + _PRINTED,
        refuted_note="Ω of eq. (Wt2) misses W₂ρ by more than rounding (it was designed for a "
                     "slightly different target), and the printed R fixes the UG ratio 3 : 5 : 2 "
                     "in every period, whatever W is: the UG allocation is structurally wrong."),
}
_LIMITED = ("This is not the paper's model: the paper has no generator limits. It is paper "
            "Case {n} with edopt's limits p_min = 0, p_max = 120 kW on every DG (its report in "
            "reports/paper/ is the limit-free one); the limits change the transients (DGs "
            "saturate in the start-up transient) and, where outputs stay at a limit, the numbers.")
for _n, _stem in ((1, "case1"), (2, "case2"), (3, "case3"), (4, "case4")):
    _c = _CASES[f"paper-{_stem}"]
    _CASES[f"limits-{_stem}-limited"] = PaperCase(
        _c.omega, claim=_c.claim, figures=_c.figures, refuted_note=_c.refuted_note,
        ran=_LIMITED.format(n=_n) + " " + _c.ran, notes=(DEFAULTS_NOTE,))
for _k, _c in list(_CASES.items()):
    if _k.startswith("paper-"):
        _CASES[_k] = PaperCase(_c.omega, claim=_c.claim, ran=_c.ran, figures=_c.figures,
                               printed=_c.printed, refuted_note=_c.refuted_note,
                               notes=(DEFAULTS_NOTE, LIMIT_FREE_NOTE))


def paper_case(problem_name: str) -> PaperCase | None:
    """The paper's data for a shipped paper problem, or None for any other problem."""
    return _CASES.get(problem_name)


def printed_omega(problem_name: str, segment: int):
    """The Ω the paper prints for this case and segment, or None."""
    c = paper_case(problem_name)
    return None if c is None else c.printed_omega(segment)


def printed_R(problem_name: str, segment: int):
    """The paper prints one R (eq. (Wt1)), for Case 1's data."""
    c = paper_case(problem_name)
    return None if c is None else c.printed_R(segment)


# ------------------------------------------------------------ printed R
def perron_ratio(R, G) -> np.ndarray:
    """The Perron vector of G∘R, scaled to sum 10 (the UG ratio a weight matrix R fixes)."""
    ev, V = np.linalg.eig(np.asarray(G, float) * np.asarray(R, float))
    x = np.abs(V[:, int(np.argmax(ev.real))].real)
    return 10 * x / x.sum()
