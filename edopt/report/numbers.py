"""How the verification reports print numbers, so that they regenerate byte for byte:
3 significant digits in the text, 6 in ``verification.json``, and a check value more than
:data:`NOISE_FACTOR` below its tolerance written as that bound ("< x", ``"bound": true``)
without its location (it is arithmetic noise).
"""
from __future__ import annotations

import numpy as np

from ..verify.checks import CHECKS

__all__ = ["NOISE_FACTOR", "fmt", "noise_floor", "is_noise", "value_text", "check_text",
           "is_noise_check", "where_text", "round_json"]

#: A check value below NOISE_FACTOR × its tolerance is reported as that bound.
NOISE_FACTOR = 1e-3


def fmt(x) -> str:
    """A number as printed: 3 significant digits (exponent form outside [1e-3, 1e5)),
    ``-`` for None, ``∞``/``-∞``/``nan``, booleans as ``True``/``False``."""
    if isinstance(x, (bool, np.bool_)):
        return str(bool(x))
    if x is None:
        return "-"
    x = float(x)
    if not np.isfinite(x):
        return "∞" if x > 0 else ("-∞" if x < 0 else "nan")
    if x == 0:
        return "0"
    return f"{x:.3g}" if 1e-3 <= abs(x) < 1e5 else f"{x:.2e}"


def noise_floor(tol) -> float | None:
    """NOISE_FACTOR × ``tol`` (None without a finite positive tolerance)."""
    return tol * NOISE_FACTOR if tol is not None and np.isfinite(tol) and tol > 0 else None


def is_noise(value, tol) -> bool:
    """True when ``value`` is arithmetic noise: finite, non-zero, below NOISE_FACTOR × tol."""
    f = noise_floor(tol)
    return f is not None and np.isfinite(value) and 0 < abs(value) < f


def value_text(value, tol, unit="") -> str:
    """A check value as printed: its 3-digit rounding, or "< bound" at the noise level."""
    u = f" {unit}" if unit else ""
    if is_noise(value, tol):
        return f"< {noise_floor(tol):.0e}{u}"
    return fmt(value) + u


def check_text(c) -> str:
    """A Check's value as printed (VF08's time is never floored)."""
    tol = c.tolerance if CHECKS[c.code].tolerance is not None else None
    return value_text(c.value, tol, CHECKS[c.code].unit)


def is_noise_check(c) -> bool:
    """The Check's value is arithmetic noise (:func:`is_noise`; never for VF08)."""
    return CHECKS[c.code].tolerance is not None and is_noise(c.value, c.tolerance)


def where_text(c) -> str:
    """The Check's ``where``, or "" when its value is noise."""
    return "" if is_noise_check(c) else c.where


def round_json(x, digits=6):
    """Numbers rounded to ``digits`` significant digits, recursively (JSON output)."""
    if isinstance(x, dict):
        return {k: round_json(v, digits) for k, v in x.items()}
    if isinstance(x, list):
        return [round_json(v, digits) for v in x]
    if isinstance(x, float):
        return float(f"{x:.{digits}g}")
    return x
