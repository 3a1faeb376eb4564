"""y = M x for a fixed CSR matrix at the cost of the product alone.

``M @ x`` on a scipy sparse array spends ~60–70 µs in Python dispatch (shape and scalar
checks, dtype upcasts, a fresh zeroed output) around a kernel that takes a few µs on the
paper's matrices; the sampled model makes four such products per step, so at the paper's
size the dispatch was 70 % of a step (issue 30).  :class:`MatVec` calls scipy's own CSR
kernel (``scipy.sparse._sparsetools.csr_matvec``, what ``M @ x`` calls) on a preallocated
output: the **same sums in the same order, bit for bit** (tested), without the dispatch.
Where that private kernel is missing or refuses its arguments the public ``M @ x`` is used.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.linalg.blas import dgemv as _dgemv

try:  # scipy's CSR kernel: the one M @ x calls (a private module, hence the fallback)
    from scipy.sparse._sparsetools import csr_matvec as _csr_matvec
except ImportError:  # pragma: no cover - a scipy without it: the public product
    _csr_matvec = None

__all__ = ["MatVec", "add_matvec", "compact", "subtract_combination"]


def compact(M: sp.csr_array) -> sp.csr_array:
    """M with 32-bit indices when they fit (its products are ~7-14 % faster than with
    64-bit ones; the data are shared, not copied).  Duplicate entries are left alone."""
    if M.indices.dtype == np.int32 and M.indptr.dtype == np.int32:
        return M
    if max(M.nnz, M.shape[0]) >= np.iinfo(np.int32).max:
        return M
    out = sp.csr_array(M.shape, dtype=M.dtype)
    out.data, out.indices, out.indptr = M.data, M.indices.astype(np.int32), M.indptr.astype(np.int32)
    return out


def add_matvec(M: sp.csr_array, x: np.ndarray, y: np.ndarray) -> None:
    """y += M x in place (float64 CSR ``M`` with one index type, contiguous float64 x, y):
    scipy's kernel, the sums ``M @ x`` makes; the public product where it is missing."""
    if _csr_matvec is None:  # pragma: no cover - a scipy without the kernel
        y += M @ x
        return
    _csr_matvec(M.shape[0], M.shape[1], M.indptr, M.indices, M.data, x, y)


def subtract_combination(V: np.ndarray, h: np.ndarray, w: np.ndarray) -> None:
    """w −= h @ V in one pass over V and w: BLAS gemv accumulating into w, no temporary
    (V's rows C-contiguous, so V.T is the Fortran array gemv reads in place; the same
    kernel ``h @ V`` calls).  The Gram–Schmidt step of the Krylov routes.  ``w`` must not
    overlap ``V`` (gemv would read V while writing w; the callers pass the next basis row,
    just past V)."""
    if np.may_share_memory(V, w):
        raise ValueError("subtract_combination: w overlaps V")
    out = _dgemv(-1.0, V.T, h, beta=1.0, y=w, overwrite_y=1)
    if out is not w:  # pragma: no cover - gemv worked on a copy (w not contiguous)
        w[:] = out


class MatVec:
    """y = M x into one reused output (``out``); ``M`` is fixed (data read at creation).

    The returned array is overwritten by the next call: use it before calling again.
    ``x`` must be a float64 vector of length ``M.shape[1]``.
    """

    def __init__(self, M):
        self.M = compact(sp.csr_array(M, dtype=float))
        self.shape = self.M.shape
        self.out = np.zeros(self.M.shape[0])

    @property
    def _fast(self) -> bool:
        """Whether scipy's kernel is used (else the public ``M @ x``)."""
        return _csr_matvec is not None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        y = self.out
        y.fill(0.0)
        add_matvec(self.M, x, y)
        return y
