"""Rendering, the sixth stage: verification reports (Markdown/HTML), figures, sweep reports and
file exports.  Renders what the earlier stages computed; computes nothing new.
"""
from ..util.lazy import lazy_exports

# public name → submodule; a name equal to a submodule's is not re-exported (it would
# turn into the module once that is imported)
_API = {
    'write_report': 'verification',
    'write_index': 'index',
    'write_sweep_report': 'sweep',
    'write_trajectory': 'export'}
__getattr__, __dir__ = lazy_exports(__name__, _API)
__all__ = list(_API)
