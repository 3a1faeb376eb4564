"""The TOML problem file's schema, as data, and the machinery that checks a table by it.

:data:`SCHEMA` lists every section and its keys with their kind, whether they are required
and their default (documented field by field in ``problems/README.md``; a test keeps the
two in step).  :func:`table` checks one parsed table against its section (unknown keys with
a did-you-mean hint, missing keys, types, finiteness) and fills the defaults;
:func:`numbers` checks an array of numbers.  Findings go to an :class:`Issues` list as
:class:`~edopt.errors.Issue` records (codes ``schema.*``), so a file's issues are all
gathered before one :class:`~edopt.errors.ProblemError` is raised.
"""
from __future__ import annotations

import difflib
import math
from typing import Any, NamedTuple

import numpy as np

from ..errors import Issue

__all__ = ["Key", "SCHEMA", "TOPOLOGIES", "NUM", "Issues", "table", "numbers"]

#: The Python types a TOML number parses to.
NUM = (int, float)


class Key(NamedTuple):
    """One key of a section: its kind (``str``, ``num`` finite, ``lo`` finite or -inf,
    ``hi`` finite or +inf, ``list``, ``table``, ``any``), whether it is required, and the
    value it takes when absent."""

    kind: str
    required: bool
    default: Any


#: section -> key -> Key; the section ``""`` is the top level of the file.
SCHEMA: dict[str, dict[str, Key]] = {
    "": {"problem": Key("table", True, None), "utility_grid": Key("list", True, None),
         "subgrid": Key("list", True, None), "vpp": Key("table", True, None),
         "communication": Key("table", True, None), "weights": Key("table", False, {}),
         "initial": Key("table", False, {}), "event": Key("list", False, [])},
    "problem": {"name": Key("str", True, None), "description": Key("str", False, ""),
                "horizon": Key("num", False, 1200.0), "K1": Key("num", False, 1.0),
                "K2": Key("num", False, 1.0)},
    "utility_grid": {"name": Key("str", True, None), "price": Key("num", True, None),
                     "p_min": Key("lo", False, None), "p_max": Key("hi", False, None)},
    "subgrid": {"name": Key("str", True, None), "flexible": Key("str", True, None),
                "topology": Key("str", False, None), "edges": Key("list", False, None),
                "pm_min": Key("lo", False, None), "pm_max": Key("hi", False, None),
                "dg": Key("list", True, None)},
    "dg": {"name": Key("str", True, None), "alpha": Key("num", True, None),
           "beta": Key("num", True, None), "p_min": Key("lo", False, None),
           "p_max": Key("hi", False, None), "load": Key("num", False, 0.0)},
    "vpp": {"W": Key("list", True, None), "pinned": Key("list", True, None),
            "ug_pinned": Key("list", True, None)},
    "communication": {"flexible_edges": Key("list", True, None),
                      "ug_edges": Key("list", True, None)},
    "weights": {"objective": Key("str", False, "min-norm"), "lo": Key("num", False, None),
                "hi": Key("num", False, None), "f": Key("list", False, None),
                "sample": Key("num", False, None), "delay": Key("num", False, None),
                "omega": Key("list", False, None), "R": Key("list", False, None)},
    "initial": {"lambda": Key("list", False, None), "chi": Key("list", False, None),
                "P_M": Key("list", False, None), "P_UG": Key("list", False, None)},
    "event": {"time": Key("num", True, None), "prices": Key("list", False, None),
              "W": Key("list", False, None), "load_scale": Key("num", False, None),
              "loads": Key("table", False, None), "weights": Key("str", True, None),
              "omega": Key("list", False, None), "R": Key("list", False, None),
              "link_down": Key("any", False, None), "link_up": Key("any", False, None),
              "subgrid_leave": Key("any", False, None), "subgrid_join": Key("any", False, None),
              "handover": Key("str", False, "conserve")},
}
#: A ``subgrid_join`` table: a ``[[subgrid]]`` block plus its row of W, whether the VPP
#: pins it, and its links of 𝒜 (``links``: the block's own ``edges`` already means its
#: intra-cluster digraph).
SCHEMA["subgrid_join"] = {**SCHEMA["subgrid"], "W": Key("list", True, None),
                          "pinned": Key("any", False, False), "links": Key("list", True, None)}
#: The named intra-cluster topologies (``subgrid.topology``).
TOPOLOGIES = ("complete", "ring", "star")
# which infinite value each numeric kind admits (TOML writes them inf and -inf)
_LIMIT_OK = {"num": None, "lo": -math.inf, "hi": math.inf}
_WANT = {"str": "a string", "num": "a number", "lo": "a number", "hi": "a number",
         "list": "an array", "table": "a table"}


class Issues(list):
    """The :class:`~edopt.errors.Issue` records of one file, in the order found."""

    def at(self, where: str, msg: str, code: str) -> None:
        """Record ``msg`` about field ``where`` (the message is prefixed with it)."""
        self.append(Issue(code, where, f"{where}: {msg}" if where else msg))


def _type_ok(kind: str, val) -> bool:
    if kind in ("num", "lo", "hi"):
        return isinstance(val, NUM) and not isinstance(val, bool)
    return {"str": isinstance(val, str), "list": isinstance(val, list),
            "table": isinstance(val, dict), "any": True}[kind]


def table(raw: Any, schema: str, where: str, issues: Issues) -> dict[str, Any]:
    """Check one table's keys and types against the section ``schema``; fill defaults."""
    spec = SCHEMA[schema]
    if not isinstance(raw, dict):
        issues.at(where, f"expected a table, found {type(raw).__name__}", "schema.table")
        return {k: key.default for k, key in spec.items()}
    out: dict[str, Any] = {}
    for key in raw:
        if key not in spec:
            near = [k for k in spec if k.lower() == key.lower() or _close(k, key)]
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            issues.at(where, f"unknown field {key!r}{hint}; allowed: {', '.join(spec)}",
                      "schema.unknown")
    for key, (kind, required, default) in spec.items():
        label = f"{where}.{key}" if where else key
        if key not in raw:
            if required:
                issues.at(label, "missing required field", "schema.missing")
            out[key] = default
            continue
        val = raw[key]
        if not _type_ok(kind, val):
            issues.at(label, f"expected {_WANT[kind]}, found {type(val).__name__} {val!r}"[:200],
                      "schema.type")
            out[key] = default
            continue
        if kind in _LIMIT_OK and not (math.isfinite(val) or val == _LIMIT_OK[kind]):
            issues.at(label, {"num": "must be finite", "lo": "must be finite or -inf",
                              "hi": "must be finite or inf"}[kind] + f", found {val!r}",
                      "schema.finite")
            out[key] = default
            continue
        out[key] = val
    return out


def _close(a: str, b: str) -> bool:
    a, b = a.lower(), b.lower()
    if abs(len(a) - len(b)) > 2:
        return False
    return difflib.SequenceMatcher(None, a, b).ratio() >= 0.75


def numbers(val, shape: tuple | None, label: str, issues: Issues) -> np.ndarray | None:
    """An array of finite numbers with an expected shape, or None (issue recorded)."""
    try:
        arr = np.array(val, dtype=float)
    except (TypeError, ValueError):
        issues.at(label, "expected an array of numbers (rows of equal length)", "schema.array")
        return None
    if any(isinstance(x, bool) for x in np.asarray(val, dtype=object).ravel()):
        issues.at(label, "expected numbers, found a boolean", "schema.array")
        return None
    if shape is not None and arr.shape != shape:
        issues.at(label, f"expected shape {shape}, found {arr.shape}", "schema.array")
        return None
    if not np.all(np.isfinite(arr)):
        issues.at(label, "NaN or infinite number", "schema.array")
        return None
    return arr
