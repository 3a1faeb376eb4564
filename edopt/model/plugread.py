"""Reading plug-and-play events: ``subgrid_leave`` and ``subgrid_join`` in ``[[event]]``.

- ``subgrid_leave = "SG8"`` (or an array of names): the subgrid leaves the scheme at the
  event's time, with its DGs and its loads (it trips off or islands).
- ``subgrid_join = "SG8"`` (or an array): a subgrid that left rejoins, with its file links
  (those not down) and its row of W.
- ``subgrid_join = { name = "SG9", flexible = ..., topology = ..., dg = [...], W = [...],
  pinned = false, links = [["SG9", "SG1"], ["SG1", "SG9"]] }``: a new subgrid, a
  ``[[subgrid]]`` block with its row of W (μ numbers), whether the VPP pins it, and its
  links of 𝒜 (``[receiver, sender]`` subgrid names, each touching the new subgrid).  It is
  appended after the file's subgrids (event order) and is absent until its event.

:func:`join_blocks` collects the new subgrids' blocks before the subgrids are parsed,
:func:`join_extras` their W rows, pinning and links once every name is known, and
:func:`plug_names` an event's names as subgrid indices.
"""
from __future__ import annotations

import numpy as np

from .schema import Issues, numbers, table

__all__ = ["join_blocks", "join_extras", "plug_names"]

_EXTRA = ("W", "pinned", "links")


def _items(val):
    return val if isinstance(val, list) else [val]


def join_blocks(events_raw, issues: Issues) -> list[tuple[dict, dict]]:
    """Each new subgrid of a ``subgrid_join`` table: (its ``[[subgrid]]`` block, its W row,
    pinned and links), in event order."""
    out = []
    if not isinstance(events_raw, list):
        return out
    for k, e in enumerate(events_raw):
        if not isinstance(e, dict) or e.get("subgrid_join") is None:
            continue
        for i, item in enumerate(_items(e["subgrid_join"])):
            if not isinstance(item, dict):
                continue
            where = f"event[{k}].subgrid_join" + (f"[{i}]" if isinstance(e["subgrid_join"], list) else "")
            full = table(item, "subgrid_join", where, issues)
            block = {key: v for key, v in item.items() if key not in _EXTRA}
            out.append((block, {"where": where, **{key: full[key] for key in _EXTRA},
                                "name": full["name"]}))
    return out


def join_extras(joins, sg_index, mu: int, issues: Issues):
    """(W rows (J, μ), pinned mask (m,), links (k, 2) subgrid indices) of the new subgrids."""
    m = len(sg_index)
    rows = np.zeros((len(joins), mu))
    pinned = np.zeros(m, bool)
    links = []
    for r, (_, x) in enumerate(joins):
        where, name = x["where"], x["name"]
        if x["W"] is not None:
            w = numbers(x["W"], (mu,), f"{where}.W (one entry per utility grid)", issues)
            if w is not None:
                rows[r] = w
        if not isinstance(x["pinned"], bool):
            issues.at(f"{where}.pinned", f"expected true or false, found {x['pinned']!r}",
                      "schema.type")
        elif x["pinned"] and name in sg_index:
            pinned[sg_index[name]] = True
        for i, pair in enumerate(x["links"] or []):
            at = f"{where}.links[{i}]"
            if not (isinstance(pair, list) and len(pair) == 2 and all(isinstance(v, str) for v in pair)):
                issues.at(at, f"expected [receiver, sender] subgrid names, found {pair!r}",
                          "schema.pairs")
            elif any(v not in sg_index for v in pair):
                bad = next(v for v in pair if v not in sg_index)
                issues.at(at, f"link {pair!r} names unknown subgrid {bad!r}", "names.unknown")
            elif name not in pair:
                issues.at(at, f"link {pair!r} does not touch the joining subgrid {name!r}",
                          "plug.join")
            else:
                links.append((sg_index[pair[0]], sg_index[pair[1]]))
        if x["links"] is not None and not x["links"]:
            issues.at(f"{where}.links", "a joining subgrid needs at least one link in and one "
                      "out", "plug.join")
    return rows, pinned, np.array(links, np.int64).reshape(-1, 2)


def plug_names(val, where: str, sg_index, issues: Issues) -> tuple[int, ...]:
    """An event's ``subgrid_leave``/``subgrid_join`` as subgrid indices (a table is a new
    subgrid, found by its name)."""
    if val is None:
        return ()
    out = []
    for i, item in enumerate(_items(val)):
        at = f"{where}[{i}]" if isinstance(val, list) else where
        name = item.get("name") if isinstance(item, dict) else item
        if not isinstance(name, str):
            issues.at(at, f"expected a subgrid name{' or a subgrid table' if 'join' in where else ''}"
                      f", found {item!r}"[:200], "plug.form")
        elif name not in sg_index:
            issues.at(at, f"unknown subgrid {name!r}", "plug.unknown")
        else:
            out.append(sg_index[name])
    return tuple(out)
