"""Input checks shared by the public functions: one-line :class:`InputError` messages."""

from __future__ import annotations

import math
from numbers import Integral, Real

import numpy as np

from .errors import InputError

__all__ = ["check_roi_size", "check_int", "check_number", "check_choice", "finite",
           "per_roi", "read_only_view"]


def check_int(value, name: str, low: int = 1, high: int | None = None) -> int:
    """An integer (not a bool) in [low, high], returned as int."""
    if isinstance(value, bool) or not isinstance(value, Integral) or value < low \
            or (high is not None and value > high):
        rng = f">= {low}" if high is None else f"in {low}..{high}"
        raise InputError(f"{name} must be an integer {rng}, got {value!r}")
    return int(value)


def check_number(value, name: str, low: float = -math.inf, high: float = math.inf,
                 low_open: bool = False) -> float:
    """A finite real number in [low, high] (or (low, high] with ``low_open``)."""
    if isinstance(value, bool) or not isinstance(value, (Real, np.number)) \
            or not math.isfinite(value):
        raise InputError(f"{name} must be a finite number, got {value!r}")
    if value < low or (low_open and value <= low) or value > high:
        lo = f"> {low:g}" if low_open else f">= {low:g}"
        what = lo if high == math.inf else f"{lo} and <= {high:g}"
        raise InputError(f"{name} must be {what}, got {value!r}")
    return float(value)


def check_choice(value, name: str, choices) -> str:
    """One of ``choices`` (strings)."""
    if value not in choices:
        raise InputError(f"{name} must be one of {', '.join(choices)}, got {value!r}")
    return value


def check_roi_size(roi, name: str = "roi") -> int:
    """Validate an odd positive ROI size in pixels and return it as int."""
    if isinstance(roi, bool) or not isinstance(roi, Integral) or roi < 1 or roi % 2 == 0:
        raise InputError(f"{name} must be an odd positive integer (pixels), got {roi!r}")
    return int(roi)


def finite(name: str, value) -> np.ndarray:
    """``value`` as a float array; InputError if it is not numeric or not finite."""
    try:
        arr = np.asarray(value, float)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number or an array of numbers, got "
                         f"{value!r}") from None
    if not np.all(np.isfinite(arr)):
        got = f", got {value!r}" if arr.ndim == 0 else ""
        raise InputError(f"{name} must be finite{got}")
    return arr


def per_roi(name: str, value, n: int) -> np.ndarray:
    """A scalar or (n,) array_like as a finite (n,) float array; one-line errors."""
    arr = finite(name, value)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise InputError(f"{name} must be a scalar or an array of length {n} (one per ROI), "
                         f"got shape {arr.shape}")
    return arr


def read_only_view(a) -> np.ndarray:
    """A C-contiguous, read-only view of ``a`` (a copy if it is not contiguous).

    Every array a kernel only reads goes in this way, whatever the caller had (a table's
    cached banks, camera maps, a fresh array): numba compiles a kernel for each
    combination of writable and read-only arguments, up to a minute each for the fitter,
    so one combination is what keeps the first run's compilation short."""
    view = np.ascontiguousarray(a).view()
    view.setflags(write=False)
    return view
