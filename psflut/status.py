"""Named status codes of a fit; every result carries one, never a bare NaN."""

from enum import IntEnum

__all__ = ["FitStatus"]


class FitStatus(IntEnum):
    """Outcome of one fit."""

    #: Converged: step and likelihood change below tolerance.
    CONVERGED = 0
    #: Stopped at the iteration limit; the estimate is the last iterate.
    MAX_ITERATIONS = 1
    #: Converged onto or beyond a bound (defocus range, photons <= 0, background < 0).
    HIT_BOUND = 2
    #: The ROI had NaN, inf or negative values, or no signal; nothing was fitted.
    BAD_INPUT = 3
    #: The optimiser failed (for example a singular Fisher matrix).
    FAILED = 4
