"""Verification, the fifth stage: the check registry (stable codes VF01 ...),
``verify(plan, trajectory)`` and exact communication margins of a plan.  Imports the stages to
its left; it never simulates or re-solves.
"""
from ..util.lazy import lazy_exports

# public name → submodule; a name equal to a submodule's is not re-exported (it would
# turn into the module once that is imported)
_API = {
    'verify': 'verification',
    'Verification': 'verification',
    'Margins': 'margins',
    'RoundingBounds': 'rounding',
    'rounding_bounds': 'rounding',
    'CHECKS': 'checks',
    'DEFAULT_TOLERANCES': 'checks'}
__getattr__, __dir__ = lazy_exports(__name__, _API)
__all__ = list(_API)
