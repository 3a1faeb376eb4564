"""Running a sweep: :func:`run_sweep` (the driver), the journal ``DIR/journal.jsonl`` (one
JSON line per finished row, flushed and synced; read back, torn tail dropped, on resume), the
summary and the progress line.  The journal is strict JSON: a non-finite number (a check
value of a diverged run) is written as the marker ``{"nonfinite": "inf"}`` (``"-inf"``,
``"nan"``) and read back as the float (:data:`NONFINITE`).  The final files are written under temporary names and
renamed.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import time
from pathlib import Path

from ...errors import OptionError
from ...util.progress import Progress
from .executors import DEFAULT_EXECUTOR, EXECUTORS, check_executor, worker_count
from .spec import SweepSpec
from ...report.verdicts import verdict
from .task import SIGNIFICANT, format_csv, key_id, result_columns

__all__ = ["run_sweep", "NONFINITE"]

#: The journal's key of a non-finite number's marker, ``{"nonfinite": "inf"}``.
NONFINITE = "nonfinite"


def _json_safe(x):
    """``x`` with every non-finite float replaced by its marker (strict JSON)."""
    if isinstance(x, float) and not math.isfinite(x):
        return {NONFINITE: "nan" if x != x else ("inf" if x > 0 else "-inf")}
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x


def _from_json(x):
    """The inverse of :func:`_json_safe` on parsed JSON."""
    if isinstance(x, dict):
        if len(x) == 1 and NONFINITE in x:
            return float(x[NONFINITE])
        return {k: _from_json(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_from_json(v) for v in x]
    return x


def _out_folder(out: Path) -> tuple[Path, list[Path]]:
    """``out`` created (with its parents) and proved writable, before any work, and the
    folders this call created (removed again by :func:`_remove_created` on a refusal); an
    OptionError naming the folder and the reason otherwise (a file in the way, a parent
    that is a file, no permission), leaving no folder behind."""
    import tempfile

    created = [q for q in (out, *out.parents) if not q.exists()]
    try:
        if out.exists() and not out.is_dir():
            raise FileExistsError(0, "exists and is not a directory", str(out))
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".edopt-probe-"):
            pass
    except OSError as exc:
        _remove_created(created)
        why = exc.strerror or type(exc).__name__
        raise OptionError(f"--out: cannot write {out}: {why}"
                          + (f" ({exc.filename})" if exc.filename and str(exc.filename) != str(out) else "")) from None
    return out, created


def _remove_created(created: list[Path], journal: Path | None = None) -> None:
    """Undo :func:`_out_folder` after a refusal: the fresh journal (header only) and the
    folders it created, deepest first, each only if empty."""
    if journal is not None and created and journal.exists():
        with open(journal, encoding="utf-8") as fh:
            if len(fh.read().splitlines()) <= 1:
                journal.unlink()
    for q in created:
        try:
            q.rmdir()
        except OSError:
            break  # not empty (or gone): keep it and its parents


def run_sweep(spec: SweepSpec, out, *, executor: str = DEFAULT_EXECUTOR,
              workers: int | None = None, scheduler: str | None = None,
              limit: int | None = None, resume: bool = False, quiet: bool = True,
              report: bool = True) -> dict:
    """Run a sweep into folder ``out`` and write its files (see :mod:`edopt.studies.sweep`).

    Parameters
    ----------
    spec : SweepSpec
    out : path
        Output folder: ``journal.jsonl``, ``results.csv``, ``base.csv``, ``summary.json``,
        ``report.md``, ``report.html`` and figures.
    executor : {"serial", "process", "dask"}
        A name of :data:`~edopt.studies.sweep.executors.EXECUTORS`.
    workers : int, optional
        Worker processes (default: the machine's CPU count, at most the tasks).
    scheduler : str, optional
        ``tcp://host:port`` of a running Dask scheduler (``executor="dask"``).
    limit : int, optional
        Run only the first ``limit`` scenarios (the files then say ``complete: false``).
    resume : bool
        Keep the rows of ``out/journal.jsonl`` and run only the missing ones and the
        ``retryable`` ones (a worker failed: not a scenario's result).
    quiet : bool
        No progress line on stderr.
    report : bool
        Render report.md/report.html (:mod:`edopt.report.sweep`).

    Returns
    -------
    dict
        The summary (also written to ``summary.json``).

    Raises
    ------
    OptionError
        Bad executor, workers, limit or scheduler; a journal of another spec; an output
        folder that cannot be created or written (checked before any scenario runs).
    """
    check_executor(executor, workers, scheduler)
    if limit is not None and limit < 0:
        raise OptionError(f"--limit: must be >= 0, found {limit}")
    out, created = _out_folder(Path(out))
    jpath = out / "journal.jsonl"
    try:
        return _run(spec, out, jpath, executor, workers, scheduler, limit, resume, quiet,
                    report)
    except (OptionError, KeyboardInterrupt):  # a refusal or Ctrl-C before any row: no
        _remove_created(created, jpath)          # empty --out left behind (rows stay)
        raise


def _run(spec, out, jpath, executor, workers, scheduler, limit, resume, quiet, report):
    """:func:`run_sweep` once ``out`` is writable."""
    done = _open_journal(jpath, spec, resume)
    N = len(spec)
    n_run = N if limit is None else min(limit, N)
    keys = [("base", k) for k in range(len(spec.problems))] + list(range(n_run))
    # a retryable row (its worker failed, :func:`~.task.lost_row`) is not a result: rerun
    todo = [k for k in keys if key_id(k) not in done or done[key_id(k)].get("retryable")]
    workers = worker_count(executor, workers, len(todo))
    t0 = time.perf_counter()
    prog = Progress(enabled=not quiet, delay=0.0, interval=0.5, clock=time.perf_counter,
                    line=_progress_line, rewrite=True)
    ran = errors = 0
    with open(jpath, "a", encoding="utf-8") as journal, _closing(prog):
        def on_row(key, row):
            nonlocal ran, errors
            line = json.dumps({"key": key_id(key), "row": _json_safe(row)}, allow_nan=False)
            done[key_id(key)] = _from_json(json.loads(line)["row"])  # as a resumed run reads it
            journal.write(line + "\n")
            journal.flush()
            os.fsync(journal.fileno())
            ran += 1
            errors += bool(row.get("error"))
            prog(ran, len(todo), f"{errors} error(s)")
        where = EXECUTORS[executor].run(spec, todo, on_row, workers, scheduler) if todo else \
            f"{executor} (nothing to run)"
    wall = time.perf_counter() - t0
    rows = [done[str(i)] for i in range(N) if str(i) in done]
    base = [done[f"b{k}"] for k in range(len(spec.problems)) if f"b{k}" in done]
    summary = _summary(spec, rows, base, executor=where, workers=workers, wall=wall,
                       ran=len(todo), resumed=len(keys) - len(todo))
    _write_files(out, spec, rows, base, summary, report=report)
    return summary


@contextlib.contextmanager
def _closing(prog):
    """``prog`` closed however the block ends (the terminal's line ended on Ctrl-C too)."""
    try:
        yield prog
    finally:
        prog.close()


def _write_files(out: Path, spec: SweepSpec, rows, base, summary, *, report: bool) -> None:
    """results.csv, base.csv, summary.json and (``report``) the report, each written
    atomically."""
    from ...model.io import dumps, write_atomic

    cols = result_columns(spec)
    write_atomic(out / "results.csv", format_csv(rows, cols))
    write_atomic(out / "base.csv", format_csv(base, [c for c in cols if c not in spec.axes]))
    write_atomic(out / "summary.json", dumps(summary, indent=2) + "\n")
    if report:
        from ...report.sweep import write_sweep_report
        write_sweep_report(out, spec, rows, base, summary)


def _progress_line(done: int, total: int, what: str, elapsed: float) -> str:
    """The sweep's progress line: tasks done, errors (``what``), elapsed time and rate."""
    rate = done / max(elapsed, 1e-9)
    return f"sweep: {done}/{total} tasks, {what}, {elapsed:.1f} s ({rate:.2f}/s)"


# ---------------------------------------------------------------- journal
def _open_journal(path: Path, spec: SweepSpec, resume: bool) -> dict:
    """The rows already done ({key id: row}) and a journal ready to append to: a fresh run
    truncates it to its header line; a resumed one keeps its complete lines."""
    fp = spec.fingerprint()
    if not resume or not path.exists():
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(json.dumps({"spec": fp, "name": spec.name, "scenarios": len(spec)}) + "\n")
        return {}
    done = _read_journal(path, fp)
    _truncate_torn_tail(path)
    return done


def _read_journal(path: Path, fingerprint: str) -> dict:
    """Complete lines of a journal: {key id: row}; the header ties it to the spec."""
    done: dict = {}
    with open(path, encoding="utf-8") as fh:
        lines = fh.read().split("\n")
    # the last element is "" after a complete file; anything else is a torn line: dropped
    for k, line in enumerate(lines[:-1]):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if k == 0:
            if rec.get("spec") != fingerprint:
                raise OptionError(f"{path}: the journal was written for another spec "
                                  f"(fingerprint {rec.get('spec')!r}, this spec "
                                  f"{fingerprint!r}); use another --out or run without --resume")
            continue
        done[rec["key"]] = _from_json(rec["row"])
    return done


def _truncate_torn_tail(path: Path) -> None:
    """Drop a partial last line (a run killed mid-write) before appending."""
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        path.write_bytes(data[:data.rfind(b"\n") + 1])


# ---------------------------------------------------------------- summary
def _summary(spec, rows, base, *, executor, workers, wall, ran, resumed) -> dict:
    """``summary.json``: verdict counts per problem (and flips from the base verdict), the
    executor and the timing."""
    per: dict = {}
    base_v = {r["problem"]: verdict(r) for r in base}
    for r in rows:
        d = per.setdefault(r["problem"], {"passed": 0, "failed": 0, "error": 0, "flipped": 0,
                                          "base": base_v.get(r["problem"])})
        v = verdict(r)
        d[v] += 1
        d["flipped"] += v != "error" and base_v.get(r["problem"]) not in (None, v)
    return {"name": spec.name, "spec": spec.source, "fingerprint": spec.fingerprint(),
            "seed": spec.seed, "scenarios": len(spec), "rows": len(rows),
            "complete": len(rows) == len(spec), "axes": list(spec.axes),
            "problems": per, "executor": executor, "workers": workers,
            "timing": {"wall_s": wall, "tasks_run": ran, "tasks_from_journal": resumed,
                       "tasks_per_s": ran / wall if wall > 0 else None},
            "significant_digits": SIGNIFICANT}
