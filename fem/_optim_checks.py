"""Validation of optimiser settings and arrays, shared by the optimiser modules.

Each check raises :class:`fem.errors.FemError` with a message that names the
setting, the accepted range and the value received.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from fem.errors import FemError


def check_int(name: str, value: object, *, low: int) -> int:
    """Return ``value`` as an int, requiring an integer ``>= low``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
        raise FemError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def check_real(
    name: str,
    value: object,
    *,
    low: float = -math.inf,
    high: float = math.inf,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """Return ``value`` as a float, requiring a finite number in the given interval."""
    interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        v = float(value)
        ok = (v > low if low_open else v >= low) and (v < high if high_open else v <= high)
    if not ok:
        raise FemError(f"{name} must be a finite number in {interval}, got {value!r}")
    return v


def check_vector(name: str, value: object, n: int, *, low: float = -math.inf) -> np.ndarray:
    """Return a scalar or length-``n`` sequence as a float64 array of shape ``(n,)``.

    Every entry must be finite and ``>= low``.
    """
    try:
        arr = np.array(np.broadcast_to(np.asarray(value, dtype=np.float64), (n,)))
    except (TypeError, ValueError):
        raise FemError(
            f"{name} must be a number or a sequence of {n} numbers, got shape {np.shape(value)}"
        ) from None
    if not np.all(np.isfinite(arr)) or np.any(arr < low):
        bound = "" if low == -math.inf else f" and >= {low:g}"
        raise FemError(f"{name} entries must be finite{bound}, got {value!r}")
    return arr


def check_array(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    """Return ``value`` as a finite float64 array of exactly ``shape``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise FemError(f"{name} must be a numeric array of shape {shape}, got {type(value).__name__}") from None
    if arr.shape != shape:
        raise FemError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise FemError(f"{name} must be finite; it holds NaN or inf")
    return arr
