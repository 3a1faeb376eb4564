"""Verification reports: ``verification.json``, ``report.md``, a self-contained
``report.html`` (figures embedded) and the figures beside them (PNG, SVG or PDF).

Figures mirror the paper's simulation figures (Figs. 8–15 by their captions: two per
case, the first with (a) MCs and (b) DG outputs, the second with (a) χ, (b) P_M, (c) UG
outputs, (d) balance) for every case: (a) MC of every DG with the targets W_jρ dashed,
(b) DG outputs, (c) estimated mismatch χ, (d) exchange power P_M per subgrid, (e) each
subgrid's supply–demand balance, (f) UG outputs, plus (g) the error to the centralized
optimum over time on a log scale.  Limits are drawn dashed wherever they exist.

The committed reports regenerate identically on any machine: every number is written at
the precision of :mod:`edopt.report.numbers` (3 significant digits in the text, 6 in
``verification.json`` and the figures' CSV data); a check value below :data:`NOISE_FACTOR`
× its tolerance is arithmetic noise and is written as that floor (``"bound": true`` in the
JSON, "< x" in the text) without a ``where``; locations and the worst check break ties by
one rule (:func:`edopt.verify.checks.argmax_first`: a tolerance, then file order, code,
segment); the figures carry no dates or versions (``metadata``) and a fixed
``svg.hashsalt``, and are compared by their data (``fig_X.csv``), not their pixels.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .blocks import Figure, Heading, HtmlStyle, Para, Quote, Table, Verdict, to_html, to_markdown
from .figdata import figure_data
from .figures import FIGURES, FORMATS, figure_notes, render
from .numbers import (NOISE_FACTOR, UNFLOORED, check_text, fmt, is_noise_check, noise_floor,
                      round_json, value_text, where_text)
from .weights import weight_blocks
from ..errors import OptionError
from ..model.io import to_jsonable, write_atomic
from ..paper import PAPER_FIGURE_PANELS, paper_case
from ..verify.checks import CHECKS, argmax_first
from ..verify.verification import Verification

__all__ = ["write_report", "verdict_sentence", "report_blocks", "html_style", "FIGURES", "FORMATS",
           "NOISE_FACTOR"]


def html_style(*, left: bool = False) -> HtmlStyle:
    """The HTML look of the verification reports (cells aligned right) and of their index
    (``left``)."""
    align = "left" if left else "right"
    return HtmlStyle("body{font-family:sans-serif;max-width:1000px;margin:auto;padding:1em}"
                     "table{border-collapse:collapse;font-size:12px;margin:.5em 0}td,th{border:1px solid #ccc;"
                     f"padding:2px 6px;text-align:{align}}}th{{text-align:left}}"
                     ".pass{color:#070}.fail{color:#b00;font-weight:bold;background:#fdecea}"
                     ".verdict{font-size:1.15em;padding:.5em;border-left:6px solid #888}"
                     "blockquote{border-left:4px solid #ccc;margin:.5em 0;padding:.2em 1em;color:#333}"
                     "figure{margin:1em 0}img,svg{max-width:100%;height:auto}")


def _largest(ver: Verification, code: str):
    """(segment, check) with the largest value of ``code`` (ties: the earliest segment)."""
    pairs = [(s, s.check(code)) for s in ver.segments]
    floor = None if code in UNFLOORED else noise_floor(min(c.tolerance for _, c in pairs))
    return pairs[argmax_first([c.value for _, c in pairs], atol=floor or 0.0)]


def _seg(s) -> str:
    return f"[{s.t_start:g}, {s.t_end:g}) s"


def _in_seg(ver, s, c) -> str:
    """" in [400, 800) s" (" in every segment" when even the largest value is noise)."""
    if len(ver.segments) == 1:
        return ""
    return " in every segment" if is_noise_check(c) or c.value == 0 else f" in {_seg(s)}"


def _num(ver, code) -> str:
    """"VF01 = 0.459 $/kWh in [400, 800) s at SG5.DG3 (FAIL)" for the largest value."""
    s, c = _largest(ver, code)
    w = where_text(c)
    verdict = "ignored" if c.ignored else ("pass" if c.passed else "**FAIL**")
    return (f"{c.code} = {check_text(c)}" + _in_seg(ver, s, c) + (f" at {w}" if w else "")
            + f" (tolerance {fmt(c.tolerance)}: {verdict})")


# ------------------------------------------------------------------ content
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
        nums = "; ".join(f"{c.code} {check_text(c)}" + _in_seg(ver, s, c)
                         + (f" at {where_text(c)}" if where_text(c) else "") for s, c in worst)
        rows.append([part.text, nums, verdict])
    return rows, failed


def _rounding_blocks(ver: Verification, bounds) -> list:
    """Rounding level or structural: every failed check with a rounding bound, set against it."""
    B = [Heading("Rounding level or structural", 3)]
    B.append(Para("The printed matrices carry 4 decimals, so every printed weight may be off by "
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
            rows.append([_seg(s), c.code, c.name, check_text(c), fmt(bd), why,
                         "" if ok or c.value > bd else "within its bound, but the weights it "
                         "depends on (" + ", ".join(_DEPENDS[c.code]) + ") are not"])
            if ok:
                accept[c.code] = max(accept.get(c.code, 0.0), bd)
    if not rows:
        B.append(Para("No check with a rounding bound fails."))
        return B
    B.append(Table(["segment", "code", "check", "value", "rounding bound", "verdict", "note"], rows))
    if accept:
        opts = " ".join(f"--tol {k}={float(f'{v:.2g}'):.2g}" for k, v in sorted(accept.items()))
        B.append(Para("To accept the rounding-level deviations and keep the rest, verify this file "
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


def _intro_blocks(ver: Verification, case) -> list:
    """Title, verdict and the paper's claim."""
    B = [Heading(f"edopt verification: {ver.problem.name}"), Verdict(verdict_sentence(ver), ver.passed)]
    if case is not None and case.claim:
        B.append(Heading("The paper's claim", 2))
        B.append(Quote(case.claim))
        if case.figures:
            B.append(Para(f"The paper's figures for this case: {case.figures[0]} (MCs, DG outputs) "
                          f"and {case.figures[1]} (χ, P_M, UG outputs, balance)."))
    return B


def _choices(p, case) -> list[str]:
    """The choices of edopt's that the results depend on."""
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
        choices.append("weights marked `fixed` keep the previous segment's Ω and R")
    if any(e.weights == "keep-omega" for e in p.events):
        choices.append("weights marked `keep-omega` keep the previous segment's Ω and design R anew "
                       "for the segment's UG targets Wᵀ P_M*")
    return choices


def _event_text(p, e) -> str:
    """What an event changes: 'prices, W change, weights redesign'; a plug-and-play event
    'SG8 leaves (hand-over conserve), weights local'."""
    data = ", ".join(x for x in (("prices" if e.prices is not None else ""),
                                 ("loads" if e.loads is not None else ""),
                                 ("W" if e.W is not None else "")) if x)
    if not (e.leave or e.join):
        return data + f" change, weights {e.weights}"
    plug = ", ".join([f"{p.subgrid_names[j]} leaves" for j in e.leave]
                     + [f"{p.subgrid_names[j]} joins" for j in e.join])
    return (f"{plug} (hand-over {e.handover}), " + (f"{data} change, " if data else "")
            + f"weights {e.weights}")


def _ran_blocks(ver: Verification, case) -> list:
    """What edopt ran: the problem, the notes, edopt's choices, the simulation, warnings."""
    p, tr = ver.problem, ver.trajectory
    B = [Heading("What edopt ran", 2)]
    if case is not None and case.ran:
        B.append(Para(case.ran))
    ev = "; ".join(f"t = {e.time:g} s: " + _event_text(p, e) for e in p.events) or "none"
    B.append(Para(f"{p.description or p.name}. {p.n} DGs in {p.m} subgrids, {p.mu} utility grids; "
                  f"{len(p.flex_edges)} inter-cluster edges, pinned subgrid(s): "
                  f"{', '.join(np.array(p.subgrid_names)[p.pinned][:10])}; UG edges {len(p.ug_edges)}, "
                  f"pinned UG(s): {', '.join(np.array(p.ug_names)[p.ug_pinned])}. K1 = {p.K1:g}, "
                  f"K2 = {p.K2:g}, horizon {p.horizon:g} s. Events: {ev}."))
    for note in (case.notes if case else ()):
        B.append(Para(note))
    choices = _choices(p, case)
    if choices:
        B.append(Para("Choices of edopt's that these results depend on: " + "; ".join(choices) + "."))
    B.append(Para(_sim_sentence(ver)))
    for w in tr.warnings:
        B.append(Para(f"**Warning:** {w}"))
    return B


def _claim_blocks(ver: Verification, case) -> list:
    """The paper's claim, part by part, and (printed matrices) rounding level or structural."""
    bounds = ver.rounding
    B = [Heading("Results, claim by claim", 2)]
    rows, failed = _claim_rows(ver, case, bounds)
    B.append(Table(["the paper asserts", "largest value (segment, where)", "verdict"], rows))
    if bounds is not None:
        B += _rounding_blocks(ver, bounds)
    if not failed:
        rnd = any("rounding" in r[2] for r in rows)
        B.append(Para("**Verdict: the claim holds" + (" to the printed precision" if rnd else "")
                      + "** in every segment of this run."))
    else:
        B.append(Para("**Verdict: the claim does not hold in this run.** It fails on: "
                      + "; ".join(f.text for f in failed) + ". " + case.refuted_note))
    return B


def _figure_blocks(ver: Verification, case, images_ext: str) -> list:
    """Every figure with its paragraph (what to see, the number that proves it)."""
    notes = figure_notes(ver)
    paras = _figure_paragraphs(ver, case)
    B = [Heading("Figures", 2)]
    for key, cap in FIGURES.items():
        c = cap + (f". Coinciding curves: {notes[key]}." if notes.get(key) else ".")
        B.append(Figure(f"{key}.{images_ext}", c, cap))
        B.append(Para(paras[key]))
    return B


def _check_blocks(ver: Verification) -> list:
    """The table of every check of every segment."""
    B = [Heading("Checks", 2)]
    B.append(Para("Each segment's centralized optimum against the simulated state at the segment's end "
                  f"(just before the next event). Codes are stable across versions. A value more than "
                  f"{1 / NOISE_FACTOR:g}× below its tolerance is arithmetic noise and is shown as that "
                  "bound, without its location."))
    rows = []
    for sv in ver.segments:
        for c in sv.checks:
            rows.append([f"[{sv.t_start:g}, {sv.t_end:g})", c.code, c.name,
                         check_text(c),
                         fmt(c.tolerance), "ignored" if c.ignored else ("pass" if c.passed else "**FAIL**"),
                         where_text(c)])
    B.append(Table(["segment [s]", "code", "check", "value", "tolerance", "verdict", "worst at"], rows))
    return B


def _finding_blocks(ver: Verification) -> list:
    """What fails, segment by segment, and why; the limits the scheme cannot reach."""
    B = [Heading("Findings", 2)]
    if not ver.failures:
        B.append(Para("Every check passes: in every segment the distributed scheme reaches the centralized "
                      "optimum (MC multi-consensus, DG outputs, exchange power, balance, UG allocation)."))
        return B
    for sv in ver.segments:
        f = [c for c in sv.checks if not c.passed and not c.ignored]
        if not f:
            continue
        why = ""
        if sv.weights == "fixed":
            why = (" The weights were kept from the previous segment (rule `fixed`); they were designed for "
                   "the previous targets, so the Perron vector of 𝒜∘Ω (or G∘R) is no longer this segment's "
                   "target and the consensus converges to the old direction scaled by the pinned agents' value.")
        elif sv.weights == "keep-omega":
            why = (" Ω was kept from the previous segment (rule `keep-omega`, R designed anew): Ω was designed "
                   "for the previous target prices, so the Perron vector of 𝒜∘Ω is no longer this segment's Wρ "
                   "and the MCs converge to the old direction scaled by the pinned agents' value; R is this "
                   "segment's, so a UG error here comes from the MCs and P_M, not from R.")
        B.append(Para(f"Segment [{sv.t_start:g}, {sv.t_end:g}) s fails {len(f)} check(s): "
                      + "; ".join(f"{c.code} {c.name} = {check_text(c)} "
                                  f"(tolerance {fmt(c.tolerance)})" + (f" at {c.where}" if c.where else "")
                                  for c in f) + "." + why))
    for u in ver.unreachable:
        B.append(Para(f"**A limitation of the scheme, not a bug:** in [{u['t_start']:g}, {u['t_end']:g}) s "
                      f"the coupled limits bind at the optimum ({'; '.join(u['binding']) or 'see VF13'}), so the "
                      f"optimal price of {u['gamma_gap_at']} is γ = {u['gamma']:.6g} $/kWh instead of "
                      f"W_jρ = {u['W_rho']:.6g} $/kWh (gap {u['gamma_gap']:.4g} $/kWh; P_M differs by up to "
                      f"{u['P_M_gap']:.4g} kW). The scheme's MC targets are W_jρ by construction (eq. (ci)) "
                      "and it has no input for these limits: it converges to the optimum without them "
                      f"(cost {u['cost_scheme_target']:.6g} $/h there, {u['cost_optimum']:.6g} $/h at the "
                      "constrained optimum, which that point violates)."))
    return B


def report_blocks(ver: Verification, images_ext: str = "png") -> list:
    """The report of one verification as blocks (:mod:`edopt.report.blocks`); figures are
    named ``fig_*.{images_ext}``."""
    case = paper_case(ver.problem.name)
    B = _intro_blocks(ver, case) + _ran_blocks(ver, case)
    if case is not None and case.claim:
        B += _claim_blocks(ver, case)
    return (B + _figure_blocks(ver, case, images_ext) + weight_blocks(ver, case)
            + _check_blocks(ver) + _finding_blocks(ver))


def verdict_sentence(ver: Verification) -> str:
    """The verdict in one sentence (PASSED/FAILED, the worst check, where)."""
    s, c = ver.worst()
    if ver.passed:
        v01 = max(x.check("VF01").value for x in ver.segments)
        return (f"PASSED: the distributed scheme reaches the centralized optimum in all {len(ver.segments)} "
                f"segment(s); every check passes (largest MC error "
                f"{value_text(v01, ver.tolerances.get('VF01', 1e-6))} $/kWh, settling within "
                f"{fmt(ver.settling_time)} s).")
    n = len(ver.failures)
    segs = sorted({f"[{x.t_start:g}, {x.t_end:g}) s" for x, _ in ver.failures},
                  key=lambda t: float(t[1:].split(",")[0]))
    return (f"FAILED: {n} check(s) fail in segment(s) {', '.join(segs)}; worst: {c.code} {c.name} = "
            f"{fmt(c.value)} {CHECKS[c.code][1]} (tolerance {fmt(c.tolerance)})"
            + (f" at {c.where}" if c.where else "") + f" in [{s.t_start:g}, {s.t_end:g}) s.")


def _report_dict(ver: Verification) -> dict:
    """verification.json: ``ver.to_dict()`` as printed (rounded; noise as its bound), with
    the rounding bounds the verification carries (paper cases run as printed)."""
    d = ver.to_dict()
    for sd, sv in zip(d["segments"], ver.segments, strict=True):
        for cd, c in zip(sd["checks"], sv.checks, strict=True):
            if is_noise_check(c):
                cd["value"] = noise_floor(c.tolerance)
                cd["bound"] = True
                cd["where"] = ""
    if ver.rounding is not None:
        d["rounding_bounds"] = [b.to_dict() for b in ver.rounding]
    return round_json(to_jsonable(d))


def write_report(ver: Verification, out, *, fmt: str = "png") -> Path:
    """Write verification.json, report.md, report.html, the figures and their data
    (``fig_X.csv``, :mod:`edopt.report.figdata`) into ``out``.

    Parameters
    ----------
    ver : Verification
    out : path
        The folder (created if needed).
    fmt : {"png", "svg", "pdf"}
        Format of the figure files.  report.html embeds PNG (inline SVG with ``svg``).

    Notes
    -----
    Each file is written under a temporary name and renamed when complete.
    """
    if fmt not in FORMATS:
        raise OptionError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data = figure_data(ver)
    images = render(data, fmt)
    html_images, html_fmt = images, fmt
    if fmt == "pdf":
        html_images, html_fmt = render(data, "png"), "png"
    blocks = report_blocks(ver, fmt)
    for key, img in images.items():
        write_atomic(out / f"{key}.{fmt}", img)
        write_atomic(out / f"{key}.csv", data[key].csv_text())
    write_atomic(out / "verification.json", json.dumps(_report_dict(ver), indent=1) + "\n")
    write_atomic(out / "report.md", to_markdown(blocks))
    write_atomic(out / "report.html", to_html(blocks, f"edopt verification: {ver.problem.name}",
                                              html_style(), images=html_images, fmt=html_fmt))
    return out
