"""Scales of the data that more than one stage judges against (one definition each)."""
from __future__ import annotations

import numpy as np

__all__ = ["DRIFT_FLOOR", "DRIFT_REL", "invariant_drift_tolerance"]

#: The estimator invariant's drift tolerance: max(DRIFT_FLOOR kW, DRIFT_REL · max_j |D_j|).
DRIFT_FLOOR, DRIFT_REL = 1e-6, 1e-10


def invariant_drift_tolerance(problem, loads) -> float:
    """1e-6 kW, or 1e-10 of the largest subgrid load where that is larger [kW]: the invariant
    is a sum of powers of that size, so double-precision rounding alone drifts it by ~1e-12
    of it over a horizon (IEEE 118-bus: 2e-6 kW on a 1.08e6 kW subgrid).  VF11's default
    tolerance, and the plan's conditioning warning's reference."""
    D = problem.subgrid_sum(loads)
    return max(DRIFT_FLOOR, DRIFT_REL * float(np.max(np.abs(D), initial=0.0)))
