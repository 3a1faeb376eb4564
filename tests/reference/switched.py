"""The old mode-switching propagator of the clipped loop: an independent oracle for the tests.

edopt's exact route for DG limits (:mod:`edopt.run.clipped`) replaced it; the tests keep it
to cross-check that route (``from reference.switched import propagate_switched``).  Between
switches it propagates the fixed-mode loop ``mats(active)`` exactly
(:func:`edopt.run.linear.propagate_linear`), and locates each switch on the output grid.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from edopt.errors import SimulationError
from edopt.model.problem import Problem
from edopt.run.linear import propagate_linear

__all__ = ["SATURATION_TOL", "propagate_switched"]

#: Tolerance [kW] on the unclipped output at a limit when deciding saturation.
SATURATION_TOL = 1e-9


def propagate_switched(p: Problem, mats, x0, rel, method, max_switches: int | None = None):
    """The previous mode-switching route for DG limits (a reference for the tests).

    ``mats(active)`` gives (M, g) for a set of unsaturated DGs.  The MC dynamics do not
    depend on saturation, so the unclipped outputs P̂ = x[:n] follow one linear law; the
    estimator and P_M see Ṗ_i = 0 for saturated DGs.  Between switches the loop is linear
    and propagated exactly; a switch (a DG reaching a limit, or its P̂ moving back inside)
    is detected on the output grid and located by the Illinois (regula falsi) method on
    that DG's P̂_i(t) − limit to 1e-12 s, each evaluation an exact propagation.  Excursions
    shorter than one output step are missed: keep the grid fine (the default 0.5 s is).
    Returns (states, number of switches).
    """
    n = p.n
    lo, hi = p.p_min, p.p_max
    tol = SATURATION_TOL
    cache: dict[bytes, tuple] = {}

    def get(active):
        key = np.packbits(active).tobytes()
        if key not in cache:
            M, g = mats(active)
            dense = None
            if method == "dense":
                N = M.shape[0]
                dense = np.zeros((N + 1, N + 1))
                dense[:N, :N] = M.toarray()
                dense[:N, N] = g
            cache[key] = (M, g, dense)
        return cache[key]

    def state(mode, x, tau):
        M, g, dense = mode
        if dense is not None:
            return (sla.expm(dense * tau) @ np.append(x, 1.0))[:-1]
        return propagate_linear(M, g, x, np.array([tau]), method)[:, 0]

    def status(x, mode):
        M, g, _ = mode
        Ph = x[:n]
        dP = (M @ x + g)[:n]  # the MC block is the same in every mode
        low = (Ph < lo - tol) | ((Ph <= lo + tol) & (dP <= 0))
        high = (Ph > hi + tol) | ((Ph >= hi - tol) & (dP >= 0))
        return ~(low | high)

    def wrong(X, active):
        Ph = X[:n] if X.ndim == 2 else X[:n, None]
        outside = (Ph < lo[:, None] - tol) | (Ph > hi[:, None] + tol)
        inside = (Ph > lo[:, None] + tol) & (Ph < hi[:, None] - tol)
        return (active[:, None] & outside) | (~active[:, None] & inside)

    def crossing(mode, x, a, b, xa, xb, active):
        """Earliest τ in (a, b] where some DG's mode is wrong (x at a: not wrong)."""
        for _ in range(50):
            i = int(np.flatnonzero(wrong(xb, active)[:, 0])[0])
            # the limit DG i crosses: the violated one (active) or the one it sat on
            ref = xb[i] if active[i] else xa[i]
            bound = lo[i] if abs(ref - lo[i]) < abs(ref - hi[i]) else hi[i]
            fa, fb = xa[i] - bound, xb[i] - bound
            ta, tb = a, b
            side = 0
            for _ in range(100):
                if tb - ta <= 1e-12 * max(1.0, tb):
                    break
                tm = tb - fb * (tb - ta) / (fb - fa) if fb != fa else 0.5 * (ta + tb)
                if not (ta < tm < tb):
                    tm = 0.5 * (ta + tb)
                fm = state(mode, x, tm)[i] - bound
                if (fm > 0) == (fb > 0):
                    tb, fb = tm, fm
                    if side == 1:
                        fa *= 0.5
                    side = 1
                else:
                    ta, fa = tm, fm
                    if side == -1:
                        fb *= 0.5
                    side = -1
            xt = state(mode, x, tb)
            # another DG may have switched earlier in (a, tb): look just before tb
            before = state(mode, x, ta)
            if not wrong(before, active).any():
                return tb, xt
            b, xb = ta, before
        return b, xb

    out = np.empty((len(x0), len(rel)))
    x, t_cur, k, switches = np.asarray(x0, float), 0.0, 0, 0
    first = get(np.ones(n, bool))
    active = status(x, first)
    limit = max_switches or 20 * n + 100
    chunk = 64  # propagate ahead in chunks: a switch discards only the rest of a chunk
    while k < len(rel):
        mode = get(active)
        M, g, _ = mode
        j = min(k + chunk, len(rel))
        X = propagate_linear(M, g, x, rel[k:j] - t_cur, method)
        bad = np.flatnonzero(wrong(X, active).any(axis=0))
        if len(bad) == 0:
            out[:, k:j] = X
            x, t_cur, k = X[:, -1], rel[j - 1], j
            chunk = min(chunk * 2, 4096)
            continue
        chunk = 64
        c = int(bad[0])
        out[:, k:k + c] = X[:, :c]
        a = rel[k + c - 1] - t_cur if c > 0 else 0.0
        xa = X[:, c - 1] if c > 0 else x
        tau, x = crossing(mode, x, a, rel[k + c] - t_cur, xa, X[:, c], active)
        t_cur += tau
        k += c
        new = status(x, first)
        switches += 1
        if switches > limit or np.array_equal(new, active):
            raise SimulationError(f"saturation switching did not settle at t = {t_cur:g} s "
                                  f"({switches} switches)")
        active = new
    return out, switches
