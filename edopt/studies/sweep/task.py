"""One task of a sweep and its row: :func:`run_task` runs a scenario (or a base problem)
through :func:`edopt.pipeline.verify_problem` and returns one small row of plain floats and
strings; the task keys, the error rows, the columns of ``results.csv`` and its formatting
(:data:`SIGNIFICANT` significant digits).
"""
from __future__ import annotations

import numpy as np

from ...errors import ProblemError
from ...report.verdicts import verdict  # noqa: F401  (re-exported)
from .scenarios import apply_scenario, base_problem, scenario
from .spec import SweepSpec

__all__ = ["SIGNIFICANT", "check_codes", "result_columns", "run_task", "lost_row", "key_problem",
           "key_id", "verdict", "format_csv"]

#: Significant digits of every number in results.csv.
SIGNIFICANT = 6


def check_codes() -> tuple[str, ...]:
    """The verification's check codes, in registry order (the per-check columns)."""
    from ...verify.checks import CHECKS
    return tuple(CHECKS)


def result_columns(spec: SweepSpec) -> list[str]:
    """The columns of results.csv, in order."""
    return (["scenario", "problem", *spec.axes, "passed", "worst_code", "worst_value",
             *check_codes(), "error"])


def _verify_row(spec: SweepSpec, p, objective) -> dict:
    """plan → run → verify of one problem: the verdict, the worst check and, per check, its
    largest value over the segments."""
    from ...pipeline import verify_problem

    ver = verify_problem(p, objective=objective, options={"dt": spec.dt},
                         tolerances=dict(spec.tolerances), ignore=spec.ignore)
    _, worst = ver.worst()
    row = {"passed": bool(ver.passed), "worst_code": worst.code, "worst_value": _cell_value([worst])}
    for code in check_codes():
        row[code] = _cell_value([s.check(code) for s in ver.segments])
    return row


def _cell_value(checks):
    """The largest value of ``checks`` (one check over the segments), at the precision rule
    of the reports (:mod:`edopt.report.numbers`): a value below its noise floor (1e-3 × the
    tolerance in force, 0 included; never VF08, VF15) is that floor, written ``"<floor"``,
    so results.csv holds no arithmetic noise and regenerates cell for cell elsewhere."""
    from ...report.numbers import is_noise_check, noise_floor

    best = max(((float(noise_floor(c.tolerance)), True) if is_noise_check(c) else
                (float(c.value), False) for c in checks), key=lambda vf: (vf[0], not vf[1]))
    return f"<{best[0]:.{SIGNIFICANT}g}" if best[1] else best[0]


def run_task(spec: SweepSpec, key) -> dict:
    """The pure task: scenario ``key`` (an int) or the base problem ``("base", k)`` → one
    row of plain floats and strings.  Never raises: an exception is an error row."""
    row: dict = {"scenario": _label(key)}
    try:
        k = key_problem(spec, key)
        row["problem"] = spec.problems[k][0]
        if _is_base(key):
            p, obj = base_problem(spec, k), None
        else:
            bp = base_problem(spec, k)
            sc = scenario(spec, int(key), bp)
            row.update(sc.values)
            p, obj = apply_scenario(bp, sc)
        row.update(_verify_row(spec, p, obj))
        row["error"] = ""
    except Exception as exc:  # a failed scenario is a row, never a lost sweep
        msg = "; ".join(exc.issues) if isinstance(exc, ProblemError) else str(exc)
        msg = " ".join(msg.split())
        _failed(row, f"{type(exc).__name__}: {msg}")
    return row


def lost_row(spec: SweepSpec, key, exc: BaseException) -> dict:
    """The error row of a task whose worker failed (a process died, a scheduler gone):
    not the scenario's result, so it is marked ``retryable`` (``--resume`` runs it again;
    the mark is in the journal, not in results.csv)."""
    row = {"scenario": _label(key), "problem": spec.problems[key_problem(spec, key)][0]}
    _failed(row, f"worker failed (retryable: --resume runs it again): "
                 f"{type(exc).__name__}: {exc}")
    row["retryable"] = True
    return row


def _failed(row: dict, message: str) -> dict:
    row.update(passed=None, worst_code="", worst_value=None, error=message[:500])
    return row


def _is_base(key) -> bool:
    return isinstance(key, (tuple, list))


def _label(key):
    """The ``scenario`` column: the index, or ``base<k>`` for the base problem ``k``."""
    return f"base{key[1]}" if _is_base(key) else int(key)


def key_problem(spec: SweepSpec, key) -> int:
    """The base problem (its position in ``spec.problems``) of a task key."""
    return int(key[1]) if _is_base(key) else spec.problem_index(key)


def key_id(key) -> str:
    """The journal's id of a task key: ``"<index>"`` or ``"b<k>"``."""
    return f"b{key[1]}" if _is_base(key) else str(key)


def _cell(x) -> str:
    if x is None:
        return ""
    if isinstance(x, (bool, np.bool_)):
        return "true" if x else "false"
    if isinstance(x, (tuple, list)):
        return "+".join(_cell(v) for v in x) if all(isinstance(v, str) for v in x) \
            else ";".join(_cell(v) for v in x)
    if isinstance(x, (float, np.floating)):
        return f"{float(x):.{SIGNIFICANT}g}"
    return str(x)


def format_csv(rows: list[dict], columns: list[str]) -> str:
    """CSV text of rows (numbers with :data:`SIGNIFICANT` significant digits; a name set
    joined by ``+``, a vector by ``;``)."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in columns])
    return buf.getvalue()

