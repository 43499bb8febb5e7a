"""psflut: fixed-dipole single-molecule localization at the Cramér-Rao bound.

The exact vectorial PSF of a fixed dipole behind a low-NA objective with astigmatism
(physics.md), precomputed into tables, and fitted by maximum likelihood.
"""

__version__ = "0.1.0"

from .direct import DirectPSF
from .errors import ConfigError, InputError
from .optics import OpticalSystem

__all__ = ["OpticalSystem", "DirectPSF", "InputError", "ConfigError", "__version__"]
