"""Verification reports: ``verification.json``, ``report.md``, a self-contained
``report.html`` (figures embedded) and the figures beside them (PNG, SVG or PDF).

Figures mirror the paper's simulation figures (Figs. 8–15 by their captions: two per
case, the first with (a) MCs and (b) DG outputs, the second with (a) χ, (b) P_M, (c) UG
outputs, (d) balance) for every case: (a) MC of every DG with the targets W_jρ dashed,
(b) DG outputs, (c) estimated mismatch χ, (d) exchange power P_M per subgrid, (e) each
subgrid's supply–demand balance, (f) UG outputs, plus (g) the error to the centralized
optimum over time on a log scale.  Limits are drawn dashed wherever they exist.

The committed reports regenerate byte for byte: every printed number is rounded (3
significant digits in the text, 6 in ``verification.json``); a check value more than
:data:`NOISE_FACTOR` below its tolerance is arithmetic noise and is written as that bound
(``"bound": true`` in the JSON, "< x" in the text) without a ``where``; the worst check
breaks ties by the lowest code, then the earliest segment (:meth:`Verification.worst`);
the figures carry no dates or versions (``metadata``) and a fixed ``svg.hashsalt``.
"""
from __future__ import annotations

import base64
import html
import json
import re
from pathlib import Path

import numpy as np

from ..verify.checks import CHECKS
from ..errors import OptionError
from .figures import FIGURES, FORMATS, figure_notes, figures
from ..model.io import to_jsonable, write_atomic
from ..paper import PAPER_FIGURE_PANELS, errata, paper_case, rounding_bounds
from ..verify.verification import Verification

__all__ = ["write_report", "write_index", "verdict_sentence", "FIGURES", "FORMATS",
           "NOISE_FACTOR"]

#: A check value below NOISE_FACTOR × its tolerance is reported as that bound.
NOISE_FACTOR = 1e-3


def _fmt(x) -> str:
    if isinstance(x, (bool, np.bool_)):
        return str(bool(x))
    if x is None:
        return "-"
    x = float(x)
    if not np.isfinite(x):
        return "∞" if x > 0 else ("-∞" if x < 0 else "nan")
    if x == 0:
        return "0"
    return f"{x:.3g}" if 1e-3 <= abs(x) < 1e5 else f"{x:.2e}"


def _floor_of(tol) -> float | None:
    return tol * NOISE_FACTOR if tol is not None and np.isfinite(tol) and tol > 0 else None


def _noise(value, tol) -> bool:
    """True when ``value`` is arithmetic noise: finite, non-zero, below NOISE_FACTOR × tol."""
    f = _floor_of(tol)
    return f is not None and np.isfinite(value) and 0 < abs(value) < f


def _val(value, tol, unit="") -> str:
    """A check value as printed: its 3-digit rounding, or "< bound" at the noise level."""
    u = f" {unit}" if unit else ""
    if _noise(value, tol):
        return f"< {_floor_of(tol):.0e}{u}"
    return _fmt(value) + u


def _cval(c) -> str:
    """A Check's value as printed (VF08's time is never floored)."""
    tol = c.tolerance if CHECKS[c.code].tolerance is not None else None
    return _val(c.value, tol, CHECKS[c.code].unit)


def _is_noise_check(c) -> bool:
    return CHECKS[c.code].tolerance is not None and _noise(c.value, c.tolerance)


def _where(c) -> str:
    return "" if _is_noise_check(c) else c.where


def _largest(ver: Verification, code: str):
    """(segment, check) with the largest value of ``code`` (ties: the earliest segment)."""
    pairs = [(s, s.check(code)) for s in ver.segments]
    top = max(c.value for _, c in pairs)
    thr = top * (1 - 1e-6) if np.isfinite(top) and top > 0 else top
    return next((s, c) for s, c in pairs if c.value >= thr)


def _seg(s) -> str:
    return f"[{s.t_start:g}, {s.t_end:g}) s"


def _in_seg(ver, s, c) -> str:
    """" in [400, 800) s" (" in every segment" when even the largest value is noise)."""
    if len(ver.segments) == 1:
        return ""
    return " in every segment" if _is_noise_check(c) or c.value == 0 else f" in {_seg(s)}"


def _num(ver, code) -> str:
    """"VF01 = 0.459 $/kWh in [400, 800) s at SG5.DG3 (FAIL)" for the largest value."""
    s, c = _largest(ver, code)
    w = _where(c)
    verdict = "ignored" if c.ignored else ("pass" if c.passed else "**FAIL**")
    return (f"{c.code} = {_cval(c)}" + _in_seg(ver, s, c) + (f" at {w}" if w else "")
            + f" (tolerance {_fmt(c.tolerance)}: {verdict})")


# ------------------------------------------------------------------ content
def _matrix_rows(M, names, digits=4):
    return [[names[i]] + [("0" if x == 0 else f"{x:.{digits}f}") for x in row] for i, row in enumerate(M)]


def _weight_tables(label, M, printed, names, in_force_is_printed=False) -> list:
    """edopt's matrix, and the paper's printed one beside it when there is one."""
    if in_force_is_printed:
        return [("table", [f"{label} (paper, printed; in force)"] + list(names), _matrix_rows(M, names))]
    out = [("table", [f"{label} (edopt)"] + list(names), _matrix_rows(M, names))]
    if printed is not None and printed.shape == M.shape:
        out.append(("table", [f"{label} (paper, printed)"] + list(names), _matrix_rows(printed, names)))
    return out


def _figure_paragraphs(ver: Verification, case) -> dict[str, str]:
    """One paragraph per figure: what to see and the number that proves it."""
    p = ver.problem
    pf = {}
    if case is not None and len(case.figures) == 2:
        for key, (k, panel) in PAPER_FIGURE_PANELS.items():
            pf[key] = f" The paper's counterpart: {case.figures[k]}({panel})."
    dg_lim = p.has_dg_limits
    coupled = p.has_coupled_limits
    par = {
        "fig_a_mc": "Each DG's MC λ_i (colour: subgrid; line style: the DG's place in it); dashed: "
                    "each subgrid's target W_jρ in each segment; dotted grey: the UG price interval "
                    "[min ρ, max ρ]. What to see: every curve on its subgrid's dashed line at each "
                    "segment's end (multi-consensus) and between the grey lines (containment). "
                    f"The numbers: {_num(ver, 'VF01')}; {_num(ver, 'VF14')}.",
        "fig_b_power": "Each DG's output P_i = (λ_i − β_i)/(2α_i)"
                       + (", clipped to its limits (dashed)" if dg_lim else " (the paper's model: no limits)")
                       + ". What to see: outputs settling at the optimum's, constant within a segment. "
                       f"The number: {_num(ver, 'VF02')}.",
        "fig_c_chi": "The estimated average mismatch χ_i of every agent (eq. (pm2)). What to see: χ "
                     "returning to 0 after start-up and after every event (Theorem 3). The number: "
                     f"{_num(ver, 'VF07')}.",
        "fig_d_pm": "Each subgrid's exchange power P_M,j (eq. (ER1)); dotted: the centralized optimum "
                    "P_M* per segment" + ("; dashed: the limits on P_M,j" if coupled else "")
                    + ". What to see: each curve on its dotted line at each segment's end. The number: "
                    f"{_num(ver, 'VF03')}" + (f"; {_num(ver, 'VF13')}" if coupled else "") + ".",
        "fig_e_balance": "Each subgrid's supply–demand balance Σ_{i∈j} P_i + P_M,j − D_j. What to see: "
                         "every curve back at 0 after each transient (the balance holds even where "
                         f"the prices are wrong). The number: {_num(ver, 'VF04')}.",
        "fig_f_ug": "Each UG's output P_UG,k (eqs. (agg), (ci2)); dotted: the optimum P_UG* = Wᵀ P_M* "
                    "per segment" + ("; dashed: the UG limits" if coupled else "") + ". What to see: "
                    "each curve on its dotted line at each segment's end (the UGs supply what the "
                    f"subgrids draw, in the ratio W). The numbers: {_num(ver, 'VF05')}; {_num(ver, 'VF06')}.",
        "fig_g_error": "The largest error of the MCs, P_M, the UG outputs and the balance, each over "
                       "the optimum's scale (the scale of VF08), log scale; dashed: the 1 % band. What "
                       "to see: every curve falling through the band after each event and down to "
                       "arithmetic noise; a curve that levels off above it marks a failure. The "
                       f"number: settling {_num(ver, 'VF08')}.",
    }
    return {k: v + pf.get(k, "") for k, v in par.items()}


#: A check's value is at rounding level only if the weights it depends on are too.
_DEPENDS = {"VF01": ("VF09",), "VF02": ("VF09",), "VF03": ("VF09",), "VF05": ("VF09", "VF10"),
            "VF06": ("VF09", "VF10")}


def _at_rounding(sv, c, b) -> bool:
    """``c`` (a check of segment ``sv``) within its rounding bound, and so are the weights'
    certificates it depends on (a small MC error under an Ω that is not a rounded design is
    not rounding)."""
    bd = b.bound(c.code)
    if bd is None or not c.value <= bd:
        return False
    return all(sv.check(d).passed or sv.check(d).value <= b.bound(d) for d in _DEPENDS.get(c.code, ()))


def _claim_rows(ver: Verification, case, bounds) -> tuple[list, list]:
    """Rows of the claim-by-claim table and the parts that fail structurally."""
    rows, failed = [], []
    for part in case.parts:
        worst = [_largest(ver, c) for c in part.codes]
        bad = [(s, c) for s in ver.segments for c in s.checks
               if c.code in part.codes and not c.passed and not c.ignored]
        rounding = bool(bad) and bounds is not None and all(
            _at_rounding(s, c, bounds[s.index]) for s, c in bad)
        verdict = "holds" if not bad else ("holds to the printed precision (rounding level)"
                                           if rounding else "**fails**")
        if bad and not rounding:
            failed.append(part)
        nums = "; ".join(f"{c.code} {_cval(c)}" + _in_seg(ver, s, c)
                         + (f" at {_where(c)}" if _where(c) else "") for s, c in worst)
        rows.append([part.text, nums, verdict])
    return rows, failed


def _rounding_blocks(ver: Verification, bounds) -> list:
    """Rounding level or structural: every failed check with a rounding bound, set against it."""
    B = [("h3", "Rounding level or structural")]
    B.append(("p", "The printed matrices carry 4 decimals, so every printed weight may be off by "
                   "|δω| <= 5e-5. For each segment edopt bounds what that can explain: the "
                   "certificate residual ‖(𝒜∘δΩ)v‖∞/‖ρv‖∞ <= δ·max_i Σ_j a_ij v_j/‖ρv‖∞ (VF09, and "
                   "VF10 for R), and in steady state the MC error |δλ| <= δ F⁻¹𝒜v/ρ(𝒜) with "
                   "F = I + B − (𝒜∘Ω)/ρ(𝒜) (VF01), carried to the DG outputs (VF02, /2α_i), to P_M "
                   "(VF03) and through R's loop to the UG outputs (VF05, VF06). A value within its "
                   "bound is at rounding level; one beyond it is structural."))
    rows = []
    accept = {}
    for s in ver.segments:
        b = bounds[s.index]
        for c in s.checks:
            bd = b.bound(c.code)
            if bd is None or c.passed or c.ignored:
                continue
            ok = _at_rounding(s, c, b)
            why = "rounding level" if ok else "**structural**"
            rows.append([_seg(s), c.code, c.name, _cval(c), _fmt(bd), why,
                         "" if ok or c.value > bd else "within its bound, but the weights it "
                         "depends on (" + ", ".join(_DEPENDS[c.code]) + ") are not"])
            if ok:
                accept[c.code] = max(accept.get(c.code, 0.0), bd)
    if not rows:
        B.append(("p", "No check with a rounding bound fails."))
        return B
    B.append(("table", ["segment", "code", "check", "value", "rounding bound", "verdict", "note"], rows))
    if accept:
        opts = " ".join(f"--tol {k}={float(f'{v:.2g}'):.2g}" for k, v in sorted(accept.items()))
        B.append(("p", "To accept the rounding-level deviations and keep the rest, verify this file "
                       f"with `{opts}` (each bound rounded to 2 digits; `--tol` takes a code or a "
                       "name). The structural failures remain failures."))
    return B


def _sim_sentence(ver: Verification) -> str:
    p, tr = ver.problem, ver.trajectory
    s = f"Simulation: method {tr.method}, {len(tr.time)} output times"
    if tr.switches:
        at_end = []
        for run in tr.segments:
            P = p.output(run.state_end[:p.n])
            at_end.append(int(np.count_nonzero(np.isclose(P, p.p_min, atol=1e-6)
                                               | np.isclose(P, p.p_max, atol=1e-6))))
        s += (f", {tr.switches} saturation switches: {tr.saturated} DGs touch a limit at some time "
              "(most in the start-up transient, where the followers' MCs start at β); at the end of "
              "each segment " + ", ".join(map(str, at_end)) + " DG(s) are at a limit")
    return s + f"; ground truth: cvxpy + {ver.solver} per segment."


def _same(a, b) -> bool:
    return a.shape == b.shape and bool(np.array_equal(a, b))


def _blocks(ver: Verification, images_ext: str = "png") -> list:
    p, tr = ver.problem, ver.trajectory
    case = paper_case(p.name)
    bounds = ([rounding_bounds(p, s) for s in ver.plan.segments]
              if case is not None and case.printed and p.m <= 300 and p.mu <= 300 else None)
    B = [("h1", f"edopt verification: {p.name}"), ("verdict", verdict_sentence(ver))]
    if case is not None and case.claim:
        B.append(("h2", "The paper's claim"))
        B.append(("quote", case.claim))
        if case.figures:
            B.append(("p", f"The paper's figures for this case: {case.figures[0]} (MCs, DG outputs) "
                           f"and {case.figures[1]} (χ, P_M, UG outputs, balance)."))
    B.append(("h2", "What edopt ran"))
    if case is not None and case.ran:
        B.append(("p", case.ran))
    ev = "; ".join(f"t = {e.time:g} s: " + ", ".join(
        x for x in (("prices" if e.prices is not None else ""), ("loads" if e.loads is not None else ""),
                    ("W" if e.W is not None else "")) if x) + f" change, weights {e.weights}"
        for e in p.events) or "none"
    B.append(("p", f"{p.description or p.name}. {p.n} DGs in {p.m} subgrids, {p.mu} utility grids; "
                   f"{len(p.flex_edges)} inter-cluster edges, pinned subgrid(s): "
                   f"{', '.join(np.array(p.subgrid_names)[p.pinned][:10])}; UG edges {len(p.ug_edges)}, "
                   f"pinned UG(s): {', '.join(np.array(p.ug_names)[p.ug_pinned])}. K1 = {p.K1:g}, "
                   f"K2 = {p.K2:g}, horizon {p.horizon:g} s. Events: {ev}."))
    for note in (case.notes if case else ()):
        B.append(("p", note))
    choices = []
    if not (case is not None and case.printed):
        choices.append("R is designed for the UG targets Wᵀ P_M* of the optimum the scheme can reach "
                       "(the paper publishes neither its targets nor how it chose them)")
    if any(e.loads is not None for e in p.events):
        choices.append("a load step reaches the estimator by edopt's local injection (each agent "
                       "adds its bus's step to χ_i, the flexible agent to P_M,j); eq. (pm1) has no "
                       "load term")
    if p.has_dg_limits:
        choices.append("DG outputs are clipped to [p_min, p_max] and a saturated DG reports Ṗ_i = 0 "
                       "to the estimator (the paper's model has no limits)")
    if any(e.weights == "fixed" for e in p.events):
        choices.append("weights marked `fixed` keep the previous segment's Ω and R (for the paper's "
                       "Cases 2 and 3 this is what the paper states)")
    if choices:
        B.append(("p", "Choices of edopt's that these results depend on: " + "; ".join(choices) + "."))
    B.append(("p", _sim_sentence(ver)))
    for w in tr.warnings:
        B.append(("p", f"**Warning:** {w}"))

    if case is not None and case.claim:
        B.append(("h2", "Results, claim by claim"))
        rows, failed = _claim_rows(ver, case, bounds)
        B.append(("table", ["the paper asserts", "largest value (segment, where)", "verdict"], rows))
        if bounds is not None:
            B += _rounding_blocks(ver, bounds)
        if not failed:
            rnd = any("rounding" in r[2] for r in rows)
            B.append(("p", "**Verdict: the claim holds" + (" to the printed precision" if rnd else "")
                           + "** in every segment of this run."))
        else:
            B.append(("p", "**Verdict: the claim does not hold in this run.** It fails on: "
                           + "; ".join(f.text for f in failed) + ". " + case.refuted_note))

    notes = figure_notes(ver)
    paras = _figure_paragraphs(ver, case)
    B.append(("h2", "Figures"))
    for key, cap in FIGURES.items():
        c = cap + (f". Coinciding curves: {notes[key]}." if notes.get(key) else ".")
        B.append(("img", f"{key}.{images_ext}", c, cap))
        B.append(("p", paras[key]))

    B.append(("h2", "Communication weights in force"))
    prev = None
    for run in ver.plan.segments:
        s = run.segment
        c = run.cert_omega
        B.append(("h3", f"Segment [{s.t_start:g}, {s.t_end:g}) s — weights: {s.weights}"))
        B.append(("p", f"Ω: objective {run.omega.objective} ({run.omega.method}), ρ(𝒜) = {run.omega.rho:.10g}; "
                       f"against this segment's target Wρ: residual {_val(c.residual, 1e-9)}, irreducible "
                       f"{c.irreducible}, Hurwitz {c.hurwitz}, rate {_fmt(c.rate)} 1/s — certificate "
                       f"{'ok' if c.ok else 'FAILS'}. R: objective {run.R.objective}, residual "
                       f"{_val(run.cert_R.residual, 1e-9)} against Wᵀ P_M* — certificate "
                       f"{'ok' if run.cert_R.ok else 'FAILS'}."))
        Om = run.omega.weights.toarray()
        R = run.R.weights.toarray()
        pr_om = case.printed_omega(s.index) if case else None
        pr_R = case.printed_R(s.index) if case else None
        if prev is not None and _same(Om, prev[0]) and _same(R, prev[1]):
            B.append(("p", f"Ω and R are the matrices of [{prev[2]}) s above (unchanged)."))
            prev = (Om, R, prev[2])
            continue
        label = f"{s.t_start:g}, {s.t_end:g}"
        om_given = run.omega.method == "given" and pr_om is not None and _same(Om, pr_om)
        R_given = run.R.method == "given" and pr_R is not None and _same(R, pr_R)
        if p.m <= 12:
            if prev is not None and _same(Om, prev[0]):
                B.append(("p", f"Ω is the matrix of [{prev[2]}) s above (unchanged)."))
            else:
                B += _weight_tables("Ω", Om, pr_om, p.subgrid_names, om_given)
                if pr_om is not None and pr_om.shape == Om.shape and not om_given:
                    dev = np.abs(Om - pr_om)
                    i, j = np.unravel_index(int(np.argmax(dev)), dev.shape)
                    B.append(("p", f"Largest deviation from the paper's printed Ω: {dev.max():.2e} at "
                                   f"({p.subgrid_names[i]}, {p.subgrid_names[j]}) "
                                   f"({'within' if dev.max() <= 0.5e-4 + 1e-12 else 'beyond'} its "
                                   "4-decimal rounding)."))
        if p.mu <= 12:
            if prev is not None and _same(R, prev[1]):
                B.append(("p", f"R is the matrix of [{prev[2]}) s above (unchanged)."))
            else:
                B += _weight_tables("R", R, pr_R, p.ug_names, R_given)
                if pr_R is not None and pr_R.shape == R.shape:
                    B.append(("p", case.R_note))
        prev = (Om, R, label)

    B.append(("h2", "Checks"))
    B.append(("p", "Each segment's centralized optimum against the simulated state at the segment's end "
                   f"(just before the next event). Codes are stable across versions. A value more than "
                   f"{1 / NOISE_FACTOR:g}× below its tolerance is arithmetic noise and is shown as that "
                   "bound, without its location."))
    rows = []
    for sv in ver.segments:
        for c in sv.checks:
            rows.append([f"[{sv.t_start:g}, {sv.t_end:g})", c.code, c.name,
                         _cval(c),
                         _fmt(c.tolerance), "ignored" if c.ignored else ("pass" if c.passed else "**FAIL**"),
                         _where(c)])
    B.append(("table", ["segment [s]", "code", "check", "value", "tolerance", "verdict", "worst at"], rows))
    fails = ver.failures
    B.append(("h2", "Findings"))
    if not fails:
        B.append(("p", "Every check passes: in every segment the distributed scheme reaches the centralized "
                       "optimum (MC multi-consensus, DG outputs, exchange power, balance, UG allocation)."))
    else:
        for sv in ver.segments:
            f = [c for c in sv.checks if not c.passed and not c.ignored]
            if not f:
                continue
            why = ""
            if sv.weights == "fixed":
                why = (" The weights were kept from the previous segment (rule `fixed`); they were designed for "
                       "the previous targets, so the Perron vector of 𝒜∘Ω (or G∘R) is no longer this segment's "
                       "target and the consensus converges to the old direction scaled by the pinned agents' value.")
            B.append(("p", f"Segment [{sv.t_start:g}, {sv.t_end:g}) s fails {len(f)} check(s): "
                           + "; ".join(f"{c.code} {c.name} = {_cval(c)} "
                                       f"(tolerance {_fmt(c.tolerance)})" + (f" at {c.where}" if c.where else "")
                                       for c in f) + "." + why))
        for u in ver.unreachable:
            B.append(("p", f"**A limitation of the scheme, not a bug:** in [{u['t_start']:g}, {u['t_end']:g}) s "
                           f"the coupled limits bind at the optimum ({'; '.join(u['binding']) or 'see VF13'}), so the "
                           f"optimal price of {u['gamma_gap_at']} is γ = {u['gamma']:.6g} $/kWh instead of "
                           f"W_jρ = {u['W_rho']:.6g} $/kWh (gap {u['gamma_gap']:.4g} $/kWh; P_M differs by up to "
                           f"{u['P_M_gap']:.4g} kW). The scheme's MC targets are W_jρ by construction (eq. (ci)) "
                           "and it has no input for these limits: it converges to the optimum without them "
                           f"(cost {u['cost_scheme_target']:.6g} $/h there, {u['cost_optimum']:.6g} $/h at the "
                           "constrained optimum, which that point violates)."))
    return B


def verdict_sentence(ver: Verification) -> str:
    """The verdict in one sentence (PASSED/FAILED, the worst check, where)."""
    s, c = ver.worst()
    if ver.passed:
        v01 = max(x.check("VF01").value for x in ver.segments)
        return (f"PASSED: the distributed scheme reaches the centralized optimum in all {len(ver.segments)} "
                f"segment(s); every check passes (largest MC error "
                f"{_val(v01, ver.tolerances.get('VF01', 1e-6))} $/kWh, settling within "
                f"{_fmt(ver.settling_time)} s).")
    n = len(ver.failures)
    segs = sorted({f"[{x.t_start:g}, {x.t_end:g}) s" for x, _ in ver.failures},
                  key=lambda t: float(t[1:].split(",")[0]))
    return (f"FAILED: {n} check(s) fail in segment(s) {', '.join(segs)}; worst: {c.code} {c.name} = "
            f"{_fmt(c.value)} {CHECKS[c.code][1]} (tolerance {_fmt(c.tolerance)})"
            + (f" at {c.where}" if c.where else "") + f" in [{s.t_start:g}, {s.t_end:g}) s.")


def _md(blocks, align_left=False) -> str:
    out = []
    for b in blocks:
        kind = b[0]
        if kind == "h1":
            out.append(f"# {b[1]}\n")
        elif kind == "h2":
            out.append(f"## {b[1]}\n")
        elif kind == "h3":
            out.append(f"### {b[1]}\n")
        elif kind == "verdict":
            out.append(f"**{b[1]}**\n")
        elif kind == "p":
            out.append(b[1] + "\n")
        elif kind == "quote":
            out.append(f"> {b[1]}\n")
        elif kind == "table":
            head, rows = b[1], b[2]
            out.append("| " + " | ".join(head) + " |")
            out.append("|" + (":---|" if align_left else "---|") * len(head))
            out += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
            out.append("")
        elif kind == "img":
            out.append(f"![{b[3] if len(b) > 3 else b[2]}]({b[1]})\n\n*{b[2]}*\n")
    return "\n".join(out)


def _inline_md(text: str) -> str:
    t = html.escape(text)
    t = re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", t)
    t = re.sub(r"\[(.+?)\]\((.+?)\)", r"<a href='\2'>\1</a>", t)
    return re.sub(r"`(.+?)`", r"<code>\1</code>", t)


_FAIL_CELLS = ("**FAIL**", "**FAILED**", "**fails**", "**structural**")


def _svg_inline(data: bytes) -> str:
    """An SVG document as an inline <svg> element (XML prolog and DOCTYPE dropped)."""
    s = data.decode()
    return s[s.index("<svg"):]


def _html(blocks, images: dict[str, bytes], title: str, *, fmt: str = "png", left=False) -> str:
    align = "left" if left else "right"
    out = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
           "<style>body{font-family:sans-serif;max-width:1000px;margin:auto;padding:1em}"
           "table{border-collapse:collapse;font-size:12px;margin:.5em 0}td,th{border:1px solid #ccc;"
           f"padding:2px 6px;text-align:{align}}}th{{text-align:left}}"
           ".pass{color:#070}.fail{color:#b00;font-weight:bold;background:#fdecea}"
           ".verdict{font-size:1.15em;padding:.5em;border-left:6px solid #888}"
           "blockquote{border-left:4px solid #ccc;margin:.5em 0;padding:.2em 1em;color:#333}"
           "figure{margin:1em 0}img,svg{max-width:100%;height:auto}</style></head><body>"]
    for b in blocks:
        kind = b[0]
        if kind in ("h1", "h2", "h3"):
            out.append(f"<{kind}>{html.escape(b[1])}</{kind}>")
        elif kind == "verdict":
            color = "#070" if b[1].startswith("PASSED") else "#b00"
            out.append(f"<p class='verdict' style='border-color:{color}'>{_inline_md(b[1])}</p>")
        elif kind == "p":
            out.append(f"<p>{_inline_md(b[1])}</p>")
        elif kind == "quote":
            out.append(f"<blockquote>{_inline_md(b[1])}</blockquote>")
        elif kind == "table":
            out.append("<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in b[1]) + "</tr>")
            for r in b[2]:
                cells = []
                for x in r:
                    x = str(x)
                    cls = " class='fail'" if x in _FAIL_CELLS else (" class='pass'" if x in ("pass", "PASSED") else "")
                    inner = html.escape(x.strip("*")) if cls else _inline_md(x)
                    cells.append(f"<td{cls}>{inner}</td>")
                out.append("<tr>" + "".join(cells) + "</tr>")
            out.append("</table>")
        elif kind == "img":
            key = b[1].rsplit(".", 1)[0]
            data = images[key]
            if fmt == "svg":
                body = _svg_inline(data)
            else:
                body = (f"<img alt='{html.escape(b[3] if len(b) > 3 else b[2])}' "
                        f"src='data:image/png;base64,{base64.b64encode(data).decode()}'>")
            out.append(f"<figure>{body}<figcaption>{html.escape(b[2])}</figcaption></figure>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"


def _round(x, digits=6):
    """Numbers rounded to ``digits`` significant digits, recursively (JSON output)."""
    if isinstance(x, dict):
        return {k: _round(v, digits) for k, v in x.items()}
    if isinstance(x, list):
        return [_round(v, digits) for v in x]
    if isinstance(x, float):
        return float(f"{x:.{digits}g}")
    return x


def _report_dict(ver: Verification) -> dict:
    """verification.json: ``ver.to_dict()`` as printed (rounded; noise as its bound)."""
    d = ver.to_dict()
    for sd, sv in zip(d["segments"], ver.segments, strict=True):
        for cd, c in zip(sd["checks"], sv.checks, strict=True):
            if _is_noise_check(c):
                cd["value"] = _floor_of(c.tolerance)
                cd["bound"] = True
                cd["where"] = ""
    case = paper_case(ver.problem.name)
    if case is not None and case.printed and ver.problem.m <= 300 and ver.problem.mu <= 300:
        d["rounding_bounds"] = [rounding_bounds(ver.problem, s).to_dict() for s in ver.plan.segments]
    return _round(to_jsonable(d))


def write_report(ver: Verification, out, *, fmt: str = "png") -> Path:
    """Write verification.json, report.md, report.html and the figures into ``out``.

    Parameters
    ----------
    ver : Verification
    out : path
        The folder (created if needed).
    fmt : {"png", "svg", "pdf"}
        Format of the figure files.  report.html embeds PNG (inline SVG with ``svg``).

    Each file is written under a temporary name and renamed when complete.
    """
    if fmt not in FORMATS:
        raise OptionError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    images = figures(ver, fmt)
    html_images, html_fmt = images, fmt
    if fmt == "pdf":
        html_images, html_fmt = figures(ver, "png"), "png"
    blocks = _blocks(ver, fmt)
    for key, data in images.items():
        write_atomic(out / f"{key}.{fmt}", data)
    write_atomic(out / "verification.json", json.dumps(_report_dict(ver), indent=1) + "\n")
    write_atomic(out / "report.md", _md(blocks))
    write_atomic(out / "report.html", _html(blocks, html_images, f"edopt verification: {ver.problem.name}",
                                            fmt=html_fmt))
    return out


def _worst_cell(ver: Verification) -> tuple[str, str]:
    s, c = ver.worst()
    ratio = c.value / c.tolerance if c.tolerance > 0 and np.isfinite(c.value) else np.inf
    if ver.passed and ratio < NOISE_FACTOR:
        return f"every check >= {1 / NOISE_FACTOR:g}× below its tolerance", "-"
    return (f"{c.code} {c.name} in [{s.t_start:g}, {s.t_end:g}) s",
            f"{_val(c.value, c.tolerance)} / {_fmt(c.tolerance)}")


def write_index(entries: list[tuple[str, Verification, str]], out, *,
                invalid: list[tuple[str, str]] = ()) -> None:
    """index.md and index.html: one row per problem (verdict, worst check, settling time),
    then, for the paper's cases, the section "Errata and gaps" (:func:`edopt.paper.errata`).

    ``invalid`` holds ``(file, error)`` for files that could not be verified (a load or
    design error): each is a row ``INVALID`` with its error, after the verified ones.
    """
    out = Path(out)
    head = ["problem", "file", "verdict", "worst check", "value / tolerance", "settling [s]", "report"]
    rows = []
    for src, ver, rel in entries:
        w, r = _worst_cell(ver)
        rows.append([ver.problem.name, src, "PASSED" if ver.passed else "**FAILED**", w, r,
                     _fmt(ver.settling_time), rel])
    npass = sum(v.passed for _, v, _ in entries)
    bad = [["-", src, "**INVALID**", " ".join(err.split()).replace("|", "\\|"), "", "", ""]
           for src, err in invalid]
    extra = f" {len(bad)} file(s) could not be verified (INVALID rows)." if bad else ""
    blocks = [("h1", "edopt verification index"),
              ("p", f"{npass} of {len(entries)} problem(s) pass every check.{extra} Regenerate the "
                    "committed reports with `edopt report problems/paper --out reports/paper` and "
                    "`edopt report problems/limits --out reports/limits` (they regenerate byte "
                    "for byte; a test checks it).")]
    tail = []
    items = errata({v.problem.name: v for _, v, _ in entries})
    if items:
        tail.append(("h2", "Errata and gaps"))
        tail.append(("p", "Typos and proof gaps found while running the paper as printed, each with "
                          "its evidence (numbers from the reports above)."))
        for k, (title, text) in enumerate(items, 1):
            tail += [("h3", f"{k}. {title}"), ("p", text)]
    md = _md(blocks + [("table", head, [r[:-1] + [f"[report]({r[-1]}/report.md)"] for r in rows] + bad)]
             + tail, align_left=True)
    write_atomic(out / "index.md", md)
    body = _html(blocks + [("table", head, [r[:-1] + [f"[report]({r[-1]}/report.html)"] for r in rows] + bad)]
                 + tail, {}, "edopt verification index", left=True)
    write_atomic(out / "index.html", body)
