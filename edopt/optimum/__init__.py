"""The ground truth, the second stage: the centralized cluster ED problem built in cvxpy and
solved (Clarabel by default, OSQP too), the analytic KKT optimum, KKT residuals computed here,
polish and infeasibility certificates.  Imports ``edopt.model`` (and errors/util) only.
"""
from ..util.lazy import lazy_exports

# public name → submodule; a name equal to a submodule's is not re-exported (it would
# turn into the module once that is imported)
_API = {
    'DispatchResult': 'centralized',
    'solve_centralized': 'centralized',
    'analytic_optimum': 'centralized',
    'build_model': 'centralized',
    'kkt_residuals': 'kkt',
    'KKT': 'kkt'}
__getattr__, __dir__ = lazy_exports(__name__, _API)
__all__ = list(_API)
