"""Communication-weight design, the third stage: the objective registry (``objectives``), the
Lemma's LP/QP by closed forms and cvxpy (``weights``), certificates (``certificate``), row
kernels (``rows``), Perron spectra (``spectra``), ``fastest``, the literal Lemma (``lemma``),
the event weight rules as one registry (``events``), and :func:`plan`, which gathers per
segment the optimum, targets, Ω and R chosen by the event's weight rule, with their
certificates.  Imports ``edopt.model`` and ``edopt.optimum``.
"""
from ..util.lazy import lazy_exports

# public name → submodule; a name equal to a submodule's is not re-exported (it would
# turn into the module once that is imported)
_API = {
    'Plan': 'plan',
    'SegmentPlan': 'plan',
    'Decision': 'events',
    'design_weights': 'weights',
    'design_graph': 'weights',
    'certify': 'certificate',
    'Certificate': 'certificate',
    'WeightDesign': 'weights'}
__getattr__, __dir__ = lazy_exports(__name__, _API)
__all__ = list(_API)
