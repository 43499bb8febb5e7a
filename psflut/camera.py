"""The camera: ADU to photons, its inverse, and the read noise the fitter models.

Two objects. :class:`Camera` is the calibration a user writes in a ``[camera]`` TOML
section, with Picasso's names and units: ``baseline`` (ADU), ``sensitivity`` (electrons
per ADU), ``em_gain`` and ``quantum_efficiency``, so that photons = (ADU − baseline) ·
sensitivity / (em_gain · QE). An sCMOS camera may add per-pixel maps ``offset`` (ADU),
``variance`` (read-noise variance, ADU²) and ``adu_per_electron`` (the per-pixel inverse
of ``sensitivity``), each from a .npy file or an HDF5 file holding a dataset of that
name.

:class:`CameraMaps` is what every computation uses: three arrays of one shape (a frame,
a ROI or a stack of ROIs), ``offset_adu``, ``adu_per_photon`` and ``variance_adu2``. It
owns the conversions: :meth:`CameraMaps.photons` (ADU → photons),
:meth:`CameraMaps.adu` (photons → ADU, for simulations) and
:attr:`CameraMaps.read_variance_photons2`, the term var / (ADU per photon)² that the
fitter adds to data and model (the usual Poisson approximation of sCMOS read noise;
EMCCD excess noise is not modelled). A new camera type is a new way to make a
:class:`CameraMaps`; nothing downstream changes.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
from pathlib import Path
from typing import Any, Mapping

import h5py
import numpy as np

from ._files import read_hdf5
from ._roi import cut_out
from ._toml import read_toml, reject_unknown
from .errors import ConfigError, InputError

__all__ = ["Camera", "CameraMaps", "MAP_KEYS"]

#: Per-pixel map keys of a camera file and their units.
MAP_KEYS = {"offset": "ADU", "variance": "ADU²", "adu_per_electron": "ADU per electron"}
_UNITS_HINT = (" (units: baseline ADU, sensitivity electrons/ADU, maps offset ADU, "
               "variance ADU², adu_per_electron ADU/electron)")


#: Plausible ranges (inclusive) of the per-pixel maps and of the camera file's numbers:
#: beyond them the photons would overflow or vanish, so a value there is a unit mistake.
MAP_RANGES = {"offset_adu": (-1e6, 1e6), "adu_per_photon": (1e-4, 1e4),
              "variance_adu2": (0.0, 1e10)}
SCALAR_RANGES = {"baseline": (-1e6, 1e6), "sensitivity": (1e-4, 1e4), "em_gain": (1.0, 1e4)}


@dataclasses.dataclass(frozen=True)
class CameraMaps:
    """Per-pixel camera model; the three arrays share one shape.

    Attributes
    ----------
    offset_adu : ndarray
        Offset (dark level), ADU.
    adu_per_photon : ndarray
        ADU per detected photon (em_gain · QE / sensitivity), > 0.
    variance_adu2 : ndarray
        Read-noise variance, ADU², >= 0.

    Examples
    --------
    >>> import numpy as np
    >>> from psflut.camera import CameraMaps
    >>> cam = CameraMaps.uniform((2, 2), offset_adu=100.0, adu_per_photon=2.0,
    ...                          variance_adu2=4.0)
    >>> float(cam.photons(np.full((2, 2), 120.0))[0, 0])
    10.0
    >>> float(cam.read_variance_photons2[0, 0])
    1.0
    """

    offset_adu: np.ndarray
    adu_per_photon: np.ndarray
    variance_adu2: np.ndarray

    def __post_init__(self):
        arrays = []
        for name in ("offset_adu", "adu_per_photon", "variance_adu2"):
            try:
                arr = np.asarray(getattr(self, name), float)
            except (TypeError, ValueError):
                raise InputError(f"camera {name} must be numeric") from None
            if not np.all(np.isfinite(arr)):
                raise InputError(f"camera {name} must be finite")
            arrays.append(arr)
        try:
            arrays = np.broadcast_arrays(*arrays)
        except ValueError:
            raise InputError("camera offset_adu, adu_per_photon and variance_adu2 must have "
                             "one shape, got " + ", ".join(str(a.shape) for a in arrays)) \
                from None
        if np.any(arrays[1] <= 0) or np.any(arrays[2] < 0):
            raise InputError("camera adu_per_photon must be > 0 and variance_adu2 >= 0")
        for (name, (low, high)), arr in zip(MAP_RANGES.items(), arrays):
            if arr.size and not (low <= arr.min() and arr.max() <= high):
                raise InputError(f"camera {name} spans {arr.min():g} .. {arr.max():g}, outside "
                                 f"the plausible {low:g} .. {high:g} (a unit mistake?)")
        for name, arr in zip(("offset_adu", "adu_per_photon", "variance_adu2"), arrays):
            arr.flags.writeable = False  # views (broadcasts) of the caller's arrays
            object.__setattr__(self, name, arr)

    @classmethod
    def _checked(cls, offset_adu, adu_per_photon, variance_adu2, read_variance_photons2):
        """Maps made from maps already checked (cut-outs, broadcasts), with their read
        variance: no second pass of checks and divisions over every ROI pixel."""
        maps = object.__new__(cls)
        for name, arr in zip(("offset_adu", "adu_per_photon", "variance_adu2"),
                             (offset_adu, adu_per_photon, variance_adu2)):
            object.__setattr__(maps, name, arr)
        maps.__dict__["read_variance_photons2"] = read_variance_photons2  # the cache
        return maps

    @classmethod
    def uniform(cls, shape, offset_adu: float = 0.0, adu_per_photon: float = 1.0,
                variance_adu2: float = 0.0) -> "CameraMaps":
        """Constant maps of ``shape`` (the default is an ideal camera: ADU = photons)."""
        return cls(np.full(shape, float(offset_adu)), np.full(shape, float(adu_per_photon)),
                   np.full(shape, float(variance_adu2)))

    @classmethod
    def coerce(cls, camera, shape) -> "CameraMaps":
        """``camera`` (a CameraMaps, or a mapping of its field names to scalars or arrays
        of 2 or more dimensions) broadcast to ``shape``; one-line errors."""
        if isinstance(camera, CameraMaps):
            maps = camera
        elif isinstance(camera, Mapping):
            known = [f.name for f in dataclasses.fields(cls)]
            unknown = sorted(set(camera) - set(known))
            if unknown:
                raise InputError(f"camera: unknown key(s) {', '.join(unknown)}; known: "
                                 f"{', '.join(known)}")
            maps = cls(camera.get("offset_adu", 0.0), camera.get("adu_per_photon", 1.0),
                       camera.get("variance_adu2", 0.0))
        else:
            raise InputError(f"camera must be a CameraMaps or a mapping of offset_adu, "
                             f"adu_per_photon, variance_adu2; got {type(camera).__name__}")
        try:
            if maps.offset_adu.ndim == 1:  # a row would broadcast along columns silently
                raise ValueError
            return cls._checked(*(np.broadcast_to(a, shape) for a in (
                *maps.arrays(), maps.read_variance_photons2)))
        except ValueError:
            raise InputError(f"camera maps of shape {maps.shape} do not fit data of shape "
                             f"{tuple(shape)}") from None

    @property
    def shape(self) -> tuple:
        return self.offset_adu.shape

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(offset_adu, adu_per_photon, variance_adu2)."""
        return self.offset_adu, self.adu_per_photon, self.variance_adu2

    def photons(self, adu) -> np.ndarray:
        """ADU → photons: (ADU − offset) / (ADU per photon)."""
        return (np.asarray(adu, float) - self.offset_adu) / self.adu_per_photon

    def adu(self, photons) -> np.ndarray:
        """Photons → expected ADU (the inverse of :meth:`photons`, without read noise)."""
        return np.asarray(photons, float) * self.adu_per_photon + self.offset_adu

    @functools.cached_property
    def read_variance_photons2(self) -> np.ndarray:
        """Read-noise variance in photons², var / (ADU per photon)²: the term the fitter
        adds to data and model (computed once per maps)."""
        return self.variance_adu2 / self.adu_per_photon ** 2

    def cutouts(self, rows, cols, roi: int) -> "CameraMaps":
        """(k, roi, roi) maps of the ROIs centred on pixels ``rows``, ``cols`` of 2-D maps."""
        return CameraMaps._checked(*(cut_out(a, rows, cols, roi) for a in (
            *self.arrays(), self.read_variance_photons2)))

    def concatenate(self, others) -> "CameraMaps":
        """Stacks of ROI maps joined along the first axis (self first)."""
        parts = [self, *others]
        return CameraMaps(*(np.concatenate([p.arrays()[i] for p in parts]) for i in range(3)))


@dataclasses.dataclass(frozen=True)
class Camera:
    """Camera calibration as a user writes it (Picasso's names and units).

    Parameters
    ----------
    baseline : float
        Offset added by the camera, ADU (used where no ``offset`` map is given).
    sensitivity : float
        Electrons per ADU (> 0; used where no ``adu_per_electron`` map is given).
    em_gain : float
        Electron-multiplying gain (1 for sCMOS and CCD cameras).
    quantum_efficiency : float
        Electrons per photon, in (0, 1].
    offset, variance, adu_per_electron : str, optional
        Paths of per-pixel maps (.npy, or HDF5 with a dataset of the key's name),
        relative to the camera file: offset in ADU, read-noise variance in ADU², ADU per
        electron (the inverse of ``sensitivity``).
    source : str
        Where the configuration came from (error messages; not hashed).

    Examples
    --------
    >>> from psflut.camera import Camera
    >>> maps = Camera(baseline=100, sensitivity=0.5, quantum_efficiency=0.8).maps((4, 4))
    >>> float(maps.photons(116.0)[0, 0])  # (116 − 100) · 0.5 / 0.8
    10.0
    """

    baseline: float = 0.0
    sensitivity: float = 1.0
    em_gain: float = 1.0
    quantum_efficiency: float = 1.0
    offset: str | None = None
    variance: str | None = None
    adu_per_electron: str | None = None
    source: str = dataclasses.field(default="camera", compare=False)

    def __post_init__(self):
        for name, (low, high) in SCALAR_RANGES.items():
            v = getattr(self, name)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) \
                    and not low <= v <= high:
                raise ConfigError(f"{self.source}: {name} = {v:g} is outside the plausible "
                                  f"range {low:g} .. {high:g}")
        for name, lo, strict in (("baseline", -math.inf, False), ("sensitivity", 0.0, True),
                                 ("em_gain", 1.0, False), ("quantum_efficiency", 0.0, True)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"{self.source}: {name} must be a finite number, got {v!r}")
            if (v <= lo) if strict else (v < lo):
                raise ConfigError(f"{self.source}: {name} must be {'>' if strict else '>='} "
                                  f"{lo:g}, got {v!r}")
        if self.quantum_efficiency > 1.0:
            raise ConfigError(f"{self.source}: quantum_efficiency must be <= 1 (electrons per "
                              f"photon), got {self.quantum_efficiency!r}")
        for key in MAP_KEYS:
            v = getattr(self, key)
            if v is not None and not isinstance(v, str):
                raise ConfigError(f"{self.source}: {key} must be a file path (string)")

    @classmethod
    def from_toml(cls, path) -> "Camera":
        """Read a ``[camera]`` TOML file; unknown keys are an error naming the file."""
        data = read_toml(path)
        if set(data) != {"camera"} or not isinstance(data["camera"], dict):
            raise ConfigError(f"{path}: expected exactly one [camera] section")
        return cls.from_dict(data["camera"], source=str(path))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "camera") -> "Camera":
        """Build from a mapping of field names; map paths are relative to ``source``."""
        if "gain" in data:
            raise ConfigError(f"{source}: 'gain' is ambiguous; name the map "
                              "adu_per_electron (ADU per electron, the inverse of "
                              "sensitivity)")
        reject_unknown(data, cls.keys(), source, "camera", _UNITS_HINT)
        base = Path(source).parent if source != "camera" else Path(".")
        kw = dict(data)
        for key in MAP_KEYS:
            if isinstance(kw.get(key), str):
                p = Path(kw[key])
                kw[key] = str(p if p.is_absolute() else base / p)
        return cls(source=source, **kw)

    @classmethod
    def keys(cls) -> list[str]:
        """The keys of a ``[camera]`` section."""
        return [f.name for f in dataclasses.fields(cls) if f.name != "source"]

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.keys()}

    def to_toml_text(self) -> str:
        """The ``[camera]`` section (map paths as stored, absolute after :meth:`from_dict`)."""
        lines = ["[camera]"]
        for k, v in self.to_dict().items():
            if v is not None:
                lines.append(f"{k} = {json.dumps(v)}")
        return "\n".join(lines) + "\n"

    def map_paths(self) -> list[Path]:
        """Paths of the map files this camera names."""
        return [Path(getattr(self, k)) for k in MAP_KEYS if getattr(self, k)]

    def sha256(self) -> str:
        """Hash of the configuration and the bytes of every map file it names."""
        h = hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode())
        for p in self.map_paths():
            h.update(p.read_bytes())
        return h.hexdigest()

    def maps(self, shape: tuple[int, int]) -> CameraMaps:
        """The per-pixel model for frames of ``shape`` (height, width).

        Every map file must have exactly this shape; scalars become constant maps.
        """
        offset = np.full(shape, float(self.baseline))
        adu_per_e = np.full(shape, 1.0 / self.sensitivity)
        variance = np.zeros(shape)
        if self.offset:
            offset = _read_map(self.offset, "offset", shape)
        if self.adu_per_electron:
            adu_per_e = _read_map(self.adu_per_electron, "adu_per_electron", shape)
        if self.variance:
            variance = _read_map(self.variance, "variance", shape)
        if np.any(adu_per_e <= 0) or np.any(variance < 0):
            raise InputError(f"{self.source}: adu_per_electron must be > 0 and variance >= 0 "
                             "everywhere (ADU per electron, ADU²)")
        return CameraMaps(offset, adu_per_e * self.em_gain * self.quantum_efficiency,
                          variance)


def _check_map(p, key, found, dtype, shape) -> None:
    if tuple(found) != tuple(shape):
        raise InputError(f"{p}: camera {key} map has shape {tuple(found)}, the movie's "
                         f"frames are {tuple(shape)}")
    if dtype.kind not in "iuf":
        raise InputError(f"{p}: camera {key} map must hold real numbers, got {dtype}")


def _read_map(path: str, key: str, shape) -> np.ndarray:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: camera {key} map not found")
    try:
        if p.suffix == ".npy":
            arr = np.load(p, mmap_mode="r", allow_pickle=False)
            _check_map(p, key, arr.shape, arr.dtype, shape)
        else:
            with read_hdf5(p) as f:
                if key not in f or not isinstance(f[key], h5py.Dataset):
                    raise InputError(f"{p}: no dataset {key!r} ({MAP_KEYS[key]})")
                ds = f[key]
                if h5py.check_enum_dtype(ds.dtype) is not None:
                    raise InputError(f"{p}: camera {key} map must be numbers, not an "
                                     "enumeration")
                _check_map(p, key, ds.shape, ds.dtype, shape)  # before reading it
                arr = ds[()]
        arr = np.asarray(arr, dtype=float)
    except InputError:
        raise
    except (OSError, RuntimeError, ValueError, TypeError) as exc:
        raise InputError(f"{p}: cannot read the camera {key} map ({exc})") from None
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{p}: camera {key} map has NaN or inf values")
    return arr
