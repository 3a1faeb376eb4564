"""Directed communication graphs: adjacency, reachability, strong connectivity, and the
one wording of their messages (used by the problem's rules and by the weight design).

Edges are ``(receiver, sender)`` pairs: ``A[i, j] != 0`` means agent i hears agent j, so
information flows sender → receiver, i.e. along ``Aᵀ``.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components

__all__ = ["adjacency", "laplacian", "keep_rows", "listed", "reached_from", "cut_off",
           "strong_connectivity"]


def adjacency(edges, size: int) -> sp.csr_array:
    """Binary adjacency (csr) of ``(receiver, sender)`` edges among ``size`` agents."""
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    return sp.csr_array((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(size, size))


def laplacian(edges, size: int) -> sp.csr_array:
    """L = diag(in-degree) − 𝒜 of the edges (csr)."""
    adj = adjacency(edges, size)
    deg = np.asarray(adj.sum(axis=1)).ravel()
    return (sp.diags_array(deg) - adj).tocsr()


def keep_rows(M: sp.csr_array, keep: np.ndarray) -> sp.csr_array:
    """M with the rows where ``keep`` is False set to zero (same shape)."""
    return (sp.diags_array(keep.astype(float)) @ M).tocsr()


def listed(names, ix, k: int = 10) -> str:
    """The first ``k`` names of ``ix``, quoted, with `` ...`` when there are more."""
    return ", ".join(repr(names[i]) for i in ix[:k]) + (" ..." if len(ix) > k else "")


def reached_from(G_out: sp.csr_array, sources: np.ndarray) -> np.ndarray:
    """Boolean mask of the nodes reached from any of ``sources`` along the edges of
    ``G_out`` (``G_out[i, j] != 0``: an edge i → j); one BFS from a virtual super-source."""
    m = G_out.shape[0]
    seen = np.zeros(m, bool)
    if len(sources) == 0:
        return seen
    aug = sp.vstack([sp.hstack([G_out, sp.csr_array((m, 1))]),
                     sp.csr_array((np.ones(len(sources)), (np.zeros(len(sources), int), sources)),
                                  shape=(1, m + 1))]).tocsr()
    order = breadth_first_order(aug, m, directed=True, return_predecessors=False)
    seen[order[order < m]] = True
    return seen


def cut_off(A: sp.csr_array, root: int, members=None) -> tuple[np.ndarray, np.ndarray]:
    """``(unheard, deaf)``: the agents of ``members`` that do not hear ``root``, and those
    that ``root`` does not hear, directly or indirectly."""
    A = sp.csr_array(A)
    members = np.arange(A.shape[0]) if members is None else np.asarray(members)
    hear = reached_from(A.T.tocsr(), np.array([root]))
    heard = reached_from(A, np.array([root]))
    return members[~hear[members]], members[~heard[members]]


def strong_connectivity(A: sp.csr_array, names, what: str, field: str | None = None) -> list[str]:
    """One message naming the strong components (the six largest) and the agents cut off
    from the first agent of the largest one, or nothing when ``A`` is strongly connected
    (Assumption assu0; the Lemma needs an irreducible adjacency, Theorem THPF)."""
    A = sp.csr_array(A)
    size = A.shape[0]
    if size <= 1:
        return []
    ncomp, lab = connected_components(A, directed=True, connection="strong")
    if ncomp == 1:
        return []
    sizes = np.bincount(lab)
    comps = [np.flatnonzero(lab == c) for c in np.argsort(-sizes, kind="stable")[:6]]
    comp_list = "; ".join("{" + listed(names, c, 6) + "}" for c in comps)
    comp_list += " ..." if ncomp > 6 else ""
    root = int(comps[0][0])
    unheard, deaf = cut_off(A, root)
    parts = [f"{listed(names, unheard)} cannot hear {names[root]!r}"] if len(unheard) else []
    parts += [f"{names[root]!r} cannot hear {listed(names, deaf)}"] if len(deaf) else []
    head = f"{field}: " if field else ""
    return [f"{head}{what} is not strongly connected ({ncomp} strong components: "
            f"{comp_list}); " + "; ".join(parts) + " (Assumption assu0; the Lemma needs an "
            "irreducible adjacency)"]
