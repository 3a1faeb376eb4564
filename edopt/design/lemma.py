"""The paper's weight construction, literally (Lemma lemwt, eqs. (M1), (sle), (Wm)).

These functions mirror the paper's definitions one to one, for small m and for checking
the scalable route in :mod:`edopt.design.weights` against.  They form the m × m² Kronecker
matrix M = v'ᵀ ⊗ I_m, so memory grows as m³: use them up to m ~ 1000.

Indices are 0-based here (the paper's r = {2, 4, 6} is ``[1, 3, 5]``).
"""
from __future__ import annotations

import numpy as np

__all__ = ["vec", "vec_inv", "den", "spar", "kron_M", "zero_index", "M_hat", "min_norm_pinv"]


def vec(Theta: np.ndarray) -> np.ndarray:
    """Column-major vectorisation θ = vec(Θ) (Definition vec)."""
    return np.asarray(Theta).reshape(-1, order="F")


def vec_inv(theta: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Inverse vectorisation Θ = vec⁻¹(θ) into ``shape`` (Definition vec)."""
    return np.asarray(theta).reshape(shape, order="F")


def den(theta: np.ndarray, r) -> np.ndarray:
    """Densification den(θ)|_r: remove the components whose indices are in r (Def. denspar)."""
    keep = np.ones(len(theta), bool)
    keep[np.asarray(r, dtype=np.int64)] = False
    return np.asarray(theta)[keep]


def spar(theta_hat: np.ndarray, r, size: int) -> np.ndarray:
    """Sparsification spar(θ̂)|_r: put zeros back at indices r in a vector of ``size``."""
    keep = np.ones(size, bool)
    keep[np.asarray(r, dtype=np.int64)] = False
    out = np.zeros(size, dtype=np.result_type(theta_hat, float))
    out[keep] = theta_hat
    return out


def kron_M(v: np.ndarray) -> np.ndarray:
    """M = v'ᵀ ⊗ I_m (eq. (M1)), so that M vec(X) = X v'."""
    v = np.asarray(v, float)
    return np.kron(v[None, :], np.eye(len(v)))


def zero_index(A: np.ndarray) -> np.ndarray:
    """r: the indices of the zero components of α = vec(𝒜) (the non-edges)."""
    return np.flatnonzero(vec(A) == 0)


def M_hat(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    """M̂: M with the columns in r deleted, so M(α∘ω) = M̂ ω̂ (proof of Lemma lemwt)."""
    M = kron_M(v)
    keep = np.ones(M.shape[1], bool)
    keep[zero_index(A)] = False
    return M[:, keep]


def min_norm_pinv(A: np.ndarray, v: np.ndarray, rho: float) -> np.ndarray:
    """Ω by the paper's route: ω̂ = M̂⁺ ρ(𝒜) v' (eq. (Wm)), ω = spar(ω̂)|_r, Ω = vec⁻¹(ω)."""
    A = np.asarray(A, float)
    m = A.shape[0]
    omega_hat = np.linalg.pinv(M_hat(A, v)) @ (rho * np.asarray(v, float))
    return vec_inv(spar(omega_hat, zero_index(A), m * m), (m, m))
