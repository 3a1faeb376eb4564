"""Files written from results, each complete or not at all.

- :func:`atomic_dir`: an output folder is written under a temporary name beside (or
  inside) its target and moved into place only when every file is complete; any
  ``OSError`` becomes one :class:`~edopt.errors.OptionError` ``cannot write DIR: reason``.
- :func:`write_trajectory` (NPZ, CSV, JSON), :func:`write_dispatch_csv` (``solve --csv``),
  :func:`write_weights_csv` (``weights --csv``).
"""
from __future__ import annotations

import contextlib
import csv
import io as _io
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from ..errors import OptionError
from ..model.io import to_jsonable, write_atomic

__all__ = ["write_trajectory", "CSV_MAX_COLUMNS", "atomic_dir", "check_out_file", "write_file",
           "write_dispatch_csv", "write_weights_csv", "DISPATCH_CSV_COLUMNS",
           "WEIGHTS_CSV_COLUMNS"]

#: Columns of :func:`write_dispatch_csv` (``edopt solve --csv``).
DISPATCH_CSV_COLUMNS = ("kind", "name", "subgrid", "P", "marginal_cost", "gamma", "P_M", "D")
#: Columns of :func:`write_weights_csv` (``edopt weights --csv``).
WEIGHTS_CSV_COLUMNS = ("objective", "graph", "receiver", "sender", "weight")


_TMP_MARK = ".edopt-tmp-"


def _reason(exc: OSError) -> str:
    """``strerror: 'file'`` of an OSError (the file only where it adds something: not one of
    our temporary names, which would only puzzle)."""
    why = exc.strerror or str(exc) or type(exc).__name__
    name = str(exc.filename) if exc.filename else ""
    return f"{why}: {name!r}" if name and _TMP_MARK not in name else why


def _mode_dir(path: Path) -> None:
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o777 & ~umask)  # mkdtemp makes 0700; give the usual folder mode


def _make_dirs(path: Path) -> list[Path]:
    """mkdir -p, returning the folders it created (outermost first), to undo on failure."""
    missing = []
    p = path
    while not p.exists():
        if p.is_symlink():  # a dangling link: mkdir would fail with a confusing message
            raise FileExistsError(0, "a broken symbolic link", str(p))
        missing.append(p)
        p = p.parent
    if not p.is_dir():
        raise NotADirectoryError(0, "not a directory", str(p))
    for d in reversed(missing):
        d.mkdir()
    return list(reversed(missing))


def _undo_dirs(created: list[Path]) -> None:
    for d in reversed(created):
        with contextlib.suppress(OSError):
            d.rmdir()  # only if still empty


def _commit(tmp: Path, target: Path) -> None:
    """Move the finished folder ``tmp`` to ``target``.

    A target that does not exist is created by one rename.  An existing target is merged
    into: each entry of ``tmp`` replaces the entry of that name (a file by ``os.replace``,
    a folder by renaming the old one aside first); entries of ``target`` edopt did not
    write are left alone, so ``--out .`` never deletes anything else.
    """
    if not target.exists():
        os.replace(tmp, target)
        return
    aside = []
    for entry in sorted(tmp.iterdir()):
        dest = target / entry.name
        if (dest.is_dir() and not dest.is_symlink()) or (entry.is_dir() and dest.exists()):
            old = Path(tempfile.mkdtemp(prefix=f".{entry.name}{_TMP_MARK}old-", dir=target))
            os.replace(dest, old / entry.name)
            aside.append(old)
        os.replace(entry, dest)
    tmp.rmdir()
    for old in aside:
        shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def atomic_dir(path):
    """Write a folder completely under a temporary name, then move it to ``path``.

    Entering checks the location before any work is done: ``path`` must be a folder or
    not exist (missing parents are created), and a temporary folder is created beside it
    (inside it, when it exists), which proves it writable.  The block writes into the
    yielded temporary folder; on success its contents move into ``path`` (see
    :func:`_commit`); on any error nothing of it is left and folders created for it are
    removed.

    Yields
    ------
    pathlib.Path
        The temporary folder to write into.

    Raises
    ------
    OptionError
        ``cannot write PATH: reason`` for any ``OSError`` on entry or while writing
        (read-only or full disk, ``path`` naming a file, a parent that is a file).
    """
    label = str(path)
    target = Path(os.path.abspath(path))
    created: list[Path] = []
    try:
        if target.exists() and not target.is_dir():
            raise FileExistsError(0, "exists and is not a directory")
        if target.is_dir():
            tmp = Path(tempfile.mkdtemp(prefix=_TMP_MARK, dir=target))
        else:
            created = _make_dirs(target.parent)
            tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}{_TMP_MARK}", dir=target.parent))
        _mode_dir(tmp)
    except OSError as exc:
        _undo_dirs(created)
        raise OptionError(f"cannot write {label}: {_reason(exc)}") from None
    try:
        yield tmp
        _commit(tmp, target)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if not target.exists():
            _undo_dirs(created)
        if isinstance(exc, OSError) and not isinstance(exc, BrokenPipeError):
            raise OptionError(f"cannot write {label}: {_reason(exc)}") from None
        raise


def check_out_file(path) -> None:
    """Check before any work that a file can be written at ``path``: not a folder, its
    parent a folder or creatable (created now), writable (a probe file is created and
    removed).  OptionError ``cannot write PATH: reason`` otherwise."""
    target = Path(os.path.abspath(path))
    try:
        if target.is_dir():
            raise IsADirectoryError(0, "is a directory")
        _make_dirs(target.parent)
        fd, probe = tempfile.mkstemp(prefix=f".{target.name}{_TMP_MARK}", dir=target.parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OptionError(f"cannot write {path}: {_reason(exc)}") from None


def write_file(path, data: str | bytes) -> None:
    """:func:`edopt.model.write.write_atomic` with any OSError as OptionError ``cannot write``."""
    try:
        write_atomic(path, data)
    except OSError as exc:
        raise OptionError(f"cannot write {path}: {_reason(exc)}") from None


def _csv(rows) -> str:
    buf = _io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)  # quotes a name with a comma
    return buf.getvalue()


def _num(x) -> str:
    return format(float(x), ".12g")


def write_dispatch_csv(result, path) -> None:
    """``edopt solve --csv``: one row per subgrid, DG and utility grid.

    Columns (:data:`DISPATCH_CSV_COLUMNS`; an empty cell: not applicable):

    - ``kind``: ``subgrid``, ``dg`` or ``utility_grid``; ``name``;
    - ``subgrid``: the DG's subgrid;
    - ``P`` [kW]: a DG's output, or a utility grid's output P_UG;
    - ``marginal_cost`` [$/kWh]: a DG's λ_i = 2α_iP_i + β_i;
    - ``gamma`` [$/kWh]: the subgrid's balance multiplier γ_j (on a DG row, its subgrid's);
    - ``P_M``, ``D`` [kW]: the subgrid's exchange power and total load.
    """
    p = result.problem
    lam, gam, PM, D, PUG = result.lam, result.gamma, result.P_M, result.D, result.P_UG
    rows = [DISPATCH_CSV_COLUMNS]
    rows += [("subgrid", nm, nm, "", "", _num(gam[j]), _num(PM[j]), _num(D[j]))
             for j, nm in enumerate(p.subgrid_names)]
    rows += [("dg", nm, p.subgrid_names[p.dg_subgrid[i]], _num(result.P[i]), _num(lam[i]),
              _num(gam[p.dg_subgrid[i]]), "", "") for i, nm in enumerate(p.dg_names)]
    rows += [("utility_grid", nm, "", _num(PUG[k]), "", "", "", "")
             for k, nm in enumerate(p.ug_names)]
    write_file(path, _csv(rows))


def write_weights_csv(designs, path) -> None:
    """``edopt weights --csv``: one row per edge of 𝒜 (Ω) and of G (R), per design.

    ``designs`` is a list of :class:`~edopt.design.weights.WeightDesign`.  Columns
    (:data:`WEIGHTS_CSV_COLUMNS`): ``objective``; ``graph`` (``omega`` on 𝒜 between
    subgrids, ``R`` on G between utility grids); ``receiver`` and ``sender`` (names; an
    edge [receiver, sender] means the receiver hears the sender); ``weight`` (0 where
    the design leaves an edge unused).
    """
    rows = [WEIGHTS_CSV_COLUMNS]
    for d in designs:
        p = d.problem
        for graph, g, edges, names in (("omega", d.omega, p.flex_edges, p.subgrid_names),
                                       ("R", d.R, p.ug_edges, p.ug_names)):
            e = np.asarray(edges, int).reshape(-1, 2)
            W = sp.csr_array(g.weights)
            w = np.asarray(W[e[:, 0], e[:, 1]]).ravel() if len(e) else np.zeros(0)
            rows += [(d.objective, graph, names[r], names[s], _num(x))
                     for (r, s), x in zip(e, w)]
    write_file(path, _csv(rows))

#: Largest number of CSV columns written by :func:`write_trajectory` (NPZ always).
CSV_MAX_COLUMNS = 5000


def write_trajectory(tr, out) -> None:
    """Write a trajectory into directory ``out``, each file complete or not at all.

    - ``trajectory.npz``: ``time`` (T,), ``lambda``, ``P``, ``chi`` (n, T), ``P_M`` (m, T),
      ``P_UG`` (μ, T), and the names ``dg_names``, ``subgrid_names``, ``ug_names``;
    - ``trajectory.csv`` (when it has at most CSV_MAX_COLUMNS columns): a header row
      ``t, lambda[DG], ..., P[DG], ..., chi[DG], ..., P_M[SG], ..., P_UG[UG], ...`` and one
      row per output time (an event time appears twice: before, then after);
    - ``final.json``: the state at the horizon, keyed by name.
    """
    p = tr.problem
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)  # write_atomic per file; atomic_dir for the set
    buf = _io.BytesIO()
    np.savez_compressed(buf, time=tr.time, **{"lambda": tr.lam}, P=tr.P, chi=tr.chi,
                        P_M=tr.P_M, P_UG=tr.P_UG, dg_names=np.array(p.dg_names),
                        subgrid_names=np.array(p.subgrid_names), ug_names=np.array(p.ug_names))
    write_atomic(out / "trajectory.npz", buf.getvalue())
    ncols = 1 + 3 * p.n + p.m + p.mu
    if ncols <= CSV_MAX_COLUMNS:
        head = (["t"] + [f"lambda[{d}]" for d in p.dg_names] + [f"P[{d}]" for d in p.dg_names]
                + [f"chi[{d}]" for d in p.dg_names] + [f"P_M[{s}]" for s in p.subgrid_names]
                + [f"P_UG[{u}]" for u in p.ug_names])
        data = np.vstack([tr.time[None, :], tr.lam, tr.P, tr.chi, tr.P_M, tr.P_UG]).T
        sio = _io.StringIO()
        np.savetxt(sio, data, delimiter=",", header=",".join(head), comments="", fmt="%.12g")
        write_atomic(out / "trajectory.csv", sio.getvalue())
    f = tr.final()
    final = {"t": f["t"],
             "dgs": [{"name": d, "lambda": f["lambda"][i], "P": f["P"][i], "chi": f["chi"][i]}
                     for i, d in enumerate(p.dg_names)],
             "subgrids": [{"name": s, "P_M": f["P_M"][j]} for j, s in enumerate(p.subgrid_names)],
             "utility_grids": [{"name": u, "P": f["P_UG"][k]} for k, u in enumerate(p.ug_names)]}
    write_atomic(out / "final.json", json.dumps(to_jsonable(final), indent=1))
