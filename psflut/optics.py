"""The optical system: one frozen dataclass, the single source of defaults.

Every number of docs/physics.md §1 that affects image formation is a field of
:class:`OpticalSystem`; nothing downstream hard-codes optics. Its canonical JSON
(sorted keys, full float precision) is what table metadata hashes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from numbers import Integral, Real
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

from ._toml import reject_unknown, section, toml_value
from .errors import ConfigError
from .recipes import read_recipe

__all__ = ["OpticalSystem", "RECIPE_SECTIONS", "MAX_PUPIL_SAMPLES", "default_pupil_samples"]

#: Plausible ranges of the optics' numbers (inclusive): anything outside is a typo or a
#: unit mistake, refused with one line (docs/tables.md, "Plausibility bounds").
PLAUSIBLE = {"wavelength_nm": (200.0, 2000.0), "na": (0.05, 1.7),
             "n_sample": (1.0, 2.5), "n_intermediate": (1.0, 2.5), "n_immersion": (1.0, 2.5),
             "pixel_size_nm": (10.0, 1000.0), "d_intermediate_nm": (0.0, 1e6),
             "z_dipole_nm": (0.0, 1e6)}
#: Highest Noll index (radial order 10): its radial polynomial is exact to 1e-12 in
#: float64 (tests/test_hostile.py, against exact rational arithmetic); far beyond it the
#: alternating factorial sums cancel into noise.
MAX_NOLL = 66
#: Largest |Zernike coefficient|, rad RMS (3 waves: no objective is that aberrated).
MAX_ZERNIKE_RAD = 20.0

#: Finest pupil sampling accepted (the direct model holds 6 complex fields of this
#: size squared: 0.4 GB at 2049).
MAX_PUPIL_SAMPLES = 2049

#: Top-level sections a recipe TOML may hold. ``optics`` is read here; ``table``
#: belongs to the table builder and is ignored by :meth:`OpticalSystem.from_toml`.
RECIPE_SECTIONS = ("optics", "table")


#: Default pupil sampling by sin θ3 at the pupil edge (NA / n_immersion): the defocus
#: phase steepens towards the rim, so wide apertures need finer pupils. Measured in
#: docs/physics.md §5 (PSF against a 4x finer pupil, |d| <= 500 nm).
PUPIL_SAMPLES_BY_APERTURE = ((0.75, 129), (0.85, 193), (1.0, 385))


def default_pupil_samples(na: float, n_immersion: float) -> int:
    """Pupil samples chosen from the aperture when a recipe does not set them.

    >>> default_pupil_samples(0.7, 1.0), default_pupil_samples(1.45, 1.518)
    (129, 385)
    """
    aperture = na / n_immersion
    for limit, samples in PUPIL_SAMPLES_BY_APERTURE:
        if aperture <= limit:
            return samples
    return PUPIL_SAMPLES_BY_APERTURE[-1][1]


def _default_zernike() -> Mapping[int, float]:
    # Z6 (vertical astigmatism) 0.7 rad RMS ~ 0.11 lambda ~ 75 nm at 680 nm (paper).
    return {6: 0.7}


@dataclasses.dataclass(frozen=True)
class OpticalSystem:
    """Objective, sample stack, camera pixel and aberrations (docs/physics.md §1).

    Parameters
    ----------
    wavelength_nm : float
        Emission wavelength in vacuum, nm.
    na : float
        Numerical aperture of the objective: below ``n_immersion`` and, where an
        intermediate layer is present (``d_intermediate_nm > 0``), at most
        ``n_intermediate``. It may exceed ``n_sample``: rays beyond the sample's critical
        angle collect the dipole's evanescent near field (supercritical-angle
        fluorescence, docs/physics.md §3).
    n_sample : float
        Refractive index of the medium holding the dipole (medium 1).
    n_intermediate : float
        Refractive index of the intermediate layer (medium 2).
    d_intermediate_nm : float
        Thickness of the intermediate layer, nm; 0 means no layer.
    n_immersion : float
        Refractive index of the immersion medium (medium 3; 1.0 for air).
    z_dipole_nm : float
        Distance of the dipole from the sample/intermediate interface, nm (>= 0).
    pixel_size_nm : float
        Camera pixel size in object space, nm.
    pupil_samples : int, optional
        Pupil samples across the pupil diameter (odd, 15 … 2049). By default chosen
        from NA / n_immersion by :func:`default_pupil_samples` (129 up to 0.75, 193 up
        to 0.85, 385 above).
    zernike : mapping of int to float
        Noll index -> RMS-normalised Zernike coefficient in radians of pupil phase.
        Noll 1 (piston) and 4 (defocus, its own parameter) are rejected; tilt
        (2, 3) is allowed but shifts the image, position is a separate parameter.

    Examples
    --------
    >>> from psflut import OpticalSystem
    >>> OpticalSystem().na
    0.7
    >>> OpticalSystem(zernike={}).zernike
    mappingproxy({})
    """

    wavelength_nm: float = 680.0
    na: float = 0.7
    n_sample: float = 1.33
    n_intermediate: float = 1.46
    d_intermediate_nm: float = 0.0
    n_immersion: float = 1.0
    z_dipole_nm: float = 0.0
    pixel_size_nm: float = 108.0
    pupil_samples: int | None = None
    zernike: Mapping[int, float] = dataclasses.field(default_factory=_default_zernike)

    def __post_init__(self) -> None:
        for name in ("wavelength_nm", "na", "n_sample", "n_intermediate", "n_immersion",
                     "pixel_size_nm"):
            _check_real(name, getattr(self, name), positive=True)
        for name in ("d_intermediate_nm", "z_dipole_nm"):
            _check_real(name, getattr(self, name), positive=False)
            if getattr(self, name) < 0:
                raise ConfigError(f"optics: {name} must be >= 0, got {getattr(self, name)}")
        if self.na >= self.n_immersion:
            raise ConfigError(
                f"optics: na ({self.na}) must be below n_immersion ({self.n_immersion})")
        if self.d_intermediate_nm > 0 and self.na > self.n_intermediate:
            raise ConfigError(
                f"optics: na ({self.na}) must not exceed n_intermediate "
                f"({self.n_intermediate}) when d_intermediate_nm > 0 (light beyond it only "
                "tunnels through the layer); set d_intermediate_nm = 0 if there is no layer")
        for name, (low, high) in PLAUSIBLE.items():
            if not low <= getattr(self, name) <= high:
                raise ConfigError(f"optics: {name} = {getattr(self, name):g} is outside the "
                                  f"plausible range {low:g} .. {high:g}")
        ps = self.pupil_samples
        # Remembered so that replace(na=...) chooses the sampling afresh.
        object.__setattr__(self, "_pupil_samples_chosen", ps is None)
        if ps is None:
            ps = default_pupil_samples(self.na, self.n_immersion)
        if isinstance(ps, bool) or not isinstance(ps, Integral) or not \
                15 <= ps <= MAX_PUPIL_SAMPLES or ps % 2 == 0:
            raise ConfigError(f"optics: pupil_samples must be an odd integer in 15.."
                              f"{MAX_PUPIL_SAMPLES}, got {ps!r}")
        object.__setattr__(self, "pupil_samples", int(ps))
        zern = {}
        for key, value in dict(self.zernike).items():
            try:
                j = int(key)
            except (TypeError, ValueError):
                raise ConfigError(f"optics: zernike key {key!r} is not a Noll index") from None
            if j < 1 or str(j) != str(key).strip():
                raise ConfigError(f"optics: zernike key {key!r} is not a Noll index >= 1")
            if j > MAX_NOLL:
                raise ConfigError(f"optics: zernike Noll index {j} is above {MAX_NOLL} (radial "
                                  "order 10), beyond which the polynomial is not exact")
            if j in (1, 4):
                raise ConfigError(
                    f"optics: zernike Noll {j} ({'piston' if j == 1 else 'defocus'}) is not "
                    "allowed; defocus is the parameter d_nm")
            _check_real(f"zernike[{j}]", value, positive=False)
            if abs(value) > MAX_ZERNIKE_RAD:
                raise ConfigError(f"optics: zernike[{j}] = {value:g} rad is beyond "
                                  f"±{MAX_ZERNIKE_RAD:g} rad RMS (radians, not nm or waves?)")
            if value != 0.0:
                zern[j] = float(value)
        # Frozen and read-only: the dataclass is hashable through its canonical JSON.
        object.__setattr__(self, "zernike", MappingProxyType(dict(sorted(zern.items()))))
        for name in ("wavelength_nm", "na", "n_sample", "n_intermediate", "n_immersion",
                     "pixel_size_nm", "d_intermediate_nm", "z_dipole_nm"):
            object.__setattr__(self, name, float(getattr(self, name)))

    # -- identity ---------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain dict of all fields (zernike keys as strings, as in TOML and JSON)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["zernike"] = {str(k): v for k, v in self.zernike.items()}
        return out

    def canonical_json(self) -> str:
        """Canonical JSON (sorted keys, repr floats); hashed into table metadata."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def sha256(self) -> str:
        """SHA-256 hex digest of :meth:`canonical_json`."""
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()

    def __hash__(self) -> int:
        return hash(self.canonical_json())

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, OpticalSystem):
            return NotImplemented
        return self.canonical_json() == other.canonical_json()

    def replace(self, **changes: Any) -> "OpticalSystem":
        """A copy with some fields changed (validated again).

        A sampling chosen by default is chosen afresh for the new optics.
        """
        if self._pupil_samples_chosen and "pupil_samples" not in changes:
            changes["pupil_samples"] = None
        return dataclasses.replace(self, **changes)

    # -- derived quantities -----------------------------------------------------------
    @property
    def k0_per_nm(self) -> float:
        """Vacuum wavenumber 2π/λ in rad/nm."""
        return 2.0 * math.pi / self.wavelength_nm

    # -- TOML -------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "optics") -> "OpticalSystem":
        """Build from a mapping of field names; unknown keys are an error naming ``source``."""
        reject_unknown(data, sorted(f.name for f in dataclasses.fields(cls)), source, "optics")
        kwargs = dict(data)
        if "zernike" in kwargs and not isinstance(kwargs["zernike"], Mapping):
            raise ConfigError(f"{source}: zernike must be a table of Noll index = radians")
        try:
            return cls(**kwargs)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None
        except TypeError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    @classmethod
    def from_toml(cls, path: str | Path) -> "OpticalSystem":
        """Read the ``[optics]`` section of a recipe (or a bare optics TOML, or a built-in
        recipe by name: :mod:`psflut.recipes`).

        Unknown keys, in ``[optics]`` or at the top level, are rejected with an
        error naming the file.
        """
        data, path = read_recipe(path)
        if "optics" in data:
            data = section(data, "optics", path, RECIPE_SECTIONS)
        return cls.from_dict(data, source=str(path))

    def to_toml_text(self) -> str:
        """The ``[optics]`` section as TOML text (round-trips through :meth:`from_toml`)."""
        lines = ["[optics]"]
        for f in dataclasses.fields(self):
            if f.name == "zernike":
                continue
            lines.append(f"{f.name} = {toml_value(getattr(self, f.name))}")
        lines.append("")
        lines.append("[optics.zernike]  # Noll index = RMS coefficient in radians")
        for j, w in self.zernike.items():
            lines.append(f'"{j}" = {toml_value(w)}')
        return "\n".join(lines) + "\n"

    def to_toml(self, path: str | Path) -> None:
        """Write :meth:`to_toml_text` to ``path`` (overwrites)."""
        Path(path).write_text(self.to_toml_text())


def _check_real(name: str, value: Any, positive: bool) -> None:
    if isinstance(value, bool) or not isinstance(value, Real):
        raise ConfigError(f"optics: {name} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"optics: {name} must be finite, got {value!r}")
    if positive and value <= 0:
        raise ConfigError(f"optics: {name} must be > 0, got {value!r}")
