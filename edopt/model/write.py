"""Writing problems: :func:`problem_to_toml` (the TOML text of a problem, read back bit
for bit by :func:`edopt.model.read.load_problem`), :func:`write_problem`, and
:func:`write_atomic`, the one way edopt writes any file (temporary name, then rename).
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from .problem import Problem

__all__ = ["problem_to_toml", "write_problem", "write_atomic"]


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
    absent = np.zeros(p.m, bool) if p.absent is None else np.asarray(p.absent, bool)
    for j, sname in enumerate(p.subgrid_names):
        if absent[j]:
            continue  # written as its first event's subgrid_join table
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
    fe = np.asarray(p.flex_edges).reshape(-1, 2)
    file_edges = fe[~absent[fe[:, 0]] & ~absent[fe[:, 1]]] if len(fe) else fe
    out += ["[vpp]", f"W = {_toml_mat(p.W[~absent])}",
            f"pinned = {_toml_names(np.array(p.subgrid_names)[p.pinned & ~absent])}",
            f"ug_pinned = {_toml_names(np.array(p.ug_names)[p.ug_pinned])}", "",
            "[communication]", f"flexible_edges = {_toml_pairs(file_edges, p.subgrid_names)}",
            f"ug_edges = {_toml_pairs(p.ug_edges, p.ug_names)}", ""]
    w = p.weights
    out += ["[weights]", f"objective = {_toml_str(w.objective)}"]
    out += [f"{k} = {_toml_num(v)}" for k, v in (("lo", w.lo), ("hi", w.hi), ("sample", w.sample))
            if v is not None]
    if w.delay is not None:
        out.append(f"delay = {int(w.delay)}")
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
    written: set = set()  # the absent subgrids whose join table is written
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
        out += _membership(p, ev, absent, written)
        out.append(f"weights = {_toml_str(ev.weights)}")
        if ev.weights == "explicit":
            out += [f"{k} = {_toml_mat(M)}" for k, M in (("omega", ev.omega), ("R", ev.R))
                    if M is not None]
        out.append("")
    return "\n".join(out)


def _toml_links(p: Problem, links) -> str:
    """An event's links as TOML: pairs of names, or the table form when a name is both a
    subgrid's and a UG's (see :func:`edopt.model.read.load_problem`)."""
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


def _membership(p: Problem, ev, absent, written: set) -> list[str]:
    """An event's ``subgrid_leave``/``subgrid_join``/``handover`` lines; a subgrid absent at
    t = 0 is written as a ``subgrid_join`` table at its first join (edopt.model.plugread)."""
    out = []
    if ev.leave:
        out.append(f"subgrid_leave = {_toml_names([p.subgrid_names[j] for j in ev.leave])}")
    if ev.join:
        items = []
        for j in ev.join:
            if absent[j] and j not in written:
                written.add(j)
                items.append(_join_table(p, j, absent))
            else:
                items.append(_toml_str(p.subgrid_names[j]))
        out.append("subgrid_join = [" + ", ".join(items) + "]")
    if ev.handover != "conserve":
        out.append(f"handover = {_toml_str(ev.handover)}")
    return out


def _join_table(p: Problem, j: int, absent) -> str:
    """The inline ``subgrid_join`` table of an absent subgrid: its block, W row, pinning
    and links (each link of 𝒜 goes with the later-joining of its two ends)."""
    members = np.flatnonzero(p.dg_subgrid == j)
    e = p.intra_edges[np.isin(p.intra_edges[:, 0], members)]
    fe = np.asarray(p.flex_edges).reshape(-1, 2)
    mine = fe[np.max(np.where(absent[fe], fe, -1), axis=1) == j] if len(fe) else fe
    dgs = []
    for i in members:
        parts = [f"name = {_toml_str(p.dg_names[i])}", f"alpha = {_toml_num(p.alpha[i])}",
                 f"beta = {_toml_num(p.beta[i])}"]
        parts += _limits("p_min", "p_max", p.p_min[i], p.p_max[i])
        parts.append(f"load = {_toml_num(p.load[i])}")
        dgs.append("{ " + ", ".join(parts) + " }")
    parts = [f"name = {_toml_str(p.subgrid_names[j])}",
             f"flexible = {_toml_str(p.dg_names[p.flexible[j]])}"]
    parts += _limits("pm_min", "pm_max", p.pm_min[j], p.pm_max[j])
    parts += [f"edges = {_toml_pairs(e, p.dg_names)}", f"W = {_toml_vec(p.W[j])}",
              f"pinned = {'true' if p.pinned[j] else 'false'}",
              f"links = {_toml_pairs(mine, p.subgrid_names)}", "dg = [" + ", ".join(dgs) + "]"]
    return "{ " + ", ".join(parts) + " }"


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
