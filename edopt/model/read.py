"""Reading TOML problem files into a :class:`~edopt.model.problem.Problem`.

:func:`load_problem` reads a file, :func:`parse_problem` a parsed document; each section
has its own parser, checked by :mod:`edopt.model.schema`.  Every issue in a file is
gathered and raised at once as one :class:`~edopt.errors.ProblemError` (its ``records``
carry the codes), each message naming the file, the field, the rule and what was found.
The schema is documented field by field in ``problems/README.md``.
"""
from __future__ import annotations

import math
import os
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from .plugread import join_blocks, join_extras, plug_names
from .problem import Problem, WeightSpec
from .rules import duplicate_names
from .schema import NUM, TOPOLOGIES, Issues, numbers, table
from .timeline import WEIGHT_RULES, Event
from ..errors import Issue, ProblemError

__all__ = ["load_problem", "parse_problem"]


def _name_pairs(val, index: dict[str, int], label: str, kind: str,
                issues: Issues) -> np.ndarray:
    pairs = []
    for k, e in enumerate(val):
        if not (isinstance(e, list) and len(e) == 2 and all(isinstance(x, str) for x in e)):
            issues.at(f"{label}[{k}]", f"expected [receiver, sender] names, found {e!r}",
                      "schema.pairs")
            continue
        bad = [x for x in e if x not in index]
        if bad:
            issues.at(f"{label}[{k}]", f"edge {e!r} names unknown {kind} {bad[0]!r}",
                      "names.unknown")
            continue
        pairs.append((index[e[0]], index[e[1]]))
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def _names(val, index: dict[str, int], label: str, kind: str, issues: Issues) -> np.ndarray:
    mask = np.zeros(len(index), bool)
    for k, x in enumerate(val):
        if not isinstance(x, str) or x not in index:
            issues.at(f"{label}[{k}]", f"unknown {kind} {x!r}", "names.unknown")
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
    issues = Issues()
    top = table(raw, "", "", issues)
    prob = table(top["problem"] or {}, "problem", "problem", issues)
    ug = _parse_utility_grids(top["utility_grid"] or [], issues)
    file_subgrids = list(top["subgrid"] or [])
    joins = join_blocks(top["event"] or [], issues)
    sg = _parse_subgrids(file_subgrids + [b for b, _ in joins], issues)
    m, mu = len(sg.names), len(ug.names)
    vpp = _parse_vpp(top["vpp"] or {}, sg.index, ug.index, len(file_subgrids), mu, issues)
    flex_edges, ug_edges = _parse_communication(top["communication"] or {}, sg.index,
                                                ug.index, issues)
    absent = None
    n_file_edges = len(flex_edges)
    if joins:
        W_add, pin_add, links = join_extras(joins, sg.index, mu, issues)
        if vpp["W"] is not None:
            vpp["W"] = np.vstack([vpp["W"], W_add])
        vpp["pinned"] = vpp["pinned"] | pin_add
        flex_edges = np.vstack([flex_edges.reshape(-1, 2), links]).astype(np.int64)
        absent = np.arange(m) >= len(file_subgrids)
    spec = _parse_weights(top["weights"], m, mu, n_file_edges, issues)
    load = np.array(sg.cols["load"], float)
    events = _parse_events(top["event"] or [], load, sg.dg_index, m, mu, issues,
                           sg.index, ug.index)
    issues += duplicate_names(sg.dg_names, sg.names, ug.names)
    if issues:  # the structural issues first; semantic checks need a well-formed model
        raise ProblemError(list(issues), source)

    init = table(top["initial"], "initial", "initial", issues)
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
            pm_max=np.array(sg.pm_max, float), ug_min=ug.p_min, ug_max=ug.p_max,
            absent=absent)
    except ProblemError as exc:
        raise ProblemError(exc.records, source) from None
    return _parse_initial(problem, init, issues, source)


class _Section:
    """The parsed arrays of one section (a plain attribute bag)."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


def _parse_utility_grids(raw: list, issues: Issues) -> _Section:
    ugs = [table(u, "utility_grid", f"utility_grid[{k}]", issues) for k, u in enumerate(raw)]
    names = [u["name"] for u in ugs]
    return _Section(
        names=names, index={nm: k for k, nm in enumerate(names) if isinstance(nm, str)},
        prices=np.array([u["price"] if isinstance(u["price"], NUM) else np.nan for u in ugs]),
        p_min=np.array([-np.inf if u["p_min"] is None else u["p_min"] for u in ugs], float),
        p_max=np.array([np.inf if u["p_max"] is None else u["p_max"] for u in ugs], float))


def _parse_subgrids(raw: list, issues: Issues) -> _Section:
    """Subgrids, their DGs (in file order) and their intra-cluster digraphs."""
    sg = _Section(names=[], dg_names=[], dg_sub=[], flexible=[], intra=[], pm_min=[],
                  pm_max=[], cols={c: [] for c in ("alpha", "beta", "p_min", "p_max", "load")})
    for j, s_raw in enumerate(raw):
        s = table(s_raw, "subgrid", f"subgrid[{j}]", issues)
        sname = s["name"] if isinstance(s["name"], str) else f"#{j}"
        where = f"subgrid {sname!r}"
        sg.names.append(sname)
        sg.pm_min.append(-np.inf if s["pm_min"] is None else s["pm_min"])
        sg.pm_max.append(np.inf if s["pm_max"] is None else s["pm_max"])
        first = len(sg.dg_names)
        local: dict[str, int] = {}
        for k, d_raw in enumerate(s["dg"] or []):
            d = table(d_raw, "dg", f"{where}.dg[{k}]", issues)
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
            issues.at(where, "empty subgrid: needs at least one [[subgrid.dg]]",
                      "subgrid.empty")
        if s["flexible"] is not None and s["flexible"] not in local:
            issues.at(f"{where}.flexible", f"{s['flexible']!r} is not a DG of this subgrid",
                      "subgrid.flexible")
        sg.flexible.append(local.get(s["flexible"], first))
        if (s["topology"] is None) == (s["edges"] is None):
            issues.at(where, "give exactly one of 'topology' or 'edges' for the intra-cluster "
                      "graph", "schema.topology")
        elif s["topology"] is not None:
            if s["topology"] not in TOPOLOGIES:
                issues.at(f"{where}.topology",
                          f"must be one of {TOPOLOGIES}, found {s['topology']!r}",
                          "schema.topology")
            elif local:
                sg.intra += _topology(s["topology"], list(local.values()), sg.flexible[-1])
        else:
            e = _name_pairs(s["edges"], local, f"{where}.edges", "DG of this subgrid", issues)
            sg.intra += [tuple(x) for x in e]
    sg.index = {nm: j for j, nm in enumerate(sg.names)}
    sg.dg_index = {nm: i for i, nm in enumerate(sg.dg_names)}
    return sg


def _parse_vpp(raw, sg_index, ug_index, m, mu, issues: Issues) -> dict[str, Any]:
    vpp = table(raw, "vpp", "vpp", issues)
    W = None if vpp["W"] is None else \
        numbers(vpp["W"], (m, mu), "vpp.W (rows: subgrids, columns: UGs)", issues)
    return {"W": W,
            "pinned": _names(vpp["pinned"] or [], sg_index, "vpp.pinned", "subgrid", issues),
            "ug_pinned": _names(vpp["ug_pinned"] or [], ug_index, "vpp.ug_pinned",
                                "utility grid", issues)}


def _parse_communication(raw, sg_index, ug_index, issues: Issues):
    com = table(raw, "communication", "communication", issues)
    flex_edges = _name_pairs(com["flexible_edges"] or [], sg_index,
                             "communication.flexible_edges", "subgrid", issues)
    ug_edges = _name_pairs(com["ug_edges"] or [], ug_index, "communication.ug_edges",
                           "utility grid", issues)
    return flex_edges, ug_edges


def _parse_weights(raw, m, mu, n_edges, issues: Issues) -> WeightSpec:
    wt = table(raw, "weights", "weights", issues)

    def arr(key, shape):
        return None if wt[key] is None else numbers(wt[key], shape, f"weights.{key}", issues)
    return WeightSpec(objective=wt["objective"], lo=wt["lo"], hi=wt["hi"],
                      f=arr("f", (n_edges,)), omega=arr("omega", (m, m)), R=arr("R", (mu, mu)),
                      sample=wt["sample"], delay=wt["delay"])


def _parse_links(val, where: str, sg_index, ug_index, issues: Issues) -> tuple:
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
                issues.at(f"{where}.{key}", "unknown key (expected flexible_edges, ug_edges)",
                          "schema.unknown")
        for key, g, index, kind in (("flexible_edges", "flexible", sg_index, "subgrid"),
                                    ("ug_edges", "ug", ug_index, "utility grid")):
            if key in val and not isinstance(val[key], list):
                issues.at(f"{where}.{key}", f"expected an array of [receiver, sender] names, "
                          f"found {val[key]!r}", "schema.type")
            elif key in val:
                e = _name_pairs(val[key], index, f"{where}.{key}", kind, issues)
                out += [(g, int(r), int(s_)) for r, s_ in e]
        return tuple(out)
    if not isinstance(val, list):
        issues.at(where, f"expected an array of [receiver, sender] name pairs or a table "
                  f"{{flexible_edges = [...], ug_edges = [...]}}, found {val!r}", "schema.type")
        return ()
    for k, pair in enumerate(val):
        at = f"{where}[{k}]"
        if not (isinstance(pair, list) and len(pair) == 2
                and all(isinstance(x, str) for x in pair)):
            issues.at(at, f"expected a [receiver, sender] pair of names, found {pair!r}",
                      "schema.pairs")
            continue
        both = [x for x in pair if x in sg_index and x in ug_index]
        if both:
            issues.at(at, f"{both[0]!r} names both a subgrid and a utility grid: say the "
                      f"graph with the table form {where.rsplit('.', 1)[-1]} = "
                      "{flexible_edges = [[...]]} or {ug_edges = [[...]]}", "link.form")
        elif all(x in sg_index for x in pair):
            out.append(("flexible", sg_index[pair[0]], sg_index[pair[1]]))
        elif all(x in ug_index for x in pair):
            out.append(("ug", ug_index[pair[0]], ug_index[pair[1]]))
        else:
            bad = [x for x in pair if x not in sg_index and x not in ug_index]
            issues.at(at, f"unknown name {bad[0]!r} (expected two subgrids: an edge of "
                      "flexible_edges, or two utility grids: an edge of ug_edges)" if bad else
                      f"{pair!r} joins a subgrid and a utility grid: a link is an edge of "
                      "flexible_edges (two subgrids) or of ug_edges (two utility grids)",
                      "names.unknown" if bad else "link.form")
    return tuple(out)


def _parse_events(raw: list, load: np.ndarray, dg_index, m, mu, issues: Issues,
                  sg_index=None, ug_index=None) -> list[Event]:
    """Events in file order; loads resolved against the loads in force before each."""
    sg_index, ug_index = sg_index or {}, ug_index or {}
    events = []
    in_force = load  # events change the loads in force, in time order
    for k, e_raw in enumerate(raw):
        e = table(e_raw, "event", f"event[{k}]", issues)
        where = f"event[{k}]"
        loads = None
        if e["load_scale"] is not None:
            loads = in_force * e["load_scale"]
        if e["loads"] is not None:
            loads = (in_force if loads is None else loads).copy()
            for dname, v in e["loads"].items():
                if dname not in dg_index:
                    issues.at(f"{where}.loads", f"unknown DG {dname!r}", "event.loads")
                elif not isinstance(v, NUM) or isinstance(v, bool) or not math.isfinite(v):
                    issues.at(f"{where}.loads.{dname}",
                              f"expected a finite number [kW], found {v!r}", "event.loads")
                else:
                    loads[dg_index[dname]] = v
        if loads is not None:
            in_force = loads
        rule = e["weights"]
        if rule is not None and rule not in WEIGHT_RULES:
            issues.at(f"{where}.weights", f"must be one of {WEIGHT_RULES}, found {rule!r}",
                      "event.rule")
        if rule != "explicit" and (e["omega"] is not None or e["R"] is not None):
            issues.at(where, "omega/R given but weights is not 'explicit'", "event.explicit")

        def arr(key, shape):
            return None if e[key] is None else numbers(e[key], shape, f"{where}.{key}", issues)
        events.append(Event(
            time=float(e["time"]) if e["time"] is not None else np.nan,
            prices=arr("prices", (mu,)), loads=loads, W=arr("W", (m, mu)),
            weights=rule if rule in WEIGHT_RULES else "fixed",
            omega=arr("omega", (m, m)), R=arr("R", (mu, mu)),
            link_down=_parse_links(e["link_down"], f"{where}.link_down", sg_index, ug_index,
                                   issues),
            link_up=_parse_links(e["link_up"], f"{where}.link_up", sg_index, ug_index, issues),
            leave=plug_names(e["subgrid_leave"], f"{where}.subgrid_leave", sg_index, issues),
            join=plug_names(e["subgrid_join"], f"{where}.subgrid_join", sg_index, issues),
            handover=e["handover"] if isinstance(e["handover"], str) else "conserve"))
    return events


def _parse_initial(problem: Problem, init: dict, issues: Issues, source) -> Problem:
    """Apply an ``[initial]`` table: given parts as given, the rest by the paper's rule."""
    if all(v is None for v in init.values()):
        return problem
    vals = {}
    for key, size in (("lambda", problem.n), ("chi", problem.n), ("P_M", problem.m),
                      ("P_UG", problem.mu)):
        if init[key] is not None:
            vals[key] = numbers(init[key], (size,), f"initial.{key}", issues)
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
        text = path.read_bytes().decode("utf-8-sig")  # a byte-order mark is not content
    except FileNotFoundError:
        raise ProblemError(Issue("file.read", "", "file not found"), str(path)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ProblemError(Issue("file.read", "", f"cannot read: {exc}"), str(path)) from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProblemError(Issue("file.syntax", "", f"TOML syntax error: {exc}"), str(path)) from None
    return parse_problem(raw, str(path))
