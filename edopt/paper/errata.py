"""The paper's errata and gaps, each with its evidence, and the verdicts of the two readings
of Cases 2 and 3 (:data:`READINGS`), from the verifications of the shipped paper problems
and the committed benchmark run (:data:`BENCHMARKS`).  The report index renders them
(:mod:`edopt.report.index`); nothing here runs or designs anything.
"""
from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from .cases import R_WT1, WT2, paper_case, perron_ratio

__all__ = ["errata", "READINGS", "H_VARIANTS", "readings", "BENCHMARKS", "benchmark_row",
           "complexity_numbers"]

#: The committed full benchmark run the complexity erratum quotes (``edopt bench --out``).
BENCHMARKS = Path(__file__).resolve().parents[2] / "reports" / "benchmarks.md"


# ------------------------------------------------------------------ readings
#: The paper's Cases 2 and 3 do not say what happens to R (Case 2 keeps “the communication
#: weights between clusters”, Ω; Case 3 is “based on Case 1”): edopt runs both readings,
#: beside the redesign that is not the paper's setting.  (case, reading, problem name).
READINGS = (
    ("Case 2", "Ω and R kept (edopt's first reading)", "paper-case2"),
    ("Case 2", "Ω kept, R redesigned (edopt's second reading)", "paper-case2-redesign-R"),
    ("Case 2", "Ω and R redesigned (not the paper's setting)", "paper-case2-redesign"),
    ("Case 3", "Ω and R kept (edopt's first reading)", "paper-case3"),
    ("Case 3", "Ω kept, R redesigned (edopt's second reading)", "paper-case3-redesign-R"),
    ("Case 3", "Ω and R redesigned (not the paper's setting)", "paper-case3-redesign"),
)
#: The printed-R failures under edopt's default ℋ (UG 1 pinned) and under ℋ = I:
#: (what, problem with the default, the same with every UG pinned).
H_VARIANTS = (("Case 1 run as printed", "paper-case1-printed", "paper-case1-printed-pin-all"),
              ("Case 3 with R kept (first reading)", "paper-case3", "paper-case3-pin-all"))


def _failed(ver) -> list[str]:
    """The codes of the checks that fail in some segment, in code order."""
    return sorted({c.code for sv in ver.segments for c in sv.checks if not c.passed and not c.ignored})


def _worst(ver, vf: str):
    """The check ``vf`` (a VF code) of the segment where its value is largest."""
    return max((sv.check(vf) for sv in ver.segments), key=lambda c: c.value)


def _worst_ug(ver) -> float:
    """The largest UG output error to the optimum (VF06) over the segments [kW]."""
    return _worst(ver, "VF06").value


def readings(verifications: dict, check_text=None) -> list[list[str]]:
    """Rows ``[case, reading, problem, verdict, failing checks, worst VF01, worst VF06]`` of
    :data:`READINGS` whose problem is among ``verifications`` (name -> Verification).
    ``check_text(check)`` writes a value with its unit (the report's precision rule;
    default: 3 significant digits)."""
    text = check_text or (lambda c: f"{c.value:.3g}")
    rows = []
    for case, reading, name in READINGS:
        v = verifications.get(name)
        if v is not None:
            rows.append([case, reading, f"`{name.removeprefix('paper-')}`",
                         "PASSED" if v.passed else "**FAILED**", ", ".join(_failed(v)) or "-",
                         text(_worst(v, "VF01")), text(_worst(v, "VF06"))])
    return rows


# -------------------------------------------------------------------- errata
def errata(verifications: dict, check_text=None, benchmarks=None) -> list[tuple[str, str]]:
    """The paper's typos and proof gaps, each with its evidence: ``[(title, text)]``.

    ``verifications`` maps problem names to the :class:`~edopt.verify.Verification` of
    the shipped problems in the index; the numbers come from them (an item whose evidence
    is not among them is given without its number).  Empty unless ``paper-case1`` is there
    (the index of the paper's cases).  ``check_text(check)`` writes a check's value with
    its unit (the report's precision rule; default: 2 significant digits and the unit).
    The measured times of the complexity item are read from ``benchmarks`` (default
    :data:`BENCHMARKS`, the committed run; see :func:`complexity_numbers`).
    """
    if "paper-case1" not in verifications:
        return []
    v1 = verifications["paper-case1"]
    vf11 = max((s.check("VF11") for s in v1.segments), key=lambda c: c.value)
    drift = check_text(vf11) if check_text else f"{vf11.value:.1e} kW"
    s1 = v1.plan.segments[0]
    c1 = s1.cert_omega
    out = []
    v4 = verifications.get("paper-case4")
    wt2 = ""
    if v4 is not None:
        seg = v4.plan.segments[1]
        W2rho = np.asarray(seg.target_prices)
        dev = np.abs(seg.omega.weights.toarray() - WT2)
        i, j = np.unravel_index(int(np.argmax(dev)), dev.shape)
        names = v4.problem.subgrid_names
        wt2 = (f" The period's own target is W₂ρ = [{', '.join(f'{x:.4g}' for x in W2rho)}], "
               "exactly the vector the paper prints.")
        wt2_dev = (f"edopt's Lemma design for W₂ρ differs from the printed Ω of eq. (Wt2) by up "
                   f"to {dev.max():.2e} ({names[i]} ← {names[j]}: {seg.omega.weights.toarray()[i, j]:.5f} "
                   f"vs the printed {WT2[i, j]:.4f}), more than the 5e-5 its 4 decimals allow")
        v4p = verifications.get("paper-case4-printed")
        if v4p is not None and v4p.rounding is not None:
            sp_ = v4p.plan.segments[1]
            b = v4p.rounding[1]
            wt2_dev += (f"; run as printed, its certificate residual against W₂ρ is "
                        f"{sp_.cert_omega.residual:.2e}, above the {b.omega_residual:.2e} that "
                        "rounding can explain")
        out.append(("Eq. (Wt2) is not the Lemma's Ω for W₂ρ", wt2_dev + ". The single-in-edge "
                    "rows fix ρ(𝒜)·v_i/v_j, and the ρ(𝒜) each printed entry implies spreads "
                    "beyond rounding: most likely the paper designed it for a target differing "
                    "from its printed W₂ρ in the 4th significant digit."))
    out.append(("Case 4's second period labelled “0 < t ≤ 400 s”",
                "Section V, Case 4 gives Wρ = [0.23, 0.2, 0.55, 0.57, 0.42, 0.47, 0.38, 0.39] "
                "“(0 < t ≤ 400 s)”, the label of the first period; it is the second period's "
                "(400 s ≤ t < 800 s) price vector." + wt2 + " (The first period is also written "
                "“0 < t ≤ 400 s” there and “0 ≤ t < 400 s” everywhere else.)"))
    out.append(("Wrong figure references in Case 3",
                "Case 3 says the power deficit is “well estimated as shown in Fig. 12(b)”, "
                "“allocated to all UGs … as shown in Fig. 12(c)” and balanced “as shown in "
                "Fig. 12(d)” (\\ref{demandMC}); Fig. 12's caption is “Evolution of MC and output "
                "power of each DG under load switching” (panels (a), (b) only). These are Fig. 13 "
                "(\\ref{demandUG}) (b), (c), (d). (The paper's simulation figures are Figs. 8–15 by "
                "their captions' order: 8–9 Case 1, 10–11 Case 2, 12–13 Case 3, 14–15 Case 4.)"))
    out.append(("“eigenvalue” for “eigenvector” in the Lemma",
                "Lemma 5 (\\ref{lemwt}) states “v₁′ is the leading eigenvalue of 𝒜∘Ω associated with ρ(𝒜)”, "
                "and its proof repeats it; v₁′ is a vector (the definition just before the Lemma "
                "names the leading eigenvalue and eigenvector separately): it must read "
                "“leading eigenvector”."))
    out.append(("The estimator's theorem needs balanced intra-cluster digraphs",
                "The proof of Theorem 3 (\\ref{TH21}) uses 𝒬ᵀ L χ = 0, i.e. 1ᵀ L_j = 0 for every "
                "cluster: each intra-cluster digraph must be balanced (in-degree = out-degree). "
                "Assumption 1 asks only “directed and connected”. Without balance the invariant "
                "𝒬ᵀ(χ − ΔP) + P_M drifts and P_M converges to a wrong value, so that subgrid does "
                "not balance (edopt's `validate` reports it and `simulate` warns). The paper's "
                "complete digraph on 4 agents is balanced, so its cases are unaffected: VF11 "
                f"(the invariant's drift) is {drift} "
                "in Case 1."))
    out.append(("The Remark on when (sle) is determined",
                "The Remark after Lemma 5 says (sle) is determined iff v₁′ has distinct entries. "
                "Each unknown ω_ij appears in row i only, so (sle) is determined iff every row has "
                f"exactly one in-edge (|E| = m), whatever v₁′ is: the paper's 𝒜 gives "
                f"{c1.unknowns} unknowns for {c1.equations} equations (rank {c1.rank}), "
                "underdetermined, and the Remark's test on Wρ (which has repeated entries) "
                "happens to agree here only by coincidence of the two criteria."))
    ratio = perron_ratio(R_WT1, v1.problem.G.toarray())
    u = np.asarray(s1.ug_target, float)
    out.append(("The printed R cannot come from the paper's own data",
                f"On the ring G the printed R of eq. (Wt1) makes (G∘R)'s Perron vector "
                f"{' : '.join(f'{x:.4g}' for x in ratio)} = W's last row (SG8: 0.3, 0.5, 0.2), "
                "with ρ(G∘R) = (0.6·2.5·0.6667)^(1/3) = 1.0000167 (the rounded 0.6667); the Lemma "
                "needs the UG targets Wᵀ P_M*, here "
                f"[{', '.join(f'{x:.1f}' for x in u)}] kW (ratio "
                f"{' : '.join(f'{x:.3g}' for x in 10 * u / u.sum())}). Run as printed "
                "(`case1-printed`) the UG outputs miss the optimum by "
                + (f"{verifications['paper-case1-printed'].segments[0].check('VF06').value:.4g} kW"
                   if "paper-case1-printed" in verifications else "hundreds of kW") + "."))
    h = _h_text(verifications)
    if h:
        out.append(("The sizes of the printed-R failures depend on ℋ, which the paper never gives", h))
    v2 = verifications.get("paper-case2")
    if v2 is not None:
        c = max((s.check("VF14") for s in v2.segments), key=lambda c: c.value)
        out.append(("Containment (Table I) is not a property of the scheme",
                    "Table I credits the scheme with “containment control” and the Conclusion says "
                    "each subgrid's price is a convex combination of the UG prices. W_jρ is one by "
                    "construction, so the optimum satisfies it; the scheme does only when Ω's "
                    "Perron vector is this segment's Wρ. In Case 2 with Case 1's Ω kept, as the "
                    "paper states (either reading of R: λ does not involve R), "
                    f"VF14 = {c.value:.3g} $/kWh ({c.where}): an MC outside "
                    "every convex combination of the prices."))
    out += _proof_errata(v1, c1)
    out.append(("Tables I and II, row by row", _tables_text(verifications)))
    out.append(("Section IV's complexity bounds hold, far from tight",
                _complexity_text(benchmarks, (c1.equations, c1.unknowns))))
    out.append(("Smaller slips",
                "Problem 2 mixes its indices (w_ik P_M,j and Σ_i w_ik P_M,j for w_jk P_M,j and "
                "Σ_j w_jk P_M,j); Theorem 2's proof concludes “(𝒜 − B) is Hurwitz” for (A − B) "
                "and calls F “positive” for “a nonsingular M-matrix”."))
    return out


def _h_text(verifications: dict) -> str:
    """Erratum: the printed-R failures' sizes under ℋ = UG 1 only and ℋ = I (:data:`H_VARIANTS`)."""
    parts = []
    for what, base, every in H_VARIANTS:
        if base in verifications and every in verifications:
            a, b = _worst_ug(verifications[base]), _worst_ug(verifications[every])
            parts.append(f"{what} misses the UG optimum by {a:.4g} kW with ℋ pinning UG 1 "
                         f"(`{base.removeprefix('paper-')}`) and by {b:.4g} kW with ℋ = I "
                         f"(`{every.removeprefix('paper-')}`)")
    if not parts:
        return ""
    return ("The UGs are pinned through ℋ = diag(h_kk) of eq. (ci2), which Section V never gives; "
            "edopt's default pins UG 1 only. With one UG pinned, the UG outputs settle on the "
            "Perron direction of G∘R scaled by the pinned UG's reference (with the printed R, the "
            "ratio 3 : 5 : 2 exactly); with more pinned each UG is also pulled towards its own "
            "reference Wᵀ_k P_M. The failures remain under ℋ = I; their sizes depend on ℋ (VF06, "
            "the worst segment): " + "; ".join(parts) + ".")


def _proof_errata(v1, c1) -> list[tuple[str, str]]:
    """Errata in the statements and proofs of Lemma 1, Lemma 5 and Theorem 2."""
    multi = int(np.sum(np.asarray((v1.problem.A != 0).sum(axis=1)).ravel() > 1))
    p = v1.problem
    pinned = ", ".join(n for n, b in zip(p.subgrid_names, p.pinned) if b)
    return [
        ("Lemma 1 (Farkas) ends with the wrong inequality",
         "Lemma 1 (\\ref{lemeq}) reads: exactly one of (1) Θx = φ with x > 0, (2) Θᵀy ≥ 0 and "
         "yᵀφ ≥ 0 holds. Alternative (2) holds for every Θ and φ with y = 0, so as written the "
         "first could never hold. Farkas' lemma (the cited 1951 result) is: exactly "
         "one of Θx = φ with x ≥ 0, or Θᵀy ≥ 0 with yᵀφ < 0 (with x > 0 strict the alternative "
         "is a different one). The proof of Lemma 5 uses it only for a non-negative solution of "
         "(sle), which each row gives directly (its coefficients v_j are positive)."),
        ("Lemma 5's proof: each unknown is in one equation, not each equation one unknown",
         "The proof of Lemma 5 (\\ref{lemwt}) derives that each column of M̂ has one non-zero "
         "entry, and concludes “each linear equation only has one unknown variable”. One "
         "non-zero per column means each unknown ω_ij appears in one equation (row i); row i "
         "has as many unknowns as receiver i has in-edges. In the paper's 𝒜, "
         f"{multi} of the {c1.equations} rows have two in-edges ({c1.unknowns} unknowns for "
         f"{c1.equations} equations, rank {c1.rank}). The conclusion the proof needs, a "
         "non-negative solution, still holds row by row."),
        ("Theorem 2's proof holds for one pinned cluster only, and mismatches Lemma 3's signs",
         "The proof of Theorem 2 (\\ref{TH1}) writes F = Ã + ρ(𝒜)bbᵀ = −ρ(𝒜)(A − B). With "
         "Ã = −ρ(𝒜)A this needs B = bbᵀ; B = diag(b) is bbᵀ only when at most one b_j is 1, "
         "i.e. one pinned cluster (b is never defined; the paper's cases pin "
         f"{pinned} only). Lemma 3 (\\ref{{Mm}}), which the proof applies to this "
         "rank-one term, assumes x ≤ 0 and y ≤ 0, while the term used has x = ρ(𝒜)b ≥ 0, "
         "y = b ≥ 0 (the product is the same as for −x, −y, so the step survives with the "
         "signs flipped). The conclusion, A − B Hurwitz, holds for any pinning B ≠ 0 (edopt "
         "certifies it directly; the sensitivity sweep's `pinned` axis pins SG1 + SG5 and "
         "Case 1 passes there, reports/sensitivity), but not by this proof."),
        ("The panels of Figs. 9, 11, 13 and 15: captions and text disagree",
         "The captions list “total estimated power mismatch, exchange power, and supply-demand "
         "balance of each subgrid and the output power of each UG”: (a) χ, (b) P_M, (c) "
         "balance, (d) UG outputs. The text of Cases 2–4 uses (c) for the UG allocation and "
         "(d) for the balance, and Case 1's text cites (c) for the power the VPP provides. "
         "edopt follows the text of Case 4 (the only case citing all four): (a) χ, (b) P_M, "
         "(c) UG outputs, (d) balance (edopt.paper.PAPER_FIGURE_PANELS)."),
    ]


def _passes(verifications: dict, codes) -> tuple[list[str], list[str]]:
    """The paper problems (short names, sorted) where every check of ``codes`` passes / fails;
    the runs with the printed matrices are left out (their deviations are set against
    rounding in their own reports)."""
    ok, bad = [], []
    for name, v in sorted(verifications.items()):
        case = paper_case(name)
        if name.startswith("paper-") and not (case is not None and case.printed):
            good = all(c.passed for sv in v.segments for c in sv.checks if c.code in codes)
            (ok if good else bad).append(f"`{name.removeprefix('paper-')}`")
    return ok, bad


def _tables_text(verifications: dict) -> str:
    """Erratum: a verdict for every row of Tables I and II (the paper's column)."""
    def where(codes):
        ok, bad = _passes(verifications, codes)
        return (f"passes in {', '.join(ok) or 'none'}; fails in {', '.join(bad) or 'none'}")
    return (
        "Each ✓/✗ of the paper's column, with the check that decides it (the other columns, "
        "the cited methods, are not checkable: edopt does not implement them; the runs with "
        "the printed matrices are judged against rounding in their own reports and left out "
        "here). Table I: “Multiconsensus control” ✓: holds where Ω is designed for the "
        "segment's Wρ, refuted where it is kept after a price change (VF01, every agent's MC "
        f"against its cluster's W_jρ: {where(('VF01',))}). “Consensus control” ✓: holds "
        "wherever VF01 passes (it bounds every MC's distance to its cluster's value, so the "
        "agents of a cluster agree); where VF01 fails edopt has no check of the spread within "
        "a cluster alone, so it is not decided there. “Containment control” ✓: "
        "refuted as a property of the scheme (VF14, the item above). “Prescribed steady "
        "state” ✓: holds where Ω and R are designed for the segment's targets, refuted where "
        "they are kept or printed (VF02, VF03, VF06, the optimum the VPP prescribes: "
        f"{where(('VF02', 'VF03', 'VF06'))}). Table II: “Multiple UGs” ✓ and “Multiple "
        "subgrids” ✓: hold (three UGs and eight subgrids; VF04, every subgrid balanced: "
        f"{where(('VF04',))}). “Differential demand between subgrids” ✓: holds, though the "
        "paper's cases with edopt's loads do not exercise it (every subgrid has the same bus "
        "loads); the sensitivity sweep's `load_scale` axis draws one factor per subgrid and "
        "Case 1 passes in every scenario (reports/sensitivity). “Switching communication "
        "topology” ✗: the paper claims no support, so nothing to refute; edopt's link-failure "
        "runs (reports/links) show the claims survive a link failure only if the weights are "
        "re-solved (rules `local`, `redesign`).")


# ------------------------------------------------------- committed benchmarks
def benchmark_row(text: str, group: str, size: int, method: str) -> tuple[float, str]:
    """``(time [s], notes)`` of one row of a ``edopt bench`` Markdown table.

    Raises
    ------
    KeyError
        No row has this group, size and method (the message names all three).
    """
    for line in text.splitlines():
        cells = line.strip().strip("|").split("|")
        if len(cells) < 7:
            continue
        g, n, m, t = (c.strip() for c in cells[:4])
        if (g, n, m) == (group, str(size), method):
            return float(t), "|".join(cells[6:]).strip()
    raise KeyError(f"benchmarks: no row ({group!r}, size {size}, {method!r})")


def complexity_numbers(path=None) -> dict[str, float]:
    """The numbers the complexity erratum quotes, read from a benchmark report.

    ``path``: an ``edopt bench --out`` Markdown file (default :data:`BENCHMARKS`).  Keys:
    ``pinv_500``, ``pinv_1000`` [s], ``peak_500``, ``peak_1000`` [MiB] (the paper's
    route, eq. (Wm)), ``exponent`` (log₂ of their time ratio), ``closed_500``,
    ``closed_1000`` [s] (the row closed form), ``cert_1e6`` [s] and ``edges_1e6`` (the
    design with its certificate at m = 10⁶), ``krylov_90003`` [s] (exact propagation of
    90 003 states over the horizon).  Raises :class:`FileNotFoundError` without the file
    and :class:`KeyError` naming a missing row.
    """
    text = Path(path or BENCHMARKS).read_text()
    w = "weights: min-norm Ω"
    row = lambda g, n, m: benchmark_row(text, g, n, m)  # noqa: E731
    out = {}
    for n in (500, 1000):
        out[f"pinv_{n}"], notes = row(w, n, "paper pinv (eq. Wm, dense)")
        out[f"peak_{n}"] = float(re.search(r"peak ([0-9.]+) MiB", notes).group(1))
        out[f"closed_{n}"] = row(w, n, "edopt closed form (sparse)")[0]
    out["exponent"] = math.log2(out["pinv_1000"] / out["pinv_500"])
    out["cert_1e6"] = row("weights: min-norm design + certificate", 1000000, "edopt")[0]
    notes = row("weights: ρ(𝒜) (power iteration, CW bracket)", 1000000, "one sparse mat-vec")[1]
    out["edges_1e6"] = int(re.search(r"\|E\| = ([0-9]+)", notes).group(1))
    out["krylov_90003"] = row("simulation over the horizon", 90003,
                              "edopt exact propagation (krylov)")[0]
    return out


def _complexity_text(path, shape) -> str:
    """Erratum: Section IV's O(n_m²), O(m³) and O(n_m³) are upper bounds; measured.

    ``shape``: M̂'s (rows, columns) = (m, |E|) for the paper's 𝒜 (from its certificate).
    """
    head = ("Section IV puts building (sle) at O(n_m²), solving it by eq. (Wm) at O(m³) and the "
            "dynamics at O(n_m³). These are upper bounds, and nothing measured contradicts them; "
            "they are far from tight. M̂ (M = v₁′ᵀ ⊗ I_m with the columns of the non-edges "
            "deleted) is m × |E|, {} × {} for the paper's 𝒜.".format(*shape))
    try:
        b = complexity_numbers(path)
    except FileNotFoundError:
        return head + " (The measured times are in reports/benchmarks.md, not found here.)"
    m = 1000
    return head + (
        f" Built literally (edopt.design.lemma), the route first forms the dense Kronecker M, "
        f"m × m² (8m³ bytes: {8 * m ** 3 / 2 ** 20:.0f} MiB at m = {m}), then deletes columns; "
        f"with the pseudo-inverse of M̂ it is measured (reports/benchmarks.md, committed full run) "
        f"at {b['pinv_500']:.3g} s and {b['peak_500']:.0f} MiB peak for m = 500, {b['pinv_1000']:.3g} s "
        f"and {b['peak_1000']:.0f} MiB for m = 1000 (×{b['pinv_1000'] / b['pinv_500']:.3g} for ×2: "
        f"a growth exponent of {b['exponent']:.2g}, consistent with the paper's O(m³) at these "
        "sizes). (sle) separates by rows, so the same minimum-norm Ω is a closed form in "
        f"O(|E|): {b['closed_500'] * 1e3:.3g} ms at m = 500, {b['closed_1000'] * 1e3:.3g} ms at "
        f"m = 1000, {b['cert_1e6']:.3g} s with its certificate at m = 10⁶ ({b['edges_1e6']} "
        "edges). A step of the linear loop costs O(nnz), within the O(n_m³) bound: edopt's exact "
        f"(Krylov) propagation takes 90 003 states over 1200 s in {b['krylov_90003']:.3g} s.")
