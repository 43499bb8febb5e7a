"""Fit parameters: names, units, and the parameter sets (masks over one layout).

The layout is defined once here; the direct fitter, the CRB and the compiled fitter
select subsets of it by name.
"""

from __future__ import annotations

from .errors import InputError

__all__ = ["PARAM_NAMES", "PARAM_UNITS", "PARAM_SETS", "X", "Y", "D", "PHOTONS",
           "BACKGROUND", "THETA", "PHI", "GAMMA", "param_indices"]

#: The full parameter layout, in this order.
PARAM_NAMES = ("x", "y", "d", "photons", "background", "theta", "phi", "gamma")
X, Y, D, PHOTONS, BACKGROUND, THETA, PHI, GAMMA = range(len(PARAM_NAMES))
#: Units of each parameter (background is the mean per pixel, b² in the paper's terms).
PARAM_UNITS = {"x": "nm", "y": "nm", "d": "nm", "photons": "photons",
               "background": "photons/pixel", "theta": "rad", "phi": "rad",
               "gamma": "1 (rotational constraint: 1 fixed, 0 freely rotating)"}

#: Parameter sets: ``xyd`` is the paper's (photons and background known or fixed).
PARAM_SETS = {
    "xyd": (X, Y, D),
    "xydNb": (X, Y, D, PHOTONS, BACKGROUND),
    "xydNb+theta": (X, Y, D, PHOTONS, BACKGROUND, THETA),
    "xydNb+thetaphi": (X, Y, D, PHOTONS, BACKGROUND, THETA, PHI),
    "xydNb+thetaphi+gamma": (X, Y, D, PHOTONS, BACKGROUND, THETA, PHI, GAMMA),
}


def param_indices(params: str) -> tuple[int, ...]:
    """Indices into :data:`PARAM_NAMES` of a parameter set name."""
    try:
        return PARAM_SETS[params]
    except KeyError:
        raise InputError(f"params must be one of {', '.join(PARAM_SETS)}, "
                         f"got {params!r}") from None
