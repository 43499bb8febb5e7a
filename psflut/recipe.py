"""Table recipes: the optics plus the table grid, one typed TOML file.

A recipe has two sections, ``[optics]`` (:class:`psflut.optics.OpticalSystem`) and
``[table]`` (:class:`TableConfig`). Unknown keys or sections are rejected; the canonical
JSON of both is hashed into every table built from it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from numbers import Integral, Real
from pathlib import Path
from typing import Any, Mapping

from ._toml import read_toml, reject_unknown, section, toml_value
from .errors import ConfigError
from .layouts import LAYOUTS
from .optics import RECIPE_SECTIONS, OpticalSystem
from .pupil import AXIAL_TERMS
from .recipes import read_recipe

__all__ = ["TableConfig", "Recipe", "choose_resolution", "RESOLUTION_KEYS"]

#: Table keys chosen from the optics when a recipe leaves them out (docs/tables.md,
#: "Resolution from the optics").
RESOLUTION_KEYS = ("nodes_per_px", "subsamples_per_node", "defocus_step_nm")
#: Largest spline node spacing, in units of λ/NA: the cubic spline's error falls as
#: (spacing·NA/λ)⁴; 0.06 gives the paper's s = 2 at NA 0.7, λ 680 nm, 108 nm pixels.
NODE_SPACING_PER_LAMBDA_NA = 0.06
#: Largest pixel-integration sub-sample spacing, in units of λ/NA (9 nm at the default).
SUBSAMPLE_SPACING_PER_LAMBDA_NA = 0.0095
#: Largest defocus node spacing, in units of the depth of field λ / (n3 (1 − cos θ3,max)).
DEFOCUS_STEP_PER_DEPTH_OF_FIELD = 0.025
#: Defocus steps the rule picks from (nm), largest first.
_NICE_STEPS_NM = (200.0, 100.0, 50.0, 25.0, 20.0, 10.0, 5.0, 2.5, 2.0, 1.0)


#: Integer table keys and their accepted ranges (upper bounds keep a recipe from asking
#: for more memory than any machine has; the build also checks its memory estimate).
INTEGER_RANGES = {"roi_max_px": (1, 255), "nodes_per_px": (1, 32),
                  "subsamples_per_node": (1, 64), "margin_nodes": (3, 16)}
#: Plausible ranges of the real table keys (inclusive): beyond them a table is a typo
#: (1e300 px, 1e-300°), refused with one line before any size is computed.
REAL_RANGES = {"emitter_max_px": (1e-3, 64.0), "defocus_min_nm": (-1e5, 1e5),
               "defocus_max_nm": (-1e5, 1e5), "defocus_step_nm": (0.1, 1e4),
               "theta_step_deg": (0.5, 90.0), "phi_step_deg": (0.5, 180.0)}

_UNITS = {
    "layout": "dipole-basis (exact for every orientation) or orientation-grid",
    "axial_term": "exact or hinterer2022 (the published code's axial term)",
    "roi_max_px": "odd ROI size for which emitter_max_px holds, px",
    "emitter_max_px": "emitter anywhere within ± this of the central pixel centre, px",
    "nodes_per_px": "spline nodes per pixel, s",
    "defocus_min_nm": "smallest usable defocus, nm",
    "defocus_max_nm": "largest usable defocus, nm",
    "defocus_step_nm": "defocus node spacing, nm",
    "subsamples_per_node": "pixel-integration sub-samples per node spacing, q "
                           "(s*q per pixel and axis)",
    "margin_nodes": "stored nodes beyond the usable range on every side (>= 3)",
    "theta_step_deg": "orientation-grid θ node spacing, degrees (divides 90)",
    "phi_step_deg": "orientation-grid φ node spacing, degrees (divides 180)",
}


@dataclasses.dataclass(frozen=True)
class TableConfig:
    """The table grid and layout (the ``[table]`` section of a recipe).

    Parameters
    ----------
    layout : {"dipole-basis", "orientation-grid"}
    axial_term : {"exact", "hinterer2022"}
    roi_max_px : int
        The (odd) ROI size, pixels, for which ``emitter_max_px`` holds.
    emitter_max_px : float
        Usable emitter offsets from the central pixel centre, ± pixels, for a ROI of
        ``roi_max_px``. The table's usable half-width is
        ``U = (roi_max_px - 1)/2 + emitter_max_px`` pixels; a ROI of R pixels allows
        offsets up to ``U - (R - 1)/2`` (larger for smaller ROIs).
    nodes_per_px : int, optional
        Spline nodes per pixel (s).
    defocus_min_nm, defocus_max_nm, defocus_step_nm : float
        Usable defocus range and node spacing, nm; the range must be a whole number of
        steps.
    subsamples_per_node : int, optional
        Pixel-integration sub-samples per node spacing (q); a pixel integral uses
        ``s*q`` sub-samples per axis.

    ``nodes_per_px``, ``subsamples_per_node`` and ``defocus_step_nm`` left as None are
    chosen from the optics by :class:`Recipe` (:func:`choose_resolution`).
    margin_nodes : int
        Nodes stored beyond the usable range on every side of every axis (>= 3), so the
        spline's boundary never touches usable values.
    theta_step_deg, phi_step_deg : float
        Orientation-grid node spacing, degrees; θ covers [0°, 90°], φ [0°, 360°). Unused
        by the dipole basis.
    """

    layout: str = "dipole-basis"
    axial_term: str = "exact"
    roi_max_px: int = 17
    emitter_max_px: float = 1.5
    nodes_per_px: int | None = None
    defocus_min_nm: float = -600.0
    defocus_max_nm: float = 600.0
    defocus_step_nm: float | None = None
    subsamples_per_node: int | None = None
    margin_nodes: int = 3
    theta_step_deg: float = 5.0
    phi_step_deg: float = 10.0

    def __post_init__(self) -> None:
        if self.layout not in LAYOUTS:
            raise ConfigError(f"table: layout must be one of {', '.join(LAYOUTS)}, "
                              f"got {self.layout!r}")
        if self.axial_term not in AXIAL_TERMS:
            raise ConfigError(f"table: axial_term must be one of {', '.join(AXIAL_TERMS)}, "
                              f"got {self.axial_term!r}")
        for name, (low, high) in INTEGER_RANGES.items():
            value = getattr(self, name)
            if value is None and name in RESOLUTION_KEYS:
                continue
            if isinstance(value, bool) or not isinstance(value, Integral) or \
                    not low <= value <= high:
                raise ConfigError(f"table: {name} must be an integer in {low}..{high}, "
                                  f"got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.roi_max_px % 2 == 0:
            raise ConfigError(f"table: roi_max_px must be odd, got {self.roi_max_px}")
        for name in ("emitter_max_px", "defocus_min_nm", "defocus_max_nm", "defocus_step_nm",
                     "theta_step_deg", "phi_step_deg"):
            value = getattr(self, name)
            if value is None and name in RESOLUTION_KEYS:
                continue
            if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(value):
                raise ConfigError(f"table: {name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        for name in ("emitter_max_px", "defocus_step_nm", "theta_step_deg", "phi_step_deg"):
            if getattr(self, name) is not None and getattr(self, name) <= 0:
                raise ConfigError(f"table: {name} must be > 0, got {getattr(self, name)}")
        for name, (low, high) in REAL_RANGES.items():
            value = getattr(self, name)
            if value is not None and not low <= value <= high:
                raise ConfigError(f"table: {name} = {value:g} is outside the plausible range "
                                  f"{low:g} .. {high:g}")
        if self.defocus_max_nm <= self.defocus_min_nm:
            raise ConfigError(f"table: defocus_max_nm ({self.defocus_max_nm}) must exceed "
                              f"defocus_min_nm ({self.defocus_min_nm})")
        if self.defocus_step_nm is not None:
            _whole("defocus range / defocus_step_nm",
                   (self.defocus_max_nm - self.defocus_min_nm) / self.defocus_step_nm)
        _whole("90 / theta_step_deg", 90.0 / self.theta_step_deg)
        _whole("180 / phi_step_deg", 180.0 / self.phi_step_deg)

    @property
    def resolved(self) -> bool:
        """True when every resolution key has a value (see :class:`Recipe`)."""
        return all(getattr(self, k) is not None for k in RESOLUTION_KEYS)

    @property
    def usable_half_width_px(self) -> float:
        """U: usable |pixel − emitter| offset along x and y, pixels."""
        return (self.roi_max_px - 1) / 2.0 + self.emitter_max_px

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "table") -> "TableConfig":
        """Build from a mapping; unknown keys are an error naming ``source``."""
        reject_unknown(data, [f.name for f in dataclasses.fields(cls)], source, "table")
        try:
            return cls(**data)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    def to_toml_text(self) -> str:
        """The ``[table]`` section as commented TOML text."""
        lines = ["[table]"]
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            text = f'"{value}"' if isinstance(value, str) else toml_value(value)
            lines.append(f"{f.name} = {text}  # {_UNITS[f.name]}")
        return "\n".join(lines) + "\n"


def choose_resolution(optics: OpticalSystem, defocus_min_nm: float = -600.0,
                      defocus_max_nm: float = 600.0) -> dict[str, Any]:
    """Table resolution from λ/NA, the pixel size and the depth of field.

    The rule of docs/tables.md ("Resolution from the optics"): spline nodes at most
    0.06·λ/NA apart, pixel-integration sub-samples at most 0.0095·λ/NA apart and
    defocus nodes at most 0.025 of the depth of field λ / (n3 (1 − cos θ3,max)), the
    largest of 200, 100, 50, 25, 20, 10, 5, … nm that divides the defocus range.

    Returns
    -------
    dict
        ``nodes_per_px``, ``subsamples_per_node``, ``defocus_step_nm``.

    Examples
    --------
    >>> from psflut import OpticalSystem
    >>> choose_resolution(OpticalSystem())
    {'nodes_per_px': 2, 'subsamples_per_node': 6, 'defocus_step_nm': 50.0}
    """
    scale = optics.wavelength_nm / optics.na
    pixel = optics.pixel_size_nm
    s = max(1, math.ceil(pixel / (NODE_SPACING_PER_LAMBDA_NA * scale) - 1e-9))
    q = max(1, math.ceil(pixel / (s * SUBSAMPLE_SPACING_PER_LAMBDA_NA * scale) - 1e-9))
    cos_max = math.sqrt(1.0 - (optics.na / optics.n_immersion) ** 2)
    depth_of_field = optics.wavelength_nm / (optics.n_immersion * (1.0 - cos_max))
    target = DEFOCUS_STEP_PER_DEPTH_OF_FIELD * depth_of_field
    span = defocus_max_nm - defocus_min_nm
    step = None
    for nice in _NICE_STEPS_NM:
        if nice <= target and abs(span / nice - round(span / nice)) < 1e-9 * max(1.0, span):
            step = nice
            break
    if step is None:
        step = span / math.ceil(span / target)
    return {"nodes_per_px": min(s, INTEGER_RANGES["nodes_per_px"][1]),
            "subsamples_per_node": min(q, INTEGER_RANGES["subsamples_per_node"][1]),
            "defocus_step_nm": float(step)}


def _whole(what: str, ratio: float) -> None:
    if abs(ratio - round(ratio)) > 1e-9 * max(1.0, abs(ratio)) or round(ratio) < 1:
        raise ConfigError(f"table: {what} must be a whole number, got {ratio:g}")


@dataclasses.dataclass(frozen=True)
class Recipe:
    """Everything a table is built from: optics and table grid.

    Examples
    --------
    >>> from psflut.recipe import Recipe
    >>> r = Recipe()
    >>> r.table.nodes_per_px, r.optics.na
    (2, 0.7)
    >>> Recipe.from_toml_text(r.to_toml_text()) == r
    True
    """

    optics: OpticalSystem = dataclasses.field(default_factory=OpticalSystem)
    table: TableConfig = dataclasses.field(default_factory=TableConfig)

    def __post_init__(self) -> None:
        if not self.table.resolved:
            chosen = choose_resolution(self.optics, self.table.defocus_min_nm,
                                       self.table.defocus_max_nm)
            changes = {k: v for k, v in chosen.items() if getattr(self.table, k) is None}
            object.__setattr__(self, "table", dataclasses.replace(self.table, **changes))

    @classmethod
    def from_toml(cls, path: str | Path) -> "Recipe":
        """Read a recipe file, or a built-in recipe by name (``default``,
        ``tirf-na149-oil``, …: :mod:`psflut.recipes`); errors name the file and the key."""
        return cls._from_data(*read_recipe(path))

    @classmethod
    def from_toml_text(cls, text: str, source: str = "recipe") -> "Recipe":
        """Parse recipe TOML text (errors name ``source``)."""
        return cls._from_data(read_toml(source, text=text), source)

    @classmethod
    def _from_data(cls, data, path) -> "Recipe":
        optics = OpticalSystem.from_dict(section(data, "optics", path, RECIPE_SECTIONS),
                                         source=str(path))
        table = TableConfig.from_dict(section(data, "table", path, RECIPE_SECTIONS),
                                      source=str(path))
        return cls(optics, table)

    def to_toml_text(self) -> str:
        """Both sections as TOML text (round-trips through :meth:`from_toml_text`)."""
        return self.optics.to_toml_text() + "\n" + self.table.to_toml_text()

    def replace_table(self, **changes: Any) -> "Recipe":
        """A copy with some table fields changed (validated again)."""
        return Recipe(self.optics, dataclasses.replace(self.table, **changes))

    def canonical_json(self) -> str:
        """Canonical JSON of optics and table config (sorted keys)."""
        return json.dumps({"optics": self.optics.to_dict(), "table": self.table.to_dict()},
                          sort_keys=True, separators=(",", ":"))

    def sha256(self) -> str:
        """SHA-256 hex digest of :meth:`canonical_json`."""
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()
