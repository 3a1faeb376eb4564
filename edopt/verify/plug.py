"""The conserved quantity across a subgrid joining or leaving (Theorem TH21).

Each subgrid j in the scheme carries c_j = 𝒬_jᵀ(χ − ΔP) + P_M,j, conserved between events
(VF11 measures its drift).  Across a membership event (:mod:`edopt.design.plug`) the new
set's quantity must be what TH21 needs: each subgrid that stays keeps its c_j (the load
steps' local injection keeps it too), and each joiner starts with c_j = 0, so the mismatch
states of the new set sum to its deficit.  :func:`handover_jump` is the largest departure
from that over the subgrids in the scheme after the event, with the one it is at; VF11
reports it when it exceeds the segment's own drift.  The ``naive`` hand-over fails it by
the joiner's mismatch 𝒬_jᵀΔP at the join.
"""
from __future__ import annotations

import numpy as np

__all__ = ["handover_jump", "terms"]


def terms(p, lam, chi, P_M, loads) -> np.ndarray:
    """c_j = 𝒬_jᵀ(χ − (d − P(λ))) + P_M,j per subgrid [kW] for one state."""
    return p.subgrid_sum(chi - (loads - p.output(lam))) + P_M


def handover_jump(ctx) -> tuple[float, str]:
    """(max_j |c_j(t_e+) − c_j expected|, where) over the subgrids in the scheme after the
    event at ``ctx.segment``'s start (module docstring); (0, "") with no column there."""
    p, seg, tr = ctx.problem, ctx.segment, ctx.trajectory
    if seg.index == 0 or len(ctx.cols) == 0:
        return 0.0, ""
    prev = p.segments[seg.index - 1]
    before = tr.segments[seg.index - 1].state_end
    n, m = p.n, p.m
    c0 = terms(p, before[:n], before[n:2 * n], before[2 * n:2 * n + m], prev.loads)
    k = int(ctx.cols[0])
    c1 = terms(p, tr.lam[:, k], tr.chi[:, k], tr.P_M[:, k], seg.loads)
    expected = np.where(np.isin(np.arange(m), seg.joined), 0.0, c0)
    on = np.ones(m, bool) if seg.active is None else np.asarray(seg.active, bool)
    err = np.where(on, np.abs(c1 - expected), 0.0)
    j = int(np.argmax(err))
    return float(err[j]), (f"hand-over at t = {seg.t_start:g} s: {p.subgrid_names[j]} "
                           f"(c_j = {c1[j]:.6g} kW, expected {expected[j]:.6g} kW)")
