"""The propagation routes of the closed loop and the one dispatcher between them.

Between events the loop is ẋ = M x + g in power coordinates (:mod:`edopt.run.loop`); with
DG limits it is piecewise linear (the clipped loop).  :data:`ROUTES` names every way to
propagate it, and :func:`propagate` is the only place that chooses one:

- ``dense``, ``sparse``, ``krylov``: the exact routes of the linear loop
  (:mod:`edopt.run.linear`, :mod:`edopt.run.krylov`);
- ``clipped``: the exact propagation of the clipped loop (:mod:`edopt.run.clipped`), taken
  by every exact method when the problem has DG limits;
- ``ivp``: ``scipy.integrate.solve_ivp`` (:mod:`edopt.run.ivp`), a numerical cross-check,
  of the clipped right-hand side when there are limits.

:data:`METHODS` holds the user-facing method names (``simulate(method=...)``,
``edopt simulate --method``) and their descriptions.  A new route is one entry in
:data:`ROUTES` plus its module and tests.  This module imports the routes; no route
imports it.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from ..errors import OptionError
from ..model.problem import Problem
from .clipped import propagate_clipped
from .ivp import IVP_METHODS, IVP_TOL, integrate_ivp
from .krylov import KRYLOV_TOL
from .linear import EXACT_METHODS, propagate_linear

__all__ = ["DENSE_MAX", "EXACT_METHODS", "IVP_METHODS", "METHODS", "ROUTES", "Route",
           "propagate", "resolve_method", "route_of"]

#: Largest state dimension propagated with dense ``expm``; above it, Krylov.
DENSE_MAX = 1500
#: Every method name :func:`edopt.run.continuous.simulate` accepts, with a one-line description.
METHODS = {
    "auto": f"dense up to {DENSE_MAX} states, else krylov",
    "dense": "exact: scipy.linalg.expm of the augmented matrix",
    "krylov": f"exact: one Arnoldi basis per segment, a posteriori error {KRYLOV_TOL:g} (else sparse)",
    "sparse": "exact: scipy.sparse.linalg.expm_multiply",
    **{m: f"numerical: scipy.integrate.solve_ivp({m!r}), rtol = atol = {IVP_TOL:g}"
       for m in IVP_METHODS},
}


class Route(NamedTuple):
    """A propagation route: ``run(p, Mp, gp, x0, rel, method, progress)`` returns the
    states (N, len(rel)) in power coordinates and the number of saturation switches."""

    run: Callable
    summary: str


def _linear(p, Mp, gp, x0, rel, method, progress):
    return propagate_linear(Mp, gp, x0, rel, method), 0


def _clipped(p, Mp, gp, x0, rel, method, progress):
    X, log = propagate_clipped(p, Mp, gp, x0, rel, method=method, progress=progress)
    return X, log.count


def _ivp(p, Mp, gp, x0, rel, method, progress):
    return integrate_ivp(Mp, gp, x0, rel, method=method,
                         saturation=p if p.has_dg_limits else None), 0


ROUTES = {
    "dense": Route(_linear, "expm of the augmented matrix, one per distinct output step"),
    "sparse": Route(_linear, "expm_multiply on the sparse augmented matrix"),
    "krylov": Route(_linear, "one Arnoldi basis per segment (falls back to sparse)"),
    "clipped": Route(_clipped, "the exact clipped loop with DG limits (Taylor steps, "
                     "located switches, a certified switch-free tail)"),
    "ivp": Route(_ivp, "scipy.integrate.solve_ivp, of the clipped right-hand side with limits"),
}


def resolve_method(method: str, n_states: int) -> str:
    """The concrete method for ``method`` (``auto`` resolved); OptionError if unknown."""
    if method not in METHODS:
        raise OptionError(f"method: unknown propagation method {method!r}; choose one of "
                          + ", ".join(METHODS))
    if method == "auto":
        return "dense" if n_states <= DENSE_MAX else "krylov"
    return method


def route_of(p: Problem, method: str) -> str:
    """The key of :data:`ROUTES` that propagates ``p``'s loop with the concrete ``method``:
    an exact method is ``clipped`` when ``p`` has DG limits, a ``solve_ivp`` one ``ivp``."""
    if method in EXACT_METHODS:
        return "clipped" if p.has_dg_limits else method
    if method in IVP_METHODS:
        return "ivp"
    raise OptionError(f"method: expected a concrete method (one of "
                      f"{', '.join(EXACT_METHODS + IVP_METHODS)}), found {method!r}")


def propagate(p: Problem, Mp, gp: np.ndarray, x0: np.ndarray, rel: np.ndarray,
              method: str, *, progress=None) -> tuple[np.ndarray, int]:
    """States (N, len(rel)) at relative times ``rel`` of the segment's loop, in power
    coordinates, and the number of saturation switches located.

    ``method`` is a concrete method (see :func:`resolve_method`).  With DG limits the
    exact methods go through the ``clipped`` route (the MC block is autonomous, every DG's
    switch times are found on the exact P̂_i(t), the rest is a fixed linear system driven
    by the clipped outputs); ``solve_ivp`` integrates the clipped right-hand side
    directly.  ``progress`` (callable(fraction)) is passed on to the clipped route.
    """
    return ROUTES[route_of(p, method)].run(p, Mp, gp, x0, rel, method, progress)
