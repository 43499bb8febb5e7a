"""psflut: fixed-dipole single-molecule localization at the Cramér-Rao bound.

The exact vectorial PSF of a fixed dipole behind a stratified sample with aberrations
(docs/physics.md), precomputed into tables, and fitted by maximum likelihood.

The whole public API is here; ``import psflut`` stays light (the functions load their
modules, and numba, on first use). Conventions everywhere: lengths in nm, angles in rad,
``photons`` and ``background`` in photons (the background per pixel), the parameter set
``"xydNb"`` by default.

Examples
--------
>>> import psflut
>>> sorted(psflut.recipes.names())[0]
'paper-na07-astig75'
"""

from importlib import import_module

from ._version import __version__
from .errors import ConfigError, InputError, TableError

#: Public name -> the module that defines it (imported on first use).
_LAZY = {
    "OpticalSystem": "optics", "DirectPSF": "direct", "Recipe": "recipe",
    "TableConfig": "recipe", "PSFTable": "table", "build_table": "table",
    "open_table": "table", "fit_rois": "fit", "fit_orientation": "fit",
    "fit_direct": "fit", "FitResult": "fit", "fit_groups": "groups", "crb_table": "crb",
    "crb_direct": "crb",
    "simulate_rois": "simulate", "simulate_movie": "simulate", "Camera": "camera",
    "LocalizeSettings": "localize",
    "read_localizations": "io", "FitStatus": "status",
}
#: Submodules that are public names: ``psflut.localize`` is also callable
#: (:func:`psflut.localize.localize_movie`: a movie array or file, a table).
_SUBMODULES = ("recipes", "localize")

__all__ = sorted([*_LAZY, "InputError", "ConfigError", "TableError", "__version__",
                  *_SUBMODULES])


def __getattr__(name):
    if name in _LAZY:
        value = getattr(import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value  # later lookups skip this function
        return value
    if name in _SUBMODULES:
        return import_module(f".{name}", __name__)
    raise AttributeError(f"module 'psflut' has no attribute {name!r}")


def __dir__():
    return __all__
