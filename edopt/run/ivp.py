"""The ``ivp`` route: the closed loop integrated numerically by ``scipy.integrate.solve_ivp``.

A cross-check of the exact routes (:mod:`edopt.run.linear`, :mod:`edopt.run.clipped`): the
same system in the same coordinates, every ``solve_ivp`` method, and with DG limits the
clipped (piecewise-linear) right-hand side integrated directly.  Imports only
:mod:`edopt.errors`.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..errors import SimulationError

__all__ = ["IVP_METHODS", "IVP_TOL", "integrate_ivp"]

#: The ``solve_ivp`` methods (numerical cross-checks).
IVP_METHODS = ("RK45", "RK23", "DOP853", "Radau", "BDF", "LSODA")
#: Default relative and absolute tolerance of :func:`integrate_ivp`.
IVP_TOL = 1e-10


def integrate_ivp(M, g, x0, t_eval, *, method: str = "RK45", rtol: float = IVP_TOL,
                  atol: float = IVP_TOL, saturation=None):
    """The same system with ``scipy.integrate.solve_ivp`` (an independent check).

    ``saturation = problem`` integrates the clipped (piecewise-linear) loop directly:
    M and g are the all-active matrices in power coordinates, and at every right-hand-side
    evaluation a saturated DG's Ṗ is removed from the estimator and P_M rows.
    """
    from scipy.integrate import solve_ivp

    Ms = sp.csr_array(M)
    if saturation is not None:
        p = saturation
        n = p.n
        fol = (~p.is_flexible).astype(float)
        Qflx = (p.Q.T @ sp.diags_array(p.is_flexible.astype(float))).tocsr()
        lo, hi = p.p_min, p.p_max

        def rhs(t, x):
            dx = Ms @ x + g
            Ph, dP = x[:n], dx[:n]
            sat = ((Ph <= lo) & (dP < 0)) | ((Ph >= hi) & (dP > 0)) | (Ph < lo) | (Ph > hi)
            corr = np.where(sat, dP, 0.0)
            dx[n:2 * n] += fol * corr  # undo −(1 − b̄)∘Ṗ̂ for saturated DGs
            dx[2 * n:2 * n + p.m] += Qflx @ corr  # undo −𝒬ᵀ(b̄∘Ṗ̂)
            return dx
        sol = solve_ivp(rhs, (0.0, float(t_eval[-1])), x0, method=method, t_eval=t_eval,
                        rtol=rtol, atol=atol)
        if not sol.success:
            raise SimulationError(f"solve_ivp ({method}) failed: {sol.message}")
        return sol.y
    # LSODA takes a dense Jacobian, as a callable (scipy tests `jac or ...` on it); BDF
    # and Radau take the sparse one
    if method == "LSODA":
        Jd = Ms.toarray()
        extra = {"jac": lambda t, x: Jd}
    else:
        extra = {"jac": Ms} if method in ("BDF", "Radau") else {}
    sol = solve_ivp(lambda t, x: Ms @ x + g, (0.0, float(t_eval[-1])), x0, method=method,
                    t_eval=t_eval, rtol=rtol, atol=atol, **extra)
    if not sol.success:
        raise SimulationError(f"solve_ivp ({method}) failed: {sol.message}")
    return sol.y
