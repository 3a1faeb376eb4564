"""Scenario sweeps: how the verdicts depend on the choices the paper does not publish.

A *sweep spec* (TOML, documented field by field in ``problems/sweeps/README.md``) names
one or more base problem files and *axes*: a list of values is a grid axis (the sweep
runs their Cartesian product), a distribution table (``{distribution = "uniform", low =
.., high = ..}``) is a random axis drawn ``samples`` times per grid point.  Scenario ``i``
is a pure function of the spec and ``i``:

* its random numbers come from ``numpy.random.SeedSequence(seed).spawn(N)[i]``
  (= ``SeedSequence(seed, spawn_key=(i,))``), one child stream per axis (the axis'
  position in :data:`AXES`), so scenario ``i`` is the same on every executor, in any
  order, and adding an axis to a spec does not change the draws of the others;
* :func:`run_task` builds the scenario's problem (a new validated :class:`Problem` through
  :func:`dataclasses.replace`), runs plan → simulate → verify once and returns one small
  row of plain floats and strings.  Any exception becomes an error row.

Executors (:data:`EXECUTORS`): ``serial`` (in order, in this process), ``process``
(:class:`concurrent.futures.ProcessPoolExecutor`, spawned workers) and ``dask``
(:mod:`dask.distributed`: a ``LocalCluster`` or an existing scheduler).  Every executor
runs BLAS/OpenMP with one thread (:data:`THREAD_ENV`), so that the floating-point
operations, and hence ``results.csv``, are the same byte for byte.  Numbers in
``results.csv`` are printed with :data:`SIGNIFICANT` significant digits; timings go to
``summary.json`` only.

Each finished row is appended to ``DIR/journal.jsonl`` (one JSON line, flushed and
synced); ``resume=True`` reads its complete lines and runs only what is missing.  The
final files are written under temporary names and renamed.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import sys
import time
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import OptionError, ProblemError

__all__ = ["SweepSpec", "Scenario", "AXES", "RESERVED_AXES", "EXECUTORS", "THREAD_ENV",
           "SIGNIFICANT", "load_spec", "parse_spec", "is_sweep_spec", "scenario",
           "scenario_problem", "run_task", "run_sweep", "result_columns", "format_csv",
           "scenario_seed"]

#: The axes a spec may vary, in canonical order (the order of results.csv's columns and of
#: the per-axis random streams).
AXES = ("ug_pinned", "pinned", "K1", "K2", "alpha_noise", "beta_noise", "load_scale",
        "load_step", "initial", "weights", "objective")
#: Axes reserved for the execution models of the communication issue (sampled agents,
#: delays, message loss): named here so a spec that uses them fails with a clear message
#: until those models exist; they will pass their values to the execution model.
RESERVED_AXES = ("sample", "delay", "loss")
EXECUTORS = ("serial", "process", "dask")
#: Values of ``initial``.
INITIAL_STATES = ("default", "optimum", "random")
#: Values of ``weights`` (the rule applied to every event).
WEIGHT_OVERRIDES = ("file", "fixed", "redesign")
#: Distributions of a random axis.
DISTRIBUTIONS = ("uniform", "loguniform", "choice")
#: Significant digits of every number in results.csv.
SIGNIFICANT = 6
#: One BLAS/OpenMP thread in every executor (set before a worker imports numpy).
THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "VECLIB_MAXIMUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1"}
#: Relative spread of λ_i(0) around W_jρ for ``initial = "random"``.
RANDOM_INITIAL_SPREAD = 0.5

_NUMERIC = {"K1", "K2", "alpha_noise", "beta_noise", "load_scale", "load_step"}
_NAMES = {"ug_pinned", "pinned"}
_CHOICES = {"initial": INITIAL_STATES, "weights": WEIGHT_OVERRIDES}


# ------------------------------------------------------------------ the spec
@dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep spec: plain, picklable data (the problem files' text included, so a
    remote Dask worker needs no shared file system).

    Attributes
    ----------
    name : str
    seed : int
        Root of every scenario's random numbers.
    samples : int
        Random draws per grid point (1 when no axis is random).
    problems : tuple of (label, source, text)
        The base problem files: the label used in results.csv, the path as written in
        the spec, and the TOML text.
    grid : tuple of (axis, values)
        Grid axes in :data:`AXES` order.
    random : tuple of (axis, distribution)
        Random axes in :data:`AXES` order (each distribution a tuple of key/value pairs).
    dt : float or None
        The simulation's output step [s] (``simulate(dt=...)``).
    tolerances : tuple of (code, value)
        Overrides of the verification tolerances.
    ignore : tuple of str
        Checks kept out of the verdict.
    source : str
        Path of the spec file.
    """

    name: str
    seed: int
    samples: int
    problems: tuple
    grid: tuple
    random: tuple
    dt: float | None = None
    tolerances: tuple = ()
    ignore: tuple = ()
    source: str = ""

    @property
    def axes(self) -> tuple[str, ...]:
        """The axes the spec varies, in :data:`AXES` order."""
        named = {a for a, _ in self.grid} | {a for a, _ in self.random}
        return tuple(a for a in AXES if a in named)

    @property
    def grid_size(self) -> int:
        return math.prod(len(v) for _, v in self.grid)

    def __len__(self) -> int:
        """Number of scenarios N = problems × grid points × samples."""
        return len(self.problems) * self.grid_size * self.samples

    def fingerprint(self) -> str:
        """A hash of everything that decides the rows (the journal is tied to it)."""
        data = json.dumps([self.seed, self.samples, self.problems, self.grid, self.random,
                           self.dt, self.tolerances, self.ignore], default=str)
        return hashlib.sha256(data.encode()).hexdigest()[:16]


_SPEC_KEYS = {"sweep": ("name", "seed", "samples", "problems", "dt", "tolerances", "ignore"),
              "axes": AXES + RESERVED_AXES}


def load_spec(path) -> SweepSpec:
    """Read a sweep spec file (problem paths are relative to the spec's folder).

    Raises
    ------
    ProblemError
        Every issue of the spec at once, naming the field and the rule.
    """
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise ProblemError("file not found", str(path)) from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ProblemError(f"cannot read the sweep spec: {exc}", str(path)) from None
    return parse_spec(raw, base=path.parent, source=str(path))


def is_sweep_spec(path) -> bool:
    """True for a TOML file with a top-level ``[sweep]`` table and no ``[problem]`` (so
    that folder walks of ``edopt validate``/``edopt report`` skip sweep specs)."""
    try:
        raw = tomllib.loads(Path(path).read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return False  # not readable as a spec: the problem loader reports it
    return isinstance(raw.get("sweep"), dict) and "problem" not in raw


def parse_spec(raw: dict, *, base=".", source: str = "") -> SweepSpec:
    """Build a :class:`SweepSpec` from a parsed TOML document (see the module docstring)."""
    issues: list[str] = []
    for key in raw:
        if key not in _SPEC_KEYS:
            issues.append(f"unknown table [{key}]; allowed: [sweep], [axes]")
    sw = raw.get("sweep", {})
    ax = raw.get("axes", {})
    for tbl, t in (("sweep", sw), ("axes", ax)):
        if not isinstance(t, dict):
            issues.append(f"[{tbl}]: expected a table")
            sw, ax = (sw if tbl == "axes" else {}), (ax if tbl == "sweep" else {})
            continue
        for key in t:
            if key not in _SPEC_KEYS[tbl]:
                issues.append(f"{tbl}.{key}: unknown field; allowed: {', '.join(_SPEC_KEYS[tbl])}")
    name = sw.get("name", Path(source).stem if source else "sweep")
    if not isinstance(name, str):
        issues.append(f"sweep.name: expected a string, found {name!r}")
    seed = sw.get("seed")
    if not (isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0):
        issues.append(f"sweep.seed: required, an integer >= 0, found {seed!r}")
    dt = sw.get("dt")
    if dt is not None and not (_is_num(dt) and dt > 0):
        issues.append(f"sweep.dt: expected a number > 0 [s], found {dt!r}")
    tol = sw.get("tolerances", {})
    tolerances = ()
    if not isinstance(tol, dict):
        issues.append("sweep.tolerances: expected a table NAME = value")
    else:
        from ..verify.checks import check_code
        try:
            tolerances = tuple(sorted((check_code(k), float(v)) for k, v in tol.items()))
        except (OptionError, TypeError, ValueError) as exc:
            issues.append(f"sweep.tolerances: {exc}")
    ign = sw.get("ignore", [])
    ignore = ()
    if not (isinstance(ign, list) and all(isinstance(x, str) for x in ign)):
        issues.append("sweep.ignore: expected an array of check codes")
    else:
        from ..verify.checks import check_code
        try:
            ignore = tuple(sorted({check_code(c) for c in ign}))
        except OptionError as exc:
            issues.append(f"sweep.ignore: {exc}")
    problems = _spec_problems(sw.get("problems"), Path(base), issues)
    grid, rnd = [], []
    for a in RESERVED_AXES:
        if a in ax:
            issues.append(f"axes.{a}: not yet available: the sampled, delayed and lossy "
                          "execution models (the communication issue) are being built; this "
                          "axis is reserved and will pass its values to them")
    for a in AXES:
        if a not in ax:
            continue
        v = ax[a]
        where = f"axes.{a}"
        if isinstance(v, dict):
            d = _distribution(a, v, where, issues)
            if d is not None:
                rnd.append((a, d))
        elif isinstance(v, list) and v:
            vals = [_axis_value(a, x, f"{where}[{k}]", issues) for k, x in enumerate(v)]
            grid.append((a, tuple(vals)))
        else:
            issues.append(f"{where}: expected a non-empty array of values (grid) or a "
                          f"distribution table, found {v!r}")
    samples = sw.get("samples", 1 if not rnd else None)
    if not (isinstance(samples, int) and not isinstance(samples, bool) and samples >= 1):
        issues.append(f"sweep.samples: an integer >= 1 (required with random axes), found "
                      f"{samples!r}")
        samples = 1
    if issues:
        raise ProblemError(issues, source or None)
    return SweepSpec(name=name, seed=int(seed), samples=int(samples), problems=problems,
                     grid=tuple(grid), random=tuple(rnd), dt=None if dt is None else float(dt),
                     tolerances=tolerances, ignore=ignore, source=source)


def _is_num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _spec_problems(val, base: Path, issues) -> tuple:
    if not (isinstance(val, list) and val and all(isinstance(x, str) for x in val)):
        issues.append(f"sweep.problems: required, a non-empty array of problem file paths "
                      f"(relative to the spec's folder), found {val!r}")
        return ()
    from ..model.io import parse_problem

    out = []
    stems = [Path(x).stem for x in val]
    for k, rel in enumerate(val):
        f = base / rel
        try:
            text = f.read_text(encoding="utf-8")
            parse_problem(tomllib.loads(text), str(f))  # every base problem valid up front
        except FileNotFoundError:
            issues.append(f"sweep.problems[{k}]: file not found: {f}")
            continue
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            issues.append(f"sweep.problems[{k}]: cannot read {f}: {exc}")
            continue
        except ProblemError as exc:
            issues.append(f"sweep.problems[{k}]: invalid problem: " + "; ".join(exc.issues))
            continue
        label = stems[k] if stems.count(stems[k]) == 1 else str(Path(rel).with_suffix(""))
        out.append((label, rel, text))
    return tuple(out)


def _axis_value(axis: str, x, where: str, issues):
    """One value of an axis, checked (numbers as floats, name sets as sorted tuples)."""
    if axis in _NAMES:
        names = [x] if isinstance(x, str) else x
        if not (isinstance(names, list) and names and all(isinstance(s, str) for s in names)):
            issues.append(f"{where}: expected a name or a non-empty array of names, found {x!r}")
            return ()
        return tuple(names)
    if axis in _NUMERIC:
        if axis == "load_scale" and isinstance(x, list):
            if not (x and all(_is_num(s) for s in x)):
                issues.append(f"{where}: expected a number or an array of numbers (one per "
                              f"subgrid), found {x!r}")
                return 1.0
            return tuple(float(s) for s in x)
        if not _is_num(x):
            issues.append(f"{where}: expected a finite number, found {x!r}")
            return 0.0
        if axis in ("alpha_noise", "beta_noise") and not 0 <= x < 1:
            issues.append(f"{where}: noise amplitude a must lie in [0, 1) (α_i(1+ε_i) must "
                          f"stay > 0), found {x!r}")
        return float(x)
    if not isinstance(x, str):
        issues.append(f"{where}: expected a string, found {x!r}")
        return ""
    if axis == "objective":
        from ..model.problem import OBJECTIVE_NAMES
        ok = ("file",) + OBJECTIVE_NAMES
    else:
        ok = _CHOICES[axis]
    if x not in ok:
        issues.append(f"{where}: must be one of {', '.join(ok)}, found {x!r}")
    return x


def _distribution(axis: str, d: dict, where: str, issues):
    kind = d.get("distribution")
    if kind not in DISTRIBUTIONS:
        issues.append(f"{where}.distribution: must be one of {', '.join(DISTRIBUTIONS)}, "
                      f"found {kind!r}")
        return None
    allowed = {"uniform": ("low", "high"), "loguniform": ("low", "high"),
               "choice": ("values",)}[kind]
    for key in d:
        if key != "distribution" and key not in allowed:
            issues.append(f"{where}.{key}: unknown field for {kind!r}; allowed: "
                          f"{', '.join(allowed)}")
    if kind == "choice":
        vals = d.get("values")
        if not (isinstance(vals, list) and vals):
            issues.append(f"{where}.values: expected a non-empty array")
            return None
        return (("distribution", "choice"),
                ("values", tuple(_axis_value(axis, x, f"{where}.values[{k}]", issues)
                                 for k, x in enumerate(vals))))
    if axis not in _NUMERIC:
        issues.append(f"{where}: axis {axis!r} takes names or strings: use distribution = "
                      "'choice'")
        return None
    lo, hi = d.get("low"), d.get("high")
    if not (_is_num(lo) and _is_num(hi) and lo <= hi):
        issues.append(f"{where}: needs numbers low <= high, found low = {lo!r}, high = {hi!r}")
        return None
    if kind == "loguniform" and not lo > 0:
        issues.append(f"{where}: loguniform needs low > 0, found {lo!r}")
        return None
    if axis in ("alpha_noise", "beta_noise") and not (0 <= lo and hi < 1):
        issues.append(f"{where}: noise amplitude must lie in [0, 1), found [{lo!r}, {hi!r}]")
        return None
    return (("distribution", kind), ("low", float(lo)), ("high", float(hi)))


# ------------------------------------------------------------- scenarios
@dataclass(frozen=True)
class Scenario:
    """Scenario ``index``: its base problem, its axis values and its random draws.

    ``values`` maps each axis of the spec to its value (a random ``load_scale`` is a tuple,
    one factor per subgrid); ``alpha_eps``/``beta_eps`` are the per-DG relative
    perturbations ε_i (None without that axis); ``lam0`` the random initial MCs' relative
    offsets (``initial = "random"``).
    """

    index: int
    problem: int
    values: dict
    alpha_eps: np.ndarray | None = None
    beta_eps: np.ndarray | None = None
    lam0: np.ndarray | None = None


def scenario_seed(spec: SweepSpec, index: int) -> np.random.SeedSequence:
    """``SeedSequence(spec.seed).spawn(N)[index]``, without spawning the other N − 1."""
    return np.random.SeedSequence(spec.seed, spawn_key=(int(index),))


def _stream(spec: SweepSpec, index: int, axis: str) -> np.random.Generator:
    # child j of scenario i's SeedSequence = scenario_seed(i).spawn(len(AXES))[j]
    return np.random.default_rng(np.random.SeedSequence(spec.seed, spawn_key=(int(index),
                                                                              AXES.index(axis))))


def scenario(spec: SweepSpec, index: int, problem=None) -> Scenario:
    """The axis values and draws of scenario ``index`` (0 <= index < len(spec)).

    Order: index = ((problem · G) + grid point) · samples + sample, the grid points in
    row-major order of the grid axes (the last axis fastest).  ``problem`` (the parsed
    base problem) is needed for the per-DG and per-subgrid draws.
    """
    N = len(spec)
    if not 0 <= index < N:
        raise OptionError(f"scenario index {index} outside [0, {N})")
    k, rest = divmod(index, spec.grid_size * spec.samples)
    g = rest // spec.samples
    values = {}
    for a, vals in reversed(spec.grid):
        g, r = divmod(g, len(vals))
        values[a] = vals[r]
    p = problem if problem is not None else _base_problem(spec, k)
    for a, dist in spec.random:
        d = dict(dist)
        rng = _stream(spec, index, a)
        if d["distribution"] == "choice":
            values[a] = d["values"][int(rng.integers(len(d["values"])))]
        else:
            size = p.m if a == "load_scale" else None  # load scale: one factor per subgrid
            if d["distribution"] == "uniform":
                x = rng.uniform(d["low"], d["high"], size)
            else:
                x = np.exp(rng.uniform(np.log(d["low"]), np.log(d["high"]), size))
            values[a] = tuple(float(v) for v in x) if size else float(x)
    values = {a: values[a] for a in AXES if a in values}
    eps = {}
    for a in ("alpha_noise", "beta_noise"):
        if a in values:  # ε_i ~ U(−a, a) per DG, its own stream (the value's draw is before)
            rng = np.random.default_rng(np.random.SeedSequence(
                spec.seed, spawn_key=(int(index), len(AXES) + AXES.index(a))))
            eps[a] = rng.uniform(-values[a], values[a], p.n)
    lam0 = None
    if values.get("initial") == "random":
        rng = np.random.default_rng(np.random.SeedSequence(
            spec.seed, spawn_key=(int(index), 2 * len(AXES))))
        lam0 = rng.uniform(-RANDOM_INITIAL_SPREAD, RANDOM_INITIAL_SPREAD, p.n)
    return Scenario(index, k, values, eps.get("alpha_noise"), eps.get("beta_noise"), lam0)


def _base_problem(spec: SweepSpec, k: int):
    from ..model.io import parse_problem

    label, rel, text = spec.problems[k]
    return parse_problem(tomllib.loads(text), rel)


def _file_initial_is_default(p) -> bool:
    d = p.default_initial()
    return all(np.array_equal(getattr(p.initial, f), getattr(d, f))
               for f in ("lam", "chi", "P_M", "P_UG"))


def scenario_problem(spec: SweepSpec, index: int):
    """The validated :class:`Problem` of scenario ``index`` and the plan objective.

    Applied in this order to the base problem:

    1. ``alpha_noise``/``beta_noise`` a: α_i ← α_i(1 + ε_i), β_i ← β_i(1 + ε_i),
       ε_i ~ U(−a, a) per DG;
    2. ``load_scale`` c (one number, or one per subgrid): every bus load of subgrid j, at
       t = 0 and in every event, × c_j;
    3. ``load_step`` s: each event's load change Δd = loads_new − loads_prev becomes s·Δd
       (applied in time order, on the scaled loads);
    4. ``K1``, ``K2``, ``pinned`` (B), ``ug_pinned`` (ℋ) replaced;
    5. ``weights``: every event's rule set to ``fixed`` or ``redesign`` (``file``: as given);
    6. ``initial``: ``default`` λ(0) = β (the paper's rule on the scenario's data),
       ``optimum`` λ_i(0) = W_jρ (the loop starts at rest at the t = 0 optimum, so only
       the events excite it), ``random`` λ_i(0) = W_jρ·(1 + δ_i), δ_i ~ U(−½, ½); χ, P_M
       and P_UG follow the paper's rule (χ = 0, P_M = D − ΣP(0), P_UG = WᵀP_M).  Without
       the axis, a file's explicit ``[initial]`` is kept, else the default is recomputed.

    Returns
    -------
    (Problem, Scenario, str or None)
        The problem, the scenario, and the objective for :func:`edopt.plan.plan` (None:
        the file's).

    Raises
    ------
    ProblemError
        When the changed data break a rule (e.g. K1 <= 0, unknown UG name in ``ug_pinned``).
    """
    base = _base_problem(spec, index // (spec.grid_size * spec.samples))
    sc = scenario(spec, index, base)
    p, obj = _apply(base, sc)
    return p, sc, obj


def _apply(base, sc: Scenario):
    """The scenario's changes applied to its base problem (see :func:`scenario_problem`)."""
    v = sc.values
    p = base
    changes: dict = {}
    alpha = p.alpha * (1 + sc.alpha_eps) if sc.alpha_eps is not None else p.alpha
    beta = p.beta * (1 + sc.beta_eps) if sc.beta_eps is not None else p.beta
    changes.update(alpha=alpha, beta=beta)
    c = np.ones(p.n)
    if "load_scale" in v:
        ls = v["load_scale"]
        if isinstance(ls, tuple):
            if len(ls) != p.m:
                raise ProblemError(f"axes.load_scale: {len(ls)} factors for {p.m} subgrids")
            c = np.asarray(ls)[p.dg_subgrid]
        else:
            c = np.full(p.n, ls)
    s = v.get("load_step", 1.0)
    load0 = p.load * c
    events = []
    prev_file, prev_new = p.load, load0
    for ev in p.events:
        changes_ev = {}
        if ev.loads is not None:
            new = prev_new + s * (np.asarray(ev.loads) * c - prev_file * c)
            prev_file, prev_new = np.asarray(ev.loads), new
            changes_ev["loads"] = new
        rule = v.get("weights", "file")
        if rule != "file":
            changes_ev.update(weights=rule, omega=None, R=None)
        events.append(replace(ev, **changes_ev) if changes_ev else ev)
    changes.update(load=load0, events=tuple(events))
    for a in ("K1", "K2"):
        if a in v:
            changes[a] = v[a]
    for a, names in (("pinned", p.subgrid_names), ("ug_pinned", p.ug_names)):
        if a in v:
            bad = [x for x in v[a] if x not in names]
            if bad:
                raise ProblemError(f"axes.{a}: unknown name {bad[0]!r}; the problem has "
                                   f"{', '.join(names)}")
            changes[a] = np.isin(np.array(names), v[a])
    init = v.get("initial")
    keep_file_initial = init is None and not _file_initial_is_default(base)
    changes["initial"] = base.initial if keep_file_initial else None
    q = replace(p, **changes)
    if init in ("optimum", "random"):
        gamma = q.W @ q.prices  # W_jρ at t = 0 (eq. (MCc))
        lam = gamma[q.dg_subgrid]
        if init == "random":
            lam = lam * (1 + sc.lam0)
        q = replace(q, initial=q.initial_from(lam))
    obj = v.get("objective", "file")
    return q, None if obj == "file" else obj


# ----------------------------------------------------------------- rows
def check_codes() -> tuple[str, ...]:
    from ..verify.checks import CHECKS
    return tuple(CHECKS)


def result_columns(spec: SweepSpec) -> list[str]:
    """The columns of results.csv, in order."""
    return (["scenario", "problem", *spec.axes, "passed", "worst_code", "worst_value",
             *check_codes(), "error"])


def _verify_row(spec: SweepSpec, p, objective) -> dict:
    from ..pipeline import verify_problem

    ver = verify_problem(p, objective=objective, options={"dt": spec.dt},
                         tolerances=dict(spec.tolerances), ignore=spec.ignore)
    _, worst = ver.worst()
    row = {"passed": bool(ver.passed), "worst_code": worst.code,
           "worst_value": float(worst.value)}
    for code in check_codes():
        row[code] = max(float(s.check(code).value) for s in ver.segments)
    return row


def run_task(spec: SweepSpec, key) -> dict:
    """The pure task: scenario ``key`` (an int) or the base problem ``("base", k)`` → one
    row of plain floats and strings.  Never raises: an exception is an error row."""
    base = isinstance(key, (tuple, list))
    row: dict = {"scenario": f"base{key[1]}" if base else int(key)}
    try:
        if base:
            k = int(key[1])
            row["problem"] = spec.problems[k][0]
            p, obj = _base_problem(spec, k), None
        else:
            k = int(key) // (spec.grid_size * spec.samples)
            row["problem"] = spec.problems[k][0]
            bp = _base_problem(spec, k)
            sc = scenario(spec, int(key), bp)
            row.update(sc.values)
            p, obj = _apply(bp, sc)
        row.update(_verify_row(spec, p, obj))
        row["error"] = ""
    except Exception as exc:  # a failed scenario is a row, never a lost sweep
        msg = "; ".join(exc.issues) if isinstance(exc, ProblemError) else str(exc)
        msg = " ".join(msg.split())
        row.update(passed=None, worst_code="", worst_value=None,
                   error=f"{type(exc).__name__}: {msg}"[:500])
    return row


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


# -------------------------------------------------------------- executors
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


def _worker_init():  # pragma: no cover - runs in the worker processes
    os.environ.update(THREAD_ENV)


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


def _run_process(spec, keys, on_row, workers, scheduler, info=None):
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with _thread_env(), ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                            initializer=_worker_init) as ex:
        futs = {ex.submit(run_task, spec, key): key for key in keys}
        for f in as_completed(futs):
            key = futs[f]
            try:
                row = f.result()
            except Exception as exc:  # the worker died (BrokenProcessPool)
                row = _lost_row(spec, key, exc)
            on_row(key, row)
    return info or f"process ({workers} workers)"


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
            name = f"edopt-sweep-{token}-{'b%d' % key[1] if isinstance(key, tuple) else key}"
            futs[client.submit(run_task, sp, key, key=name, pure=False)] = key
        for f in as_completed(list(futs)):
            key = futs[f]
            try:
                row = f.result()
            except Exception as exc:  # a worker lost, a scheduler gone
                row = _lost_row(spec, key, exc)
            on_row(key, row)
        return where


def _lost_row(spec, key, exc) -> dict:
    base = isinstance(key, tuple)
    k = key[1] if base else key // (spec.grid_size * spec.samples)
    return {"scenario": f"base{k}" if base else key, "problem": spec.problems[k][0],
            "passed": None, "worst_code": "", "worst_value": None,
            "error": f"worker failed: {type(exc).__name__}: {exc}"[:500]}


_RUNNERS = {"serial": _run_serial, "process": _run_process, "dask": _run_dask}


# ------------------------------------------------------------------ driver
def _key_id(key) -> str:
    return f"b{key[1]}" if isinstance(key, tuple) else str(key)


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
        done[rec["key"]] = rec["row"]
    return done


class _Progress:
    def __init__(self, total: int, quiet: bool):
        self.total, self.quiet, self.n, self.errors = total, quiet, 0, 0
        self.t0 = time.perf_counter()
        self.last = 0.0

    def __call__(self, row):
        self.n += 1
        self.errors += bool(row.get("error"))
        now = time.perf_counter()
        if self.quiet or (now - self.last < 0.5 and self.n < self.total):
            return
        self.last = now
        rate = self.n / max(now - self.t0, 1e-9)
        print(f"\rsweep: {self.n}/{self.total} tasks, {self.errors} error(s), "
              f"{now - self.t0:.1f} s ({rate:.2f}/s)", end="", file=sys.stderr, flush=True)

    def close(self):
        if not self.quiet and self.n:
            print(file=sys.stderr, flush=True)


def run_sweep(spec: SweepSpec, out, *, executor: str = "process", workers: int | None = None,
              scheduler: str | None = None, limit: int | None = None, resume: bool = False,
              quiet: bool = True, report: bool = True) -> dict:
    """Run a sweep into folder ``out`` and write its files (see the module docstring).

    Parameters
    ----------
    spec : SweepSpec
    out : path
        Output folder: ``journal.jsonl``, ``results.csv``, ``base.csv``, ``summary.json``,
        ``report.md``, ``report.html`` and figures.
    executor : {"serial", "process", "dask"}
    workers : int, optional
        Worker processes (default: the machine's CPU count, at most the tasks).
    scheduler : str, optional
        ``tcp://host:port`` of a running Dask scheduler (``executor="dask"``).
    limit : int, optional
        Run only the first ``limit`` scenarios (the files then say ``complete: false``).
    resume : bool
        Keep the rows of ``out/journal.jsonl`` and run only the missing ones.
    quiet : bool
        No progress line on stderr.
    report : bool
        Render report.md/report.html (:mod:`edopt.sweepreport`).

    Returns
    -------
    dict
        The summary (also written to ``summary.json``).

    Raises
    ------
    OptionError
        Bad executor, workers, limit or scheduler; a journal of another spec.
    """
    from ..model.io import dumps, write_atomic

    if executor not in EXECUTORS:
        raise OptionError(f"--executor: must be one of {', '.join(EXECUTORS)}, found {executor!r}")
    if scheduler and executor != "dask":
        raise OptionError("--scheduler needs --executor dask")
    if workers is not None and workers < 1:
        raise OptionError(f"--workers: must be >= 1, found {workers}")
    if limit is not None and limit < 0:
        raise OptionError(f"--limit: must be >= 0, found {limit}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jpath = out / "journal.jsonl"
    fp = spec.fingerprint()
    done = _read_journal(jpath, fp) if resume and jpath.exists() else {}
    N = len(spec)
    n_run = N if limit is None else min(limit, N)
    keys = [("base", k) for k in range(len(spec.problems))] + list(range(n_run))
    todo = [k for k in keys if _key_id(k) not in done]
    workers = 1 if executor == "serial" else \
        (workers or max(1, min(os.cpu_count() or 1, len(todo) or 1)))
    t0 = time.perf_counter()
    # a fresh run truncates the journal; a resumed one appends after its complete lines
    if not resume or not jpath.exists():
        with open(jpath, "w", encoding="utf-8") as fh:
            fh.write(json.dumps({"spec": fp, "name": spec.name, "scenarios": N}) + "\n")
    else:
        _truncate_torn_tail(jpath)
    prog = _Progress(len(todo), quiet)
    with open(jpath, "a", encoding="utf-8") as journal:
        def on_row(key, row):
            line = json.dumps({"key": _key_id(key), "row": row})
            done[_key_id(key)] = json.loads(line)["row"]  # as a resumed run reads it
            journal.write(line + "\n")
            journal.flush()
            os.fsync(journal.fileno())
            prog(row)
        where = _RUNNERS[executor](spec, todo, on_row, workers, scheduler) if todo else \
            f"{executor} (nothing to run)"
    prog.close()
    wall = time.perf_counter() - t0
    rows = [done[str(i)] for i in range(N) if str(i) in done]
    base = [done[f"b{k}"] for k in range(len(spec.problems)) if f"b{k}" in done]
    cols = result_columns(spec)
    write_atomic(out / "results.csv", format_csv(rows, cols))
    write_atomic(out / "base.csv", format_csv(base, [c for c in cols if c not in spec.axes]))
    summary = _summary(spec, rows, base, executor=where, workers=workers, wall=wall,
                       ran=len(todo), resumed=len(keys) - len(todo))
    write_atomic(out / "summary.json", dumps(summary, indent=2) + "\n")
    if report:
        from ..report.sweep import write_sweep_report
        write_sweep_report(out, spec, rows, base, summary)
    return summary


def _truncate_torn_tail(path: Path) -> None:
    """Drop a partial last line (a run killed mid-write) before appending."""
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        path.write_bytes(data[:data.rfind(b"\n") + 1])


def verdict(row: dict) -> str:
    """``passed``, ``failed`` or ``error`` for a row."""
    if row.get("error"):
        return "error"
    return "passed" if row.get("passed") else "failed"


def _summary(spec, rows, base, *, executor, workers, wall, ran, resumed) -> dict:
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
