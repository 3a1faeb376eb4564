"""The problem model, the first stage: :class:`Problem` and its timeline of segments and
events (``timeline``), the TOML schema as data (``schema``) and file I/O (``read``,
``write``; ``io`` gathers them with the JSON helpers), the networkx build
(``Problem.build``), the structural rules as functions (``rules``), the design-time
diagnostics (``diagnose``), the graph helpers (``graphs``) and the synthetic problems
(``synth``).  Imports only ``edopt.errors`` and ``edopt.util``: everything else builds on it.
"""
from ..util.lazy import lazy_exports

# public name → submodule; a name equal to a submodule's is not re-exported (it would
# turn into the module once that is imported)
_API = {
    'Problem': 'problem',
    'Event': 'timeline',
    'Segment': 'timeline',
    'WeightSpec': 'problem',
    'load_problem': 'read',
    'parse_problem': 'read',
    'write_problem': 'write',
    'random_problem': 'synth'}
__getattr__, __dir__ = lazy_exports(__name__, _API)
__all__ = list(_API)
