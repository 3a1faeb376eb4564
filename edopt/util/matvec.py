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

try:  # scipy's CSR kernel: the one M @ x calls (a private module, hence the fallback)
    from scipy.sparse._sparsetools import csr_matvec as _csr_matvec
except ImportError:  # pragma: no cover - a scipy without it: the public product
    _csr_matvec = None

__all__ = ["MatVec"]


class MatVec:
    """y = M x into one reused output (``out``); ``M`` is fixed (data read at creation).

    The returned array is overwritten by the next call: use it before calling again.
    ``x`` must be a float64 vector of length ``M.shape[1]``.
    """

    def __init__(self, M):
        M = sp.csr_array(M)
        self.M = M
        self.shape = M.shape
        self.out = np.zeros(M.shape[0])
        self._fast = (_csr_matvec is not None and M.dtype == np.float64
                      and M.indptr.dtype == M.indices.dtype)
        if self._fast:
            self._args = (M.shape[0], M.shape[1], M.indptr, M.indices, M.data)
            try:  # one trial call: a refusal (a changed signature) means the public product
                self(np.zeros(M.shape[1]))
            except (TypeError, ValueError):  # pragma: no cover
                self._fast = False

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if not self._fast:
            return self.M @ x
        y = self.out
        y.fill(0.0)
        _csr_matvec(*self._args, x, y)
        return y
