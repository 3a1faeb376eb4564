"""The scheme as message-passing mango agents (``edopt agents``): one process per agent or
one event loop, TCP or in-process transport; the result is a :class:`~edopt.run.Trajectory`
of the same layout as the sampled model's.
"""
from ...util.lazy import lazy_exports

# public name → submodule; mango is imported only when agents are built (``import edopt``
# works without the extra)
_API = {
    'run_agents': 'run',
    'AgentRun': 'run',
    'assemble_trajectory': 'run',
    'AgentFault': 'base',
    'DEFAULT_TIMEOUT': 'base',
    'Schedule': 'spec',
    'make_schedule': 'spec',
    'build_specs': 'spec',
    'links': 'spec',
    'loss_mask': 'spec',
    'VPP': 'spec',
    'serve': 'transport',
    'read_address_file': 'transport',
    'write_address_file': 'transport'}
__getattr__, __dir__ = lazy_exports(__name__, _API)
__all__ = list(_API)
