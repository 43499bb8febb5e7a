"""psflut: fixed-dipole single-molecule localization at the Cramér-Rao bound.

The exact vectorial PSF of a fixed dipole behind a stratified sample with aberrations
(docs/physics.md), precomputed into tables, and fitted by maximum likelihood.
"""

from ._version import __version__
from .direct import DirectPSF
from .errors import ConfigError, InputError, TableError
from .optics import OpticalSystem
from .recipe import Recipe, TableConfig
from .table import PSFTable, build_table

__all__ = ["OpticalSystem", "DirectPSF", "Recipe", "TableConfig", "PSFTable", "build_table",
           "InputError", "ConfigError", "TableError", "__version__"]
