"""Exact propagation of the closed loop with DG limits (the clipped loop), at scale.

The structure used (checked on the matrices, see :class:`ClippedLoop`):

- the MC dynamics, eqs. (MC), (ci1), (MC0), involve λ alone, so in power coordinates the
  unclipped outputs P̂ = (λ − β)/2α follow one autonomous linear law
  dP̂/dt = Λ P̂ + g_λ whatever the limits;
- the limits enter the rest of the loop only through the outputs P(t) = clip(P̂(t)): a
  saturated DG has Ṗ_i = 0 in the estimator (pm2) and in (ER1).  With x_r = [χ, P_M, P_UG]
  the clipped loop reads x_r' = A x_r − E Ṗ with E = [diag(1 − b̄); 𝒬ᵀ diag(b̄); 0], so
  y = x_r + E P obeys the *fixed* linear system  y' = A y − A E P(t)  driven by the known
  input P(t) (eqs. (pm2), (ER1), (agg), (ci2));
- A is block diagonal by subgrid (L̃ and 𝒬ᵀB̃ act within a subgrid) except for the UG
  rows, which only receive: each subgrid's local system [z_j, w_j, u_j] is small.

The algorithm, per step of length h (the output intervals, split so that ‖hA_j‖∞ <= 8):

1. P̂ on the step is its Taylor polynomial Σ a_r s^r (a_{r+1} = Λ a_r /(r+1)), the order
   chosen a posteriori with the rigorous Lagrange bound
   |remainder| <= e^{μ⁺ h} ‖a_{R+1}‖ h^{R+1}  (P̂^{(R+1)} solves the homogeneous system, so
   ‖P̂^{(R+1)}(ξ)‖ <= e^{μ ξ}‖P̂^{(R+1)}(0)‖), for the ∞-norm (μ∞, the ∞-log-norm) and for
   the weighted norm ‖x‖_w = max |x_i|/w_i with w near the Perron vector of Λ's
   comparison matrix (μ_w near the spectral abscissa, < 0 for a stable scheme), the
   smaller bound taken;
2. every switch is a sign change of a polynomial p_i(s) − limit on [0, h]: a DG with
   |a_{0,i} − limit| > Σ_{r>=1} |a_{r,i}| h^r cannot reach the limit (the bound is the
   polynomial's total variation); the others are isolated by subdivision until each piece
   is excluded the same way or p_i is strictly monotone on it (|a_1| > Σ r|a_r| L^{r−1}),
   where a sign change is bracketed and located by safeguarded Newton.  No root of the
   computed P̂ is missed, whatever the output grid (:func:`edopt.run.taylor.sign_pieces`);
3. y is advanced exactly: y(h) = e^{hA} y(0) + Σ_r Ψ_r p_r with Ψ_r = ∫_0^h e^{A(h−s)}(−AE)s^r ds
   per subgrid, p_r the Taylor coefficients of P with the statuses at the step start.
   Subgrids with identical local blocks (F_loc, G_loc) share one (n_j+1)-row propagator,
   applied to all of them as one GEMM; their UG rows differ only by the coupling c_j
   (the UG rows read c_j·P_M,j), so the UG response is Σ_q U_q (Σ_j c_jq x_j) through μ
   unit templates U_q; other subgrids go through per-subgrid stacks (einsum).  The
   propagators are cached per step length (uniform grids have one or two).  Each switch
   at s* inside the step adds the response of its own subgrid to σ(p_i(s) − limit) on
   [s*, h] (a small Taylor recursion).  No mode enumeration, no global switching iteration
   (:class:`edopt.run.subgrids.SubgridSystems`);
4. the switch-free tail: at the start of a step after a step without switches, if every
   DG is farther from its limits than |P̂_i(t+τ) − P̂_i(t)| <= ∫_0^τ |v_i| can reach,
   bounded by min(w_i‖v‖_w, ‖v‖∞)·∫_0^{T−t} e^{μσ}dσ with v = dP̂/dt (v' = Λv), no DG
   can switch before the horizon (:meth:`edopt.run.taylor.OutputLaw.quiet`, with a rounding
   margin);
   the rest is the fixed-status loop, linear and time invariant, propagated exactly from
   one Arnoldi basis (x(t) = x0 + tφ₁(tM)(Mx0 + g), :func:`edopt.run.krylov.krylov_windows`)
   or by dense ``expm`` for small loops (:func:`edopt.run.linear.dense_rows`).  A test puts
   a crossing late, after a long quiet stretch.

This module holds the entry point, the switch log and the loop that marches the steps;
:mod:`edopt.run.taylor` the P̂ side (steps 1, 2, 4's certificate), :mod:`edopt.run.subgrids`
the y side (step 3).  Imports :mod:`edopt.run.loop`, :mod:`edopt.run.linear`,
:mod:`edopt.run.krylov` and :mod:`edopt.util.progress`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import OptionError, SolverError
from ..model.problem import Problem
from ..util.progress import Fraction
from .krylov import krylov_windows
from .linear import dense_rows
from .loop import mode_matrices
from .subgrids import SubgridSystems
from .taylor import OutputLaw, horner, shift

__all__ = ["TAIL_DENSE_MAX", "TAIL_WINDOW", "ClippedLoop", "SwitchLog", "propagate_clipped"]

#: Largest state dimension whose switch-free tail is propagated with dense expm.
TAIL_DENSE_MAX = 400
#: First time window [s] of the Krylov propagation of the switch-free tail (halved on failure).
TAIL_WINDOW = math.inf

#: The methods the entry point accepts (every exact one: they mean the same here).
_METHODS = ("auto", "dense", "sparse", "krylov")


@dataclass(frozen=True, eq=False)
class SwitchLog:
    """The saturation switches of one propagation, in time order.

    ``times`` [s] relative to the segment start, ``dgs`` the DG indices, ``limits``
    −1 (p_min) or +1 (p_max), ``entering`` True when the DG becomes saturated.
    """

    times: np.ndarray
    dgs: np.ndarray
    limits: np.ndarray
    entering: np.ndarray

    @property
    def count(self) -> int:
        return len(self.times)

    def events(self) -> list[tuple[float, int, str]]:
        """(t, dg, kind) with kind ``enter_min``, ``leave_min``, ``enter_max``, ``leave_max``."""
        return [(float(t), int(i), ("enter_" if e else "leave_") + ("min" if lim < 0 else "max"))
                for t, i, lim, e in zip(self.times, self.dgs, self.limits, self.entering)]

    def of(self, dg: int) -> np.ndarray:
        """Switch times of one DG."""
        return self.times[self.dgs == dg]


def propagate_clipped(p: Problem, Mp, gp: np.ndarray, x0: np.ndarray, rel: np.ndarray, *,
                      method: str = "auto", progress=None) -> tuple[np.ndarray, SwitchLog]:
    """States of the clipped loop at the times ``rel`` and its switches.

    Parameters
    ----------
    p : Problem
    Mp, gp : sparse (N, N), ndarray (N,)
        The all-active closed loop ẋ = Mp x + gp in power coordinates (as built by
        ``simulate``): x = [P̂ (n), χ (n), P_M (m), P_UG (μ)], P̂ = (λ − β)/2α unclipped.
    x0 : ndarray (N,)
        Initial state in the same coordinates.
    rel : ndarray
        Sorted output times >= 0 relative to the segment start (rel[0] may be 0).
    method : str
        ``auto`` (``dense``, ``sparse`` and ``krylov`` are accepted and mean the same: the
        propagation is exact in every case).
    progress : callable, optional
        Called with the fraction of the horizon done (0..1), nondecreasing, each time it
        has grown by 1 % (at most ~100 calls; the tail's Arnoldi basis, built once, is
        not subdivided), and with 1.0 at the end.

    Returns
    -------
    X : ndarray (N, len(rel))
        States (P̂ unclipped; a saturated DG's output is its limit, ``clip(P̂)``).
    log : SwitchLog
    """
    if method not in _METHODS:
        raise OptionError(f"method: expected one of {_METHODS}, found {method!r}")
    rel = np.asarray(rel, float)
    if rel.ndim != 1 or len(rel) == 0 or not np.all(np.isfinite(rel)) or rel[0] < 0 \
            or np.any(np.diff(rel) < 0):
        raise OptionError("rel: output times must be a non-empty sorted array of finite times >= 0")
    loop = ClippedLoop(p, Mp, gp)
    x0 = np.asarray(x0, float)
    if x0.shape != (loop.N,):
        raise OptionError(f"x0: expected shape ({loop.N},), found {x0.shape}")
    return loop.run(x0, rel, progress)


class ClippedLoop:
    """The clipped loop split into the P̂ law (:class:`~edopt.run.taylor.OutputLaw`) and
    the per-subgrid systems y_j' = A_j y_j + G_j P_j
    (:class:`~edopt.run.subgrids.SubgridSystems`), marched step by step.

    Raises OptionError when ``Mp, gp`` is not the all-active closed loop of ``p`` in power
    coordinates (the structure the split relies on).
    """

    def __init__(self, p: Problem, Mp, gp):
        n, m, mu = p.n, p.m, p.mu
        N = 2 * n + m + mu
        Mp = sp.csr_array(Mp)
        gp = np.asarray(gp, float)
        if Mp.shape != (N, N) or gp.shape != (N,):
            raise OptionError(f"Mp, gp: expected shapes ({N}, {N}) and ({N},), "
                              f"found {Mp.shape} and {gp.shape}")
        self.p, self.n, self.m, self.mu, self.N = p, n, m, mu, N
        self.Mp, self.gp = Mp, gp
        Lam = Mp[:n, :n].tocsr()
        g_lam = gp[:n].copy()
        if Mp[:n, n:].nnz and np.abs(Mp[:n, n:].data).max() > 0:
            raise OptionError("Mp: the MC rows (eqs. (MC), (MC0)) must not depend on χ, P_M, P_UG")
        fol = (~p.is_flexible).astype(float)
        E = sp.vstack([sp.diags_array(fol),
                       (p.Q.T @ sp.diags_array(p.is_flexible.astype(float))),
                       sp.csr_array((mu, n))]).tocsr()
        self.E = E
        A = Mp[n:, n:].tocsr()
        C = Mp[n:, :n].tocsr()
        # all-active loop: x_r' = A x_r − E dP̂/dt, i.e. C = −EΛ and g_r = −E g_λ
        res = C + E @ Lam
        scale = max(1.0, float(np.abs(C.data).max(initial=0.0)))
        gres = gp[n:] + E @ g_lam
        if (res.nnz and np.abs(res.data).max() > 1e-12 * scale) or \
                np.abs(gres).max(initial=0.0) > 1e-12 * max(1.0, np.abs(gp).max()):
            raise OptionError("Mp, gp: not the all-active closed loop of this problem in power "
                              "coordinates (χ and P_M rows must be −(1−b̄)∘dP̂/dt and −𝒬ᵀ(b̄∘dP̂/dt))")
        self.law = OutputLaw(Lam, g_lam, p.alpha, p.p_min, p.p_max)
        self.lo, self.hi, self.fixed = self.law.lo, self.law.hi, self.law.fixed
        self.systems = SubgridSystems(p, A, -(A @ E).tocsr(), E)

    def _outputs(self, P: np.ndarray, y: np.ndarray) -> np.ndarray:
        """x_r = y − E clip(P̂): the loop's [χ, P_M, P_UG] from y."""
        return y - self.E @ np.clip(P, self.lo, self.hi)

    def run(self, x0: np.ndarray, rel: np.ndarray, progress=None):
        """States (N, len(rel)) at ``rel`` from x0 and the :class:`SwitchLog`."""
        buf = np.empty((len(rel), self.N))  # row per output time: contiguous writes
        log = ([], [], [], [])
        T_end = float(rel[-1])
        span = T_end if T_end > 0 else 1.0
        rep = Fraction(progress)
        k, tail, P, y = self._march(x0, rel, buf, log, lambda t: rep(t / span))
        if tail is not None:
            x = np.concatenate([P, self._outputs(P, y)])
            # the certificate keeps every free DG strictly on one side of its limits
            active = (P > self.lo) & (P < self.hi) & ~self.fixed
            if not self._tail(x, active, rel[k:] - tail, buf[k:],
                              lambda f: rep((tail + f * (T_end - tail)) / span)):
                raise SolverError("saturate: the propagation of the switch-free tail did not "
                                  "converge")
        rep(1.0, force=True)
        order = np.argsort(np.array(log[0]), kind="stable")
        sw = SwitchLog(np.array(log[0], float)[order], np.array(log[1], int)[order],
                       np.array(log[2], int)[order], np.array(log[3], bool)[order])
        return buf.T, sw

    def _march(self, x0, rel, buf, log, rep):
        """Steps through the output times into the rows of ``buf`` until the end, or until
        the switch-free certificate holds (from then on the tail is linear).  Returns (the
        first output index not written, the tail's start time or None, P̂ and y there)."""
        n, lo, hi = self.n, self.lo, self.hi
        P = x0[:n].copy()
        y = x0[n:] + self.E @ np.clip(P, lo, hi)
        stat = np.where(P < lo, -1, np.where(P > hi, 1, 0)).astype(np.int8)
        stat[self.fixed] = -1
        h_max = self.systems.h_max
        T_end = float(rel[-1])
        t, first, calm = 0.0, True, True
        for k, t_out in enumerate(rel):
            L = float(t_out - t)
            if L > 0:
                nsub = max(1, math.ceil(L / h_max - 1e-9))
                ell = L / nsub
                for q in range(nsub):
                    t_goal = t + ell if q < nsub - 1 else float(t_out)
                    cur = ell  # halved by taylor in a transient: lengths stay ell/2^q
                    while t < t_goal:
                        A, hh = self.law.taylor(P, min(cur, t_goal - t))
                        # the certificate is tried once a step had no switch (cheap then)
                        if calm and self.law.quiet(P, A[1], T_end - t):
                            return k, t, P, y
                        cur = min(cur, hh)
                        end = t + hh
                        if t_goal - end < 1e-9 * hh:
                            hh, end = t_goal - t, t_goal
                        nlog = len(log[0])
                        P, y, stat = self._step(A, hh, P, y, stat, t, log, first)
                        calm = len(log[0]) == nlog
                        first = False
                        t = end
                        rep(t)
                t = float(t_out)
            buf[k, :n] = P
            buf[k, n:] = self._outputs(P, y)
            rep(float(t_out))
        return len(rel), None, P, y

    def _tail(self, x, active, ts, out, progress) -> bool:
        """States at ``ts`` (>= 0, from x) of the fixed-status loop into the rows of ``out``:
        the closed loop with the saturated DGs' Ṗ removed (:func:`edopt.run.loop.mode_matrices`),
        linear and time invariant, by dense ``expm`` (small) or one Arnoldi basis."""
        M, g = mode_matrices(self.p, self.Mp, self.gp)(active)
        if self.N <= TAIL_DENSE_MAX:
            return dense_rows(M, g, x, ts, out, progress)
        return krylov_windows(M, g, x, ts, out, progress, TAIL_WINDOW)

    def _step(self, A, h, P, y, stat, t, log, first=False):
        """One step h from t: the switches (logged), y advanced with the statuses at the
        step start plus each switch's response, P̂ at the end; (P̂, y, statuses)."""
        st0, st1, sw = self.law.switches(A, h, stat)
        if first:  # the initial status is that of the first piece: no switch at t = 0
            stat = st0
        # switches at the step start (a root exactly on the knot)
        for i in np.flatnonzero((st0 != stat) & ~self.fixed):
            for side in (-1, 1):
                if (stat[i] == side) != (st0[i] == side):
                    log[0].append(t)
                    log[1].append(int(i))
                    log[2].append(side)
                    log[3].append(bool(st0[i] == side))
        act = st0 == 0
        Pin = A * act
        Pin[0] = np.where(act, A[0], np.where(st0 < 0, self.lo, self.hi))
        y_new = self.systems.advance(Pin, y, h)
        if sw:
            for s, i, side, entering in sw:
                log[0].append(t + s)
                log[1].append(i)
                log[2].append(side)
                log[3].append(entering)
            self._corrections(A, h, sw, y_new)
        return horner(A, h), y_new, st1

    def _corrections(self, A, h, sw, y):
        """Add each switch's response: input σ(p_i(s) − lim) on [s*, h] in its subgrid."""
        s_ = np.array([w[0] for w in sw])
        i_ = np.array([w[1] for w in sw])
        lim = np.where(np.array([w[2] for w in sw]) < 0, self.lo[i_], self.hi[i_])
        sig = np.where(np.array([w[3] for w in sw]), -1.0, 1.0)
        C = shift(A[:, i_], s_)  # re-centre p_i at s*
        C[0] -= lim
        C *= sig
        tau = np.maximum(h - s_, 0.0)
        sub = np.asarray(self.p.dg_subgrid)[i_]
        self.systems.respond(i_, sub, C, tau, y)
