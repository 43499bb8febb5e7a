"""The camera: ADU to photons, and the read noise the fitter models.

Names and units follow Picasso: ``baseline`` (ADU), ``sensitivity`` (electrons per ADU),
``em_gain`` and ``quantum_efficiency``; photons = (ADU − baseline) · sensitivity /
(em_gain · QE). An sCMOS camera may add per-pixel maps ``offset`` (ADU), ``variance``
(read-noise variance, ADU²) and ``gain`` (**ADU per electron: the inverse of
sensitivity**), each from a .npy file or an HDF5 file holding a dataset of that name.
Scalars become constant maps, so there is one noise-model path: photons = (ADU − offset)
/ (gain · QE) with ``gain`` = em_gain / sensitivity where no map is given, and the
fitter adds variance / (gain · QE)² to data and model (physics of the sCMOS Poisson
approximation; EMCCD excess noise is not modelled).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .errors import ConfigError, InputError
from .optics import read_toml

__all__ = ["Camera", "MAP_KEYS"]

#: Per-pixel maps and their units.
MAP_KEYS = {"offset": "ADU", "variance": "ADU²", "gain": "ADU per electron"}
_MAX_MAP_PIXELS = 2 ** 26  # 8192 x 8192: larger maps are refused before reading


@dataclasses.dataclass(frozen=True)
class Camera:
    """Camera calibration (Picasso's names and units).

    Parameters
    ----------
    baseline : float
        Offset added by the camera, ADU (used where no ``offset`` map is given).
    sensitivity : float
        Electrons per ADU (> 0; used where no ``gain`` map is given).
    em_gain : float
        Electron-multiplying gain (1 for sCMOS and CCD cameras).
    quantum_efficiency : float
        Electrons per photon, in (0, 1].
    offset, variance, gain : str, optional
        Paths of per-pixel maps (.npy, or HDF5 with a dataset of the key's name),
        relative to the camera file: offset in ADU, read-noise variance in ADU², gain in
        ADU per electron (the inverse of ``sensitivity``).
    source : str
        Where the configuration came from (error messages; not hashed).
    """

    baseline: float = 0.0
    sensitivity: float = 1.0
    em_gain: float = 1.0
    quantum_efficiency: float = 1.0
    offset: str | None = None
    variance: str | None = None
    gain: str | None = None
    source: str = dataclasses.field(default="camera", compare=False)

    def __post_init__(self):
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
        known = [f.name for f in dataclasses.fields(cls) if f.name != "source"]
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ConfigError(f"{source}: unknown camera key(s) {', '.join(unknown)}; known: "
                              f"{', '.join(known)} (units: baseline ADU, sensitivity "
                              "electrons/ADU, offset ADU, variance ADU², gain ADU/electron)")
        base = Path(source).parent if source != "camera" else Path(".")
        kw = dict(data)
        for key in MAP_KEYS:
            if isinstance(kw.get(key), str):
                p = Path(kw[key])
                kw[key] = str(p if p.is_absolute() else base / p)
        return cls(source=source, **kw)

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if f.name != "source"}

    def sha256(self) -> str:
        """Hash of the configuration and the bytes of every map file it names."""
        h = hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode())
        for key in MAP_KEYS:
            if getattr(self, key):
                h.update(Path(getattr(self, key)).read_bytes())
        return h.hexdigest()

    def maps(self, shape: tuple[int, int]) -> dict[str, np.ndarray]:
        """Per-pixel ``offset`` (ADU), ``gain`` (ADU per photon) and ``variance`` (ADU²).

        Parameters
        ----------
        shape : (height, width)
            The movie's frame shape; every map file must have exactly this shape.

        Returns
        -------
        dict of (height, width) float64 arrays, the fitter's ``camera`` convention
        (photons = (ADU − offset) / gain).
        """
        out = {"offset": np.full(shape, float(self.baseline)),
               "gain": np.full(shape, self.em_gain / self.sensitivity),
               "variance": np.zeros(shape)}
        for key in MAP_KEYS:
            if getattr(self, key):
                out[key] = _read_map(getattr(self, key), key, shape)
        if np.any(out["gain"] <= 0) or np.any(out["variance"] < 0):
            raise InputError(f"{self.source}: gain must be > 0 and variance >= 0 everywhere "
                             "(gain is ADU per electron, variance ADU²)")
        out["gain"] = out["gain"] * self.quantum_efficiency
        return out


def _read_map(path: str, key: str, shape) -> np.ndarray:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: camera {key} map not found")
    try:
        if p.suffix == ".npy":
            arr = np.load(p, mmap_mode="r", allow_pickle=False)
        else:
            import h5py
            with h5py.File(p, "r") as f:
                if key not in f or not isinstance(f[key], h5py.Dataset):
                    raise InputError(f"{p}: no dataset {key!r} ({MAP_KEYS[key]})")
                ds = f[key]
                if ds.size > _MAX_MAP_PIXELS:
                    raise InputError(f"{p}: {key} map of {ds.shape} is too large")
                arr = ds[()]
    except (OSError, ValueError) as exc:
        raise InputError(f"{p}: cannot read the camera {key} map ({exc})") from None
    if arr.shape != tuple(shape):
        raise InputError(f"{p}: camera {key} map has shape {arr.shape}, the movie's frames "
                         f"are {tuple(shape)}")
    arr = np.asarray(arr, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{p}: camera {key} map has NaN or inf values")
    return arr
