"""The problem of the subgrids in the scheme in one segment (plug and play).

:func:`restrict` builds it from a problem and a segment with a subgrid out of the scheme
(:mod:`edopt.model.plug`): the plan designs, certifies and solves such a segment on it.
"""
from __future__ import annotations

import numpy as np

from .problem import Problem, WeightSpec

__all__ = ["restrict"]


def restrict(p, seg):
    """The problem of the subgrids active in segment ``seg`` alone, with the data in force
    there and no events (indices re-numbered in file order): what the plan designs,
    certifies and solves on for a segment with a subgrid out of the scheme.

    Returns ``(sub, sg, dg)``: the :class:`Problem` and the index arrays of its subgrids and
    DGs in ``p``.
    """
    act = np.ones(p.m, bool) if seg.active is None else np.asarray(seg.active, bool)
    sg = np.flatnonzero(act)
    dg = np.flatnonzero(act[p.dg_subgrid])
    sg_pos = -np.ones(p.m, np.int64)
    sg_pos[sg] = np.arange(len(sg))
    dg_pos = -np.ones(p.n, np.int64)
    dg_pos[dg] = np.arange(len(dg))
    intra = p.intra_edges[np.all(np.isin(p.intra_edges, dg), axis=1)]
    flex = p.flex_edges if seg.flex_edges is None else seg.flex_edges
    flex = np.asarray(flex).reshape(-1, 2)
    flex = flex[act[flex[:, 0]] & act[flex[:, 1]]]
    ug = p.ug_edges if seg.ug_edges is None else seg.ug_edges
    w = p.weights
    sub = Problem(
        name=p.name, dg_names=tuple(p.dg_names[i] for i in dg),
        dg_subgrid=sg_pos[p.dg_subgrid[dg]], alpha=p.alpha[dg], beta=p.beta[dg],
        p_min=p.p_min[dg], p_max=p.p_max[dg], load=seg.loads[dg],
        subgrid_names=tuple(p.subgrid_names[j] for j in sg), flexible=dg_pos[p.flexible[sg]],
        intra_edges=dg_pos[intra], ug_names=p.ug_names, prices=seg.prices, W=seg.W[sg],
        flex_edges=sg_pos[flex], pinned=p.pinned[sg], ug_edges=ug, ug_pinned=p.ug_pinned,
        K1=p.K1, K2=p.K2, horizon=max(seg.t_end - seg.t_start, 1e-9),
        weights=WeightSpec(w.objective, w.lo, w.hi), pm_min=p.pm_min[sg], pm_max=p.pm_max[sg],
        ug_min=p.ug_min, ug_max=p.ug_max)
    return sub, sg, dg
