"""The problem model, the first stage: :class:`Problem` and its timeline of segments and
events, the TOML schema and file I/O, the networkx build, structural rules and the synthetic
problems.  Imports only ``edopt.errors`` and ``edopt.util``: everything else builds on it.
"""
from ..util.lazy import lazy_exports

# public name → submodule; a name equal to a submodule's is not re-exported (it would
# turn into the module once that is imported)
_API = {
    'Problem': 'problem',
    'Event': 'problem',
    'Segment': 'problem',
    'WeightSpec': 'problem',
    'load_problem': 'io',
    'parse_problem': 'io',
    'write_problem': 'io',
    'random_problem': 'synth'}
__getattr__, __dir__ = lazy_exports(__name__, _API)
__all__ = list(_API)
