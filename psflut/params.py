"""Fit parameters: names, units, and the parameter sets (masks over one layout).

The layout is defined once here; the direct fitter, the CRB and (later) the compiled
fitter select subsets of it by name.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["PARAM_NAMES", "PARAM_UNITS", "PARAM_SETS", "X", "Y", "D", "PHOTONS",
           "BACKGROUND", "THETA", "PHI", "param_indices", "per_roi"]

#: The full parameter layout, in this order.
PARAM_NAMES = ("x", "y", "d", "photons", "background", "theta", "phi")
X, Y, D, PHOTONS, BACKGROUND, THETA, PHI = range(len(PARAM_NAMES))
#: Units of each parameter (background is the mean per pixel, b² in the paper's terms).
PARAM_UNITS = {"x": "nm", "y": "nm", "d": "nm", "photons": "photons",
               "background": "photons/pixel", "theta": "rad", "phi": "rad"}

#: Parameter sets: ``xyd`` is the paper's (photons and background known or fixed).
PARAM_SETS = {
    "xyd": (X, Y, D),
    "xydNb": (X, Y, D, PHOTONS, BACKGROUND),
    "xydNb+theta": (X, Y, D, PHOTONS, BACKGROUND, THETA),
    "xydNb+thetaphi": (X, Y, D, PHOTONS, BACKGROUND, THETA, PHI),
}


def param_indices(params: str) -> tuple[int, ...]:
    """Indices into :data:`PARAM_NAMES` of a parameter set name."""
    try:
        return PARAM_SETS[params]
    except KeyError:
        raise InputError(f"params must be one of {', '.join(PARAM_SETS)}, "
                         f"got {params!r}") from None


def per_roi(name, value, n):
    """A scalar or (n,) array_like as a finite (n,) float array; one-line errors."""
    try:
        arr = np.asarray(value, float)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number or an array of numbers, got "
                         f"{value!r}") from None
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise InputError(f"{name} must be a scalar or an array of length {n} (one per ROI), "
                         f"got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite")
    return arr
