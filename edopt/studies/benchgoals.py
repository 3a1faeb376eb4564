"""The speed goals the issues set, judged on a benchmark run's rows (``edopt bench``).

Each :class:`Goal` names the rows it reads (group, size, method prefix), how the figure is
formed from them (a time, a ratio of two times in the same run, or a count of mat-vecs'
worth: a time divided by the time of one sparse mat-vec measured in the same run) and the
limit.  :func:`judge` gives one :class:`Verdict` per goal: ``met``, ``not met``, or
``not run`` when a row is absent (``--quick``, or a route the run left out, e.g. for its
length).  The verdicts are written into ``reports/benchmarks.md`` by ``edopt bench --out``
as a table under "Goals", so the committed file, and the documentation that quotes it,
state each goal against the very figures it was judged on; nothing here is hand-copied.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["Goal", "Verdict", "GOALS", "judge", "judge_runs", "goals_markdown", "rows_from_markdown"]


@dataclass(frozen=True)
class Goal:
    issue: int
    what: str  # the goal in words
    # "time": row a's seconds <= limit (inf: the row is measured at all); "ratio":
    # b / a >= limit (a speed-up); "at_most": a / b <= limit
    kind: str
    a: tuple  # (group, size, method prefix)
    limit: float
    b: tuple | None = None
    unit: str = "s"


@dataclass(frozen=True)
class Verdict:
    goal: Goal
    value: float | None  # None: not run
    state: str  # "met" | "not met" | "not run"

    @property
    def text(self) -> str:
        if self.value is None:
            return "n/a"
        return f"{self.value:.3g}{'' if self.goal.unit == '×' else ' '}{self.goal.unit}"


_RHO = "weights: ρ(𝒜) (power iteration, CW bracket)"
_MATVEC = "one sparse mat-vec"
_CENT = "centralized ED"
_SIM = "simulation over the horizon"
_CLIP = "simulation with DG limits (clipped loop)"
_EXACT_CLIP = "edopt exact (saturate"
_DAY = "a day of 96 intervals"

#: The goals of issues 27 (a day), 29 (co-design) and 30 (performance at the floor).
GOALS: tuple[Goal, ...] = (
    Goal(30, "ρ(𝒜) at m = 10^5 in ≤ 60 mat-vecs' worth", "at_most", (_RHO, 100_000, "edopt"),
         60.0, (_RHO, 100_000, _MATVEC), "mat-vecs"),
    Goal(30, "ρ(𝒜) at m = 10^6 in ≤ 60 mat-vecs' worth", "at_most", (_RHO, 1_000_000, "edopt"),
         60.0, (_RHO, 1_000_000, _MATVEC), "mat-vecs"),
    Goal(30, "design + certificate + ρ at m = 10^6 < 3 s", "time",
         ("weights: design + certificate + ρ (defaults)", 1_000_000, "edopt"), 3.0),
    Goal(30, "`fastest` at m = 10^5 < 10 s (with its certificate)", "time",
         ("fastest (selective greedy)", 100_000, "edopt fastest"), 10.0),
    Goal(30, "`fastest` at m = 10^6 < 60 s (with its certificate)", "time",
         ("fastest (selective greedy)", 1_000_000, "edopt fastest"), 60.0),
    Goal(30, "ground truth, default route, 10^5 DGs: no slower than plain cvxpy + Clarabel",
         "ratio", (_CENT, 100_000, "edopt solve_centralized() default route"), 1.0,
         (_CENT, 100_000, "plain cvxpy + CLARABEL"), "×"),
    Goal(30, "analytic optimum (with its certificate), 10^5 DGs: within 2× a bare numpy closed form",
         "at_most", (_CENT, 100_000, "edopt analytic"), 2.0,
         (_CENT, 100_000, "bare numpy closed form"), "×"),
    Goal(30, "linear closed loop, 10^4 × 4 DGs, end to end: ≥ 20× RK45 (1e-6)", "ratio",
         (_SIM, 90_003, "edopt simulate() end to end"), 20.0, (_SIM, 90_003, "solve_ivp RK45"), "×"),
    Goal(30, "the paper's Case 1 over 1200 s, end to end, < 0.1 s", "time",
         (_SIM, 75, "edopt simulate() end to end"), 0.1),
    Goal(30, "clipped loop, Case 1 with limits: ≥ 10× RK45 (1e-6)", "ratio",
         (_CLIP, 75, _EXACT_CLIP, 0), 10.0, (_CLIP, 75, "solve_ivp RK45", 0), "×"),
    Goal(30, "clipped loop, Case 1 with p_max 60 kW: ≥ 10× RK45 (1e-6)", "ratio",
         (_CLIP, 75, _EXACT_CLIP, 1), 10.0, (_CLIP, 75, "solve_ivp RK45", 1), "×"),
    Goal(29, "`robust-step` design time given at m = 10^3", "time",
         ("weights: network-aware objectives", 1000, "edopt robust-step"), math.inf),
    Goal(29, "`robust-step` design time given at m = 10^4", "time",
         ("weights: network-aware objectives", 10_000, "edopt robust-step"), math.inf),
    Goal(27, "the paper's day (96 intervals), simulated exactly, < 1 s beyond set-up (slowest rule)",
         "time", (_DAY, "paper-day", "edopt", "slowest"), 1.0),
    Goal(27, "the 100-subgrid day, simulated exactly, < 30 s beyond set-up (slowest rule)", "time",
         (_DAY, "synth100-day", "edopt", "slowest"), 30.0),
)


def _find(rows, key):
    """The row matching (group, size, method prefix[, k-th match | "slowest"]); size may
    name a problem, matched in the row's accuracy text."""
    group, size, prefix, *k = key
    hits = [r for r in rows if r.group == group and r.method.startswith(prefix)
            and (r.size == size if isinstance(size, int) else str(size) in r.accuracy)
            and math.isfinite(r.seconds) and r.runs > 0]
    if k and k[0] == "slowest":  # every matching row must meet the goal: judge the slowest
        return max(hits, key=lambda r: r.seconds, default=None)
    i = k[0] if k else 0
    return hits[i] if len(hits) > i else None


def judge(rows) -> list[Verdict]:
    """One verdict per goal of :data:`GOALS` on the rows of one run."""
    out = []
    for g in GOALS:
        a = _find(rows, g.a)
        b = _find(rows, g.b) if g.b else None
        if a is None or (g.b and b is None):
            out.append(Verdict(g, None, "not run"))
            continue
        if g.kind == "time":
            v, ok = a.seconds, a.seconds <= g.limit
        elif g.kind == "ratio":
            v = b.seconds / a.seconds
            ok = v >= g.limit
        else:
            v = a.seconds / b.seconds
            ok = v <= g.limit
        out.append(Verdict(g, v, "met" if ok else "not met"))
    return out


def judge_runs(runs) -> list[tuple[Verdict, list]]:
    """Each goal on several runs' rows: (the verdict on the median of the runs' own
    figures, each run's figure or None).  A figure is always formed within one run (a ratio
    of two routes timed in that run), never from rows of different runs; the median of an
    even count is the mean of the middle two; "not run" only when no run has the rows."""
    per_run = [judge(rows) for rows in runs]
    out = []
    for k, g in enumerate(GOALS):
        vals = [v[k].value for v in per_run]
        got = sorted(x for x in vals if x is not None)
        if not got:
            out.append((Verdict(g, None, "not run"), vals))
            continue
        n = len(got)
        med = got[n // 2] if n % 2 else 0.5 * (got[n // 2 - 1] + got[n // 2])
        ok = med <= g.limit if g.kind in ("time", "at_most") else med >= g.limit
        out.append((Verdict(g, med, "met" if ok else "not met"), vals))
    return out


def goals_markdown(rows, other_runs=()) -> list[str]:
    """The "Goals" section of the benchmark report: one table row per goal.  With
    ``other_runs`` (earlier runs' rows), each goal is judged on the median of every run's
    own figure (:func:`judge_runs`) and each run's figure is listed, this file's run last."""
    if not other_runs:
        lines = ["## Goals", "",
                 "Each goal of the issues, judged on the rows above (a ratio is of two routes in "
                 "this run; \"mat-vecs' worth\" is a time over this run's one sparse mat-vec).", "",
                 "| issue | goal | measured | verdict |", "|---:|---|---:|---|"]
        for v in judge(rows):
            lines.append(f"| {v.goal.issue} | {v.goal.what} | {v.text} | {v.state} |")
        return lines + [""]
    runs = list(other_runs) + [rows]
    lines = ["## Goals", "",
             f"Each goal of the issues, judged on the median of {len(runs)} full runs' own figures "
             "(each figure formed within one run: a ratio is of two routes timed in turns in that "
             "run, \"mat-vecs' worth\" a time over that run's one sparse mat-vec); the rows "
             "above are the last run's.  The machine is shared and its speed drifts between "
             "runs, so every run's figure is listed.", "",
             "| issue | goal | measured (median) | each run | verdict |", "|---:|---|---:|---|---|"]
    for v, vals in judge_runs(runs):
        each = " / ".join("n/a" if x is None else Verdict(v.goal, x, "").text for x in vals)
        lines.append(f"| {v.goal.issue} | {v.goal.what} | {v.text} | {each} | {v.state} |")
    return lines + [""]


def rows_from_markdown(text: str) -> list:
    """The rows of a benchmark report written by ``write_markdown`` (for judging an earlier
    run's goals): group, size, method, time, runs; the accuracy column whole (its text may
    hold "|"), the speed-up as the ratio.  A time "n/a" is NaN."""
    from .benchcore import Row

    out = []
    for line in text.splitlines():
        if not line.startswith("| ") or line.startswith("| group |") or line.startswith("| issue |"):
            continue
        parts = line[2:].rstrip().removesuffix(" |").split(" | ")
        if len(parts) < 6 or not parts[1].isdigit():
            continue
        group, size, method, t, runs, ratio = parts[:6]
        acc = " | ".join(parts[6:])
        out.append(Row(group, int(size), method, float("nan") if t == "n/a" else float(t),
                       int(runs), acc, float(ratio.rstrip("×")) if ratio else None,
                       "baseline" if acc == "baseline" or acc.endswith("; baseline") else ""))
    return out
