"""Scenario sweeps: how the verdicts depend on the choices the paper does not publish.

A *sweep spec* (TOML, documented field by field in ``problems/sweeps/README.md``) names
one or more base problem files and *axes*: a list of values is a grid axis (the sweep
runs their Cartesian product), a distribution table (``{distribution = "uniform", low =
.., high = ..}``) is a random axis drawn ``samples`` times per grid point.  Scenario ``i``
is a pure function of the spec and ``i``:

* its random numbers come from ``numpy.random.SeedSequence(seed).spawn(N)[i]``
  (= ``SeedSequence(seed, spawn_key=(i,))``), one child stream per axis (the axis'
  position in :data:`~.spec.AXES`), so scenario ``i`` is the same on every executor, in any
  order, and adding an axis to a spec does not change the draws of the others;
* :func:`~.task.run_task` builds the scenario's problem (a new validated :class:`Problem` through
  :func:`dataclasses.replace`), runs plan → simulate → verify once and returns one small
  row of plain floats and strings.  Any exception becomes an error row.

Executors (:data:`~.executors.EXECUTORS`): ``serial`` (in order, in this process), ``process``
(:class:`concurrent.futures.ProcessPoolExecutor`, spawned workers) and ``dask``
(:mod:`dask.distributed`: a ``LocalCluster`` or an existing scheduler).  Every executor
runs BLAS/OpenMP with one thread (:data:`~.executors.THREAD_ENV`), so that the floating-point
operations, and hence ``results.csv``, are the same byte for byte.  Numbers in
``results.csv`` are printed with :data:`~.task.SIGNIFICANT` significant digits; timings go to
``summary.json`` only.

Each finished row is appended to ``DIR/journal.jsonl`` (one JSON line, flushed and
synced); ``resume=True`` reads its complete lines and runs only what is missing or was
lost with its worker (a ``retryable`` row).  The
final files are written under temporary names and renamed.

Modules, in the order a sweep uses them: :mod:`.spec` (the spec and its validation),
:mod:`.scenarios` (scenario ``i``'s values, draws and problem), :mod:`.task` (one task →
one row; the CSV), :mod:`.executors` (the executor registry), :mod:`.run` (the driver, the
journal, the summary).  Imports every stage up to ``edopt.report``.
"""

from ...util.lazy import lazy_exports

# public name → submodule; a name equal to a submodule's is not re-exported (it would
# turn into the module once that is imported): hence ``scenarios.py`` beside ``scenario``
_API = {
    'SweepSpec': 'spec',
    'AXES': 'spec',
    'RESERVED_AXES': 'spec',
    'MAX_SCENARIOS': 'spec',
    'load_spec': 'spec',
    'parse_spec': 'spec',
    'is_sweep_spec': 'spec',
    'Scenario': 'scenarios',
    'scenario_seed': 'scenarios',
    'scenario': 'scenarios',
    'scenario_problem': 'scenarios',
    'SIGNIFICANT': 'task',
    'run_task': 'task',
    'result_columns': 'task',
    'format_csv': 'task',
    'EXECUTORS': 'executors',
    'DEFAULT_EXECUTOR': 'executors',
    'THREAD_ENV': 'executors',
    'executor_help': 'executors',
    'run_sweep': 'run'}
__getattr__, __dir__ = lazy_exports(__name__, _API)
__all__ = list(_API)
