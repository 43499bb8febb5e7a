"""PSF tables: cubic B-spline banks of the pixel-integrated PSF, in HDF5.

A table is a set of spline banks on one regular grid plus a weight rule that maps an
orientation (θ, φ) to bank weights; every evaluation is ``PSF = Σ_b w_b(θ, φ) S_b(u, v, d)``
(the banks and the rule are the table's :mod:`layout <psflut.layouts>`). Grid axes:
``u = x_pixel − x_emitter`` and ``v = y_pixel − y_emitter`` in pixels with ``s`` nodes per
pixel, and defocus ``d`` in nm. Each node holds the pixel integral (``s·q`` sub-samples
per axis) of the whole-plane-normalised PSF of docs/physics.md §5.

Bounds policy
-------------
Queries outside the usable range (offsets beyond ``U`` pixels, defocus outside
``[defocus_min_nm, defocus_max_nm]``) raise :class:`psflut.errors.InputError` naming the
parameter and the range; nothing is clamped. The stored grid extends ``margin_nodes``
beyond the usable range so that boundary handling never reaches usable values.
"""

from __future__ import annotations

import dataclasses
import datetime
import fcntl
import hashlib
import math
import os
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from . import _stop
from . import recipes as _recipes
from ._checks import check_int, check_roi_size, read_only_view
from ._files import NO_ROOM, atomic_hdf5, atomic_path, cache_dir, read_hdf5, write_error
from ._kernels import _flags
from ._kernels import spline as _spline
from ._kernels import weights as _weights
from ._roi import broadcast_emitters, check_normalize, finish_roi
from ._version import __version__
from .crb import crb_from_fisher, poisson_fisher
from .direct import DirectPSF
from .errors import ConfigError, InputError, TableError
from .layouts import get_layout
from .optics import OpticalSystem
from .orientation import moment_weights
from .recipe import Recipe, TableConfig

__all__ = ["PSFTable", "TableGrid", "build_table", "build_or_open", "open_table", "table_path",
           "cached_table_path", "update_manifest", "table_nbytes", "build_nbytes",
           "TABLE_FORMAT", "TABLE_FORMAT_VERSION", "TOLERANCES",
           "MAX_TABLE_BYTES"]

TABLE_FORMAT = "psflut-table"
TABLE_FORMAT_VERSION = 1

# Extra nodes computed beyond the stored margin for the prefilter and then cropped: the
# mirror boundary condition's error decays by 2 - √3 ≈ 0.27 per node, so after 6 nodes it
# is 4e-4 of its size at the edge, before the stored margin even starts.
_PREFILTER_PAD = 6


@dataclasses.dataclass(frozen=True)
class TableGrid:
    """The stored node grid of a table.

    Node ``k`` along u (and v) is at ``u0 + k·du`` pixels, ``du = 1/s``; defocus node
    ``k`` at ``d0_nm + k·dd_nm``. Usable: ``|u|, |v| <= usable_px`` and
    ``usable_d_min_nm <= d <= usable_d_max_nm``.
    """

    nodes_per_px: int
    half_nodes: int
    d0_nm: float
    dd_nm: float
    nd: int
    usable_px: float
    usable_d_min_nm: float
    usable_d_max_nm: float

    @classmethod
    def from_config(cls, cfg: TableConfig) -> "TableGrid":
        s = cfg.nodes_per_px
        half = math.ceil(cfg.usable_half_width_px * s - 1e-9) + cfg.margin_nodes
        steps = round((cfg.defocus_max_nm - cfg.defocus_min_nm) / cfg.defocus_step_nm)
        return cls(nodes_per_px=s, half_nodes=half,
                   d0_nm=cfg.defocus_min_nm - cfg.margin_nodes * cfg.defocus_step_nm,
                   dd_nm=cfg.defocus_step_nm, nd=steps + 1 + 2 * cfg.margin_nodes,
                   usable_px=cfg.usable_half_width_px,
                   usable_d_min_nm=cfg.defocus_min_nm, usable_d_max_nm=cfg.defocus_max_nm)

    @property
    def nu(self) -> int:
        """Nodes along u (and v)."""
        return 2 * self.half_nodes + 1

    @property
    def u0(self) -> float:
        """First node along u (and v), pixels."""
        return -self.half_nodes / self.nodes_per_px

    @property
    def du(self) -> float:
        """Node spacing along u (and v), pixels."""
        return 1.0 / self.nodes_per_px

    def attrs(self) -> dict:
        """The HDF5 ``grid`` attributes: u0, du, nu, v0, dv, nv, d0, dd, nd, usable_*."""
        return {"u0": self.u0, "du": self.du, "nu": self.nu, "v0": self.u0, "dv": self.du,
                "nv": self.nu, "d0": self.d0_nm, "dd": self.dd_nm, "nd": self.nd,
                "usable_u": self.usable_px, "usable_v": self.usable_px,
                "usable_d_min": self.usable_d_min_nm, "usable_d_max": self.usable_d_max_nm}

    def max_offset_px(self, roi: int) -> float:
        """Largest usable |emitter offset| from the central pixel centre for a ROI, px."""
        return self.usable_px - (roi - 1) / 2.0


#: Largest table build_table makes (bytes of float32 coefficients; the build needs about
#: twice this in memory).
MAX_TABLE_BYTES = 16e9


#: Largest working memory a build may need (the sample grid of one defocus plane and the
#: padded node values), bytes.
MAX_BUILD_BYTES = 8e9


def build_nbytes(recipe: Recipe) -> int:
    """Estimated peak working memory of :func:`build_table` for ``recipe``, bytes: the
    six complex pupil fields, one defocus plane's DFT intermediates and samples on the
    grid of step pixel/(s·q), and the padded float64 node values."""
    cfg = recipe.table
    grid = TableGrid.from_config(cfg)
    n_pupil = recipe.optics.pupil_samples
    sq = cfg.nodes_per_px * cfg.subsamples_per_node
    n_side = grid.nu + 2 * _PREFILTER_PAD
    points = (n_side - 1) * cfg.subsamples_per_node + sq
    per_plane = 16 * 6 * (n_pupil * n_pupil + points * n_pupil + points * points) \
        + 8 * 6 * points * points
    return int(per_plane + 8 * 6 * (grid.nd + 2 * _PREFILTER_PAD) * n_side * n_side)


def table_nbytes(cfg: TableConfig) -> int:
    """Size of the float32 coefficients of a table built from ``cfg``, bytes."""
    grid = TableGrid.from_config(cfg)
    return 4 * get_layout(cfg.layout).n_banks(cfg) * grid.nd * grid.nu ** 2


def _as_recipe(recipe) -> Recipe:
    if recipe is None:
        return Recipe()
    if isinstance(recipe, Recipe):
        return recipe
    if isinstance(recipe, OpticalSystem):
        return Recipe(optics=recipe)
    if isinstance(recipe, (str, os.PathLike)):
        return Recipe.from_toml(recipe)
    raise InputError(f"recipe must be a Recipe, an OpticalSystem or a TOML path, "
                     f"got {type(recipe).__name__}")


def _box_sum(samples: np.ndarray, q: int, width: int, n: int, axis: int) -> np.ndarray:
    """Sum of ``width`` consecutive samples starting every ``q``-th, ``n`` results."""
    sl = [slice(None)] * samples.ndim
    out = 0.0
    for a in range(width):
        sl[axis] = slice(a, a + q * (n - 1) + 1, q)
        out = out + samples[tuple(sl)]
    return out


def basis_node_values(model: DirectPSF, cfg: TableConfig, d_nm: float,
                      pad: int = 0) -> np.ndarray:
    """Pixel-integrated basis images at every (v, u) node of one defocus plane.

    One matrix DFT on a grid of step ``pixel/(s·q)`` and a running box sum of ``s·q``
    samples per axis .

    Parameters
    ----------
    model : DirectPSF
    cfg : TableConfig
    d_nm : float
    pad : int
        Extra nodes on every side beyond the stored grid.

    Returns
    -------
    (6, nu + 2·pad, nu + 2·pad) ndarray, order :data:`psflut.orientation.BASIS_NAMES`.
    """
    grid = TableGrid.from_config(cfg)
    s, q = cfg.nodes_per_px, cfg.subsamples_per_node
    sq = s * q
    half = grid.half_nodes + pad
    n = 2 * half + 1
    p = model.optics.pixel_size_nm
    step = p / sq
    xs = -half / s * p - (sq - 1) / 2.0 * step + np.arange((n - 1) * q + sq) * step
    samples = model.basis_samples(xs, xs, d_nm)
    rows = _box_sum(samples, q, sq, n, axis=1)
    return _box_sum(rows, q, sq, n, axis=2) / (sq * sq)


def _prefilter(values: np.ndarray, pad: int) -> np.ndarray:
    """B-spline coefficients of samples (n_d, n_v, n_u) padded by ``pad``, then cropped."""
    from scipy.ndimage import spline_filter  # ~0.1 s to import; only builds need it

    coef = spline_filter(values, order=3, mode="mirror", output=np.float64)
    return coef[pad:-pad, pad:-pad, pad:-pad] if pad else coef


def build_table(recipe=None, layout: str | None = None, progress: bool = True,
                **table_changes) -> "PSFTable":
    """Tabulate the direct model into a :class:`PSFTable` (in memory; see :meth:`PSFTable.save`).

    Parameters
    ----------
    recipe : Recipe, OpticalSystem, str or Path, optional
        A recipe, optics (with the default table grid), or a recipe TOML file. Default:
        the paper's system and grid.
    layout : {"dipole-basis", "orientation-grid"}, optional
        Overrides the recipe's layout.
    progress : bool
        Show a progress bar over defocus planes.
    **table_changes
        Further :class:`psflut.recipe.TableConfig` fields to override.

    Returns
    -------
    PSFTable

    Examples
    --------
    >>> from psflut import build_table
    >>> t = build_table(progress=False, roi_max_px=5, emitter_max_px=0.5,
    ...                 nodes_per_px=2, defocus_min_nm=-50, defocus_max_nm=50,
    ...                 defocus_step_nm=25)
    >>> t.coefficients.shape
    (6, 11, 17, 17)
    """
    rec = _as_recipe(recipe)
    if layout is not None:
        table_changes["layout"] = layout
    if table_changes:
        rec = rec.replace_table(**table_changes)
    cfg = rec.table
    grid = TableGrid.from_config(cfg)
    size = table_nbytes(cfg)
    if size > MAX_TABLE_BYTES:
        raise InputError(f"table would hold {size / 1e9:.1f} GB of coefficients, more than "
                         f"the {MAX_TABLE_BYTES / 1e9:.0f} GB limit; coarsen the grid")
    work = build_nbytes(rec)
    if work > MAX_BUILD_BYTES:
        raise InputError(f"building this table would need {work / 1e9:.1f} GB of memory, "
                         f"more than the {MAX_BUILD_BYTES / 1e9:.0f} GB limit; lower "
                         "nodes_per_px x subsamples_per_node or pupil_samples")
    t0 = time.perf_counter()
    model = DirectPSF(rec.optics, cfg.axial_term)
    pad = _PREFILTER_PAD
    d_nodes = grid.d0_nm + (np.arange(grid.nd + 2 * pad) - pad) * grid.dd_nm
    n_side = grid.nu + 2 * pad
    values = np.empty((6, d_nodes.size, n_side, n_side))
    for k, d in enumerate(tqdm(d_nodes, desc="tabulate", unit="plane", disable=not progress,
                               leave=False)):
        _stop.check()
        values[:, k] = basis_node_values(model, cfg, float(d), pad)
    basis = np.stack([_prefilter(v, pad) for v in values])  # (6, nd, nv, nu) float64
    del values
    P = model.pupil_power()
    coef, banks = get_layout(cfg.layout).banks_from_basis(basis, P, cfg, progress)
    meta = {"created": _now(), "build_seconds": time.perf_counter() - t0}
    return PSFTable(rec, grid, coef, banks, P, meta)


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _sha256(coef: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(coef, dtype="<f4").data).hexdigest()


#: Accuracy a table must reach against the direct model:
#: max |table − direct| per ROI relative to the ROI's peak; derivatives in x, y, d as the
#: relative L2 norm over the ROI; CRB of x, y, d as |crb_table / crb_direct − 1|.
TOLERANCES = {"value_max_rel": 1e-3, "deriv_x_max_rel": 1e-2, "deriv_y_max_rel": 1e-2,
              "deriv_d_max_rel": 1e-2, "crb_x_max_dev": 1e-2, "crb_y_max_dev": 1e-2,
              "crb_d_max_dev": 1e-2}
#: Photons and mean backgrounds per pixel at which validation compares CRBs: N = 5e5 as
#: in the paper; bg = 1 (nearly b = 0, where dim pixels weigh most) and bg = 1e4 (b = 100).
VALIDATION_PHOTONS = 5e5
VALIDATION_BACKGROUNDS = (1.0, 1e4)
#: Configurations whose θ, φ derivatives validation compares (reported, not checked).
ORIENTATION_DERIVATIVE_CHECKS = 100
#: Validation configurations per random position (x, y, d), each at its own random
#: orientation: the direct model's cost is per position (docs/tables.md).
VALIDATION_ORIENTATIONS_PER_POSITION = 25


class PSFTable:
    """A tabulated fixed-dipole PSF: spline banks, grid, weight rule and provenance.

    Build one with :func:`build_table` or open a file with :meth:`open`. Evaluation is
    :meth:`roi`, a thin wrapper over the numba kernels in ``psflut._kernels``.

    Attributes
    ----------
    recipe : Recipe
    optics : OpticalSystem
    config : TableConfig
    grid : TableGrid
    coefficients : (n_banks, n_d, n_v, n_u) float32 ndarray, read-only
    banks : (6,) bytes names (dipole basis) or (n_banks, 2) θ, φ nodes in rad (grid)
    P : (3, 3) ndarray, pupil-power matrix
    sha256 : str
        SHA-256 of the coefficient bytes (the file's ``checksum`` attribute).
    validation : dict
        Figures of the last :meth:`validate` (empty if never validated).
    path : Path or None
    """

    def __init__(self, recipe: Recipe, grid: TableGrid, coefficients: np.ndarray, banks,
                 P: np.ndarray, meta: dict, path=None, validation=None):
        self.recipe = recipe
        self.optics = recipe.optics
        self.config = recipe.table
        self.grid = grid
        coef = np.ascontiguousarray(coefficients, dtype=np.float32)
        coef.setflags(write=False)
        self.coefficients = coef
        self.banks = banks
        self.P = np.ascontiguousarray(P, dtype=float)
        self.meta = dict(meta)
        self.sha256 = self.meta.get("checksum") or _sha256(coef)
        self.validation = dict(validation or {})
        self.path = None if path is None else Path(path)
        self._node_maps: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._combined: dict[tuple[float, float], np.ndarray] = {}
        self._defocus_planes: dict[tuple, np.ndarray] = {}

    # -- description ------------------------------------------------------------------
    @property
    def layout(self) -> str:
        """The layout's name (recipe value)."""
        return self.config.layout

    @property
    def layout_rule(self):
        """The :class:`psflut.layouts.Layout` of this table."""
        return get_layout(self.config.layout)

    @property
    def axial_term(self) -> str:
        return self.config.axial_term

    @property
    def n_banks(self) -> int:
        return self.coefficients.shape[0]

    @property
    def nbytes(self) -> int:
        """Size of the coefficients, bytes."""
        return self.coefficients.nbytes

    def max_offset_nm(self, roi: int = 17) -> float:
        """Largest usable |x_nm|, |y_nm| of an emitter for a ROI of ``roi`` pixels, nm."""
        roi = check_roi_size(roi)
        return self.grid.max_offset_px(roi) * self.optics.pixel_size_nm

    def __repr__(self) -> str:
        cfg = self.config
        return (f"PSFTable({self.layout}, {self.n_banks} banks, s={cfg.nodes_per_px}, "
                f"d {cfg.defocus_min_nm:g}..{cfg.defocus_max_nm:g} step "
                f"{cfg.defocus_step_nm:g} nm, ROI <= {cfg.roi_max_px} px, "
                f"{self.nbytes / 1e6:.1f} MB)")

    # -- evaluation -------------------------------------------------------------------
    def check_query(self, x_nm, y_nm, d_nm, roi: int) -> None:
        """Raise :class:`InputError` if a query leaves the usable range (bounds policy).

        The usable range is a half-width U of pixel-minus-emitter offsets, so a ROI of R
        pixels allows emitter offsets up to U − (R − 1)/2: more than ``emitter_max_px``
        for ROIs below ``roi_max_px``, less for ROIs above it (while that stays >= 0).
        """
        lim = self.max_offset_nm(roi)
        if lim < 0:
            raise InputError(f"roi {roi} exceeds this table's usable width (roi_max_px "
                             f"{self.config.roi_max_px}, U = {self.grid.usable_px:g} px)")
        eps = 1e-9 * self.optics.pixel_size_nm
        for name, v in (("x_nm", x_nm), ("y_nm", y_nm)):
            worst = float(np.max(np.abs(v))) if np.size(v) else 0.0
            if worst > lim + eps:
                raise InputError(f"{name} = {worst:g} outside the table's usable range "
                                 f"±{lim:g} nm for a {roi} px ROI")
        g = self.grid
        lo, hi = float(np.min(d_nm)), float(np.max(d_nm))
        if lo < g.usable_d_min_nm - 1e-9 or hi > g.usable_d_max_nm + 1e-9:
            bad = lo if lo < g.usable_d_min_nm else hi
            raise InputError(f"d_nm = {bad:g} outside the table's usable range "
                             f"[{g.usable_d_min_nm:g}, {g.usable_d_max_nm:g}] nm")

    def bank_weights(self, theta, phi, orientation_derivatives: bool = False, gamma=None):
        """Banks and weights of each orientation.

        Parameters
        ----------
        theta, phi : (n,) ndarray, rad
        orientation_derivatives : bool
            Also the θ and φ derivatives of the weights (rows 1 and 2), and the γ
            derivative (row 3) when ``gamma`` is given.
        gamma : (n,) ndarray, optional
            Rotational constraint in [0, 1] (dipole-basis tables): the moment tensor
            γ μμᵀ + (1 − γ) I/3 instead of a fixed dipole.

        Returns
        -------
        banks : (n, k) int64 ndarray
        weights : (n, r, k) float64 ndarray
            r = 1 without derivatives, 3 with them, 4 with them and ``gamma``.
        """
        theta = np.ascontiguousarray(theta, dtype=float)
        phi = np.ascontiguousarray(phi, dtype=float)
        if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(phi))):
            raise InputError("theta and phi must be finite")
        if gamma is not None:
            gamma = np.ascontiguousarray(np.broadcast_to(np.asarray(gamma, float), theta.shape))
            if not self.layout_rule.fits_orientation:
                raise InputError(f"gamma needs a dipole-basis table, not a {self.layout} table")
            if not np.all((gamma >= 0.0) & (gamma <= 1.0)):
                raise InputError("gamma must be in [0, 1] (1 a fixed dipole, 0 freely "
                                 "rotating)")
            w = np.empty((theta.size, 4, 6))
            _weights.basis_bank_weights_batch(theta, phi, gamma, self.P, w)
            banks = np.broadcast_to(np.arange(6, dtype=np.int64), (theta.size, 6))
            return np.ascontiguousarray(banks), (w if orientation_derivatives else w[:, :1])
        banks, w = self.layout_rule.bank_weights(theta, phi, self.P, self.config)
        if not orientation_derivatives:
            w = w[:, :1]
        return np.ascontiguousarray(banks), np.ascontiguousarray(w)

    def check_moments(self, moments, n: int) -> np.ndarray:
        """Validated second-moment tensors, (n, 3, 3) float64: one (3, 3) for all ROIs or
        one per ROI; symmetric, positive semidefinite, finite, with tr(PM) > 0 (a
        dipole-basis table only)."""
        if not self.layout_rule.fits_orientation:
            raise InputError(f"moments need a dipole-basis table, not a {self.layout} table")
        m = np.asarray(moments, float)
        if m.shape == (3, 3):
            m = np.broadcast_to(m, (n, 3, 3))
        if m.shape != (n, 3, 3):
            raise InputError(f"moments must have shape (3, 3) or ({n}, 3, 3), got {m.shape}")
        if not np.all(np.isfinite(m)):
            raise InputError("moments must be finite")
        scale = np.abs(m).max(axis=(1, 2))
        if np.any(np.abs(m - m.transpose(0, 2, 1)).max(axis=(1, 2)) > 1e-9 * scale):
            raise InputError("moments must be symmetric")
        if np.any(np.linalg.eigvalsh(m)[:, 0] < -1e-9 * scale):
            raise InputError("moments must be positive semidefinite (a second-moment tensor)")
        if not np.all(np.einsum("ij,nji->n", self.P, m) > 0):
            raise InputError("moments must carry power: tr(PM) > 0")
        return np.ascontiguousarray(m)

    def moment_weights(self, moments):
        """Banks and weights of second-moment tensors (n, 3, 3) (checked by
        :meth:`check_moments`): ``(Mxx, Myy, Mzz, 2Mxy, 2Mxz, 2Myz) / tr(PM)``.

        Returns
        -------
        banks : (n, 6) int64 ndarray
        weights : (n, 1, 6) float64 ndarray
        """
        m = np.asarray(moments, float)
        w = moment_weights(m) / np.einsum("ij,nji->n", self.P, m)[:, None]
        banks = np.broadcast_to(np.arange(6, dtype=np.int64), (m.shape[0], 6))
        return np.ascontiguousarray(banks), np.ascontiguousarray(w[:, None, :])

    def combined(self, theta: float | None = None, phi: float | None = None,
                 moments=None) -> np.ndarray:
        """The table collapsed to one bank for one orientation (or one second-moment
        tensor ``moments`` (3, 3), checked), (1, n_d, n_v, n_u) float32.

        ``Σ_b w_b(θ, φ) · coef_b``, combined in float64 and stored as float32 like the
        table (splines are linear in their coefficients, so the only difference from the
        per-bank evaluation is that rounding: ~1e-5 nm in fitted positions). The last few
        orientations are kept, so repeated fits with one orientation pay for this once.
        """
        if moments is not None:
            m = np.asarray(moments, float)
            key = ("moments",) + tuple(m.ravel().tolist())
        else:
            key = (float(theta), float(phi))
        cache = self._combined
        if key not in cache:
            banks, w = (self.bank_weights(np.array([theta]), np.array([phi]))
                        if moments is None else self.moment_weights(m[None]))
            acc = np.zeros(self.coefficients.shape[1:])
            for b, wb in zip(banks[0], w[0, 0]):
                if wb != 0.0:
                    acc += wb * self.coefficients[b]
            if len(cache) >= 4:
                cache.pop(next(iter(cache)), None)  # (threads share tables)
            one = acc.astype(np.float32)[None]
            one.setflags(write=False)  # like the table: one kernel type for both
            cache[key] = one
        return cache[key]

    def defocus_planes(self, d_nm, orientation=None, moments=None) -> np.ndarray:
        """The table at fixed defocus values, (n_banks, n, n_v, n_u) float64: each bank's
        defocus B-spline summed at every ``d_nm`` (n,), a lateral spline per value (the
        fitter's start scan evaluates these; ~1e-16 from summing the defocus weights
        at every node). ``orientation`` (θ, φ), rad, or ``moments`` (3, 3): of
        :meth:`combined`'s one bank instead. The last few are kept.
        """
        d_nm = tuple(float(d) for d in np.atleast_1d(d_nm))
        key = (d_nm, None if orientation is None else tuple(map(float, orientation)),
               None if moments is None else tuple(np.asarray(moments, float).ravel().tolist()))
        cache = self._defocus_planes
        if key not in cache:
            g = self.grid
            td = (np.array(d_nm, float) - g.d0_nm) / g.dd_nm
            nd = self.coefficients.shape[1]
            if np.any(~np.isfinite(td) | (np.floor(td) < 1) | (np.floor(td) + 2 >= nd)):
                raise InputError(f"defocus planes outside the table's grid: {d_nm} nm")
            coef = (self.combined(moments=moments) if moments is not None
                    else self.coefficients if orientation is None
                    else self.combined(*orientation))
            out = np.empty((coef.shape[0], td.size) + coef.shape[2:])
            _spline.defocus_planes(coef, td, out)
            out.setflags(write=False)
            if len(cache) >= 4:
                cache.pop(next(iter(cache)), None)  # (threads share tables)
            cache[key] = out
        return cache[key]

    def node_map(self, roi: int):
        """Node offsets and per-pixel node positions of a ROI (see ``_kernels.spline``)."""
        if roi not in self._node_maps:
            self._node_maps[roi] = _spline.node_map(self.grid.nodes_per_px, roi)
        return self._node_maps[roi]

    def roi(self, theta, phi, x_nm=0.0, y_nm=0.0, d_nm=0.0, roi: int = 17,
            derivatives: bool = False, normalize: str = "plane", gamma=None):
        """Pixel-integrated, normalised PSF of a ROI from the table.

        Same conventions and return values as :meth:`psflut.DirectPSF.roi` (without
        ``oversampling``: the table's pixel integral uses ``s·q`` sub-samples per axis).

        Parameters
        ----------
        theta, phi : float or (n,) array_like
            Orientation, rad (any value; mapped by the PSF's symmetries).
        x_nm, y_nm : float or (n,) array_like
            Emitter position from the centre of the central pixel, nm; at most
            :meth:`max_offset_nm` in magnitude.
        d_nm : float or (n,) array_like
            Defocus, nm, within the table's usable range.
        roi : int
            Odd ROI size, pixels.
        derivatives : bool
            Also return the derivatives (keys ``x, y, d`` per nm, ``theta, phi`` per rad,
            and ``gamma`` when ``gamma`` is given).
        normalize : {"plane", "roi"}
        gamma : float or (n,) array_like, optional
            Rotational constraint in [0, 1] of a partially mobile emitter (dipole-basis
            tables; docs/fitting.md): the PSF of γ μμᵀ + (1 − γ) I/3.

        Returns
        -------
        img : (roi, roi) or (n, roi, roi) ndarray
        grads : dict, only if ``derivatives``

        Raises
        ------
        InputError
            A query outside the usable range (never clamped).
        """
        check_normalize(normalize)
        roi = check_roi_size(roi)
        scalar = all(np.ndim(v) == 0 for v in (theta, phi, x_nm, y_nm, d_nm))
        theta, phi, x, y, d = broadcast_emitters(theta, phi, x_nm, y_nm, d_nm)
        if theta.size == 0:
            raise InputError("theta, phi, x_nm, y_nm, d_nm are empty: no emitters")
        self.check_query(x, y, d, roi)
        if gamma is not None:
            scalar = scalar and np.ndim(gamma) == 0
            g = np.asarray(gamma, float)
            if g.ndim > 1 or (g.ndim == 1 and g.size not in (1, theta.size)):
                raise InputError(f"gamma must be a scalar or {theta.size} values")
            gamma = np.broadcast_to(g, theta.shape)
        out = self._evaluate(theta, phi, x, y, d, roi, derivatives, gamma)
        img = out[:, 0]
        grads = {}
        if derivatives:
            s, p = self.grid.nodes_per_px, self.optics.pixel_size_nm
            grads = {"x": out[:, 1] * (-s / p), "y": out[:, 2] * (-s / p),
                     "d": out[:, 3] / self.grid.dd_nm, "theta": out[:, 4], "phi": out[:, 5]}
            if gamma is not None:
                grads["gamma"] = out[:, 6]
        img, grads = finish_roi(img, grads, normalize, scalar)
        return (img, grads) if derivatives else img

    def _evaluate(self, theta, phi, x, y, d, roi, derivatives, gamma=None):
        """Kernel call on validated (n,) arrays: (n, 3 + n_comb, roi, roi) in node units."""
        banks, w = self.bank_weights(theta, phi, orientation_derivatives=derivatives,
                                     gamma=gamma)
        g = self.grid
        s, p = g.nodes_per_px, self.optics.pixel_size_nm
        c = (roi - 1) / 2.0
        t = np.empty((theta.size, 3))
        t[:, 0] = (-c - x / p) * s + g.half_nodes
        t[:, 1] = (-c - y / p) * s + g.half_nodes
        t[:, 2] = (d - g.d0_nm) / g.dd_nm
        out = np.empty((theta.size, 3 + w.shape[1], roi, roi))
        status = np.empty(theta.size, np.int8)
        with _flags.threads_for(theta.size, _spline.SERIAL_MAX):
            _spline.roi_eval_batch(self.coefficients, read_only_view(banks), w, t,
                                   self.node_map(roi), derivatives, out, status)
        if np.any(status != _spline.OK):  # unreachable after check_query; never silent
            raise InputError("query outside the stored table grid")
        return out

    # -- validation -------------------------------------------------------------------
    def validate(self, n: int = 500, seed: int = 0, roi: int | None = None,
                 progress: bool = False) -> dict:
        """Compare the table with the direct model at random (θ, φ, x, y, d).

        The direct model integrates pixels with the table's ``s·q`` sub-samples, so the
        difference is the table's interpolation error alone. For the orientation grid,
        the checked figures come from orientations on grid nodes (spatial interpolation);
        the ``orientation_*`` figures, at random orientations, add the orientation
        interpolation and are reported, not checked; so are the θ, φ derivatives, on
        the first ORIENTATION_DERIVATIVE_CHECKS configurations.

        Parameters
        ----------
        n : int
            Random configurations (θ, φ, x, y uniform over [0, π], [0, 2π) and the usable
            range for ``roi``, d uniform over the usable defocus; each position x, y, d
            shared by :data:`VALIDATION_ORIENTATIONS_PER_POSITION` orientations).
        seed : int
        roi : int, optional
            ROI size, default the table's ``roi_max_px``.
        progress : bool

        Returns
        -------
        dict
            Figures (see :data:`TOLERANCES`), ``min_value_rel`` (most negative value over
            the peak), ``passed`` and the settings. Also stored in :attr:`validation`.
        """
        check_int(n, "n", 1)
        roi = self.config.roi_max_px if roi is None else check_roi_size(roi)
        lim = self.max_offset_nm(roi)
        if lim < 0:
            raise InputError(f"roi {roi} exceeds this table's usable width "
                             f"(U = {self.grid.usable_px:g} px)")
        rng = np.random.default_rng(seed)
        g = self.grid
        # θ uniform (not isotropic): the poles, where an orientation grid is worst, are
        # sampled as densely as the equator. Positions (x, y, d) are shared by
        # VALIDATION_ORIENTATIONS_PER_POSITION consecutive configurations: the direct
        # model then works out each position's pupil-to-image transform once.
        theta = rng.uniform(0.0, math.pi, n)
        phi = rng.uniform(0.0, 2 * math.pi, n)
        k = VALIDATION_ORIENTATIONS_PER_POSITION
        n_pos = -(-n // k)
        x, y = (np.repeat(v, k)[:n] for v in rng.uniform(-lim, lim, (2, n_pos)))
        d = np.repeat(rng.uniform(g.usable_d_min_nm, g.usable_d_max_nm, n_pos), k)[:n]
        sets = self.layout_rule.validation_orientations(self, rng, n, theta, phi)
        model = DirectPSF(self.optics, self.axial_term)
        q = self.config.nodes_per_px * self.config.subsamples_per_node
        spatial = ("x", "y", "d")
        orient = ("theta", "phi") if self.layout_rule.fits_orientation else ()
        # θ, φ derivatives are reported, not checked, on the first configurations
        n_orient = min(n, ORIENTATION_DERIVATIVE_CHECKS)
        report = {}
        chunk = 2 * k  # whole positions
        for prefix, (th, ph) in sets.items():
            ref = np.empty((n, roi, roi))
            ref_g = {key: np.empty((n, roi, roi)) for key in spatial}
            ref_g.update({key: np.empty((n_orient, roi, roi)) for key in orient})
            for lo in tqdm(range(0, n, chunk), desc=f"validate {prefix or 'table'}".strip("_ "),
                           unit="chunk", disable=not progress, leave=False):
                _stop.check()
                sl = slice(lo, lo + chunk)
                want = spatial + (orient if lo < n_orient else ())
                img, gr = model.roi(th[sl], ph[sl], x[sl], y[sl], d[sl], roi=roi,
                                    oversampling=q, derivatives=want)
                ref[sl] = img
                for key in want:
                    ref_g[key][sl] = gr[key][:ref_g[key][sl].shape[0]]
            img, gr = self.roi(th, ph, x, y, d, roi=roi, derivatives=True)
            for key, value in _compare(img, gr, ref, ref_g, orient).items():
                report[prefix + key] = value
        checked = {k: report[k] for k in TOLERANCES}
        report.update(passed=all(v <= TOLERANCES[k] for k, v in checked.items()),
                      n=n, seed=seed, roi=roi, psflut_version=__version__, date=_now())
        self.validation = report
        return report

    def validation_summary(self) -> str:
        """Human-readable lines of :attr:`validation` against :data:`TOLERANCES`."""
        v = self.validation
        if not v:
            return "not validated"
        if not all(k in v for k in (*TOLERANCES, "n", "roi", "seed", "passed")):
            return "validation figures incomplete (run psflut validate)"
        lines = [f"validation against the direct model: {v['n']} random configurations, "
                 f"{v['roi']}x{v['roi']} px, seed {v['seed']}"]
        for key, tol in TOLERANCES.items():
            mark = "ok  " if v[key] <= tol else "FAIL"
            lines.append(f"  {mark} {key:20s} {v[key]:.2e}  (tolerance {tol:.0e})")
        for key in sorted(v):
            if key.startswith(("value_rms", "min_value", "deriv_theta", "deriv_phi",
                               "orientation_")) and isinstance(v[key], float):
                lines.append(f"       {key:20s} {v[key]:.2e}")
        lines.append("  PASSED" if v["passed"] else "  FAILED: out of tolerance")
        lines.extend("  " + hint for hint in self.resolution_hints())
        return "\n".join(lines)

    def resolution_hints(self) -> list[str]:
        """Recipe changes expected to pass a failed validation (empty when it passed).

        Interpolation errors of a cubic spline fall as the fourth power of the node
        spacing: spatial figures (values, x and y derivatives and CRBs) point at
        ``nodes_per_px``, the defocus figures (when they are the worst) at
        ``defocus_step_nm``; the suggested values aim at half the tolerance.
        """
        v = self.validation
        if not v or v.get("passed", True):
            return []
        cfg = self.config

        def worst(keys):
            return max(v[k] / TOLERANCES[k] for k in keys)

        spatial = worst(["value_max_rel", "deriv_x_max_rel", "deriv_y_max_rel",
                         "crb_x_max_dev", "crb_y_max_dev"])
        axial = worst(["deriv_d_max_rel", "crb_d_max_dev"])
        hints = []
        if spatial > 1.0:
            s = math.ceil(cfg.nodes_per_px * (2.0 * spatial) ** 0.25)
            q = max(1, math.ceil(cfg.nodes_per_px * cfg.subsamples_per_node / s))
            hints.append(f"to pass, set [table] nodes_per_px = {s} and subsamples_per_node "
                         f"= {q} (now {cfg.nodes_per_px} and {cfg.subsamples_per_node})")
        # A coarse x-y grid also spoils the d derivative; the defocus step is the cause
        # only when the defocus figures are the worst.
        if axial > 1.0 and axial >= spatial:
            span = cfg.defocus_max_nm - cfg.defocus_min_nm
            steps = math.ceil(span / (cfg.defocus_step_nm / (2.0 * axial) ** 0.25) - 1e-9)
            hints.append(f"to pass, set [table] defocus_step_nm = {span / steps:g} "
                         f"(now {cfg.defocus_step_nm:g})")
        return hints

    # -- files ------------------------------------------------------------------------
    def save(self, path, listed_as: str | None = None) -> Path:
        """Write the table (HDF5 format version 1) atomically (a temporary file renamed).

        Parameters
        ----------
        path : path
        listed_as : str, optional
            Also list the table in the MANIFEST beside it with this recipe label
            (:func:`update_manifest`), before the rename: when either fails (a full disk),
            neither is written.

        Returns
        -------
        Path
        """
        path = Path(path)
        then = None if listed_as is None else (
            lambda: update_manifest(self, listed_as, path=path))
        with atomic_hdf5(path, then=then) as f:
            a = f.attrs
            a["format"] = TABLE_FORMAT
            a["format_version"] = TABLE_FORMAT_VERSION
            a["layout"] = self.layout
            a["psflut_version"] = __version__
            a["created"] = self.meta.get("created", _now())
            a["build_seconds"] = float(self.meta.get("build_seconds", math.nan))
            a["recipe"] = self.recipe.to_toml_text()
            a["recipe_sha256"] = self.recipe.sha256()
            a["optics_sha256"] = self.optics.sha256()
            a["axial_term"] = self.axial_term
            a["checksum"] = self.sha256
            nv, nu = self.coefficients.shape[2:]
            f.create_dataset("coefficients", data=self.coefficients,
                             chunks=(1, 1, nv, nu))
            f.create_group("grid").attrs.update(self.grid.attrs())
            self.layout_rule.write_extras(f, self)
            _write_validation(f, self.validation)
        self.path = path
        return path

    def store_validation(self, path=None) -> None:
        """Write :attr:`validation` into the table file (attributes only; checksum unchanged).

        The file is copied, updated and renamed into place, never modified in place, so
        readers always see a complete table.
        """
        path = Path(path or self.path)
        with atomic_hdf5(path, "r+", copy_from=path) as f:
            _write_validation(f, self.validation)

    @classmethod
    def open(cls, path, optics: OpticalSystem | None = None,
             axial_term: str | None = None) -> "PSFTable":
        """Open a table file read-only and verify it.

        The whole table is read into memory and the file closed, so any number of
        processes can share one file. Checked: format and version, the recipe against
        the stored hashes and grid, the coefficient shape and the SHA-256 checksum.

        Parameters
        ----------
        path : str or Path
        optics : OpticalSystem, optional
            Assert the table was built for these optics.
        axial_term : str, optional
            Assert the table holds this axial term.

        Raises
        ------
        TableError
            Naming the file and what is wrong.
        """
        path = Path(path)
        if not path.is_file():
            raise TableError(f"{path}: no such table file")
        try:
            f = read_hdf5(path, locking=False)
        except OSError as exc:
            raise TableError(f"{path}: not a readable HDF5 file, truncated or corrupted "
                             f"({exc})") from None
        try:
            with f:
                table = cls._read(f, path)
        except TableError:
            raise
        except (KeyError, OSError, RuntimeError, ValueError, TypeError, AttributeError,
                IndexError, UnicodeDecodeError) as exc:
            raise TableError(f"{path}: corrupted psflut table ({exc})") from None
        except MemoryError:
            raise TableError(f"{path}: table too large for this machine's memory") from None
        if optics is not None and optics != table.optics:
            mine, theirs = table.optics.to_dict(), optics.to_dict()
            diff = ", ".join(f"{k} {mine[k]!r} (expected {theirs[k]!r})"
                             for k in mine if mine[k] != theirs[k])
            raise TableError(f"{path}: table built for other optics: {diff}")
        if axial_term is not None and axial_term != table.axial_term:
            raise TableError(f"{path}: table holds axial_term {table.axial_term!r}, "
                             f"expected {axial_term!r}")
        return table

    @classmethod
    def _read(cls, f, path) -> "PSFTable":
        a = f.attrs
        fmt = a.get("format")
        if fmt != TABLE_FORMAT:
            raise TableError(f"{path}: not a psflut table (format attribute {fmt!r})")
        version = a.get("format_version", -1)
        if not isinstance(version, (int, np.integer)) or version != TABLE_FORMAT_VERSION:
            raise TableError(f"{path}: table format version {version}; this psflut reads "
                             f"version {TABLE_FORMAT_VERSION} (rebuild with psflut build-tables)")
        recipe = Recipe.from_toml_text(str(a["recipe"]), source=f"{path} (recipe attribute)")
        problems = []
        if a["optics_sha256"] != recipe.optics.sha256():
            problems.append("optics_sha256 does not match the recipe")
        if a["recipe_sha256"] != recipe.sha256():
            problems.append("recipe_sha256 does not match the recipe")
        for name in ("layout", "axial_term"):
            if a[name] != getattr(recipe.table, name):
                problems.append(f"{name} {a[name]!r} differs from the recipe's")
        grid = TableGrid.from_config(recipe.table)
        stored = dict(f["grid"].attrs)
        for key, value in grid.attrs().items():
            if key not in stored or not np.isclose(stored[key], value, rtol=1e-12, atol=0):
                problems.append(f"grid attribute {key} {stored.get(key)!r} != {value!r}")
        dset = f["coefficients"]
        layout = get_layout(recipe.table.layout)
        shape = (layout.n_banks(recipe.table), grid.nd, grid.nu, grid.nu)
        if dset.shape != shape or dset.dtype != np.float32:
            problems.append(f"coefficients {dset.shape} {dset.dtype}, expected {shape} float32")
        elif dset.compression is not None or dset.id.get_storage_size() != 4 * math.prod(shape):
            # Sizes are checked against the bytes actually stored before anything is
            # allocated: a small hostile file cannot make us allocate a huge array.
            problems.append(f"coefficients store {dset.id.get_storage_size()} bytes, "
                            f"expected {4 * math.prod(shape)} uncompressed")
        if problems:
            raise TableError(f"{path}: inconsistent table metadata: {'; '.join(problems)}")
        coef = dset[...]
        checksum = _sha256(coef)
        if checksum != a["checksum"]:
            raise TableError(f"{path}: checksum mismatch, the coefficients are corrupted "
                             "(rebuild the table)")
        if not np.all(np.isfinite(coef)):
            raise TableError(f"{path}: coefficients contain NaN or inf")
        expected_P = DirectPSF(recipe.optics, recipe.table.axial_term).pupil_power()
        banks, P = layout.read_extras(f, recipe, path, expected_P)
        meta = {"created": str(a["created"]), "build_seconds": float(a["build_seconds"]),
                "psflut_version": str(a["psflut_version"]), "checksum": checksum}
        validation = dict(f["validation"].attrs) if "validation" in f else {}
        validation = {k: (v.item() if isinstance(v, np.generic) else v)
                      for k, v in validation.items()}
        return cls(recipe, grid, coef, banks, P, meta, path=path, validation=validation)


def cached_table_path(name: str, recipe: Recipe | None = None, suffix: str = "") -> Path:
    """Where the table of built-in recipe ``name`` is kept in the user cache folder
    (:func:`psflut._files.cache_dir`): ``tables/NAME[SUFFIX]-HASH.h5``, the hash that of
    the recipe (``recipe``, default the built-in's own), so a psflut whose recipe changed
    builds its own table beside the old one."""
    found = _recipes.canonical(name)
    if found is None:
        raise ConfigError(f"no built-in recipe {name!r}")
    sha = (Recipe.from_toml(found) if recipe is None else recipe).sha256()[:12]
    return cache_dir() / "tables" / f"{found}{suffix}-{sha}.h5"


def table_path(table, echo=print, progress: bool = True, build: bool = True) -> Path:
    """The table file ``table`` names: a path to an HDF5 table, or a built-in recipe's
    name (``default``, …), whose table is built on first use into the user cache folder
    (:func:`cached_table_path`) and reused afterwards (``build=False``: only its path).
    An existing file is not opened here: whoever opens it verifies it.

    Raises
    ------
    TableError
        No such file (naming the next step), or a recipe TOML given as a table.
    """
    name = _recipes.builtin(table)
    if name is not None:
        path = cached_table_path(name)
        if build and not path.is_file():
            _build_cached(name, path, echo, progress)
        return path
    path = Path(table)
    if path.suffix.lower() == ".toml":
        raise TableError(f"{path}: a recipe, not a table; build its table with psflut "
                         f"build-tables {path} -o TABLE.h5")
    if not path.exists():
        raise TableError(f"{path}: no such table file; build one with psflut build-tables "
                         f"RECIPE -o {path}, or name a built-in recipe (default, …: psflut "
                         "recipe --list) to use its cached table")
    return path


def _build_cached(name, path, echo, progress) -> "PSFTable":
    echo(f"building the table of the built-in recipe {name!r} (once; it is kept in "
         f"{path.parent}, PSFLUT_CACHE moves it)")
    return build_or_open(name, path, progress=progress, echo=echo)[0]


def open_table(table, echo=print, progress: bool = True) -> "PSFTable":
    """Open a PSF table: a :class:`PSFTable` (returned as is), a path to a table file or
    a built-in recipe's name (its table built into the user cache on first use, and
    built again if the cached file is damaged: see :func:`table_path`).

    Examples
    --------
    >>> import psflut
    >>> table = psflut.open_table("default", progress=False)  # doctest: +SKIP
    """
    if isinstance(table, PSFTable):
        return table
    name = _recipes.builtin(table)
    if name is None:
        return PSFTable.open(table_path(table))
    path = cached_table_path(name)
    if path.is_file():
        try:
            return PSFTable.open(path)
        except TableError as exc:
            echo(f"rebuilding {path}: {exc}")
    return _build_cached(name, path, echo, progress)


def build_or_open(recipe, path, validate_n: int = 500, progress: bool = True,
                  echo=print) -> tuple["PSFTable", bool]:
    """Open the table at ``path`` if it was built from ``recipe``; otherwise build it.

    A corrupted file is rebuilt; a valid table from another recipe is never overwritten
    (:class:`InputError`). A new table is validated with ``validate_n`` random
    configurations, saved atomically and listed in the MANIFEST beside it.

    Returns
    -------
    table : PSFTable
    built : bool
        True if the table was (re)built.
    """
    rec = _as_recipe(recipe)
    path = Path(path)
    if path.exists():
        try:
            table = PSFTable.open(path)
        except TableError as exc:
            echo(f"rebuilding {path}: {exc}")
        else:
            if table.recipe != rec:
                raise InputError(f"{path} was built from another recipe; give another path "
                                 "or remove it")
            return table, False
    path.parent.mkdir(parents=True, exist_ok=True)
    table = build_table(rec, progress=progress)
    if validate_n:
        table.validate(n=validate_n, progress=progress)
    if recipe is None:
        label = "built-in default"
    elif _recipes.builtin(recipe):
        label = f"built-in {_recipes.builtin(recipe)}"
    elif isinstance(recipe, (str, os.PathLike)):
        label = str(recipe)
    else:
        label = f"recipe {rec.sha256()[:16]}"
    table.save(path, listed_as=label)
    return table, True


def _write_validation(f, report: dict) -> None:
    if "validation" in f:
        del f["validation"]
    if report:
        f.create_group("validation").attrs.update(report)


def update_manifest(table: PSFTable, recipe_label: str, manifest=None, path=None) -> Path:
    """Add or replace a table's line in ``MANIFEST`` beside it (tab-separated).

    Columns: name, sha256 (of the coefficients, as in the file's ``checksum``), recipe,
    psflut version, created. ``path``: the table's file (default ``table.path``).
    """
    path = Path(path) if path is not None else table.path
    if path is None:
        raise InputError("save the table before adding it to a MANIFEST")
    manifest = Path(manifest) if manifest else path.parent / "MANIFEST"
    header = "# name\tsha256\trecipe\tpsflut_version\tcreated"
    # Concurrent builds serialise their read-modify-write on a lock file.
    try:
        lock = open(manifest.with_name(manifest.name + ".lock"), "w")
    except OSError as exc:
        if exc.errno in NO_ROOM:
            raise write_error(manifest, exc) from None
        raise
    with lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        lines = []
        if manifest.exists():
            lines = [ln for ln in manifest.read_text().splitlines() if ln
                     and not ln.startswith("#") and ln.split("\t")[0] != path.name]
        lines.append("\t".join([path.name, table.sha256, recipe_label, __version__,
                                table.meta.get("created", _now())]))
        with atomic_path(manifest) as tmp:
            tmp.write_text("\n".join([header, *sorted(lines)]) + "\n")
    return manifest


def _compare(img, grads, ref, ref_grads, orientation_keys) -> dict:
    """Table-vs-direct figures for (n, R, R) images and their derivative dicts.

    The θ, φ references (``orientation_keys``) may cover only the first configurations.
    """
    peak = ref.max(axis=(1, 2))
    rel = (img - ref) / peak[:, None, None]
    out = {"value_max_rel": float(np.abs(rel).max()),
           "value_rms_rel": float(np.sqrt(np.mean(rel ** 2))),
           "min_value_rel": float((img.min(axis=(1, 2)) / peak).min())}
    for k in ("x", "y", "d", *orientation_keys):
        m = ref_grads[k].shape[0]
        num = np.linalg.norm((grads[k][:m] - ref_grads[k]).reshape(m, -1), axis=1)
        den = np.linalg.norm(ref_grads[k].reshape(m, -1), axis=1)
        out[f"deriv_{k}_max_rel"] = float((num / den).max())
    dev = np.zeros(3)
    for bg in VALIDATION_BACKGROUNDS:
        crbs = []
        for im, gr in ((img, grads), (ref, ref_grads)):
            mu = VALIDATION_PHOTONS * im + bg
            if np.any(mu <= 0):
                return {**out, **{f"crb_{k}_max_dev": math.inf for k in "xyd"}}
            jac = VALIDATION_PHOTONS * np.stack([gr["x"], gr["y"], gr["d"]], axis=1)
            crbs.append(crb_from_fisher(poisson_fisher(jac, mu)))
        dev = np.maximum(dev, np.abs(crbs[0] / crbs[1] - 1.0).max(axis=0))
    out.update({f"crb_{k}_max_dev": float(v) for k, v in zip("xyd", dev)})
    return out
