"""The sampled execution model: agents that update every h seconds over real links.

``simulate_sampled(problem, plan, sample=h, delay=d, loss=p, seed=s)`` runs the plan's
scheme as a network of sampled agents and returns the same :class:`Trajectory` layout as
:func:`edopt.run.continuous.simulate` (a :class:`SampledTrajectory`, with
``execution = {"model": "sampled", "sample": h, "delay": d, "loss": p, "seed": s}``).
Its message structure, step coefficients and sample grid are :mod:`edopt.run.kernel`'s,
shared with the mango agents (:mod:`edopt.run.agents`).

Agents and what they own (state x = [λ, χ, P_M, P_UG] of :mod:`edopt.run.loop`):

- DG agent i owns λ_i and χ_i; the flexible agent of subgrid j also owns P_M,j;
- UG agent k owns P_UG,k;
- the VPP owns nothing that changes between events: it announces the tariff W ρ with
  each event (eq. (ci1)) and relays the reference W_kᵀ P_M to the pinned UGs (eq. (ci2)).

**Sampled agents.**  At every sample instant t_k = k h each agent takes one forward-Euler
step of its own equation, using its own current state and the latest values it has
*received*.  Without delay and loss this is exactly x[k+1] = (I + hM) x[k] + h g with the
closed loop (M, g) of :func:`edopt.run.loop.closed_loop` (a test checks it to 1e-12).
The estimator integrates the *actual* output change of its DG: per step
ΔP_i = P_i[k+1] − P_i[k] of the clipped outputs P = clip((λ − β)/2α, p_min, p_max), so a
saturated DG has ΔP_i = 0 exactly as Ṗ_i = 0 in the continuous loop, and the estimator's
invariant 𝒬ᵀ(χ − ΔP) + P_M (Theorem TH21) is conserved per step to rounding.

**Messages** (the split M = M_loc + M_nb of :func:`split_loop`; an entry of M is *local*
when its row and column states are owned by the same agent, otherwise it is a message):

- λ_l of a DG to its intra-cluster out-neighbours (eqs. (MC0), through L̃), and a flexible
  agent's λ to the flexible agents that hear it (eq. (MC), through 𝒜∘Ω);
- χ_l to its intra-cluster out-neighbours (eq. (pm2) through L̃ and, for the flexible
  agent's P_M,j, eq. (ER1) through B̃);
- P_UG,l to the UG agents that hear it (eq. (agg), through G∘R);
- P_M,j to each pinned UG k, relayed by the VPP as W_kᵀ P_M (eq. (ci2)): one message per
  (k, j) with W_jk's coefficient, relayed without extra delay.

A DG's own output change ΔP_i enters its χ_i (or P_M,j) *through its own λ step*, which
used the received λ's: those λ's are the same received copies (one packet per link carries
λ_l and χ_l together).  **Not** a message: the tariff W ρ of the pinned flexible agents
(eq. (ci1)); it changes only at events and edopt assumes it is delivered with the event
(an acknowledged broadcast), so neither delayed nor lost.

**Delay.**  A value sent at step k is used by its receivers from step k + d on (d >= 0
whole steps, τ = d h); an agent's own state is always current.  Before t = 0 every agent's
history is its initial state.  This is x[k+1] = x[k] + h(M_loc x[k] + M_nb x[k−d] + g), the
iteration whose stability :mod:`edopt.verify.margins` computes exactly.  With a delay the plain
invariant is not conserved while messages are in flight; the conserved quantity adds the
estimator mass in flight, h K2 Σ_{s=k−d}^{k−1} 𝒬ᵀ(o∘χ[s]) (o the intra-cluster out-degrees;
minus its value for the initial history), and that is what ``invariant_drift`` measures
for sampled runs.

**Packet loss.**  Each message on each link (one link per ordered pair of agents) is lost
independently with probability p at every step; the receiver keeps the last value it
received.  Draws are raw 64-bit outputs of ``PCG64(SeedSequence(seed))`` (a message is lost
when its draw is below p·2^64): the same seed gives the same run, bit for bit.  With loss
the in-flight accounting above no longer telescopes (a stale value is used twice), the
invariant drifts, and the subgrids' P_M can settle off the power deficit: verification reports it (VF03, VF04, VF11).
A subgrid out of the scheme (``subgrid_leave``, :mod:`edopt.design.plug`) sends the state it
is frozen at once, reliably, and is then silent (:func:`edopt.run.agents.spec.sends`): its
messages of the rounds it is out are never lost, so that its out-neighbours hold its
frozen state when it rejoins (the draws are made all the same: the other links' are
unchanged).

**Events** take effect at the first sample instant at or after the event time (the
segment boundary of the plan); the weights of the new segment are the plan's, and load
steps are injected locally as in :func:`edopt.run.continuous.simulate`.  A link taken down by an
event (``link_down``) simply stops carrying messages from that instant (its channel's
weight is 0 in the segment: :meth:`Problem.adjacency`), and a repaired one (``link_up``)
carries them again; the weights of the other links are the plan's rule's (``fixed``,
``renormalize``, ``local``, ``redesign``: :mod:`edopt.plan`).  The run ends at the first
sample instant at or after the horizon.  Output columns are sample instants (every
``dt``, rounded to whole steps), event instants (twice: before and after), and requested
times, which hold the state of the last sample at or before them (agents' states are
piecewise constant between samples).

**Divergence.**  When a state exceeds :data:`DIVERGENCE_FACTOR` times the problem's scale
(or is not finite) the run stops; the trajectory records ``diverged_at`` [s] and the
growth modulus per step estimated from the last steps' finite increments (for the linear
loop they obey the same iteration as the state, without g; a defective dominant eigenvalue,
as with K1 = K2 where λ drives χ at the same rate, adds a polynomial factor that fades only
slowly), and verification reports VF15 with finite numbers instead of overflowing.  When
fewer than two checks saw a finite increment (the run blew up before its second check), the
growth is that of max|x| per step since t = 0, and if the state overflowed to inf it is the
lower bound (float max / scale)^(1/k) (``growth_lower``: "at least"); never inf.
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import OptionError
from ..util.matvec import MatVec
from .loop import closed_loop, step_membership
from ..model.problem import Problem
from .continuous import run_inputs
from .kernel import (Channels, SegmentStep, by_channel, channel_matrix, check_options,
                     loss_threshold, output_columns, sample_bounds)
from .trajectory import LIMIT_TOL, SegmentRun, Trajectory

__all__ = ["simulate_sampled", "SampledTrajectory", "split_loop", "owners",
           "full_state", "DIVERGENCE_FACTOR", "CHECK_EVERY", "LOSS_COMPENSATIONS"]

#: A run stops when max|x| exceeds this factor times the problem's scale.
DIVERGENCE_FACTOR = 1e6
#: Steps between divergence checks (each a max over the state).
CHECK_EVERY = 8


@dataclass(frozen=True, eq=False)
class SampledTrajectory(Trajectory):
    """A :class:`Trajectory` of the sampled model, with its divergence record.

    ``diverged_at`` is the time [s] at which the run stopped (None: it ran to the end),
    ``growth`` the growth modulus of the error per step estimated from the last steps, and
    ``bound`` the value max|x| had to exceed; ``growth_lower`` True when ``growth`` is only
    a lower bound (the state overflowed before two checks: module docstring).
    """

    diverged_at: float | None = None
    growth: float | None = None
    bound: float = math.inf
    steps: int = 0
    growth_lower: bool = False

    def to_dict(self, times=()) -> dict:
        d = super().to_dict(() if self.diverged_at is not None else times)
        d["execution"] = dict(self.execution)
        d["divergence"] = None if self.diverged_at is None else {
            "diverged_at": self.diverged_at, "growth_per_step": self.growth,
            "growth_is_lower_bound": self.growth_lower, "bound": self.bound}
        d["steps"] = self.steps
        return d


def owners(problem: Problem) -> np.ndarray:
    """(N,) the agent owning each state: DG i for λ_i, χ_i; the flexible DG of subgrid j
    for P_M,j; n + k for P_UG,k."""
    p = problem
    return np.concatenate([np.arange(p.n), np.arange(p.n), p.flexible, p.n + np.arange(p.mu)])


def split_loop(problem: Problem, seg, omega, R):
    """The closed loop ẋ = Mx + g split into its local and message parts.

    Returns ``(M_loc, M_nb, g)`` (sparse CSR, dense) with M_loc + M_nb = M of
    :func:`edopt.run.loop.closed_loop`: an entry is local when its row and column states
    belong to the same agent (:func:`owners`), a message otherwise (module docstring).
    The delayed iteration is x[k+1] = x[k] + h(M_loc x[k] + M_nb x[k−d] + g).
    """
    M, g = closed_loop(problem, seg, omega, R)
    C = M.tocoo()
    own = owners(problem)
    loc = own[C.row] == own[C.col]
    shape = M.shape
    M_loc = sp.csr_array((C.data[loc], (C.row[loc], C.col[loc])), shape=shape)
    M_nb = sp.csr_array((C.data[~loc], (C.row[~loc], C.col[~loc])), shape=shape)
    return M_loc, M_nb, g


# --------------------------------------------------------------------------- the run
#: The loss rules of the estimator's messages (module docstring).
LOSS_COMPENSATIONS = ("none", "running-sum")


def simulate_sampled(problem: Problem, plan, *, sample: float, delay: int = 0,
                     loss: float = 0.0, seed=None, times=(), dt: float | None = None,
                     loss_compensation: str = "none", cost: bool = False) -> SampledTrajectory:
    """Run the plan's scheme as sampled agents with delayed, lossy links (module doc).

    Parameters
    ----------
    problem : Problem
    plan : Plan
        The designed scheme (:func:`edopt.plan`; ``ground_truth=False`` is enough to run).
    sample : float
        The sampling period h [s] of every agent.
    delay : int
        Link delay d in whole steps (τ = d h).
    loss : float
        Probability in [0, 1) that a message on a link is lost at a step.
    seed : int, optional
        Seed of the loss draws (``SeedSequence``); None draws fresh entropy, recorded in
        ``execution["seed"]`` so the run can be repeated.
    times : iterable of float
        Extra output times [s] (holding the last sample's state).
    dt : float, optional
        Output grid step [s], rounded to whole steps (default as :func:`simulate`).
    loss_compensation : {"none", "running-sum"}
        How the estimator's messages survive loss: ``none`` (the receiver keeps the last
        value; the invariant drifts) or ``running-sum`` (mass-preserving running sums: the
        invariant holds and P_M settles at the power deficit; module docstring).
    cost : bool
        Also integrate the distributed dispatch's cost rate C(t) = Σ_i (α_iP_i² + β_iP_i)
        + ρᵀP_UG [$/h] of each segment, exactly: the agents hold their states between
        samples, so the integral over a segment's steps is the sum h·C(x[k]) [$ after /3600]
        (``execution["cost_integral_usd"]``, one per segment, over the sample-aligned span
        ``execution["cost_span_s"]``; a diverged run's last entry is partial).

    Returns
    -------
    SampledTrajectory

    Raises
    ------
    OptionError
        Bad sample, delay, loss, seed, time, step or loss_compensation; two events within
        one sample step.
    """
    t_wall = time.perf_counter()
    p = problem
    h = check_options(sample, delay, loss, seed)
    d = int(delay)
    loss = float(loss)
    if loss_compensation not in LOSS_COMPENSATIONS:
        raise OptionError(f"loss_compensation: choose one of {', '.join(LOSS_COMPENSATIONS)}, "
                          f"found {loss_compensation!r}")
    plan, times, dt = run_inputs(p, plan, times=times, dt=dt, step=h)
    stride = max(int(round(dt / h)), 1)
    ss = np.random.SeedSequence(seed)
    rng = np.random.Generator(np.random.PCG64(ss))
    seed_used = int(ss.entropy) if seed is None else seed
    bounds = sample_bounds([s.segment for s in plan.segments], p.horizon, h)
    run = _SampledRun(p, plan, h, d, loss, rng, output_columns(bounds, stride, times, h),
                      compensate=loss_compensation == "running-sum", bounds=bounds)
    if cost:
        run.costs = []
    for s_idx, sp_ in enumerate(plan.segments):
        if run.run_segment(s_idx, sp_, bounds[s_idx + 1]):
            break
    execution = {"model": "sampled", "sample": h, "delay": d, "loss": loss, "seed": seed_used}
    if loss_compensation != "none":
        execution["loss_compensation"] = loss_compensation
    if cost:
        execution["cost_integral_usd"] = list(run.costs)
        execution["cost_span_s"] = [(bounds[i] * h, bounds[i + 1] * h)
                                    for i in range(len(run.costs))]
    return run.trajectory(plan, execution, t_wall)


class _SampledRun:
    """One sampled run's state: the ring buffers of x[k], the clipped outputs, the loss
    draws' buffers, the output columns filled so far and the divergence record."""

    def __init__(self, p: Problem, plan, h: float, d: int, loss: float, rng, cols, *,
                 compensate: bool = False, bounds=None):
        n, m, mu = p.n, p.m, p.mu
        self.p, self.plan, self.h, self.d = p, plan, h, d
        self.cols, self.T, self.col, self.k = cols, len(cols), 0, 0
        self.out_t = np.array([c[1] for c in cols])
        self.out = {nm: np.empty((sz, self.T))
                    for nm, sz in (("lam", n), ("chi", n), ("pm", m), ("ug", mu))}
        self.ch = ch = Channels(p)
        init = p.initial
        lam, chi = np.array(init.lam, float), np.array(init.chi, float)
        pm, ug = np.array(init.P_M, float), np.array(init.P_UG, float)
        self.inv2a = 1.0 / (2 * p.alpha)
        self.P = np.clip(lam * self.inv2a - p.beta * self.inv2a, p.p_min, p.p_max)  # as in the step
        scale = max(1.0, *(float(np.max(np.abs(v), initial=0.0)) for v in (lam, chi, pm, ug)),
                    *(float(np.max(np.abs(np.concatenate([s.reachable.P, s.reachable.P_M,
                                                           s.reachable.P_UG]))))
                      for s in plan.segments))
        self.bound = DIVERGENCE_FACTOR * scale
        # ring buffers: row k % L holds x[k]; the d + 1 most recent states plus the one being
        # computed (L = d + 2, so the new, current and delayed rows never alias); the history
        # before t = 0 is the initial state
        self.L = d + 2
        self.bufs = [np.repeat(v[None, :], self.L, axis=0) for v in (lam, chi, pm, ug)]
        self.pats = pats = (ch.lam, ch.chi, ch.ug, ch.ref)
        self.lossy = loss > 0
        if self.lossy:
            self.copies = [v[pt["indices"]].copy() for v, pt in zip((lam, chi, ug, pm), pats)]
            self.links = [pt["link"] for pt in pats]
            self.bitgen = rng.bit_generator
            self.lost_below = loss_threshold(loss)
            self.arrive = np.empty(ch.n_links, bool)
            self.gathered = [np.empty(len(pt["indices"])) for pt in pats]
            self.masks = [np.empty(len(pt["indices"]), bool) for pt in pats]
            # plug and play: per segment, the subgrids out of the scheme (None: all in), and
            # each channel's sender subgrid (λ, χ: a DG's; P_UG: none; the relays: j)
            segs = [s.segment for s in plan.segments]
            self.out_sub = [None if not s.partial else ~np.asarray(s.active, bool) for s in segs]
            if any(o is not None for o in self.out_sub):
                self.event_steps = np.asarray(bounds[1:-1], int)
                self.src_sub = [p.dg_subgrid[ch.lam["indices"]], p.dg_subgrid[ch.chi["indices"]],
                                None, ch.ref["indices"]]
            else:
                self.out_sub = None
        # running-sum compensation of the χ channels: π_c, the mass sent on channel c and not
        # yet received (module docstring), and the channels' subgrids for the invariant
        self.compensate = self.lossy and compensate
        if self.compensate:
            self.pending = np.zeros(len(ch.chi["indices"]))
            self.pending_sub = p.dg_subgrid[ch.chi["indices"]]
        # in-flight estimator mass h K2 Σ_{s=k−d}^{k−1} 𝒬ᵀ(o∘χ[s]) (module docstring)
        self.hist0 = d * p.subgrid_sum(ch.out_deg * chi)
        self.runs, self.sat_any = [], np.zeros(n, bool)
        self.costs: list | None = None  # per segment ∫ C dt [$] (simulate_sampled's cost)
        self.incs: deque = deque(maxlen=6)
        self.diverged_at, self.growth, self.growth_lower = None, None, False
        self.P_new = np.empty(n)

    def inflight(self, k):
        """The estimator mass in flight at step k, minus its value for the initial history
        (with loss compensation, plus the mass sent and not yet received, h K2 𝒬_cᵀ π)."""
        d, p = self.d, self.p
        pend = 0.0
        if self.compensate:
            pend = self.h * p.K2 * np.bincount(self.pending_sub, weights=self.pending,
                                               minlength=p.m)
        if d == 0:
            return pend
        s = np.zeros(p.m)
        for j in range(1, d + 1):
            s += p.subgrid_sum(self.ch.out_deg * self.bufs[1][(k - j) % self.L])
        return self.h * p.K2 * (s - self.hist0) + pend

    def inject_loads(self, seg, handover=None):
        """A load step at the segment's first step: injected locally (simulate.py); then
        the plan's hand-over at a subgrid join (:func:`edopt.run.loop.step_membership`)."""
        p, cur = self.p, self.k % self.L
        if seg.index > 0:
            prev = p.segments[seg.index - 1]
            if seg.loads is not prev.loads or handover is not None:
                x = step_membership(p, prev, seg, handover,
                                    np.concatenate([b[cur] for b in self.bufs]))
                n, m = p.n, p.m
                for b, part in zip(self.bufs, (x[:n], x[n:2 * n], x[2 * n:2 * n + m], x[2 * n + m:])):
                    b[cur] = part

    def matrices(self, F):
        """The segment's message matrices (λ, χ, UG, relay); lossy: one column per channel."""
        p = self.p
        datas = (F.lam_in, F.chi_in, F.ug_in, F.ref_in)
        if self.lossy:
            return [channel_matrix(by_channel(pt), dat, len(pt["indices"]))
                    for pt, dat in zip(self.pats, datas)]
        return [channel_matrix(pt, dat, nc)
                for pt, dat, nc in zip(self.pats, datas, (p.n, p.n, p.mu, p.m))]

    def received(self, old, r=None):
        """With loss, the values the receivers use at this step: of the delayed row ``old``
        of x (the data of step ``r``), the messages that arrive (a message is lost when a
        raw 64-bit draw falls below p·2^64; a subgrid out of the scheme at step r loses
        none, module docstring), else the last copy received; in the order (λ, χ, P_UG, P_M)."""
        rows = [b[old] for b in self.bufs]
        delayed = (rows[0], rows[1], rows[3], rows[2])
        np.greater_equal(self.bitgen.random_raw(self.ch.n_links), self.lost_below, out=self.arrive)
        off = None
        if self.out_sub is not None and r is not None and r >= 0:
            off = self.out_sub[int(np.searchsorted(self.event_steps, r, side="right"))]
        for i_, (v, pt) in enumerate(zip(delayed, self.pats)):
            np.take(self.arrive, self.links[i_], out=self.masks[i_])
            if off is not None and self.src_sub[i_] is not None:
                self.masks[i_] |= off[self.src_sub[i_]]  # a silent subgrid's frozen state
            np.take(v, pt["indices"], out=self.gathered[i_])
            if i_ == 1 and self.compensate:  # χ: deliver the pending mass on arrival
                self.pending += self.gathered[1]
                self.copies[1].fill(0.0)
                np.copyto(self.copies[1], self.pending, where=self.masks[1])
                np.copyto(self.pending, 0.0, where=self.masks[1])
                continue
            np.copyto(self.copies[i_], self.gathered[i_], where=self.masks[i_])
        return self.copies

    def next_record(self, s_idx) -> int:
        """The step of the next output column of segment ``s_idx`` (−1: none left)."""
        c = self.col
        return self.cols[c][0] if c < self.T and self.cols[c][2] == s_idx else -1

    def record(self, k, s_idx, cur, P, loads) -> int:
        """Fill the output columns of step k (the state current at t_k) and the drift;
        returns the step of the next column (:meth:`next_record`)."""
        p, out, cols = self.p, self.out, self.cols
        lam, chi, pm, ug = (b[cur] for b in self.bufs)
        while self.col < self.T and cols[self.col][0] == k and cols[self.col][2] == s_idx:
            col = self.col
            out["lam"][:, col], out["chi"][:, col] = lam, chi
            out["pm"][:, col], out["ug"][:, col] = pm, ug
            Ph = (lam - p.beta) * self.inv2a
            self.sat_any |= (Ph > p.p_max + LIMIT_TOL) | (Ph < p.p_min - LIMIT_TOL)
            inv = p.subgrid_sum(chi - (loads - P)) + pm + self.inflight(k)
            if self.active is not None:  # the subgrids in the scheme only
                inv = inv * self.active
            if self.inv_start is None:
                self.inv_start = inv
            self.drift = max(self.drift, float(np.max(np.abs(inv - self.inv_start), initial=0.0)))
            self.col += 1
        return self.next_record(s_idx)

    def diverged(self, k, s_idx, nxt, cur) -> bool:
        """Check x[k] (row ``nxt``; x[k−1] is row ``cur``) against the bound; on divergence
        the stopped state (the last finite one) becomes the run's last column."""
        new = [b[nxt] for b in self.bufs]
        now = [b[cur] for b in self.bufs]
        big = max(float(np.max(np.abs(v), initial=0.0)) for v in new)
        inc = max(float(np.max(np.abs(a - b), initial=0.0)) for a, b in zip(new, now))
        self.incs.append((k, inc))
        if math.isfinite(big) and big <= self.bound:
            return False
        self.diverged_at = k * self.h
        state = new if math.isfinite(big) else now
        last = (k, big) if math.isfinite(big) else (
            k - 1, max(float(np.max(np.abs(v), initial=0.0)) for v in now))
        self.growth, self.growth_lower = _growth(self.incs, k, last, self.bound / DIVERGENCE_FACTOR)
        col = self.col
        self.cols = self.cols[:col] + [(k, k * self.h, s_idx)]
        for nm, v in zip(("lam", "chi", "pm", "ug"), state):
            self.out[nm][:, col] = v
        self.T = self.col = col + 1
        self.out_t = np.array([c[1] for c in self.cols])
        return True

    def run_segment(self, s_idx, sp_, k_end) -> bool:
        """Step through one segment up to step ``k_end``; True when the run diverged."""
        p, h, d, L, bufs = self.p, self.h, self.d, self.L, self.bufs
        n, flexible, lo, hi = p.n, p.flexible, p.p_min, p.p_max
        inv2a, binv, limited = self.inv2a, p.beta * self.inv2a, p.has_dg_limits
        folf = (~p.is_flexible).astype(float)
        dP, dP_fol = np.empty(n), np.empty(n)
        self.inject_loads(sp_.segment, sp_.handover)
        self.active = None if not sp_.segment.partial else np.asarray(sp_.segment.active, float)
        F = SegmentStep(p, self.ch, sp_).folded(h)
        Mlam, Mchi, Mug, Mref = (MatVec(M) for M in self.matrices(F))
        h_lam_loc, h_g = F.lam_self, F.g
        h_chi_loc, h_pm_loc, h_ug_loc = F.chi_self, F.pm_self, F.ug_self
        self.inv_start, self.drift = None, 0.0
        loads, k, P, P_new = sp_.segment.loads, self.k, self.P, self.P_new
        lossy, rec, stopped = self.lossy, self.next_record(s_idx), False
        costs, acc, prices = self.costs, 0.0, sp_.segment.prices
        rows = [tuple(b[r] for b in bufs) for r in range(L)]  # the ring's row views, once
        while True:
            cur = k % L
            lam, chi, pm, ug = rows[cur]
            if k == rec:
                rec = self.record(k, s_idx, cur, P, loads)
            if k >= k_end:
                break
            if costs is not None:  # C(x[k]), held on [t_k, t_k+1)
                Pc = np.multiply(lam, inv2a)
                Pc -= binv
                if limited:
                    np.clip(Pc, lo, hi, out=Pc)
                acc += float(Pc @ (p.alpha * Pc + p.beta)) + float(prices @ ug)
            nxt = (k + 1) % L
            lam_n, chi_n, pm_n, ug_n = rows[nxt]
            if lossy:
                r_lam, r_chi, r_ug, r_pm = self.received((k - d) % L, k - d)
            else:
                r_lam, r_chi, r_pm, r_ug = rows[(k - d) % L]
            nb_lam, nb_chi = Mlam(r_lam), Mchi(r_chi)  # each its own reused output
            nb_ug = Mug(r_ug)
            nb_ug += Mref(r_pm)
            # λ: own state current, neighbours' received (h folded into the messages)
            np.multiply(h_lam_loc, lam, out=lam_n)
            lam_n += nb_lam
            lam_n += h_g
            # clipped outputs and their change (the estimator integrates it)
            np.multiply(lam_n, inv2a, out=P_new)
            P_new -= binv
            if limited:
                np.clip(P_new, lo, hi, out=P_new)
            np.subtract(P_new, P, out=dP)
            # χ (followers; χ_f stays: its row is zero) and P_M (the flexible agent's)
            pm_fix = chi[flexible]  # (indexing: np.take with out= is the slower path)
            pm_fix *= h_pm_loc
            np.multiply(h_chi_loc, chi, out=chi_n)
            chi_n += nb_chi[:n]
            np.multiply(dP, folf, out=dP_fol)
            chi_n -= dP_fol
            np.add(pm, pm_fix, out=pm_n)
            pm_n += nb_chi[n:]
            pm_n -= dP[flexible]
            np.multiply(h_ug_loc, ug, out=ug_n)
            ug_n += nb_ug
            k += 1
            P, P_new = P_new, P
            if (k % CHECK_EVERY == 0 or k == k_end) and self.diverged(k, s_idx, nxt, cur):
                stopped = True
                break
        self.k, self.P, self.P_new = k, P, P_new
        if costs is not None:
            costs.append(acc * h / 3600.0)
        self.finish_segment(s_idx, sp_, stopped)
        return stopped

    def finish_segment(self, s_idx, sp_, stopped):
        """The segment's run record (its drift and end state); after a divergence every
        later segment gets the stopped state."""
        if not stopped:
            x_end = np.concatenate([b[self.k % self.L] for b in self.bufs])
            self.runs.append(SegmentRun(sp_, self.drift, x_end))
            return
        x_end = np.concatenate([self.out[nm][:, self.T - 1] for nm in ("lam", "chi", "pm", "ug")])
        self.runs.append(SegmentRun(sp_, self.drift, x_end))
        for rest in self.plan.segments[s_idx + 1:]:
            self.runs.append(SegmentRun(rest, self.drift, x_end.copy()))

    def trajectory(self, plan, execution: dict, t_wall: float) -> SampledTrajectory:
        """The run as a :class:`SampledTrajectory` (the columns filled, the divergence)."""
        T = self.T
        lam_o, chi_o, pm_o, ug_o = (self.out[nm][:, :T].copy() if T < self.out[nm].shape[1]
                                    else self.out[nm] for nm in ("lam", "chi", "pm", "ug"))
        warnings = tuple(plan.warnings)
        if self.diverged_at is not None:
            least = "at least " if self.growth_lower else ""
            warnings += (f"sampled run diverged: stopped at t = {self.diverged_at:g} s (max|x| > "
                         f"{self.bound:.3g}), error growing {least}×{self.growth:.6g} per step",)
        return SampledTrajectory(self.p, self.out_t.copy(), lam_o, chi_o, pm_o, ug_o,
                                 tuple(self.runs), warnings, "sampled",
                                 time.perf_counter() - t_wall, int(self.sat_any.sum()), 0,
                                 plan, execution, self.diverged_at, self.growth, self.bound,
                                 self.k, self.growth_lower)


#: The largest growth per step reported (a lower bound capped here stays a lower bound).
GROWTH_MAX = 1e300


def _growth(incs, k: int, last: tuple, scale: float) -> tuple[float, bool]:
    """(growth modulus per step, True if only a lower bound), always finite: from the first
    and last finite increments x[k+1] − x[k] over the last checks; else from max|x| at
    ``last = (step, value)`` against the problem's ``scale`` at t = 0; else (the state
    overflowed) the lower bound (float max / scale)^(1/k)."""
    fin = [(kk, v) for kk, v in incs if math.isfinite(v) and v > 0]
    if len(fin) >= 2 and fin[-1][0] > fin[0][0]:
        (k0, a), (k1, b) = fin[0], fin[-1]
        g = (b / a) ** (1.0 / (k1 - k0))
        if math.isfinite(g) and g <= GROWTH_MAX:
            return float(g), False
        log_g, lower = (math.log(b) - math.log(a)) / (k1 - k0), False
    elif math.isfinite(last[1]) and last[1] > 0 and last[0] > 0:
        log_g, lower = (math.log(last[1]) - math.log(scale)) / last[0], False
    else:
        log_g, lower = (math.log(np.finfo(float).max) - math.log(scale)) / max(k, 1), True
    return float(math.exp(min(log_g, math.log(GROWTH_MAX)))), lower


def full_state(tr: Trajectory) -> np.ndarray:
    """(N, T) stacked states of a trajectory (λ, χ, P_M, P_UG)."""
    return np.vstack([tr.lam, tr.chi, tr.P_M, tr.P_UG])
