"""The ground truth, the second stage: the centralized cluster ED problem built in cvxpy and
solved (Clarabel by default, OSQP too), the analytic KKT optimum, KKT residuals computed here,
polish and infeasibility certificates.  Imports ``edopt.model`` (and errors/util) only.

Modules: ``solvers`` (capabilities, per-solver options, THE default solver), ``build`` (the
cvxpy model, not solved), ``result`` (:class:`DispatchResult`), ``solve`` (the routes as a
list of steps → polish → accept), ``kkt`` (KKT residuals), ``polish`` (the active-set
polish that makes a point exact), ``feasibility`` (infeasibility certificates),
``analytic`` (the closed-form optimum).
"""
from ..util.lazy import lazy_exports

# public name → submodule; a name equal to a submodule's is not re-exported (it would
# turn into the module once that is imported)
_API = {
    'DispatchResult': 'result',
    'solve_centralized': 'solve',
    'analytic_optimum': 'analytic',
    'build_model': 'build',
    'CentralizedModel': 'build',
    'infeasibility': 'feasibility',
    'DEFAULT_SOLVER': 'solvers',
    'solvers_for': 'solvers',
    'solver_name': 'solvers',
    'available_solvers': 'solvers',
    'kkt_residuals': 'kkt',
    'KKT': 'kkt'}
__getattr__, __dir__ = lazy_exports(__name__, _API)
__all__ = list(_API)
