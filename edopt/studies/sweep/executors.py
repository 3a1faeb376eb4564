"""Executors of a sweep: the one registry :data:`EXECUTORS` (``serial`` | ``process`` |
``dask``) that :func:`~edopt.studies.sweep.run.run_sweep` and the CLI's ``--executor`` read,
the single-BLAS-thread environment (:data:`THREAD_ENV`) every executor runs in, and the
worker set-up.

A runner is called as ``run(spec, keys, on_row, workers, scheduler)``: it runs
:func:`~edopt.studies.sweep.task.run_task` for every key, calls ``on_row(key, row)`` in this
process as each row arrives (a lost worker gives an error row marked ``retryable``, which
``--resume`` reruns; the ``process`` executor first rebuilds its pool and reruns the lost
tasks itself), and returns the line that names where the tasks ran (``summary.json``'s
``executor``).
"""
from __future__ import annotations

import contextlib
import os
import sys
from dataclasses import dataclass
from typing import Callable

from ...errors import OptionError
from ...util.orphan import exit_with_parent
from .task import key_id, lost_row, run_task

__all__ = ["Executor", "EXECUTORS", "DEFAULT_EXECUTOR", "THREAD_ENV", "MAX_REBUILDS",
           "executor_help", "check_executor", "worker_count"]

#: One BLAS/OpenMP thread in every executor (set before a worker imports numpy).
THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "VECLIB_MAXIMUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1"}


@contextlib.contextmanager
def _thread_env():
    """THREAD_ENV in os.environ while workers start (they inherit it before numpy loads)."""
    old = {k: os.environ.get(k) for k in THREAD_ENV}
    os.environ.update(THREAD_ENV)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _env_is_single_threaded() -> bool:
    return all(os.environ.get(k) == "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"))


def _worker_init(parent: int):  # pragma: no cover - runs in the worker processes
    """A pool worker's set-up: one BLAS thread, and exit when the sweep is gone (a sweep
    killed by SIGKILL leaves no worker, and so no resource tracker, behind)."""
    os.environ.update(THREAD_ENV)
    exit_with_parent(parent, what="edopt sweep worker")


def _serial_limits():
    """In-process BLAS limit for ``serial``: threadpoolctl when installed, else None."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return None
    return threadpool_limits(limits=1)


def _run_serial(spec, keys, on_row, workers, scheduler):
    limiter = _serial_limits()
    if limiter is None and not _env_is_single_threaded():
        # numpy's BLAS was loaded with its default thread count and threadpoolctl is absent:
        # run one task at a time, in order, in one spawned process with one BLAS thread
        return _run_process(spec, keys, on_row, 1, scheduler, info="serial (one spawned "
                            "process: threadpoolctl absent)")
    with limiter or contextlib.nullcontext():
        for key in keys:
            on_row(key, run_task(spec, key))
    return "serial (in process)"


#: How many times a sweep rebuilds a broken process pool (a worker died) and reruns the
#: tasks it lost, before those become retryable error rows (``--resume`` runs them again).
MAX_REBUILDS = 2


def _run_process(spec, keys, on_row, workers, scheduler, info=None):
    """The ``process`` executor: a spawn-context pool of ``workers``.

    A worker that dies (killed, out of memory) breaks the whole pool: every task it had not
    finished fails with BrokenProcessPool.  That is the machine's failure, not the
    scenario's: the pool is rebuilt and those tasks are rerun, at most :data:`MAX_REBUILDS`
    times; then each still lost is an error row marked ``retryable`` (:func:`lost_row`),
    which ``--resume`` runs again."""
    import multiprocessing as mp

    pending, rebuilds = list(keys), 0
    while pending:
        broken = _pool_pass(spec, pending, on_row, workers, mp.get_context("spawn"))
        if not broken:
            break
        if rebuilds == MAX_REBUILDS:
            for key, exc in broken:
                on_row(key, lost_row(spec, key, exc))
            break
        rebuilds += 1
        print(f"edopt sweep: warning: a worker died ({type(broken[0][1]).__name__}); "
              f"{len(broken)} task(s) rerun on a new pool (rebuild {rebuilds} of "
              f"{MAX_REBUILDS})", file=sys.stderr, flush=True)
        pending = [key for key, _ in broken]
    return (info or f"process ({workers} workers)") + (f"; pool rebuilt {rebuilds}x"
                                                        if rebuilds else "")


def _pool_pass(spec, keys, on_row, workers, ctx) -> list:
    """Run ``keys`` on one pool; return the (key, exception) of the tasks a broken pool
    lost (their rows not written), the others' rows given to ``on_row``."""
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    ex = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init,
                             initargs=(os.getpid(),))
    broken = []
    try:
        with _thread_env():  # the workers start at submit and inherit it
            futs = {ex.submit(run_task, spec, key): key for key in keys}
        for f in as_completed(futs):
            key = futs[f]
            try:
                row = f.result()
            except BrokenProcessPool as exc:  # a worker died: rerun, not a result
                broken.append((key, exc))
                continue
            except Exception as exc:  # the task could not reach a worker (pickling)
                row = lost_row(spec, key, exc)
            on_row(key, row)
    except BaseException:  # Ctrl-C (or a failing on_row): stop now, not after every task
        _stop_pool(ex)
        raise
    ex.shutdown(wait=True)
    return broken


def _stop_pool(ex) -> None:
    """Shut a process pool down without waiting: pending tasks cancelled, the workers'
    running tasks ended (their rows are not journalled; ``--resume`` runs them again)."""
    terminate = getattr(ex, "terminate_workers", None)  # Python >= 3.14
    if terminate is not None:  # it shuts the pool down itself
        terminate()
        return
    procs = list((getattr(ex, "_processes", None) or {}).values())  # shutdown drops the map
    ex.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        proc.terminate()


def _run_dask(spec, keys, on_row, workers, scheduler):
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise OptionError("--executor dask needs dask.distributed: pip install 'edopt[dask]'") \
            from None
    import logging

    with contextlib.ExitStack() as stack:
        if scheduler:
            try:
                client = stack.enter_context(Client(scheduler, timeout="10s"))
            except (OSError, TimeoutError) as exc:
                raise OptionError(f"--scheduler {scheduler}: cannot connect: {exc}") from None
            where = f"dask (scheduler {scheduler})"
        else:
            stack.enter_context(_thread_env())
            cluster = stack.enter_context(LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True,
                dashboard_address=None, silence_logs=logging.ERROR))
            client = stack.enter_context(Client(cluster))
            where = f"dask (LocalCluster, {workers} workers)"
        env = client.run(lambda: {k: os.environ.get(k) for k in THREAD_ENV})
        multi = [w for w, e in env.items() if e.get("OPENBLAS_NUM_THREADS") != "1"
                 or e.get("OMP_NUM_THREADS") != "1"]
        if multi:
            print(f"edopt sweep: warning: {len(multi)} Dask worker(s) do not run with one "
                  "BLAS thread (OMP_NUM_THREADS/OPENBLAS_NUM_THREADS != 1): results may "
                  "differ in the last digits from the other executors", file=sys.stderr)
        sp = client.scatter(spec, broadcast=True)
        token = spec.fingerprint()
        futs = {}
        for key in keys:
            futs[client.submit(run_task, sp, key, key=f"edopt-sweep-{token}-{key_id(key)}",
                               pure=False)] = key
        try:
            for f in as_completed(list(futs)):
                key = futs[f]
                try:
                    row = f.result()
                except Exception as exc:  # a worker lost, a scheduler gone
                    row = lost_row(spec, key, exc)
                on_row(key, row)
        except BaseException:  # Ctrl-C: cancel what is left before the cluster closes
            client.cancel(list(futs), force=True)
            raise
        return where


@dataclass(frozen=True)
class Executor:
    """One way to run a sweep's tasks.

    Attributes
    ----------
    name : str
        The value of ``--executor``.
    run : callable
        ``run(spec, keys, on_row, workers, scheduler) -> str`` (see the module docstring).
    summary : str
        What it is, in a few words (the ``--executor`` help of the default).
    parallel : bool
        False: one worker whatever ``workers`` says.
    remote : bool
        True: it may connect to a running scheduler (``--scheduler``).
    """

    name: str
    run: Callable[..., str]
    summary: str
    parallel: bool = True
    remote: bool = False


#: The executors by name, in the order ``--executor`` lists them.
EXECUTORS: dict[str, Executor] = {e.name: e for e in (
    Executor("serial", _run_serial, "in order, in this process", parallel=False),
    Executor("process", _run_process, "concurrent.futures, local"),
    Executor("dask", _run_dask, "dask.distributed: a LocalCluster or a scheduler", remote=True))}
#: The executor of ``run_sweep`` and ``edopt sweep`` when none is named.
DEFAULT_EXECUTOR = "process"


def executor_help() -> str:
    """The ``--executor`` help: the names, the default one with its summary."""
    names = [n + (f" (default: {e.summary})" if n == DEFAULT_EXECUTOR else "")
             for n, e in EXECUTORS.items()]
    return ", ".join(names[:-1]) + " or " + names[-1]


def check_executor(executor: str, workers: int | None, scheduler: str | None) -> None:
    """Raise :class:`OptionError` for an unknown executor, a ``scheduler`` it cannot use or
    ``workers < 1``."""
    if executor not in EXECUTORS:
        raise OptionError(f"--executor: must be one of {', '.join(EXECUTORS)}, found {executor!r}")
    if scheduler and not EXECUTORS[executor].remote:
        remote = " or ".join(f"--executor {n}" for n, e in EXECUTORS.items() if e.remote)
        raise OptionError(f"--scheduler needs {remote}")
    if workers is not None and workers < 1:
        raise OptionError(f"--workers: must be >= 1, found {workers}")


def worker_count(executor: str, workers: int | None, tasks: int) -> int:
    """The workers to start: 1 for a serial executor, else ``workers`` or the machine's CPU
    count, at most the tasks."""
    if not EXECUTORS[executor].parallel:
        return 1
    return workers or max(1, min(os.cpu_count() or 1, tasks or 1))
