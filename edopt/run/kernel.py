"""The sampled model's kernel: its message structure, step coefficients and sample grid.

What the sampled model (:func:`edopt.run.sampled.simulate_sampled`) and the mango agents
(:mod:`edopt.run.agents`) share so that they compute the same numbers: the fixed
:class:`Channels` of a problem (one per receiver row and sender state on each link, in the
order of the loss draws), each segment's :class:`SegmentStep` coefficients and their
forward-Euler :class:`FoldedStep`, the options' checks (:func:`check_options`), the sample
grid (:func:`sample_index`, :func:`sample_bounds`), the output columns
(:func:`output_columns`) and the loss threshold (:func:`loss_threshold`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import OptionError
from ..model.problem import Problem

__all__ = ["Channels", "SegmentStep", "FoldedStep", "channel_matrix", "by_channel",
           "check_options", "sample_index", "sample_bounds", "output_columns",
           "loss_threshold"]

#: Relative tolerance when placing event times and the horizon on the sample grid.
_GRID_TOL = 1e-9


class Channels:
    """Fixed message structure of a problem: one channel per (receiver row, sender state)
    on every edge of the communication graphs, whatever its weight (weights change at
    events, the links do not).  Each block is a CSR pattern (indptr, indices) whose
    columns are sender states; ``link`` maps each channel to its link (agent pair)."""

    def __init__(self, p: Problem):
        n, m, mu = p.n, p.m, p.mu
        fol = ~p.is_flexible
        e = p.intra_edges
        fe = p.flex_edges
        ue = p.ug_edges
        n_intra, n_flex, n_ug = len(e), len(fe), len(ue)
        pinned_k = np.flatnonzero(p.ug_pinned)
        # λ rows: followers hear intra in-neighbours (L̃); flexible agents hear flexible ones
        lam_fol = fol[e[:, 0]] if n_intra else np.zeros(0, bool)
        lam_rows = np.concatenate([e[lam_fol, 0], p.flexible[fe[:, 0]]])
        lam_cols = np.concatenate([e[lam_fol, 1], p.flexible[fe[:, 1]]])
        lam_link = np.concatenate([np.flatnonzero(lam_fol), n_intra + np.arange(n_flex)])
        lam_kind = np.concatenate([np.zeros(lam_fol.sum(), np.int64), 1 + np.arange(n_flex)])
        # χ rows (n + m): a follower's χ_i row, or the flexible agent's P_M,j row (n + j)
        chi_rows = np.where(fol[e[:, 0]], e[:, 0], n + p.dg_subgrid[e[:, 0]]) if n_intra else \
            np.zeros(0, np.int64)
        self.lam = _pattern(lam_rows, lam_cols, lam_link, n, extra=lam_kind)
        self.chi = _pattern(chi_rows, e[:, 1] if n_intra else np.zeros(0, np.int64),
                            np.arange(n_intra), n + m)
        self.ug = _pattern(ue[:, 0], ue[:, 1], n_intra + n_flex + np.arange(n_ug), mu,
                           extra=np.arange(n_ug))
        rr = np.repeat(pinned_k, m)
        cc = np.tile(np.arange(m), len(pinned_k))
        self.ref = _pattern(rr, cc, n_intra + n_flex + n_ug + np.arange(len(rr)), mu)
        self.n_links = n_intra + n_flex + n_ug + len(rr)
        self.fe, self.ue = fe, ue
        self.out_deg = np.bincount(e[:, 1], minlength=n).astype(float) if n_intra else np.zeros(n)
        self.in_deg = np.bincount(e[:, 0], minlength=n).astype(float) if n_intra else np.zeros(n)


def _pattern(rows, cols, link, n_rows, extra=None):
    """Channels sorted by (row, col) as a CSR pattern: (indptr, indices, link, extra)."""
    rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
    order = np.lexsort((cols, rows))
    rows, cols, link = rows[order], cols[order], np.asarray(link, np.int64)[order]
    indptr = np.zeros(n_rows + 1, np.int64)
    np.cumsum(np.bincount(rows, minlength=n_rows), out=indptr[1:])
    ex = None if extra is None else np.asarray(extra)[order]
    return {"indptr": indptr, "indices": cols, "link": link, "extra": ex, "n_rows": n_rows}


def channel_matrix(pat, data, n_cols):
    """The CSR matrix of a channel pattern with per-channel values ``data``; explicit zeros
    are kept, so the pattern (and the summation order) is the same in every segment."""
    return sp.csr_array((np.asarray(data, float), pat["indices"], pat["indptr"]),
                        shape=(pat["n_rows"], n_cols))


def by_channel(pat):
    """The same pattern with column j = channel j (for the lossy path: same order)."""
    k = len(pat["indices"])
    return {**pat, "indices": np.arange(k, dtype=np.int64)}


class SegmentStep:
    """The per-segment step data: local diagonals, message matrices, constant terms.

    Built from one :class:`~edopt.design.plan.SegmentPlan` (its segment, Ω and R) on the
    fixed :class:`Channels` of the problem: ``*_loc`` are the diagonal (own-state)
    coefficients, ``*_data`` the per-channel message coefficients in the channels' order,
    ``g_lam`` the constant term of the λ rows (the tariff W ρ of the pinned flexible
    agents, eq. (ci1)).  :meth:`folded` gives the coefficients of one forward-Euler step.
    """

    def __init__(self, p: Problem, ch: Channels, sp_):
        seg, om, R = sp_.segment, sp_.omega, sp_.R
        K1, K2 = p.K1, p.K2
        fol = ~p.is_flexible
        deg = ch.in_deg
        # λ: flexible rows −K1(1 + b_j) λ_f, followers −K1 deg_i λ_i (eqs. (MC), (MC0))
        self.lam_loc = np.where(fol, -K1 * deg, 0.0)
        self.lam_loc[p.flexible] = -K1 * (1.0 + p.pinned)
        self.g_lam = np.zeros(p.n)
        self.g_lam[p.flexible] = K1 * p.pinned * seg.target_prices
        W_om = sp.csr_array(om.weights)
        kind = ch.lam["extra"]
        fe = ch.fe
        A_seg, G_seg = p.adjacency(seg)
        # a link that is down carries no message in this segment: its channel's weight is 0
        # (the pattern stays, so the summation order is the same in every segment)
        wf = np.asarray(W_om[fe[:, 0], fe[:, 1]]).ravel() * \
            np.asarray(sp.csr_array(A_seg)[fe[:, 0], fe[:, 1]]).ravel() if len(fe) else np.zeros(0)
        lam_data = np.where(kind == 0, K1, 0.0)
        flex = kind > 0
        lam_data[flex] = K1 * wf[kind[flex] - 1] / om.rho
        self.lam_data = lam_data
        # χ rows: followers −K2 deg_i χ_i + K2 Σ χ_l (eq. (pm2)); P_M,j: −K2 (deg_f χ_f
        # − Σ χ_l) (eq. (ER1))
        self.chi_loc = np.where(fol, -K2 * deg, 0.0)
        self.pm_loc = -K2 * deg[p.flexible]
        self.chi_data = np.full(len(ch.chi["indices"]), K2)
        # UG: −K2(1 + h_k) P_UG,k + K2/ρ(G) Σ r P_UG,l + K2 h_k W_kᵀ P_M (eqs. (agg), (ci2))
        self.ug_loc = -K2 * (1.0 + p.ug_pinned)
        ue = ch.ue
        W_R = sp.csr_array(R.weights)
        wr = np.asarray(W_R[ue[:, 0], ue[:, 1]]).ravel() * \
            np.asarray(sp.csr_array(G_seg)[ue[:, 0], ue[:, 1]]).ravel() if len(ue) else np.zeros(0)
        self.ug_data = K2 * wr[ch.ug["extra"]] / R.rho if len(ue) else np.zeros(0)
        rows = np.repeat(np.arange(p.mu), np.diff(ch.ref["indptr"]))
        self.ref_data = K2 * seg.W[ch.ref["indices"], rows]
        if seg.partial:
            self._freeze(p, ch, np.asarray(seg.active, bool))

    def _freeze(self, p: Problem, ch: Channels, active: np.ndarray) -> None:
        """A subgrid out of the scheme (:mod:`edopt.design.plug`): its agents' rows step by
        the identity (no own term, no message, no tariff), so λ, χ and P_M stay frozen."""
        off = ~active[p.dg_subgrid]
        self.lam_loc[off] = 0.0
        self.g_lam[off] = 0.0
        self.chi_loc[off] = 0.0
        self.pm_loc[~active] = 0.0
        lam_rows = np.repeat(np.arange(p.n), np.diff(ch.lam["indptr"]))
        self.lam_data = np.where(off[lam_rows], 0.0, self.lam_data)
        chi_off = np.concatenate([off, ~active])
        chi_rows = np.repeat(np.arange(p.n + p.m), np.diff(ch.chi["indptr"]))
        self.chi_data = np.where(chi_off[chi_rows], 0.0, self.chi_data)

    def folded(self, h: float) -> FoldedStep:
        """The coefficients of one forward-Euler step of period h [s] (h folded in)."""
        return FoldedStep(lam_in=h * self.lam_data, chi_in=h * self.chi_data,
                          ug_in=h * self.ug_data, ref_in=h * self.ref_data,
                          lam_self=1.0 + h * self.lam_loc, g=h * self.g_lam,
                          chi_self=1.0 + h * self.chi_loc, pm_self=h * self.pm_loc,
                          ug_self=1.0 + h * self.ug_loc)


@dataclass(frozen=True, eq=False)
class FoldedStep:
    """One segment's step x[k+1] = x[k] + h(M_loc x[k] + M_nb x[k−d] + g), h folded in.

    ``*_in`` are the message coefficients per channel (h × :class:`SegmentStep`'s
    ``*_data``); ``lam_self``, ``chi_self``, ``ug_self`` the own-state factors 1 + h·loc;
    ``pm_self`` is h × the P_M,j row's coefficient of χ_f (P_M,j itself has factor 1);
    ``g`` the constant term h g of the λ rows.  The sampled model and the agents both step
    with these arrays, so they round alike.
    """

    lam_in: np.ndarray
    chi_in: np.ndarray
    ug_in: np.ndarray
    ref_in: np.ndarray
    lam_self: np.ndarray
    g: np.ndarray
    chi_self: np.ndarray
    pm_self: np.ndarray
    ug_self: np.ndarray


def sample_index(t: float, h: float) -> int:
    """The first sample index k with k h >= t (within the grid tolerance)."""
    return int(math.ceil(t / h - _GRID_TOL * max(1.0, t / h)))


def sample_bounds(segments, horizon: float, h: float) -> list[int]:
    """The first step of each segment and the last step K (the first sample at or after
    the horizon): events take effect at the first sample at or after their time.

    Raises
    ------
    OptionError
        Two events within one sample step (a segment without a step).
    """
    K = sample_index(horizon, h)
    bounds = [0] + [sample_index(s.t_end, h) for s in segments[:-1]] + [K]
    for s, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
        if b <= a:
            raise OptionError(f"sample h = {h:g} s: the events at t = "
                              f"{segments[s].t_start:g} s and "
                              f"{segments[s].t_end:g} s fall in one sample step; "
                              "choose a smaller h")
    return bounds


def loss_threshold(loss: float) -> np.uint64:
    """A message is lost when its raw 64-bit draw of ``PCG64`` falls below this: p·2⁶⁴."""
    return np.uint64(min(int(loss * 2.0 ** 64), 2 ** 64 - 1))


def output_columns(bounds, stride, times, h) -> list[tuple[int, float, int]]:
    """Output columns (step, label time, segment) in time order.

    ``bounds`` are the segments' first steps and the last step (:func:`sample_bounds`),
    ``stride`` the output grid in whole steps, ``times`` the requested times [s].  Each
    segment gives its grid steps and both its bounds (an event instant appears twice:
    before and after); a requested time on the grid is a step, one off the grid is an extra
    column holding the state of the last sample at or before it
    (:mod:`edopt.run.sampled`'s docstring).
    """
    nseg = len(bounds) - 1
    req = []
    for t in times:
        kk = int(math.floor(t / h + _GRID_TOL * max(1.0, t / h)))
        req.append((kk, t, abs(t - kk * h) <= _GRID_TOL * max(1.0, t)))
    cols = []
    for s in range(nseg):
        a, b = bounds[s], bounds[s + 1]
        steps = {a, b} | set(range(-(-a // stride) * stride, b, stride))
        extra: dict[int, list] = {}
        for kk, t, on_grid in req:
            if on_grid and a <= kk <= b:
                steps.add(kk)
            elif not on_grid and (a <= kk < b or (s == nseg - 1 and kk >= b)):
                kk = min(kk, b)
                steps.add(kk)
                extra.setdefault(kk, []).append(t)
        for kk in sorted(steps):
            cols.append((kk, kk * h, s))
            cols += [(kk, t, s) for t in sorted(extra.get(kk, ()))]
    return cols


def check_options(sample, delay, loss, seed) -> float:
    """Check the sampled model's options and return the sampling period h [s].

    Raises
    ------
    OptionError
        Naming the option: ``sample`` not a finite number > 0, ``delay`` not a whole
        number >= 0, ``loss`` not a probability in [0, 1), ``seed`` not a whole number >= 0.
    """
    try:
        h = float(sample)
    except (TypeError, ValueError):
        raise OptionError(f"sample: expected a number of seconds, found {sample!r}") from None
    if not (math.isfinite(h) and h > 0):
        raise OptionError(f"sample: must be a finite number > 0 [s], found {sample!r}")
    if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) or delay < 0:
        raise OptionError(f"delay: must be a whole number of steps >= 0, found {delay!r}")
    try:
        pl = float(loss)
    except (TypeError, ValueError):
        raise OptionError(f"loss: expected a probability, found {loss!r}") from None
    if not 0 <= pl < 1:
        raise OptionError(f"loss: must be a probability in [0, 1), found {loss!r}")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))
                             or seed < 0):
        raise OptionError(f"seed: must be a whole number >= 0, found {seed!r}")
    return h
