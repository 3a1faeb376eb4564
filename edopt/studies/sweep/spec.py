"""The sweep spec: :class:`SweepSpec`, the axes a spec may vary (:data:`AXES`, the reserved
:data:`RESERVED_AXES`), the random axes' distributions, and reading a spec file
(:func:`load_spec`, :func:`parse_spec`, :func:`is_sweep_spec`) with every issue gathered and
raised once.  The fields are documented one by one in ``problems/sweeps/README.md``.
"""
from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from ...errors import OptionError, ProblemError

__all__ = ["SweepSpec", "AXES", "RESERVED_AXES", "INITIAL_STATES", "WEIGHT_OVERRIDES",
           "DISTRIBUTIONS", "MAX_SCENARIOS", "load_spec", "parse_spec", "is_sweep_spec"]

#: The most scenarios a spec may hold (problems × grid points × samples): a sweep keeps
#: every row in memory to write results.csv, so a larger spec is refused when it is read,
#: before any folder is created or scenario runs; split it into several specs (or --limit).
MAX_SCENARIOS = 1_000_000

#: The axes a spec may vary, in canonical order (the order of results.csv's columns and of
#: the per-axis random streams).
AXES = ("ug_pinned", "pinned", "K1", "K2", "alpha_noise", "beta_noise", "load_scale",
        "load_step", "initial", "weights", "objective")
#: Axes reserved for the sampled execution model (sampled agents, delays, message loss):
#: the model exists (``edopt verify --sample``) but sweeps run the continuous model only,
#: so a spec that uses them fails with a message saying so.
RESERVED_AXES = ("sample", "delay", "loss")
#: Values of ``initial``.
INITIAL_STATES = ("default", "optimum", "random")
#: Values of ``weights`` (the rule applied to every event).
WEIGHT_OVERRIDES = ("file", "fixed", "redesign")
#: Distributions of a random axis.
DISTRIBUTIONS = ("uniform", "loguniform", "choice")

_NUMERIC = {"K1", "K2", "alpha_noise", "beta_noise", "load_scale", "load_step"}
_NAMES = {"ug_pinned", "pinned"}
_CHOICES = {"initial": INITIAL_STATES, "weights": WEIGHT_OVERRIDES}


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
        """Number of grid points (the product of the grid axes' lengths)."""
        return math.prod(len(v) for _, v in self.grid)

    def __len__(self) -> int:
        """Number of scenarios N = problems × grid points × samples."""
        return len(self.problems) * self.grid_size * self.samples

    def problem_index(self, index: int) -> int:
        """The base problem (its position in :attr:`problems`) of scenario ``index``."""
        return int(index) // (self.grid_size * self.samples)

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
    """Build a :class:`SweepSpec` from a parsed TOML document (see
    :mod:`edopt.studies.sweep`)."""
    issues: list[str] = []
    sw, ax = _spec_tables(raw, issues)
    name = sw.get("name", Path(source).stem if source else "sweep")
    if not isinstance(name, str):
        issues.append(f"sweep.name: expected a string, found {name!r}")
    seed = sw.get("seed")
    if not (isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0):
        issues.append(f"sweep.seed: required, an integer >= 0, found {seed!r}")
    dt = sw.get("dt")
    if dt is not None and not (_is_num(dt) and dt > 0):
        issues.append(f"sweep.dt: expected a number > 0 [s], found {dt!r}")
    tolerances, ignore = _spec_checks(sw, issues)
    problems = _spec_problems(sw.get("problems"), Path(base), issues)
    grid, rnd = _spec_axes(ax, issues)
    samples = sw.get("samples", 1 if not rnd else None)
    if not (isinstance(samples, int) and not isinstance(samples, bool) and samples >= 1):
        issues.append(f"sweep.samples: an integer >= 1 (required with random axes), found "
                      f"{samples!r}")
        samples = 1
    total = len(problems) * math.prod(len(v) for _, v in grid) * samples
    if total > MAX_SCENARIOS:
        issues.append(f"sweep.samples: {len(problems)} problem(s) × "
                      f"{math.prod(len(v) for _, v in grid)} grid point(s) × {samples} "
                      f"sample(s) = {total:,} scenarios, over the maximum of {MAX_SCENARIOS:,} "
                      "(edopt.studies.sweep.MAX_SCENARIOS: every row is kept in memory); "
                      "split the sweep into several specs")
    if issues:
        raise ProblemError(issues, source or None)
    return SweepSpec(name=name, seed=int(seed), samples=int(samples), problems=problems,
                     grid=tuple(grid), random=tuple(rnd), dt=None if dt is None else float(dt),
                     tolerances=tolerances, ignore=ignore, source=source)


def _spec_tables(raw: dict, issues) -> tuple[dict, dict]:
    """The ``[sweep]`` and ``[axes]`` tables (an unknown table or field is an issue)."""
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
    return sw, ax


def _spec_checks(sw: dict, issues) -> tuple[tuple, tuple]:
    """``sweep.tolerances`` (sorted (code, value) pairs) and ``sweep.ignore`` (sorted codes)."""
    from ...verify.checks import check_code

    tol = sw.get("tolerances", {})
    tolerances = ()
    if not isinstance(tol, dict):
        issues.append("sweep.tolerances: expected a table NAME = value")
    else:
        try:
            tolerances = tuple(sorted((check_code(k), float(v)) for k, v in tol.items()))
        except (OptionError, TypeError, ValueError) as exc:
            issues.append(f"sweep.tolerances: {exc}")
    ign = sw.get("ignore", [])
    ignore = ()
    if not (isinstance(ign, list) and all(isinstance(x, str) for x in ign)):
        issues.append("sweep.ignore: expected an array of check codes")
    else:
        try:
            ignore = tuple(sorted({check_code(c) for c in ign}))
        except OptionError as exc:
            issues.append(f"sweep.ignore: {exc}")
    return tolerances, ignore


def _spec_axes(ax: dict, issues) -> tuple[list, list]:
    """The grid axes ``(axis, values)`` and the random axes ``(axis, distribution)``, in
    :data:`AXES` order (a reserved axis is an issue)."""
    grid, rnd = [], []
    for a in RESERVED_AXES:
        if a in ax:
            issues.append(f"axes.{a}: not an axis of sweeps: a sweep runs the continuous "
                          "model only; run the sampled, delayed, lossy model on one problem "
                          "with `edopt verify FILE --sample H --delay D --loss P` "
                          "(edopt.pipeline.verify_problem(model='sampled'))")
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
    return grid, rnd


def _is_num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _spec_problems(val, base: Path, issues) -> tuple:
    if not (isinstance(val, list) and val and all(isinstance(x, str) for x in val)):
        issues.append(f"sweep.problems: required, a non-empty array of problem file paths "
                      f"(relative to the spec's folder), found {val!r}")
        return ()
    from ...model.io import parse_problem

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
        from ...model.problem import OBJECTIVE_NAMES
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
