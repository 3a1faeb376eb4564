"""Execution models, the fourth stage: the closed loop of eqs. (lam1), (ci), (pm1)-(pm2) and (agg), its exact
propagation, the clipped loop with limits, the sampled/delayed/lossy model and the mango
agents; each takes a :class:`~edopt.design.Plan` and returns a :class:`Trajectory`.  Imports
``edopt.model``, ``edopt.optimum`` and ``edopt.design``; never builds a plan itself.
"""
from ..util.lazy import lazy_exports

# public name → submodule; a name equal to a submodule's is not re-exported (it would
# turn into the module once that is imported)
_API = {
    'Trajectory': 'trajectory', 'simulate_sampled': 'sampled', 'run_agents': 'agents.run'}
__getattr__, __dir__ = lazy_exports(__name__, _API)
__all__ = list(_API)
