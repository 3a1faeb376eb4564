"""The sampled execution model: agents that update every h seconds over real links.

``simulate_sampled(problem, plan, sample=h, delay=d, loss=p, seed=s)`` runs the plan's
scheme as a network of sampled agents and returns the same :class:`Trajectory` layout as
:func:`edopt.simulate.simulate` (a :class:`SampledTrajectory`, with
``execution = {"model": "sampled", "sample": h, "delay": d, "loss": p, "seed": s}``).
Its message structure, step coefficients and sample grid are :mod:`edopt.run.kernel`'s,
shared with the mango agents (:mod:`edopt.run.agents`).

Agents and what they own (state x = [λ, χ, P_M, P_UG] of :mod:`edopt.dynamics`):

- DG agent i owns λ_i and χ_i; the flexible agent of subgrid j also owns P_M,j;
- UG agent k owns P_UG,k;
- the VPP owns nothing that changes between events: it announces the tariff W ρ with
  each event (eq. (ci1)) and relays the reference W_kᵀ P_M to the pinned UGs (eq. (ci2)).

**Sampled agents.**  At every sample instant t_k = k h each agent takes one forward-Euler
step of its own equation, using its own current state and the latest values it has
*received*.  Without delay and loss this is exactly x[k+1] = (I + hM) x[k] + h g with the
closed loop (M, g) of :func:`edopt.dynamics.closed_loop` (a test checks it to 1e-12).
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
iteration whose stability :mod:`edopt.margins` computes exactly.  With a delay the plain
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

**Events** take effect at the first sample instant at or after the event time (the
segment boundary of the plan); the weights of the new segment are the plan's, and load
steps are injected locally as in :func:`edopt.simulate.simulate`.  A link taken down by an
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
growth modulus per step estimated from the last steps' increments (for the linear loop
they obey the same iteration as the state, without g; a defective dominant eigenvalue, as
with K1 = K2 where λ drives χ at the same rate, adds a polynomial factor that fades only
slowly), and verification reports VF15
with finite numbers instead of overflowing.
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .dynamics import closed_loop
from ..model.problem import Problem
from .kernel import (Channels, SegmentStep, by_channel, channel_matrix, check_options,
                     loss_threshold, output_columns, sample_bounds)
from .simulate import LIMIT_TOL, SegmentRun, Trajectory, run_inputs

__all__ = ["simulate_sampled", "SampledTrajectory", "split_loop", "owners",
           "full_state", "DIVERGENCE_FACTOR", "CHECK_EVERY"]

#: A run stops when max|x| exceeds this factor times the problem's scale.
DIVERGENCE_FACTOR = 1e6
#: Steps between divergence checks (each a max over the state).
CHECK_EVERY = 8


@dataclass(frozen=True, eq=False)
class SampledTrajectory(Trajectory):
    """A :class:`Trajectory` of the sampled model, with its divergence record.

    ``diverged_at`` is the time [s] at which the run stopped (None: it ran to the end),
    ``growth`` the growth modulus of the error per step estimated from the last steps, and
    ``bound`` the value max|x| had to exceed.
    """

    diverged_at: float | None = None
    growth: float | None = None
    bound: float = math.inf
    steps: int = 0

    def to_dict(self, times=()) -> dict:
        d = super().to_dict(() if self.diverged_at is not None else times)
        d["execution"] = dict(self.execution)
        d["divergence"] = None if self.diverged_at is None else {
            "diverged_at": self.diverged_at, "growth_per_step": self.growth,
            "bound": self.bound}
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
    :func:`edopt.dynamics.closed_loop`: an entry is local when its row and column states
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
def simulate_sampled(problem: Problem, plan, *, sample: float, delay: int = 0,
                     loss: float = 0.0, seed=None, times=(), dt: float | None = None) -> SampledTrajectory:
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

    Returns
    -------
    SampledTrajectory

    Raises
    ------
    OptionError
        Bad sample, delay, loss, seed, time or step; two events within one sample step.
    """
    t_wall = time.perf_counter()
    p = problem
    h = check_options(sample, delay, loss, seed)
    d = int(delay)
    loss = float(loss)
    plan, times, dt = run_inputs(p, plan, times=times, dt=dt)
    stride = max(int(round(dt / h)), 1)
    ss = np.random.SeedSequence(seed)
    rng = np.random.Generator(np.random.PCG64(ss))
    seed_used = int(ss.entropy) if seed is None else seed

    n, m, mu = p.n, p.m, p.mu
    bounds = sample_bounds([s.segment for s in plan.segments], p.horizon, h)
    cols = output_columns(bounds, stride, times, h)
    T = len(cols)
    out_t = np.array([c[1] for c in cols])
    out = {nm: np.empty((sz, T)) for nm, sz in (("lam", n), ("chi", n), ("pm", m), ("ug", mu))}

    ch = Channels(p)
    fol = ~p.is_flexible
    inv2a = 1.0 / (2 * p.alpha)
    beta, lo, hi = p.beta, p.p_min, p.p_max
    flexible = p.flexible
    init = p.initial
    lam, chi = np.array(init.lam, float), np.array(init.chi, float)
    pm, ug = np.array(init.P_M, float), np.array(init.P_UG, float)
    P = np.clip(lam * inv2a - beta * inv2a, lo, hi)  # as in the step (same rounding)
    scale = max(1.0, *(float(np.max(np.abs(v), initial=0.0)) for v in (lam, chi, pm, ug)),
                *(float(np.max(np.abs(np.concatenate([s.reachable.P, s.reachable.P_M,
                                                       s.reachable.P_UG]))))
                  for s in plan.segments))
    bound = DIVERGENCE_FACTOR * scale
    # ring buffers: row k % L holds x[k]; the d + 1 most recent states plus the one being
    # computed (L = d + 2, so the new, current and delayed rows never alias); the history
    # before t = 0 is the initial state
    L = d + 2
    bufs = [np.repeat(v[None, :], L, axis=0) for v in (lam, chi, pm, ug)]
    lossy = loss > 0
    pats = (ch.lam, ch.chi, ch.ug, ch.ref)
    if lossy:
        copies = [v[pt["indices"]].copy() for v, pt in zip((lam, chi, ug, pm), pats)]
        links = [pt["link"] for pt in pats]
        bitgen = rng.bit_generator
        lost_below = loss_threshold(loss)
        arrive = np.empty(ch.n_links, bool)
        gathered = [np.empty(len(pt["indices"])) for pt in pats]
        masks = [np.empty(len(pt["indices"]), bool) for pt in pats]
    limited = p.has_dg_limits
    binv = beta * inv2a
    # in-flight estimator mass h K2 Σ_{s=k−d}^{k−1} 𝒬ᵀ(o∘χ[s]) (module docstring)
    o = ch.out_deg
    hist0 = d * p.subgrid_sum(o * chi)

    def inflight(k):
        if d == 0:
            return 0.0
        s = np.zeros(m)
        for j in range(1, d + 1):
            s += p.subgrid_sum(o * bufs[1][(k - j) % L])
        return h * p.K2 * (s - hist0)

    col = 0
    runs, sat_any = [], np.zeros(n, bool)
    incs: deque = deque(maxlen=6)
    diverged_at, growth = None, None
    k = 0
    P_new = np.empty(n)
    dP = np.empty(n)
    dP_fol = np.empty(n)
    folf = fol.astype(float)
    pm_fix = np.empty(m)
    for s_idx, sp_ in enumerate(plan.segments):
        seg = sp_.segment
        cur = k % L
        if seg.index > 0:
            prev = p.segments[seg.index - 1]
            if seg.loads is not prev.loads:  # load step: local injection (simulate.py)
                dd = seg.loads - prev.loads
                bufs[1][cur] += np.where(fol, dd, 0.0)
                bufs[2][cur] += p.subgrid_sum(np.where(p.is_flexible, dd, 0.0))
        F = SegmentStep(p, ch, sp_).folded(h)
        datas = (F.lam_in, F.chi_in, F.ug_in, F.ref_in)
        if lossy:
            mats = [channel_matrix(by_channel(pt), dat, len(pt["indices"])) for pt, dat in zip(pats, datas)]
        else:
            mats = [channel_matrix(pt, dat, nc) for pt, dat, nc in zip(pats, datas, (n, n, mu, m))]
        Mlam, Mchi, Mug, Mref = mats
        h_lam_loc, h_g = F.lam_self, F.g
        h_chi_loc, h_pm_loc, h_ug_loc = F.chi_self, F.pm_self, F.ug_self
        k_end = bounds[s_idx + 1]
        inv_start = None
        drift = 0.0
        loads = seg.loads
        while True:
            cur = k % L
            lam, chi, pm, ug = (b[cur] for b in bufs)
            # record the columns of step k (the state current at t_k)
            while col < T and cols[col][0] == k and cols[col][2] == s_idx:
                out["lam"][:, col], out["chi"][:, col] = lam, chi
                out["pm"][:, col], out["ug"][:, col] = pm, ug
                Ph = (lam - beta) * inv2a
                sat_any |= (Ph > hi + LIMIT_TOL) | (Ph < lo - LIMIT_TOL)
                inv = p.subgrid_sum(chi - (loads - P)) + pm + inflight(k)
                if inv_start is None:
                    inv_start = inv
                drift = max(drift, float(np.max(np.abs(inv - inv_start), initial=0.0)))
                col += 1
            if k >= k_end:
                break
            old, nxt = (k - d) % L, (k + 1) % L
            lam_d, chi_d, pm_d, ug_d = (b[old] for b in bufs)
            lam_n, chi_n, pm_n, ug_n = (b[nxt] for b in bufs)
            if lossy:
                # a message is lost when a raw 64-bit draw falls below p·2^64
                np.greater_equal(bitgen.random_raw(ch.n_links), lost_below, out=arrive)
                for i_, (v, pt) in enumerate(zip((lam_d, chi_d, ug_d, pm_d), pats)):
                    np.take(arrive, links[i_], out=masks[i_])
                    np.take(v, pt["indices"], out=gathered[i_])
                    np.copyto(copies[i_], gathered[i_], where=masks[i_])
                nb_lam, nb_chi = Mlam @ copies[0], Mchi @ copies[1]
                nb_ug = Mug @ copies[2] + Mref @ copies[3]
            else:
                nb_lam, nb_chi = Mlam @ lam_d, Mchi @ chi_d
                nb_ug = Mug @ ug_d + Mref @ pm_d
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
            np.take(chi, flexible, out=pm_fix)
            pm_fix *= h_pm_loc
            np.multiply(h_chi_loc, chi, out=chi_n)
            chi_n += nb_chi[:n]
            np.multiply(dP, folf, out=dP_fol)
            chi_n -= dP_fol
            np.add(pm, pm_fix, out=pm_n)
            pm_n += nb_chi[n:]
            pm_n -= np.take(dP, flexible, out=pm_fix)
            np.multiply(h_ug_loc, ug, out=ug_n)
            ug_n += nb_ug
            k += 1
            P, P_new = P_new, P
            if k % CHECK_EVERY == 0 or k == k_end:
                big = max(float(np.max(np.abs(v), initial=0.0)) for v in (lam_n, chi_n, pm_n, ug_n))
                inc = max(float(np.max(np.abs(a - b), initial=0.0))
                          for a, b in ((lam_n, lam), (chi_n, chi), (pm_n, pm), (ug_n, ug)))
                incs.append((k, inc))
                if not (math.isfinite(big) and big <= bound):
                    diverged_at = k * h
                    growth = _growth(incs)
                    state = (lam_n, chi_n, pm_n, ug_n)
                    if not math.isfinite(big):  # keep the last finite state
                        state = (lam, chi, pm, ug)
                    # the stopped state becomes the run's last column
                    cols = cols[:col] + [(k, k * h, s_idx)]
                    for nm, v in zip(("lam", "chi", "pm", "ug"), state):
                        out[nm][:, col] = v
                    T = col = col + 1
                    out_t = np.array([c[1] for c in cols])
                    break
        x_end = np.concatenate([b[k % L] for b in bufs]) if diverged_at is None else \
            np.concatenate([out[nm][:, T - 1] for nm in ("lam", "chi", "pm", "ug")])
        runs.append(SegmentRun(sp_, drift, x_end))
        if diverged_at is not None:
            for rest in plan.segments[s_idx + 1:]:
                runs.append(SegmentRun(rest, drift, x_end.copy()))
            break
    lam_o, chi_o, pm_o, ug_o = (out[nm][:, :T].copy() if T < out[nm].shape[1] else out[nm]
                                for nm in ("lam", "chi", "pm", "ug"))
    execution = {"model": "sampled", "sample": h, "delay": d, "loss": loss, "seed": seed_used}
    warnings = tuple(plan.warnings)
    if diverged_at is not None:
        warnings += (f"sampled run diverged: stopped at t = {diverged_at:g} s (max|x| > "
                     f"{bound:.3g}), error growing ×{growth:.6g} per step",)
    return SampledTrajectory(p, out_t.copy(), lam_o, chi_o, pm_o, ug_o, tuple(runs), warnings,
                             "sampled", time.perf_counter() - t_wall, int(sat_any.sum()), 0,
                             plan, execution, diverged_at, growth, bound, k)


def _growth(incs) -> float:
    """Growth modulus per step of the increments x[k+1] − x[k] over the last checks."""
    (k0, a), (k1, b) = incs[0], incs[-1]
    if k1 <= k0 or not (a > 0) or not math.isfinite(b):
        return math.inf
    return float((b / a) ** (1.0 / (k1 - k0)))


def full_state(tr: Trajectory) -> np.ndarray:
    """(N, T) stacked states of a trajectory (λ, χ, P_M, P_UG)."""
    return np.vstack([tr.lam, tr.chi, tr.P_M, tr.P_UG])
