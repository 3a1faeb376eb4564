"""TOML problem files <-> :class:`~edopt.problem.Problem`; JSON output helpers.

The schema is documented field by field in ``problems/README.md``.  Every issue in a file
is gathered and raised at once as one :class:`~edopt.errors.ProblemError`, each message
naming the file, the field, the rule and what was found.  Nothing is ever written here
except through :func:`write_atomic` (temporary name, then rename).
"""
from __future__ import annotations

import json
import math
import os
import tempfile
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ProblemError
from .problem import WEIGHT_RULES, Event, Problem, WeightSpec

__all__ = ["load_problem", "parse_problem", "write_problem", "problem_to_toml", "write_atomic",
           "to_jsonable", "dumps"]

_NUM = (int, float)

# field -> (kind, required, default); kinds: str, num (finite), lo (finite or -inf),
# hi (finite or +inf), list, table, any
_SCHEMA: dict[str, dict[str, tuple[str, bool, Any]]] = {
    "": {"problem": ("table", True, None), "utility_grid": ("list", True, None),
         "subgrid": ("list", True, None), "vpp": ("table", True, None),
         "communication": ("table", True, None), "weights": ("table", False, {}),
         "initial": ("table", False, {}), "event": ("list", False, [])},
    "problem": {"name": ("str", True, None), "description": ("str", False, ""),
                "horizon": ("num", False, 1200.0), "K1": ("num", False, 1.0),
                "K2": ("num", False, 1.0)},
    "utility_grid": {"name": ("str", True, None), "price": ("num", True, None),
                     "p_min": ("lo", False, None), "p_max": ("hi", False, None)},
    "subgrid": {"name": ("str", True, None), "flexible": ("str", True, None),
                "topology": ("str", False, None), "edges": ("list", False, None),
                "pm_min": ("lo", False, None), "pm_max": ("hi", False, None),
                "dg": ("list", True, None)},
    "dg": {"name": ("str", True, None), "alpha": ("num", True, None),
           "beta": ("num", True, None), "p_min": ("lo", False, None),
           "p_max": ("hi", False, None), "load": ("num", False, 0.0)},
    "vpp": {"W": ("list", True, None), "pinned": ("list", True, None),
            "ug_pinned": ("list", True, None)},
    "communication": {"flexible_edges": ("list", True, None), "ug_edges": ("list", True, None)},
    "weights": {"objective": ("str", False, "min-norm"), "lo": ("num", False, None),
                "hi": ("num", False, None), "f": ("list", False, None),
                "omega": ("list", False, None), "R": ("list", False, None)},
    "initial": {"lambda": ("list", False, None), "chi": ("list", False, None),
                "P_M": ("list", False, None), "P_UG": ("list", False, None)},
    "event": {"time": ("num", True, None), "prices": ("list", False, None),
              "W": ("list", False, None), "load_scale": ("num", False, None),
              "loads": ("table", False, None), "weights": ("str", True, None),
              "omega": ("list", False, None), "R": ("list", False, None),
              "link_down": ("any", False, None), "link_up": ("any", False, None)},
}
_TOPOLOGIES = ("complete", "ring", "star")
# which infinite value each numeric kind admits (TOML writes them inf and -inf)
_LIMIT_OK = {"num": None, "lo": -math.inf, "hi": math.inf}


class _Issues(list):
    def at(self, where: str, msg: str) -> None:
        self.append(f"{where}: {msg}" if where else msg)


def _table(raw: Any, schema: str, where: str, issues: _Issues) -> dict[str, Any]:
    """Check one table's keys and types against the schema; fill defaults."""
    spec = _SCHEMA[schema]
    if not isinstance(raw, dict):
        issues.at(where, f"expected a table, found {type(raw).__name__}")
        return {k: d for k, (_, _, d) in spec.items()}
    out: dict[str, Any] = {}
    for key in raw:
        if key not in spec:
            near = [k for k in spec if k.lower() == key.lower() or _close(k, key)]
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            issues.at(where, f"unknown field {key!r}{hint}; allowed: {', '.join(spec)}")
    for key, (kind, required, default) in spec.items():
        label = f"{where}.{key}" if where else key
        if key not in raw:
            if required:
                issues.at(label, "missing required field")
            out[key] = default
            continue
        val = raw[key]
        ok = {"str": isinstance(val, str),
              "num": isinstance(val, _NUM) and not isinstance(val, bool),
              "lo": isinstance(val, _NUM) and not isinstance(val, bool),
              "hi": isinstance(val, _NUM) and not isinstance(val, bool),
              "list": isinstance(val, list), "table": isinstance(val, dict),
              "any": True}[kind]
        if not ok:
            want = {"str": "a string", "num": "a number", "lo": "a number", "hi": "a number",
                    "list": "an array", "table": "a table"}[kind]
            issues.at(label, f"expected {want}, found {type(val).__name__} {val!r}"[:200])
            out[key] = default
            continue
        if kind in _LIMIT_OK and not (math.isfinite(val) or val == _LIMIT_OK[kind]):
            issues.at(label, {"num": "must be finite", "lo": "must be finite or -inf",
                              "hi": "must be finite or inf"}[kind] + f", found {val!r}")
            out[key] = default
            continue
        out[key] = val
    return out


def _close(a: str, b: str) -> bool:
    a, b = a.lower(), b.lower()
    if abs(len(a) - len(b)) > 2:
        return False
    import difflib
    return difflib.SequenceMatcher(None, a, b).ratio() >= 0.75


def _numbers(val, shape: tuple | None, label: str, issues: _Issues) -> np.ndarray | None:
    """An array of finite numbers with an expected shape, or None (issue recorded)."""
    try:
        arr = np.array(val, dtype=float)
    except (TypeError, ValueError):
        issues.at(label, "expected an array of numbers (rows of equal length)")
        return None
    if any(isinstance(x, bool) for x in np.asarray(val, dtype=object).ravel()):
        issues.at(label, "expected numbers, found a boolean")
        return None
    if shape is not None and arr.shape != shape:
        issues.at(label, f"expected shape {shape}, found {arr.shape}")
        return None
    if not np.all(np.isfinite(arr)):
        issues.at(label, "NaN or infinite number")
        return None
    return arr


def _name_pairs(val, index: dict[str, int], label: str, kind: str,
                issues: _Issues) -> np.ndarray:
    pairs = []
    for k, e in enumerate(val):
        if not (isinstance(e, list) and len(e) == 2 and all(isinstance(x, str) for x in e)):
            issues.at(f"{label}[{k}]", f"expected [receiver, sender] names, found {e!r}")
            continue
        bad = [x for x in e if x not in index]
        if bad:
            issues.at(f"{label}[{k}]", f"edge {e!r} names unknown {kind} {bad[0]!r}")
            continue
        pairs.append((index[e[0]], index[e[1]]))
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def _names(val, index: dict[str, int], label: str, kind: str, issues: _Issues) -> np.ndarray:
    mask = np.zeros(len(index), bool)
    for k, x in enumerate(val):
        if not isinstance(x, str) or x not in index:
            issues.at(f"{label}[{k}]", f"unknown {kind} {x!r}")
        else:
            mask[index[x]] = True
    return mask


def _topology(kind: str, members: list[int], flex: int) -> list[tuple[int, int]]:
    """Intra-cluster edge list for a named topology (receiver, sender)."""
    if kind == "complete":
        return [(a, b) for a in members for b in members if a != b]
    if kind == "ring":  # directed ring through the members in order, both ways
        k = len(members)
        return sorted({(members[i], members[(i + 1) % k]) for i in range(k) if k > 1}
                      | {(members[(i + 1) % k], members[i]) for i in range(k) if k > 1})
    # star: the flexible agent talks to every follower and hears from each
    return [(a, flex) for a in members if a != flex] + [(flex, a) for a in members if a != flex]


def parse_problem(raw: dict[str, Any], source: str | None = None) -> Problem:
    """Build a :class:`Problem` from a parsed TOML document (see ``problems/README.md``).

    Each section is parsed by its own helper; every issue of every section is gathered and
    raised at once as one :class:`ProblemError` naming ``source``.
    """
    issues = _Issues()
    top = _table(raw, "", "", issues)
    prob = _table(top["problem"] or {}, "problem", "problem", issues)
    ug = _parse_utility_grids(top["utility_grid"] or [], issues)
    sg = _parse_subgrids(top["subgrid"] or [], issues)
    m, mu = len(sg.names), len(ug.names)
    vpp = _parse_vpp(top["vpp"] or {}, sg.index, ug.index, m, mu, issues)
    flex_edges, ug_edges = _parse_communication(top["communication"] or {}, sg.index,
                                                ug.index, issues)
    spec = _parse_weights(top["weights"], m, mu, len(flex_edges), issues)
    load = np.array(sg.cols["load"], float)
    events = _parse_events(top["event"] or [], load, sg.dg_index, m, mu, issues,
                           sg.index, ug.index)
    for label, names in (("dg", sg.dg_names), ("subgrid", sg.names), ("utility_grid", ug.names)):
        seen: set = set()
        for nm in names:
            if nm in seen:
                issues.at(f"{label} name {nm!r}", "duplicate name")
            seen.add(nm)
    if issues:  # the structural issues first; semantic checks need a well-formed model
        raise ProblemError(list(issues), source)

    init = _table(top["initial"], "initial", "initial", issues)
    try:
        problem = Problem(
            name=prob["name"], description=prob["description"],
            dg_names=tuple(sg.dg_names), dg_subgrid=np.array(sg.dg_sub, np.int64),
            alpha=np.array(sg.cols["alpha"]), beta=np.array(sg.cols["beta"]),
            p_min=np.array(sg.cols["p_min"], float), p_max=np.array(sg.cols["p_max"], float),
            load=load, subgrid_names=tuple(sg.names), flexible=np.array(sg.flexible, np.int64),
            intra_edges=np.array(sg.intra, np.int64).reshape(-1, 2),
            ug_names=tuple(ug.names), prices=ug.prices, W=vpp["W"], flex_edges=flex_edges,
            pinned=vpp["pinned"], ug_edges=ug_edges, ug_pinned=vpp["ug_pinned"],
            K1=float(prob["K1"]), K2=float(prob["K2"]), horizon=float(prob["horizon"]),
            weights=spec, events=tuple(events), pm_min=np.array(sg.pm_min, float),
            pm_max=np.array(sg.pm_max, float), ug_min=ug.p_min, ug_max=ug.p_max)
    except ProblemError as exc:
        raise ProblemError(exc.issues, source) from None
    return _parse_initial(problem, init, issues, source)


class _Section:
    """The parsed arrays of one section (a plain attribute bag)."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


def _parse_utility_grids(raw: list, issues: _Issues) -> _Section:
    ugs = [_table(u, "utility_grid", f"utility_grid[{k}]", issues) for k, u in enumerate(raw)]
    names = [u["name"] for u in ugs]
    return _Section(
        names=names, index={nm: k for k, nm in enumerate(names) if isinstance(nm, str)},
        prices=np.array([u["price"] if isinstance(u["price"], _NUM) else np.nan for u in ugs]),
        p_min=np.array([-np.inf if u["p_min"] is None else u["p_min"] for u in ugs], float),
        p_max=np.array([np.inf if u["p_max"] is None else u["p_max"] for u in ugs], float))


def _parse_subgrids(raw: list, issues: _Issues) -> _Section:
    """Subgrids, their DGs (in file order) and their intra-cluster digraphs."""
    sg = _Section(names=[], dg_names=[], dg_sub=[], flexible=[], intra=[], pm_min=[],
                  pm_max=[], cols={c: [] for c in ("alpha", "beta", "p_min", "p_max", "load")})
    for j, s_raw in enumerate(raw):
        s = _table(s_raw, "subgrid", f"subgrid[{j}]", issues)
        sname = s["name"] if isinstance(s["name"], str) else f"#{j}"
        where = f"subgrid {sname!r}"
        sg.names.append(sname)
        sg.pm_min.append(-np.inf if s["pm_min"] is None else s["pm_min"])
        sg.pm_max.append(np.inf if s["pm_max"] is None else s["pm_max"])
        first = len(sg.dg_names)
        local: dict[str, int] = {}
        for k, d_raw in enumerate(s["dg"] or []):
            d = _table(d_raw, "dg", f"{where}.dg[{k}]", issues)
            dname = d["name"] if isinstance(d["name"], str) else f"{sname}#{k}"
            sg.dg_names.append(dname)
            local[dname] = len(sg.dg_names) - 1
            sg.dg_sub.append(j)
            for c, col in sg.cols.items():
                v = d[c]
                if v is None:  # alpha/beta are required (reported); limits default to ±∞
                    v = {"p_min": -np.inf, "p_max": np.inf}.get(c, np.nan)
                col.append(v)
        if not s["dg"]:
            issues.at(where, "empty subgrid: needs at least one [[subgrid.dg]]")
        if s["flexible"] is not None and s["flexible"] not in local:
            issues.at(f"{where}.flexible", f"{s['flexible']!r} is not a DG of this subgrid")
        sg.flexible.append(local.get(s["flexible"], first))
        if (s["topology"] is None) == (s["edges"] is None):
            issues.at(where, "give exactly one of 'topology' or 'edges' for the intra-cluster "
                      "graph")
        elif s["topology"] is not None:
            if s["topology"] not in _TOPOLOGIES:
                issues.at(f"{where}.topology",
                          f"must be one of {_TOPOLOGIES}, found {s['topology']!r}")
            elif local:
                sg.intra += _topology(s["topology"], list(local.values()), sg.flexible[-1])
        else:
            e = _name_pairs(s["edges"], local, f"{where}.edges", "DG of this subgrid", issues)
            sg.intra += [tuple(x) for x in e]
    sg.index = {nm: j for j, nm in enumerate(sg.names)}
    sg.dg_index = {nm: i for i, nm in enumerate(sg.dg_names)}
    return sg


def _parse_vpp(raw, sg_index, ug_index, m, mu, issues: _Issues) -> dict[str, Any]:
    vpp = _table(raw, "vpp", "vpp", issues)
    W = None if vpp["W"] is None else \
        _numbers(vpp["W"], (m, mu), "vpp.W (rows: subgrids, columns: UGs)", issues)
    return {"W": W,
            "pinned": _names(vpp["pinned"] or [], sg_index, "vpp.pinned", "subgrid", issues),
            "ug_pinned": _names(vpp["ug_pinned"] or [], ug_index, "vpp.ug_pinned",
                                "utility grid", issues)}


def _parse_communication(raw, sg_index, ug_index, issues: _Issues):
    com = _table(raw, "communication", "communication", issues)
    flex_edges = _name_pairs(com["flexible_edges"] or [], sg_index,
                             "communication.flexible_edges", "subgrid", issues)
    ug_edges = _name_pairs(com["ug_edges"] or [], ug_index, "communication.ug_edges",
                           "utility grid", issues)
    return flex_edges, ug_edges


def _parse_weights(raw, m, mu, n_edges, issues: _Issues) -> WeightSpec:
    wt = _table(raw, "weights", "weights", issues)

    def arr(key, shape):
        return None if wt[key] is None else _numbers(wt[key], shape, f"weights.{key}", issues)
    return WeightSpec(objective=wt["objective"], lo=wt["lo"], hi=wt["hi"],
                      f=arr("f", (n_edges,)), omega=arr("omega", (m, m)), R=arr("R", (mu, mu)))


def _parse_links(val, where: str, sg_index, ug_index, issues: _Issues) -> tuple:
    """An event's ``link_down``/``link_up``: ``(graph, receiver, sender)`` index triples.

    Either an array of ``[receiver, sender]`` names, each pair recognised by its names (two
    subgrids: an edge of 𝒜; two UGs: an edge of G), or a table ``{flexible_edges = [...],
    ug_edges = [...]}`` that says the graph (needed when a name is both a subgrid's and a
    UG's).  Whether the pair is an edge, and up or down, is checked by the Problem.
    """
    if val is None:
        return ()
    out = []
    if isinstance(val, dict):
        for key in val:
            if key not in ("flexible_edges", "ug_edges"):
                issues.at(f"{where}.{key}", "unknown key (expected flexible_edges, ug_edges)")
        for key, g, index, kind in (("flexible_edges", "flexible", sg_index, "subgrid"),
                                    ("ug_edges", "ug", ug_index, "utility grid")):
            if key in val and not isinstance(val[key], list):
                issues.at(f"{where}.{key}", f"expected an array of [receiver, sender] names, "
                          f"found {val[key]!r}")
            elif key in val:
                e = _name_pairs(val[key], index, f"{where}.{key}", kind, issues)
                out += [(g, int(r), int(s_)) for r, s_ in e]
        return tuple(out)
    if not isinstance(val, list):
        issues.at(where, f"expected an array of [receiver, sender] name pairs or a table "
                  f"{{flexible_edges = [...], ug_edges = [...]}}, found {val!r}")
        return ()
    for k, pair in enumerate(val):
        at = f"{where}[{k}]"
        if not (isinstance(pair, list) and len(pair) == 2
                and all(isinstance(x, str) for x in pair)):
            issues.at(at, f"expected a [receiver, sender] pair of names, found {pair!r}")
            continue
        both = [x for x in pair if x in sg_index and x in ug_index]
        if both:
            issues.at(at, f"{both[0]!r} names both a subgrid and a utility grid: say the "
                      f"graph with the table form {where.rsplit('.', 1)[-1]} = "
                      "{flexible_edges = [[...]]} or {ug_edges = [[...]]}")
        elif all(x in sg_index for x in pair):
            out.append(("flexible", sg_index[pair[0]], sg_index[pair[1]]))
        elif all(x in ug_index for x in pair):
            out.append(("ug", ug_index[pair[0]], ug_index[pair[1]]))
        else:
            bad = [x for x in pair if x not in sg_index and x not in ug_index]
            issues.at(at, f"unknown name {bad[0]!r} (expected two subgrids: an edge of "
                      "flexible_edges, or two utility grids: an edge of ug_edges)" if bad else
                      f"{pair!r} joins a subgrid and a utility grid: a link is an edge of "
                      "flexible_edges (two subgrids) or of ug_edges (two utility grids)")
    return tuple(out)


def _parse_events(raw: list, load: np.ndarray, dg_index, m, mu, issues: _Issues,
                  sg_index=None, ug_index=None) -> list[Event]:
    """Events in file order; loads resolved against the loads in force before each."""
    sg_index, ug_index = sg_index or {}, ug_index or {}
    events = []
    in_force = load  # events change the loads in force, in time order
    for k, e_raw in enumerate(raw):
        e = _table(e_raw, "event", f"event[{k}]", issues)
        where = f"event[{k}]"
        loads = None
        if e["load_scale"] is not None:
            loads = in_force * e["load_scale"]
        if e["loads"] is not None:
            loads = (in_force if loads is None else loads).copy()
            for dname, v in e["loads"].items():
                if dname not in dg_index:
                    issues.at(f"{where}.loads", f"unknown DG {dname!r}")
                elif not isinstance(v, _NUM) or isinstance(v, bool) or not math.isfinite(v):
                    issues.at(f"{where}.loads.{dname}",
                              f"expected a finite number [kW], found {v!r}")
                else:
                    loads[dg_index[dname]] = v
        if loads is not None:
            in_force = loads
        rule = e["weights"]
        if rule is not None and rule not in WEIGHT_RULES:
            issues.at(f"{where}.weights", f"must be one of {WEIGHT_RULES}, found {rule!r}")
        if rule != "explicit" and (e["omega"] is not None or e["R"] is not None):
            issues.at(where, "omega/R given but weights is not 'explicit'")

        def arr(key, shape):
            return None if e[key] is None else _numbers(e[key], shape, f"{where}.{key}", issues)
        events.append(Event(
            time=float(e["time"]) if e["time"] is not None else np.nan,
            prices=arr("prices", (mu,)), loads=loads, W=arr("W", (m, mu)),
            weights=rule if rule in WEIGHT_RULES else "fixed",
            omega=arr("omega", (m, m)), R=arr("R", (mu, mu)),
            link_down=_parse_links(e["link_down"], f"{where}.link_down", sg_index, ug_index,
                                   issues),
            link_up=_parse_links(e["link_up"], f"{where}.link_up", sg_index, ug_index, issues)))
    return events


def _parse_initial(problem: Problem, init: dict, issues: _Issues, source) -> Problem:
    """Apply an ``[initial]`` table: given parts as given, the rest by the paper's rule."""
    if all(v is None for v in init.values()):
        return problem
    vals = {}
    for key, size in (("lambda", problem.n), ("chi", problem.n), ("P_M", problem.m),
                      ("P_UG", problem.mu)):
        if init[key] is not None:
            vals[key] = _numbers(init[key], (size,), f"initial.{key}", issues)
    if issues:
        raise ProblemError(list(issues), source)
    lam = vals.get("lambda", problem.beta)
    object.__setattr__(problem, "initial", problem.initial_from(lam, vals.get("chi"),
                                                                vals.get("P_M"),
                                                                vals.get("P_UG")))
    return problem


def load_problem(path: str | os.PathLike) -> Problem:
    """Read and validate a TOML problem file.

    Raises
    ------
    ProblemError
        Naming the file, the field and the rule, for every issue in the file at once.
    """
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ProblemError("file not found", str(path)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ProblemError(f"cannot read: {exc}", str(path)) from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProblemError(f"TOML syntax error: {exc}", str(path)) from None
    return parse_problem(raw, str(path))


# ------------------------------------------------------------------ output
def to_jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays (recursively) into JSON-safe Python objects."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    return obj


def dumps(obj: Any, **kw) -> str:
    """JSON text of ``obj`` (numpy-aware, NaN -> null, ±inf -> "inf"/"-inf")."""
    return json.dumps(to_jsonable(obj), **kw)


def write_atomic(path: str | os.PathLike, data: str | bytes) -> None:
    """Write a file completely under a temporary name, then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data.encode() if isinstance(data, str) else data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual file mode
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# ------------------------------------------------------------------ TOML output
def _toml_str(s: str) -> str:
    out = []
    for ch in str(s):
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_num(x) -> str:
    """repr of a float: the shortest text that reads back to the same double (inf, -inf
    are TOML literals)."""
    return repr(float(x))


def _toml_vec(a) -> str:
    return "[" + ", ".join(_toml_num(x) for x in np.asarray(a, float).ravel()) + "]"


def _toml_mat(M) -> str:
    rows = np.asarray(M, float)
    return "[\n" + "".join(f"    {_toml_vec(r)},\n" for r in rows) + "]"


def _toml_names(names) -> str:
    return "[" + ", ".join(_toml_str(x) for x in names) + "]"


def _toml_pairs(edges, names) -> str:
    return "[" + ", ".join(f"[{_toml_str(names[r])}, {_toml_str(names[s])}]"
                           for r, s in np.asarray(edges).reshape(-1, 2)) + "]"


def problem_to_toml(problem: Problem) -> str:
    """The TOML text of a problem (the schema of ``problems/README.md``).

    Loading the text gives an identical problem: every array equal, bit for bit (floats
    are written with ``repr``, which round-trips).  Intra-cluster digraphs are written as
    explicit ``edges``; event loads as a ``loads`` table of the buses that change against
    the loads in force; the ``[initial]`` table only when the initial state is not the
    default one.  Event ``omega``/``R`` are written for ``explicit`` events only (the only
    ones that use them).
    """
    p = problem
    out = ["[problem]", f"name = {_toml_str(p.name)}"]
    if p.description:
        out.append(f"description = {_toml_str(p.description)}")
    out += [f"horizon = {_toml_num(p.horizon)}", f"K1 = {_toml_num(p.K1)}",
            f"K2 = {_toml_num(p.K2)}", ""]
    for k, nm in enumerate(p.ug_names):
        out += ["[[utility_grid]]", f"name = {_toml_str(nm)}", f"price = {_toml_num(p.prices[k])}"]
        out += _limits("p_min", "p_max", p.ug_min[k], p.ug_max[k]) + [""]
    for j, sname in enumerate(p.subgrid_names):
        members = np.flatnonzero(p.dg_subgrid == j)
        e = p.intra_edges[np.isin(p.intra_edges[:, 0], members)]
        out += ["[[subgrid]]", f"name = {_toml_str(sname)}",
                f"flexible = {_toml_str(p.dg_names[p.flexible[j]])}"]
        out += _limits("pm_min", "pm_max", p.pm_min[j], p.pm_max[j])
        out += [f"edges = {_toml_pairs(e, p.dg_names)}", ""]
        for i in members:
            out += ["[[subgrid.dg]]", f"name = {_toml_str(p.dg_names[i])}",
                    f"alpha = {_toml_num(p.alpha[i])}", f"beta = {_toml_num(p.beta[i])}"]
            out += _limits("p_min", "p_max", p.p_min[i], p.p_max[i])
            out += [f"load = {_toml_num(p.load[i])}", ""]
    out += ["[vpp]", f"W = {_toml_mat(p.W)}",
            f"pinned = {_toml_names(np.array(p.subgrid_names)[p.pinned])}",
            f"ug_pinned = {_toml_names(np.array(p.ug_names)[p.ug_pinned])}", "",
            "[communication]", f"flexible_edges = {_toml_pairs(p.flex_edges, p.subgrid_names)}",
            f"ug_edges = {_toml_pairs(p.ug_edges, p.ug_names)}", ""]
    w = p.weights
    out += ["[weights]", f"objective = {_toml_str(w.objective)}"]
    out += [f"{k} = {_toml_num(v)}" for k, v in (("lo", w.lo), ("hi", w.hi)) if v is not None]
    if w.f is not None:
        out.append(f"f = {_toml_vec(w.f)}")
    out += [f"{k} = {_toml_mat(M)}" for k, M in (("omega", w.omega), ("R", w.R)) if M is not None]
    out.append("")
    default = p.default_initial()
    ini = p.initial
    if not all(np.array_equal(getattr(ini, f), getattr(default, f))
               for f in ("lam", "chi", "P_M", "P_UG")):
        out += ["[initial]", f"lambda = {_toml_vec(ini.lam)}", f"chi = {_toml_vec(ini.chi)}",
                f"P_M = {_toml_vec(ini.P_M)}", f"P_UG = {_toml_vec(ini.P_UG)}", ""]
    in_force = p.load
    for ev in p.events:
        out += ["[[event]]", f"time = {_toml_num(ev.time)}"]
        if ev.prices is not None:
            out.append(f"prices = {_toml_vec(ev.prices)}")
        if ev.W is not None:
            out.append(f"W = {_toml_mat(ev.W)}")
        if ev.loads is not None:
            changed = np.flatnonzero(np.asarray(ev.loads) != in_force)
            out.append("loads = {" + ", ".join(f"{_toml_str(p.dg_names[i])} = "
                                               f"{_toml_num(ev.loads[i])}" for i in changed) + "}")
            in_force = np.asarray(ev.loads, float)
        for key, links in (("link_down", ev.link_down), ("link_up", ev.link_up)):
            if links:
                out.append(f"{key} = " + _toml_links(p, links))
        out.append(f"weights = {_toml_str(ev.weights)}")
        if ev.weights == "explicit":
            out += [f"{k} = {_toml_mat(M)}" for k, M in (("omega", ev.omega), ("R", ev.R))
                    if M is not None]
        out.append("")
    return "\n".join(out)


def _toml_links(p: Problem, links) -> str:
    """An event's links as TOML: pairs of names, or the table form when a name is both a
    subgrid's and a UG's (see :func:`_parse_links`)."""
    names = {"flexible": p.subgrid_names, "ug": p.ug_names}
    shared = set(p.subgrid_names) & set(p.ug_names)

    def pairs(items):
        return "[" + ", ".join(f"[{_toml_str(names[g][r])}, {_toml_str(names[g][s_])}]"
                               for g, r, s_ in items) + "]"
    used = {names[g][i] for g, r, s_ in links for i in (r, s_)}
    if not (used & shared):
        return pairs(links)
    parts = [f"{key} = {pairs([t for t in links if t[0] == g])}"
             for key, g in (("flexible_edges", "flexible"), ("ug_edges", "ug"))
             if any(t[0] == g for t in links)]
    return "{" + ", ".join(parts) + "}"


def _limits(lo_f, hi_f, lo, hi) -> list[str]:
    return ([f"{lo_f} = {_toml_num(lo)}"] if np.isfinite(lo) else []) + \
        ([f"{hi_f} = {_toml_num(hi)}"] if np.isfinite(hi) else [])


def write_problem(problem: Problem, path: str | os.PathLike) -> None:
    """Write a problem as a TOML file, atomically (temporary name, then rename).

    :func:`load_problem` of the file gives an identical problem (see
    :func:`problem_to_toml`).

    Raises
    ------
    OSError
        When the folder cannot be created or written.
    """
    write_atomic(path, problem_to_toml(problem))
