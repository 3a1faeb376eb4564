"""Exact stability margins of the sampled, delayed scheme (:mod:`edopt.run.sampled`).

For each segment the linear loop (no DG limits) split as in :func:`edopt.run.sampled.split_loop`
is x[k+1] = x[k] + h(M_loc x[k] + M_nb x[k−d] + g).

**Structure.**  In the state order [λ_F, λ of the followers, χ_f, χ of the followers, P_M,
P_UG] both M_loc and M_nb are block lower triangular (the MCs drive the estimator, the
estimator drives P_M, P_M drives the UGs; nothing feeds back), so the characteristic
polynomial det(z^{d+1} I − z^d (I + hM_loc) − hM_nb) factors over the diagonal blocks.  Every
non-trivial block has the form x[k+1] = x[k] + hK(−D∘x[k] + A x[k−d]) with D > 0 diagonal (the
local part) and A >= 0 (the messages):

=================  ====  ==================  ============================================
block              K     D                   A
=================  ====  ==================  ============================================
``mc``             K1    1 + b_j             (𝒜∘Ω)/ρ(𝒜)  (eqs. (MC), (ci1))
``mc-followers:j`` K1    followers' in-deg.  follower-to-follower adjacency (eq. (MC0))
``est-followers:j`` K2   the same            the same  (eq. (pm2))
``ug``             K2    1 + h_k             (G∘R)/ρ(G)  (eqs. (agg), (ci2))
=================  ====  ==================  ============================================

(identical subgrid blocks are computed once).  The remaining 2m diagonal entries are zero:
each flexible agent's χ_f (no equation changes it) and each P_M,j (an integrator).  They are
the **marginal modes**: eigenvalue 0 of M, eigenvalue 1 of I + hM and of every delayed
iteration, for every h and d.  They are semisimple (the kernel of M has dimension 2m: χ
constant per subgrid and any P_M), so they neither grow nor decay: they carry the
conserved quantities (χ_f and the estimator invariant 𝒬ᵀ(χ − ΔP) + P_M of Theorem TH21),
which select *which* equilibrium the loop reaches (the power deficit).  In a segment with
subgrids out of the scheme (:mod:`edopt.design.plug`) their states are frozen (their rows
of M are zero): each of them, λ and χ of their DGs and P_M,j, is one more marginal mode
(:func:`marginal_count`), and the blocks are those of the subgrids in the scheme.  Hence
ρ(I + hM) = 1 always; convergence is decided by the other modes, and ``rate`` is their
spectral radius.

**Undelayed: max_step.**  |1 + hμ| < 1 ⇔ 0 < h < 2|Re μ|/|μ|² for Re μ < 0, so the largest
stable step is min over non-marginal modes of 2|Re μ|/|μ|² (0 if a mode has Re μ >= 0).

**Delayed: delay_margin_steps.**  The largest d such that the delayed iteration is stable
for every delay 0..d: the spectral radius of each block's companion matrix
[[I − hKD, 0, …, hKA], [I, 0, …], …] (size b(d+1)) is computed for d = 0, 1, … until it
reaches 1 (dense eigenvalues below :data:`DENSE_MAX`, ARPACK above).  If it reaches
``max_delay`` still stable, :func:`frequency_sweep` decides between "stable for every
delay" (margin inf) and "unknown beyond max_delay" (``None``).  The scan is skipped
when a block carries the delay-independent certificate
γ = ρ(diag(hK/(1 − |1 − hK D_i|)) A) < 1 (with hK D_i < 2): a root |z| >= 1 of
z^d(zI − A0)x = hKA x would need ρ(z^{−d}(zI − A0)^{−1}hKA) >= 1, but entrywise
|z − a_i| >= 1 − |a_i| and Wielandt's theorem bound that spectral radius by γ.  For
h <= 1/(K max D) (``positive_step``) the iteration is a positive system and γ = ρ(D⁻¹A),
< 1 exactly when the block is Hurwitz, so the margin is infinite.

**Continuous time (h → 0).**  ẋ = −KD x + KA x(t − τ) with A >= 0: a root with Re s >= 0
of det(sI + KD − KA e^{−sτ}) needs ρ((sI + KD)^{−1}KA e^{−sτ}) >= 1, but
|e^{−sτ}| <= 1, |s + KD_i| >= KD_i, and Wielandt bound it by ρ(D⁻¹A) < 1 (the Metzler
block −D + A is Hurwitz iff ρ(D⁻¹A) < 1).  So the continuous-time delay margin of this
split is **infinite** whenever the undelayed loop is Hurwitz (delay-independent
stability of positive delay systems, cf. Haddad & Chellaboina, Syst. Control Lett. 51,
2004), and 0 otherwise; ``continuous_gain`` = max over blocks of ρ(D⁻¹A).  The discrete
margin agrees at small h: below ``positive_step`` it is infinite too (a test cross-checks
by the dense companion of the whole loop).  A finite delay margin is therefore a
*sampling* effect: it appears only for h between ``positive_step`` and ``max_step``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..design.sampling import (DENSE_MAX, MAX_DELAY, STABLE_TOL, Block, companion, delay_margin,
                               frequency_sweep, spectral_radius_delayed, step_margin)
from ..errors import OptionError
from ..model.problem import Problem

__all__ = ["Block", "SegmentMargins", "Margins", "loop_blocks", "marginal_count", "margins", "companion",
           "spectral_radius_delayed", "frequency_sweep", "stability_map", "loop_radius", "full_companion",
           "DENSE_MAX", "MAX_DELAY", "STABLE_TOL"]


def loop_blocks(problem: Problem, omega, R, seg=None) -> list[Block]:
    """The non-trivial diagonal blocks of the split loop (module docstring).

    With ``seg`` a segment where some subgrids are out of the scheme (``seg.partial``,
    :mod:`edopt.design.plug`), the blocks of the active subgrids alone: ``mc`` on 𝒜 in
    force among them, the follower blocks of the active subgrids; the frozen states are
    not in any block (:func:`marginal_count`)."""
    p = problem
    fol = ~p.is_flexible
    on = np.ones(p.m, bool)
    # the graphs in force (links down removed; the plan's weights are 0 there anyway)
    A, G = (p.A, p.G) if seg is None else p.adjacency(seg)
    if seg is not None and seg.partial:
        on = np.asarray(seg.active, bool)
        idx = np.flatnonzero(on)
        A = sp.csr_array(p.adjacency(seg)[0], dtype=float)[idx][:, idx]
        omega_w = sp.csr_array(omega.weights, dtype=float)[idx][:, idx]
        blocks = [Block("mc", p.K1, 1.0 + p.pinned[idx].astype(float),
                        sp.csr_array(A.multiply(omega_w)) / omega.rho)]
    else:
        blocks = [Block("mc", p.K1, 1.0 + p.pinned.astype(float),
                        sp.csr_array(sp.csr_array(A, dtype=float).multiply(omega.weights)) / omega.rho)]
    L = p.L.tocsr()
    seen: dict[bytes, int] = {}
    sub_blocks: list[list] = []
    starts = np.searchsorted(p.dg_subgrid, np.arange(p.m + 1))
    for j in range(p.m):
        idx = np.arange(starts[j], starts[j + 1])
        f_idx = idx[fol[idx]]
        if len(f_idx) == 0 or not on[j]:
            continue
        Lj = L[f_idx][:, f_idx].toarray()
        D = Lj.diagonal().astype(float)  # in-degree (edges from the flexible agent too)
        A = np.diag(D) - Lj
        key = D.tobytes() + A.tobytes()
        if key in seen:
            sub_blocks[seen[key]][2] += 1
            continue
        seen[key] = len(sub_blocks)
        sub_blocks.append([p.subgrid_names[j], (D, A), 1])
    for name, (D, A), cnt in sub_blocks:
        for tag, K in (("mc-followers", p.K1), ("est-followers", p.K2)):
            blocks.append(Block(f"{tag}:{name}", K, D, sp.csr_array(A), cnt))
    blocks.append(Block("ug", p.K2, 1.0 + p.ug_pinned.astype(float),
                        sp.csr_array(sp.csr_array(G, dtype=float).multiply(R.weights)) / R.rho))
    return blocks


def marginal_count(p: Problem, seg=None) -> int:
    """The loop's marginal modes (eigenvalue 0 of M, modulus 1 of every iteration) in a
    segment: 2 per subgrid in the scheme (χ_f and P_M,j, module docstring), and every state
    of a subgrid out of the scheme (λ and χ of its n_j DGs and P_M,j: 2 n_j + 1, frozen,
    their rows of M are zero, so each is an eigenvalue 0 with its own eigenvector)."""
    if seg is None or not seg.partial:
        return 2 * p.m
    on = np.asarray(seg.active, bool)
    n_out = int(np.sum(~on[p.dg_subgrid]))
    return 2 * int(on.sum()) + 2 * n_out + int((~on).sum())


@dataclass(frozen=True, eq=False)
class SegmentMargins:
    """Margins of one segment's linear loop (module docstring for every number)."""

    index: int
    t_start: float
    t_end: float
    n_modes: int
    marginal: int  # modes at 0 (modulus 1 for I + hM): the conserved quantities
    max_step: float  # [s]
    limiting_block: str
    limiting_mode: complex
    positive_step: float  # [s] below it: stable for every delay
    continuous_gain: float  # max ρ(D⁻¹A); < 1 ⇒ continuous delay margin inf
    continuous_delay_margin: float  # [s]
    sample: float | None = None
    rate: float | None = None  # max |1 + hμ| over the non-marginal modes
    delay_margin_steps: float | None = None  # inf, a whole number, -1 (unstable at d = 0)
    delay_margin_s: float | None = None
    rho_at_margin: float | None = None
    rho_past_margin: float | None = None
    delay_block: str = ""
    delay_method: str = ""  # certificate (γ < 1), scan (companion ρ), sweep (unit circle)
    certificate: float | None = None  # max γ(h) over the blocks
    max_delay: int = MAX_DELAY

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in (
            "index", "t_start", "t_end", "n_modes", "marginal", "max_step", "limiting_block",
            "positive_step", "continuous_gain", "continuous_delay_margin", "sample", "rate",
            "delay_margin_steps", "delay_margin_s", "rho_at_margin", "rho_past_margin",
            "delay_block", "delay_method", "certificate", "max_delay")}
        mu = self.limiting_mode
        d["limiting_mode"] = [float(mu.real), float(mu.imag)]
        return d


@dataclass(frozen=True, eq=False)
class Margins:
    problem: Problem
    segments: tuple[SegmentMargins, ...]

    def to_dict(self) -> dict:
        return {"problem": self.problem.name, "segments": [s.to_dict() for s in self.segments]}


def _segment_margins(p, sp_, h, max_delay) -> SegmentMargins:
    seg = sp_.segment
    blocks = loop_blocks(p, sp_.omega, sp_.R, seg)
    best = (math.inf, "", 0j)
    rate = 0.0
    marginal = marginal_count(p, seg)
    n_modes = marginal
    for b in blocks:
        mu = b.modes()
        n_modes += len(mu) * b.count
        hz, z = step_margin(b, mu)
        if hz < best[0]:
            best = (hz, b.name, z)
        if h is not None and len(mu):
            rate = max(rate, float(np.max(np.abs(1 + h * mu))))
    gains = [b.gain() for b in blocks]
    cg = max(gains)
    pos = min(1.0 / (b.K * float(np.max(b.D))) for b in blocks if b.size)
    out = dict(index=seg.index, t_start=seg.t_start, t_end=seg.t_end, n_modes=n_modes,
               marginal=marginal, max_step=best[0], limiting_block=best[1],
               limiting_mode=best[2], positive_step=pos, continuous_gain=cg,
               continuous_delay_margin=math.inf if cg < 1 else 0.0, max_delay=max_delay)
    if h is not None:
        res = [(b.name,) + delay_margin(b, h, max_delay) for b in blocks]
        finite = [r for r in res if r[1] is not None and r[1] != math.inf]
        unknown = [r for r in res if r[1] is None]
        if finite:  # the block that loses stability first decides
            name, steps, r_at, r_past, _, how = min(finite, key=lambda r: r[1])
        elif unknown:
            name, steps, r_at, r_past, _, how = unknown[0]
        else:
            name, steps, r_at, r_past = "", math.inf, None, None
            how = "sweep" if any(r[5] == "sweep" for r in res) else "certificate"
        if steps is not None and steps != math.inf:  # the whole loop's ρ, not one block's
            r_past = loop_radius(blocks, h, int(steps) + 1)
            r_at = None if steps < 0 else loop_radius(blocks, h, int(steps))
        out.update(sample=h, rate=rate, delay_margin_steps=steps,
                   delay_margin_s=None if steps is None else (steps * h if steps >= 0 else -1.0),
                   rho_at_margin=r_at, rho_past_margin=r_past, delay_block=name, delay_method=how,
                   certificate=max(r[4] for r in res))
    return SegmentMargins(**out)


def margins(problem: Problem, plan, *, sample: float | None = None, at: float | None = None,
            max_delay: int = MAX_DELAY) -> Margins:
    """Stability margins of every segment's loop (or of the segment in force at ``at``).

    Parameters
    ----------
    problem : Problem
    plan : Plan
        The designed scheme (``edopt.plan(problem, ground_truth=False)`` is enough).
    sample : float, optional
        Step h [s] at which to compute the convergence factor and the delay margin.
    at : float, optional
        Only the segment in force at this time [s].
    max_delay : int
        Largest delay [steps] the scan tries before reporting ``None`` (unknown beyond).

    Returns
    -------
    Margins
    """
    if sample is not None and not (math.isfinite(float(sample)) and float(sample) > 0):
        raise OptionError(f"sample: must be a finite number > 0 [s], found {sample!r}")
    if isinstance(max_delay, bool) or not isinstance(max_delay, (int, np.integer)) or max_delay < 0:
        raise OptionError(f"max_delay: must be a whole number >= 0, found {max_delay!r}")
    if getattr(plan, "problem", None) is not problem:
        raise OptionError("plan: expected the Plan of this problem (edopt.plan(problem)); "
                          "margins never builds one")
    segs = plan.segments
    if at is not None:
        idx = problem.segment_at(float(at)).index
        segs = [plan.segments[idx]]
    h = None if sample is None else float(sample)
    return Margins(problem, tuple(_segment_margins(problem, s, h, int(max_delay)) for s in segs))


def loop_radius(blocks, h: float, d: int) -> float:
    """ρ of the whole delayed iteration at step h and delay d: the largest over the loop's
    blocks (:func:`loop_blocks`; marginal modes excluded)."""
    return max(spectral_radius_delayed(b, float(h), int(d)) for b in blocks)


def stability_map(problem: Problem, seg_plan, hs, ds) -> np.ndarray:
    """(len(hs), len(ds)) spectral radius of the delayed iteration (max over the blocks,
    marginal modes excluded) for each step h and delay d."""
    blocks = loop_blocks(problem, seg_plan.omega, seg_plan.R, seg_plan.segment)
    out = np.empty((len(hs), len(ds)))
    for i, h in enumerate(hs):
        for j, d in enumerate(ds):
            out[i, j] = loop_radius(blocks, h, d)
    return out


def full_companion(M_loc, M_nb, h: float, d: int) -> np.ndarray:
    """Dense companion of the whole split loop (for cross-checks on small cases)."""
    N = M_loc.shape[0]
    A0 = np.eye(N) + h * M_loc.toarray()
    Ad = h * M_nb.toarray()
    if d == 0:
        return A0 + Ad
    C = np.zeros((N * (d + 1), N * (d + 1)))
    C[:N, :N] = A0
    C[:N, N * d:] = Ad
    C[N:, :N * d] = np.eye(N * d)
    return C

