"""The section "Communication weights in force" of a verification report: per segment,
Ω's and R's objective and certificate, and the matrices (m, μ <= 12) beside the paper's
printed ones, with the largest deviation from them.
"""
from __future__ import annotations

import numpy as np

from .blocks import Heading, Para, Table
from .numbers import fmt, value_text

__all__ = ["weight_blocks"]


def _same(a, b) -> bool:
    return a.shape == b.shape and bool(np.array_equal(a, b))


def _matrix_rows(M, names, digits=4):
    return [[names[i]] + [("0" if x == 0 else f"{x:.{digits}f}") for x in row] for i, row in enumerate(M)]


def _weight_tables(label, M, printed, names, in_force_is_printed=False) -> list:
    """edopt's matrix, and the paper's printed one beside it when there is one."""
    if in_force_is_printed:
        return [Table([f"{label} (paper, printed; in force)"] + list(names), _matrix_rows(M, names))]
    out = [Table([f"{label} (edopt)"] + list(names), _matrix_rows(M, names))]
    if printed is not None and printed.shape == M.shape:
        out.append(Table([f"{label} (paper, printed)"] + list(names), _matrix_rows(printed, names)))
    return out


def _certificates(run) -> str:
    """Ω's and R's objective and certificate in one segment."""
    c = run.cert_omega
    return (f"Ω: objective {run.omega.objective} ({run.omega.method}), ρ(𝒜) = {run.omega.rho:.10g}; "
            f"against this segment's target Wρ: residual {value_text(c.residual, 1e-9)}, irreducible "
            f"{c.irreducible}, Hurwitz {c.hurwitz}, rate {fmt(c.rate)} 1/s — certificate "
            f"{'ok' if c.ok else 'FAILS'}. R: objective {run.R.objective}, residual "
            f"{value_text(run.cert_R.residual, 1e-9)} against Wᵀ P_M* — certificate "
            f"{'ok' if run.cert_R.ok else 'FAILS'}.")


def _matrices(p, case, run, prev) -> list:
    """Ω (m <= 12) and R (μ <= 12) of one segment, beside the printed ones; a matrix equal
    to the previous segment's ``prev = (Ω, R, label)`` is named, not repeated."""
    s = run.segment
    Om = run.omega.weights.toarray()
    R = run.R.weights.toarray()
    pr_om = case.printed_omega(s.index) if case else None
    pr_R = case.printed_R(s.index) if case else None
    om_given = run.omega.method == "given" and pr_om is not None and _same(Om, pr_om)
    R_given = run.R.method == "given" and pr_R is not None and _same(R, pr_R)
    B = []
    if p.m <= 12:
        if prev is not None and _same(Om, prev[0]):
            B.append(Para(f"Ω is the matrix of [{prev[2]}) s above (unchanged)."))
        else:
            B += _weight_tables("Ω", Om, pr_om, p.subgrid_names, om_given)
            if pr_om is not None and pr_om.shape == Om.shape and not om_given:
                dev = np.abs(Om - pr_om)
                i, j = np.unravel_index(int(np.argmax(dev)), dev.shape)
                B.append(Para(f"Largest deviation from the paper's printed Ω: {dev.max():.2e} at "
                              f"({p.subgrid_names[i]}, {p.subgrid_names[j]}) "
                              f"({'within' if dev.max() <= 0.5e-4 + 1e-12 else 'beyond'} its "
                              "4-decimal rounding)."))
    if p.mu <= 12:
        if prev is not None and _same(R, prev[1]):
            B.append(Para(f"R is the matrix of [{prev[2]}) s above (unchanged)."))
        else:
            B += _weight_tables("R", R, pr_R, p.ug_names, R_given)
            if pr_R is not None and pr_R.shape == R.shape:
                B.append(Para(case.R_note))
    return B


def weight_blocks(ver, case) -> list:
    """The communication weights in force, segment by segment, of a Verification ``ver``
    (``case``: its :class:`edopt.paper.PaperCase` or None)."""
    p = ver.problem
    B = [Heading("Communication weights in force", 2)]
    prev = None
    for run in ver.plan.segments:
        s = run.segment
        B.append(Heading(f"Segment [{s.t_start:g}, {s.t_end:g}) s — weights: {s.weights}", 3))
        B.append(Para(_certificates(run)))
        Om = run.omega.weights.toarray()
        R = run.R.weights.toarray()
        if prev is not None and _same(Om, prev[0]) and _same(R, prev[1]):
            B.append(Para(f"Ω and R are the matrices of [{prev[2]}) s above (unchanged)."))
            prev = (Om, R, prev[2])
            continue
        B += _matrices(p, case, run, prev)
        prev = (Om, R, f"{s.t_start:g}, {s.t_end:g}")
    return B
