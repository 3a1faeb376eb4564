"""``edopt selftest``'s skewed-target family (issue 26 item 4): the weight design's two
routes on one graph must give one design.

On a campaign problem's graph 𝒜, targets v_j = 10^U(−5, 3) (spanning up to 1e-5 … 1e3,
not the problem's Wρ), and bounds that keep every row of eq. (sle) feasible (lo below
each row's uniform value, hi above it, or none), two convex objectives are designed by the
closed form and by the cvxpy route (:mod:`edopt.design.cvxroute`: Clarabel for the QPs,
Clarabel or HiGHS for the LPs).  The check: the same certificate verdict, the same
support (exact zeros) and the same weights to :data:`ROUTE_RTOL` of the largest.  A
SolverError of the cvxpy route is a failure of this family (the design exists).
"""
from __future__ import annotations

import numpy as np

from ..errors import EdoptError

__all__ = ["ROUTE_RTOL", "KIND", "skewed_routes"]

#: Agreement asked of the two routes' weights, relative to the largest weight.
ROUTE_RTOL = 1e-9
#: The family's name in the campaign summary.
KIND = "routes:skewed"


def _case(A, rng):
    """Skewed targets and bounds that keep every row feasible (lo, hi or None)."""
    from ..design.spectra import spectral_radius

    m = A.shape[0]
    v = 10 ** rng.uniform(-5, 3, m)
    rho = spectral_radius(A).rho
    rows, cols = A.nonzero()
    uni = rho * v / np.bincount(rows, weights=v[cols], minlength=m)
    lo = float(rng.choice([0.0, 0.0, rng.uniform(0.05, 0.9) * uni.min()]))
    hi = None if rng.random() < 0.6 else float(uni.max() * rng.uniform(1.2, 5.0))
    return v, lo, hi


def skewed_routes(p, i: int, rng, run, *, per_problem: int = 2) -> None:
    """Run the family on problem ``p`` (index ``i``), recording into the campaign ``run``
    (``count``, ``value``, ``fail``): ``per_problem`` objectives drawn by ``rng``."""
    from ..design.weights import OBJECTIVES, design_graph

    if p.m < 2:
        return
    A = p.A
    v, lo, hi = _case(A, rng)
    names = sorted(OBJECTIVES)
    for obj in rng.choice(names, size=min(per_problem, len(names)), replace=False):
        obj = str(obj)
        solver = "CLARABEL" if OBJECTIVES[obj] == "QP" or rng.random() < 0.5 else "HIGHS"
        f = rng.uniform(0.1, 10.0, A.nnz) if obj == "lp" else None
        kw = dict(objective=obj, lo=lo, hi=hi, f=f, pinned=p.pinned, K=p.K1)
        run.count(KIND)
        try:
            a = design_graph(A, v, **kw)
            b = design_graph(A, v, method="cvxpy", solver=solver, **kw)
        except EdoptError as exc:
            run.fail(KIND, i, f"{obj} ({solver}), v in [{v.min():.2g}, {v.max():.2g}]: "
                     f"{type(exc).__name__}: {str(exc)[:160]}")
            continue
        Wa, Wb = a.weights.toarray(), b.weights.toarray()
        top = float(np.max(np.abs(Wa), initial=0.0)) or 1.0
        err = float(np.max(np.abs(Wa - Wb), initial=0.0)) / top
        run.value(KIND, err)
        msgs = []
        if a.certificate.ok != b.certificate.ok:
            msgs.append(f"verdicts differ (closed form {a.certificate.ok}, cvxpy {b.certificate.ok})")
        if not np.array_equal(Wa == 0, Wb == 0):
            msgs.append(f"supports differ in {int(np.sum((Wa == 0) != (Wb == 0)))} edge(s)")
        if err > ROUTE_RTOL:
            msgs.append(f"weights differ by {err:.2e} of the largest")
        if msgs:
            run.fail(KIND, i, f"{obj} ({solver}), v in [{v.min():.2g}, {v.max():.2g}], lo {lo:.3g}, "
                     f"hi {hi}: " + "; ".join(msgs))
