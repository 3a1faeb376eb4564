"""The sampled, delayed iteration of one consensus block: its modes, step and delay margins.

Every non-trivial diagonal block of the split loop (:mod:`edopt.verify.margins`, which
derives them and proves the factorisation) has the form x[k+1] = x[k] + hK(−D∘x[k] +
A x[k−d]) with D > 0 diagonal (the local part) and A >= 0 (the messages).  This module
owns the arithmetic of one such :class:`Block`: its continuous modes, the largest stable
undelayed step (:func:`step_margin`: |1 + hμ| < 1 ⇔ h < 2|Re μ|/|μ|²), its companion
matrix and spectral radius at (h, d), the delay margin scan with the delay-independent
certificate γ(h), and the unit-circle sweep.  It sits in the design stage because the
network-aware objectives (:mod:`edopt.design.robust`) optimise these numbers; the
verification stage (:mod:`edopt.verify.margins`) reports them for a given design.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import ArpackNoConvergence, eigs

from .spectra import perron_root

__all__ = ["Block", "companion", "companion_dense", "spectral_radius_delayed", "delay_margin", "frequency_sweep",
           "rho_dense", "step_margin", "DENSE_MAX", "MAX_DELAY", "STABLE_TOL", "SWEEP_MAX",
           "SWEEP_POINTS", "SWEEP_TOL"]


#: Largest companion size solved with dense eigenvalues; above it ARPACK.
DENSE_MAX = 1500
#: Default largest delay [steps] the margin scan tries.
MAX_DELAY = 64
#: ρ < 1 − STABLE_TOL counts as stable (a mode at modulus 1 is not asymptotically stable).
STABLE_TOL = 1e-12


@dataclass(frozen=True, eq=False)
class Block:
    """One diagonal block x[k+1] = x[k] + hK(−D∘x[k] + A x[k−d]) (module docstring).

    ``count`` is how many subgrids share it (identical blocks are computed once).
    """

    name: str
    K: float
    D: np.ndarray
    A: sp.csr_array
    count: int = 1

    @property
    def size(self) -> int:
        return len(self.D)

    def modes(self) -> np.ndarray:
        """Eigenvalues of K(A − diag D) (the undelayed continuous modes)."""
        Ad = self.A.toarray() if sp.issparse(self.A) else np.asarray(self.A)
        return np.linalg.eigvals(self.K * (Ad - np.diag(self.D)))

    def gain(self) -> float:
        """ρ(D⁻¹A): < 1 iff the block is Hurwitz (delay-independent in continuous time)."""
        return rho_dense(self._rows_scaled(1.0 / self.D))

    def certificate(self, h: float) -> float:
        """γ(h) of the module docstring (inf when some hK D_i >= 2)."""
        a = 1.0 - h * self.K * self.D
        if np.any(np.abs(a) >= 1):
            return math.inf
        return rho_dense(self._rows_scaled(h * self.K / (1 - np.abs(a))))

    def _rows_scaled(self, s: np.ndarray) -> np.ndarray:
        """diag(s) A as a dense array: s_i A_ij, one product per entry, whether A is sparse
        or (the searches' fast path) dense."""
        if sp.issparse(self.A):
            return (sp.diags_array(s) @ self.A).toarray()
        return s[:, None] * np.asarray(self.A, float)


def rho_dense(X) -> float:
    if X.size == 0:
        return 0.0
    return float(np.max(np.abs(np.linalg.eigvals(X))))


def companion(block: Block, h: float, d: int) -> sp.csr_array:
    """Companion matrix of the block's delayed iteration, size b(d + 1), acting on
    [x[k], x[k−1], …, x[k−d]]."""
    b = block.size
    A0 = sp.diags_array(1.0 - h * block.K * block.D)
    Ad = h * block.K * block.A
    if d == 0:
        return (A0 + Ad).tocsr()
    top = sp.hstack([A0] + [sp.csr_array((b, b))] * (d - 1) + [Ad])
    shift = sp.hstack([sp.eye_array(b * d), sp.csr_array((b * d, b))])
    return sp.vstack([top, shift]).tocsr()


def companion_dense(block: Block, h: float, d: int) -> np.ndarray:
    """:func:`companion` as a dense array, built in place: the same entries (the only sums
    are a₀ᵢ + (hKA)ᵢᵢ on the diagonal at d = 0, as in the sparse sum), without the sparse
    stacking that costs more than the eigenvalues of a small companion."""
    b = block.size
    A = block.A.toarray() if sp.issparse(block.A) else np.asarray(block.A, float)
    n = b * (d + 1)
    C = np.zeros((n, n))
    C[:b, b * d:] = h * block.K * A
    i = np.arange(b)
    C[i, i] += 1.0 - h * block.K * block.D
    if d:
        k = np.arange(b * d)
        C[b + k, k] = 1.0
    return C


def spectral_radius_delayed(block: Block, h: float, d: int) -> float:
    """ρ of the block's companion matrix at step h and delay d: dense eigenvalues up to
    :data:`DENSE_MAX` states; above, the certified Perron root when the companion is
    nonnegative (h K D_i <= 1 and A >= 0: then ρ is its Perron root, by
    :func:`~edopt.design.spectra.perron_root` with its Collatz–Wielandt bracket), else
    ARPACK (whose answer near ρ = 1 can vary from run to run)."""
    if block.size * (d + 1) <= DENSE_MAX:
        return rho_dense(companion_dense(block, h, d))
    C = companion(block, h, d)
    if C.nnz and float(C.data.min()) >= 0.0:
        r = perron_root(C, tol=1e-12)
        if r.converged:
            return float(r.rho)
    try:
        vals = eigs(C, k=6, which="LM", tol=1e-10, maxiter=20 * C.shape[0],
                    return_eigenvectors=False)
    except ArpackNoConvergence as exc:  # pragma: no cover - reported, not hidden
        vals = exc.eigenvalues
        if len(vals) == 0:
            return math.nan
    return float(np.max(np.abs(vals)))


def delay_margin(block: Block, h: float, max_delay: int):
    """(margin steps or inf or None, ρ at the margin, ρ one past it, certificate γ,
    how it was decided: ``certificate``, ``scan`` or ``sweep``)."""
    gam = block.certificate(h)
    r0 = spectral_radius_delayed(block, h, 0)
    if not r0 < 1 - STABLE_TOL:
        return -1, None, r0, gam, "scan"  # unstable without delay
    if gam < 1:
        return math.inf, None, None, gam, "certificate"
    prev = r0
    for d in range(1, max_delay + 1):
        r = spectral_radius_delayed(block, h, d)
        if not r < 1 - STABLE_TOL:
            return d - 1, prev, r, gam, "scan"
        prev = r
    if block.size <= SWEEP_MAX and frequency_sweep(block, h) < 1 - SWEEP_TOL:
        return math.inf, None, None, gam, "sweep"
    return None, prev, None, gam, "scan"


#: Largest block for the unit-circle sweep; points of the sweep; its safety margin.
SWEEP_MAX = 400
SWEEP_POINTS = 4096
SWEEP_TOL = 1e-6


def frequency_sweep(block: Block, h: float, points: int = SWEEP_POINTS) -> float:
    """max over θ ∈ [0, π] (a uniform grid) of ρ((e^{iθ}I − A0)^{−1} hKA).

    A root z = e^{iθ} of the delayed iteration needs z^d to be an eigenvalue of that
    matrix, so a value < 1 means no root reaches the unit circle for any d (scaling hKA
    by ε ∈ [0, 1] moves the roots continuously from inside): stable for every delay.  A
    value > 1 means some large delay is unstable.  Grid-based, hence the safety margin
    :data:`SWEEP_TOL`; used only after the exact scan found every d <= max_delay stable.
    """
    a = 1.0 - h * block.K * block.D
    Ad = h * block.K * (block.A.toarray() if sp.issparse(block.A) else np.asarray(block.A))
    th = np.linspace(0.0, np.pi, points)
    F = Ad[None, :, :] / (np.exp(1j * th)[:, None, None] - a[None, :, None])
    return float(np.max(np.abs(np.linalg.eigvals(F))))


def step_margin(block: Block, mu=None) -> tuple[float, complex]:
    """(largest stable undelayed step [s], the mode that sets it) of one block.

    h is stable iff |1 + hμ| < 1 for every mode μ of K(A − diag D), i.e. h < 2|Re μ|/|μ|²
    for Re μ < 0; a mode with Re μ >= 0 gives 0.  ``mu``: the modes, when computed already.
    An empty block gives (inf, 0).
    """
    mu = block.modes() if mu is None else mu
    best = (math.inf, 0j)
    for z in mu:
        hz = 0.0 if z.real >= 0 else 2 * abs(z.real) / abs(z) ** 2
        if hz < best[0]:
            best = (hz, complex(z))
    return best
