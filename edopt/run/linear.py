"""The exact routes of a linear time-invariant loop ẋ = Mx + g: dense, sparse and krylov.

Between events (and, with DG limits, on the clipped loop's switch-free tail) the closed loop
is linear and time invariant, and these routes propagate it exactly:

- ``dense``: ``scipy.linalg.expm`` of the augmented matrix [[M, g], [0, 0]], one per
  distinct output step (:func:`dense_rows`);
- ``krylov``: one Arnoldi basis for the whole stretch with an a posteriori error estimate
  (:func:`edopt.run.krylov.krylov_affine`), falling back to ``sparse`` when it does not
  converge within the largest dimension;
- ``sparse``: ``scipy.sparse.linalg.expm_multiply`` on the sparse augmented matrix, uniform
  stretches of the grid through its time-grid mode.

:func:`propagate_linear` is the entry point (``edopt.run.propagate`` dispatches to it).
Imports :mod:`edopt.run.krylov` only.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.sparse.linalg import expm_multiply

from .krylov import krylov_affine

__all__ = ["EXACT_METHODS", "dense_rows", "propagate_linear"]

#: The exact routes (matrix exponential).
EXACT_METHODS = ("dense", "krylov", "sparse")


def _augmented(M, g: np.ndarray):
    """[[M, g], [0, 0]] (sparse csc), so that z = [x; 1] obeys ż = aug z."""
    N = M.shape[0]
    return sp.block_array([[sp.csr_array(M), sp.csr_array(g[:, None])],
                           [sp.csr_array((1, N)), sp.csr_array((1, 1))]], format="csc")


def dense_rows(M, g: np.ndarray, x: np.ndarray, ts: np.ndarray, out: np.ndarray,
               progress=None) -> bool:
    """out[c] = state at ts[c] (sorted, >= 0) of ẋ = Mx + g from x: ``expm`` of the
    augmented matrix, one per distinct step (cached to 1e-12 s).  ``progress(fraction)``
    after each row.  Returns True (the signature of :func:`krylov_windows`)."""
    N = M.shape[0]
    aug = np.zeros((N + 1, N + 1))
    aug[:N, :N] = sp.csr_array(M).toarray()
    aug[:N, N] = g
    z, t_prev = np.append(x, 1.0), 0.0
    cache: dict[float, np.ndarray] = {}
    for c, t in enumerate(ts):
        h = float(t - t_prev)
        if h > 0:
            key = round(h, 12)
            if key not in cache:
                cache[key] = sla.expm(aug * h)
            z = cache[key] @ z
        out[c] = z[:N]
        t_prev = t
        if progress is not None:
            progress((c + 1) / len(ts))
    return True


def _sparse_rows(M, g: np.ndarray, x0: np.ndarray, rel: np.ndarray, out: np.ndarray) -> None:
    """out[k] = state at rel[k] by ``expm_multiply``; a uniform run of the grid in one call
    of its time-grid mode."""
    N = M.shape[0]
    aug = _augmented(M, g)
    k = 0
    z, t_prev = np.append(x0, 1.0), 0.0
    while k < len(rel):
        h = rel[k] - t_prev
        # longest uniform run starting at k with spacing h
        j = k + 1
        if h > 0:
            while j < len(rel) and abs((rel[j] - rel[j - 1]) - h) <= 1e-9 * max(h, 1.0):
                j += 1
        if h <= 0:
            out[k] = z[:N]
        elif j - k == 1:
            z = expm_multiply(aug * h, z)
            out[k] = z[:N]
        else:
            Z = expm_multiply(aug, z, start=0.0, stop=h * (j - k), num=j - k + 1, endpoint=True)
            out[k:j] = Z[1:, :N]
            z = Z[-1]
        t_prev = rel[j - 1]
        k = j


def propagate_linear(M, g: np.ndarray, x0: np.ndarray, rel: np.ndarray,
                     method: str) -> np.ndarray:
    """States at relative times ``rel`` (sorted, >= 0) of ẋ = Mx + g from x0: (N, len(rel)).

    ``method`` is one of :data:`EXACT_METHODS`; ``krylov`` falls back to ``sparse`` when
    its basis does not converge within :data:`~edopt.run.krylov.KRYLOV_DIMS`.
    """
    M = sp.csr_array(M)
    rel = np.asarray(rel, float)
    out = np.empty((len(rel), M.shape[0]))
    if method == "dense":
        dense_rows(M, g, x0, rel, out)
    elif method == "krylov" and krylov_affine(M, g, np.asarray(x0, float), rel, out) is not None:
        pass
    else:  # sparse, or krylov not converged
        _sparse_rows(M, g, x0, rel, out)
    return out.T
