"""How edopt's artefacts write numbers: one rule, so that a report is a function of the
inputs and the code, not of the machine's last bits (BLAS threads, solver versions).

- **Text** (``report.md``, ``report.html``, ``index.md``): :data:`TEXT_DIGITS` = 3
  significant digits (:func:`fmt`; exponent form outside [1e-3, 1e5)).
- **Data** (``verification.json``, the figures' ``fig_*.csv``): :data:`SIGNIFICANT` = 6
  significant digits (:func:`round_json`, :func:`data_text`); a figure's value just above
  its floor with fewer, none finer than floor / 10^:data:`FLOOR_DIGITS`
  (:func:`data_digits`).
- **Floors**: a check's value whose magnitude is below its noise floor
  :data:`~edopt.verify.checks.NOISE_FACTOR` × its tolerance — an exact 0 included — is
  arithmetic noise: it is written as that floor, ``"< 1e-09"`` in the text and
  ``{"value": 1e-09, "bound": true}`` in the JSON, without its location (``where``).
  VF08 (a settling time) and VF15 (a growth modulus, 0 when the run did not diverge) are
  not floored.  A figure's series use their figure's floor the same way
  (:mod:`edopt.report.figdata`).  Other numbers with a natural floor (a certificate
  residual against its 1e-9 tolerance) use :func:`value_text` with that tolerance.
- **Locations**: the ``where`` of a check, the worst check and the segment with the
  largest value are chosen by :func:`edopt.verify.checks.argmax_first`: a tolerance
  (:data:`~edopt.verify.checks.TIE_RTOL` = 1e-6 relative, the noise floor absolute), then
  file order.

Why these are above the noise: the simulated states agree to ~1e-12 of their scale
between BLAS thread counts and the ground truth is polished to a KKT residual ~1e-13, so
a 6th significant digit (1e-6 relative) of any value above its floor is stable except on
a rounding boundary, and the floors (1e-3 of each tolerance, e.g. 1e-9 $/kWh for VF01)
are orders of magnitude above the ~1e-12 that noise reaches.
"""
from __future__ import annotations

import numpy as np

from ..verify.checks import CHECKS, NOISE_FACTOR, noise_floor

__all__ = ["NOISE_FACTOR", "TEXT_DIGITS", "SIGNIFICANT", "UNFLOORED", "fmt", "noise_floor",
           "is_noise", "floor_text", "value_text", "check_text", "is_noise_check", "where_text",
           "round_json", "data_text", "data_digits", "FLOOR_DIGITS"]

#: Significant digits of the numbers in the text of a report.
TEXT_DIGITS = 3
#: Significant digits of the numbers in verification.json and the figures' CSV files.
SIGNIFICANT = 6
#: Checks whose values are never floored (a time; a modulus that is 0 by definition).
UNFLOORED = frozenset({"VF08", "VF15"})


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


def is_noise(value, tol) -> bool:
    """True when ``value`` is arithmetic noise: finite and of magnitude below NOISE_FACTOR ×
    tol (an exact 0 included)."""
    f = noise_floor(tol)
    return f is not None and bool(np.isfinite(value)) and abs(value) < f


def floor_text(floor: float) -> str:
    """How a value below ``floor`` is written: ``"< 1e-09"``."""
    return f"< {floor:.0e}"


def value_text(value, tol, unit="") -> str:
    """A value as printed: its 3-digit rounding, or "< floor" at the noise level of ``tol``.

    Examples
    --------
    >>> value_text(3e-13, 1e-9)
    '< 1e-12'
    >>> value_text(0.0, 1e-9)
    '< 1e-12'
    """
    u = f" {unit}" if unit else ""
    if is_noise(value, tol):
        return floor_text(noise_floor(tol)) + u
    return fmt(value) + u


def _floored(c) -> bool:
    return c.code not in UNFLOORED and CHECKS[c.code].tolerance is not None


def check_text(c) -> str:
    """A Check's value as printed (VF08 and VF15 are never floored)."""
    return value_text(c.value, c.tolerance if _floored(c) else None, CHECKS[c.code].unit)


def is_noise_check(c) -> bool:
    """The Check's value is arithmetic noise (:func:`is_noise`; never for VF08, VF15)."""
    return _floored(c) and is_noise(c.value, c.tolerance)


def where_text(c) -> str:
    """The Check's ``where``, or "" when its value is noise."""
    return "" if is_noise_check(c) else c.where


def _sig(x: float, digits: int) -> float:
    return float(f"{x:.{digits}g}")


def round_json(x, digits=SIGNIFICANT):
    """Numbers rounded to ``digits`` significant digits, recursively (JSON output)."""
    if isinstance(x, dict):
        return {k: round_json(v, digits) for k, v in x.items()}
    if isinstance(x, list):
        return [round_json(v, digits) for v in x]
    if isinstance(x, float):
        return _sig(x, digits)
    return x


#: A value above its floor is written to no finer than floor / 10^FLOOR_DIGITS: the floors
#: sit a few decades above the noise, so the digits further down are rounding, which any
#: change in the last bits of a sum (another BLAS, another summation order) would flip.
FLOOR_DIGITS = 2


def data_digits(x: float, floor: float | None = None) -> int:
    """Significant digits :func:`data_text` writes ``x`` with: :data:`SIGNIFICANT`, fewer
    near ``floor`` (none finer than floor / 10^FLOOR_DIGITS; at least one).

    Examples
    --------
    >>> data_digits(0.123456789, 1e-10), data_digits(1.25062e-10, 1e-10), data_digits(3e-9, 1e-10)
    (6, 3, 4)
    """
    if floor is None or not (np.isfinite(x) and x != 0 and floor > 0):
        return SIGNIFICANT
    span = int(np.floor(np.log10(abs(x)))) - int(np.floor(np.log10(floor))) + FLOOR_DIGITS + 1
    return max(1, min(SIGNIFICANT, span))


def data_text(x, floor: float | None = None) -> str:
    """A number of a data file (CSV): :data:`SIGNIFICANT` significant digits (fewer near
    ``floor``: :func:`data_digits`), or :func:`floor_text` when its magnitude is below
    ``floor`` (an exact 0 included).

    Examples
    --------
    >>> data_text(0.123456789)
    '0.123457'
    >>> data_text(-3e-13, 1e-12)
    '< 1e-12'
    >>> data_text(1.25062e-10, 1e-10)
    '1.25e-10'
    """
    x = float(x)
    if floor is not None and np.isfinite(x) and abs(x) < floor:
        return floor_text(floor)
    if not np.isfinite(x):
        return "inf" if x > 0 else ("-inf" if x < 0 else "nan")
    return f"{x:.{data_digits(x, floor)}g}"
