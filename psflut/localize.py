"""The movie pipeline: camera movie -> candidates -> ROIs -> orientation -> fit -> table.

Work is split into chunks of frames, the unit of scale-out and of resumption. Each chunk
is processed by :func:`process_chunk` (a plain function of paths and plain settings, so it
runs the same in a thread, a process or on a Dask worker, which opens the movie and the
table itself, read-only). Finished chunks are written, each atomically, into a parts
folder beside the output; the output is assembled from them at the end and moved into
place. ``resume=True`` skips the chunks already there: a run killed at any point loses
at most the chunks in flight, and nothing is duplicated.

Coordinates: ``x_px``, ``y_px`` are camera pixels with the centre of pixel (row 0,
column 0) at (0, 0), x along columns; ``z_nm`` is the fitted defocus d.
"""

from __future__ import annotations

import dataclasses
import fcntl
import functools
import hashlib
import json
import math
import os
import shutil
import sys
import tempfile
import threading
import time
import types
import warnings
from concurrent.futures import FIRST_COMPLETED, Executor, ThreadPoolExecutor, wait
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy import ndimage
from tqdm import tqdm

from . import _stop
from ._kernels import _flags
from ._kernels import detect as _detect
from ._checks import check_choice, check_int, check_number, check_roi_size
from ._files import MAX_EXPANSION, NO_ROOM, atomic_path, check_outputs, fingerprint
from ._roi import cut_out
from ._warmup import one_time, warm_up_fit
from .camera import Camera, CameraMaps
from .errors import InputError
from .fit import best_of, fit_orientation, fit_rois
from .io import (
    check_formats,
    check_part,
    format_paths,
    psf_sigma_nm,
    read_columns,
    read_localizations,
    read_part,
    write_formats,
    write_localizations,
    write_part,
)
from .movie import open_movie
from .params import PARAM_SETS
from .plots import plot_localizations
from .status import FitStatus
from .table import PSFTable, table_path as table_path_of

__all__ = ["LocalizeSettings", "detect", "extract_rois", "process_chunk", "localize",
           "localize_movie", "dask_executor", "match_localizations", "COLUMNS"]

#: Native columns: name -> unit / meaning.
COLUMNS = {
    "frame": "0-based frame index", "x_px": "camera pixels (pixel centre = integer)",
    "y_px": "camera pixels", "x_nm": "nm (x_px · pixel size)", "y_nm": "nm",
    "z_nm": "fitted defocus, nm", "photons": "photons", "background": "photons per pixel",
    "crb_x_nm": "nm", "crb_y_nm": "nm", "crb_z_nm": "nm", "crb_photons": "photons",
    "crb_background": "photons per pixel", "loglik": "log-likelihood",
    "p_value": "goodness of fit: probability of a worse fit under the model",
    "iterations": "", "status": "psflut.status.FitStatus", "theta": "rad (used or fitted)",
    "phi": "rad (used or fitted)",
    "crb_theta": "rad (0 when the orientation was not fitted)",
    "crb_phi": "rad (0 when the orientation was not fitted; large near θ = 0)",
    "ambiguous": "1: the fitted dipole axis is not determined by the data, else 0",
    "gamma": "rotational constraint (1 fixed dipole, 0 freely rotating; 1 unless fitted)",
    "crb_gamma": "(0 when γ was not fitted)",
    "molecule_id": "id from the orientation file, or -1",
    "net_gradient": "Picasso's net gradient at the candidate (box_px), photons",
}


@dataclasses.dataclass(frozen=True)
class LocalizeSettings:
    """Detection and chunking settings.

    Attributes
    ----------
    chunk_frames : int
        Frames per work unit.
    threshold : float
        Detection threshold of the filtered image, in units of its noise (background shot
        noise plus read noise, so camera-independent).
    sigma_px : (float, float)
        Difference-of-Gaussians widths, pixels.
    nms_radius_px : int
        A candidate is the maximum within this radius (one per PSF, even an elongated one).
    min_separation_px : float or None
        Candidates closer than this to another are dropped (default (roi + 1)/2).
    roi : int or None
        ROI size, pixels (default the table's ``roi_max_px``).
    theta, phi : float or None
        One orientation for every candidate, rad (or an orientation file instead).
    params : str
        Fit parameter set (``xydNb`` default; ``xydNb+thetaphi`` fits the orientation).
    background : {"rim", "median"}
        Start value of each ROI's background: the mean of its one-pixel rim, or of the
        chunk's per-pixel temporal median (photons; for sparse, blinking emitters).
    polarization_max_photons : float or None
        With two polarisation channels: the background-corrected photons (per channel)
        of an in-plane dipole along that channel's polarisation; default the 99th
        percentile of the chunk's summed brightness.
    detector : {"dog", "gradient"}
        Difference of Gaussians with a noise-unit threshold (default), or Picasso's
        rule: maxima of the net gradient (the image gradient projected onto the unit
        vectors towards a ``box_px`` box's centre, summed) above ``min_net_gradient``
        (photons per pixel, on photon-converted frames).
    allow_external_data : bool
        Read movies whose frames are stored in other files (HDF5 external links,
        external storage, virtual datasets; multi-file OME-TIFF); those files are
        fingerprinted into the run's identity, so ``--resume`` refuses changed data.
    max_expansion : float
        A compressed movie may declare at most this many times its file size of frames.
    """

    chunk_frames: int = 200
    threshold: float = 6.0
    sigma_px: tuple = (1.5, 4.0)
    nms_radius_px: int = 4
    min_separation_px: float | None = None
    roi: int | None = None
    theta: float | None = None
    phi: float | None = None
    params: str = "xydNb"
    background: str = "rim"
    polarization_max_photons: float | None = None
    detector: str = "dog"
    box_px: int = 7
    min_net_gradient: float = 5000.0
    allow_external_data: bool = False
    max_expansion: float = MAX_EXPANSION

    def __post_init__(self):
        check_choice(self.detector, "detector", ("dog", "gradient"))
        check_choice(self.background, "background", ("rim", "median"))
        check_choice(self.params, "params", PARAM_SETS)
        if check_int(self.box_px, "box_px (--box)", 3) % 2 == 0:
            raise InputError(f"box_px (--box) must be odd, got {self.box_px}")
        check_int(self.chunk_frames, "chunk_frames (--chunk-frames)", 1, 1_000_000)
        check_int(self.nms_radius_px, "nms_radius_px", 1, 100)
        check_number(self.threshold, "threshold (--threshold, noise units)", 0.0,
                     low_open=True)
        check_number(self.min_net_gradient, "min_net_gradient (--min-net-gradient, photons)",
                     0.0, low_open=True)
        check_number(self.max_expansion, "max_expansion (--max-expansion)", 1.0)
        if self.polarization_max_photons is not None:
            check_number(self.polarization_max_photons,
                         "polarization_max_photons (--polarization-max-photons)", 0.0,
                         low_open=True)
        if self.min_separation_px is not None:
            check_number(self.min_separation_px, "min_separation_px", 0.0, low_open=True)
        if self.roi is not None:
            check_roi_size(self.roi, "roi")
        for name in ("theta", "phi"):
            if getattr(self, name) is not None:
                check_number(getattr(self, name), f"{name} (--{name}, rad)")
        if len(self.sigma_px) != 2:
            raise InputError(f"sigma_px must be two widths, got {self.sigma_px!r}")
        for v in self.sigma_px:
            check_number(v, "sigma_px", 0.0, low_open=True)


#: Variance (photons²) added to every pixel's noise in the detection threshold.
NOISE_FLOOR_PHOTONS = 1.0

#: Without a camera file, a movie whose darkest pixels (5th percentile of the first
#: frame) read above this many ADU gets a warning: it looks like raw camera counts.
DARK_LEVEL_WARN_ADU = 50.0

#: Fits below this p-value are counted as poor (the data are unlikely under the model).
POOR_FIT_P = 1e-3
#: When more than this fraction of fits is poor, the summary says what usually causes it.
POOR_FIT_WARN_FRACTION = 0.2


def poor_fit_hint(summary) -> str | None:
    """One line on the usual causes when many fits are poor, else None."""
    fitted = sum(v for k, v in summary["fits"].items() if k != "BAD_INPUT")
    if not fitted or summary["poor_fits"] <= POOR_FIT_WARN_FRACTION * fitted:
        return None
    return (f"{summary['poor_fits']} of {fitted} fits have p < {POOR_FIT_P:g}: the model does "
            "not describe the data; usually the table is for another microscope (pixel "
            "size, NA, wavelength, aberrations), the movie is in ADU without --camera, or "
            "the orientations are wrong")


# -- detection ---------------------------------------------------------------------------
def default_match_radius_px(optics) -> float:
    """Orientation-file match radius that follows the PSF: λ/NA in pixels, at least 3.

    A near-axial dipole's image is a donut of radius ~0.6 λ/NA, and its detected peak
    can sit on the ring, 3–6 px from the molecule at NA 0.7 (λ/NA = 9 px there): a fixed
    3 px radius dropped most of them. Candidates are kept (roi + 1)/2 apart, so a radius
    of λ/NA does not mix up neighbours.

    >>> from psflut import OpticalSystem
    >>> round(default_match_radius_px(OpticalSystem()), 2)
    8.99
    """
    return max(3.0, optics.wavelength_nm / optics.na / optics.pixel_size_nm)


class Candidates(NamedTuple):
    """Detected candidates of a stack of frames, in frame then row-major order."""

    #: (n,) int64: index of the frame in the stack.
    frame: np.ndarray
    #: (n,) int64: pixel (row, column) of the re-centred maximum.
    rows: np.ndarray
    cols: np.ndarray
    #: (n,) float64: Picasso's net gradient at the candidate (``box_px``), photons.
    net_gradient: np.ndarray
    #: Candidates within roi/2 of the edge, and closer than the minimum separation.
    dropped_border: int
    dropped_close: int
    #: Pixels whose photon count is not finite (only when converted here, see
    #: :func:`detect_frames`); filled with their frame's median before detection.
    missing_pixels: int = 0
    #: Frames whose float32 difference of Gaussians had a decision within its rounding,
    #: redone in float64 (the candidates are the float64 ones either way).
    float64_frames: int = 0


def detect_frames(photons, read_var, settings: LocalizeSettings, roi: int,
                  camera=None) -> Candidates:
    """Candidates of a stack of photon-converted frames (numba, one pass per frame).

    Parameters
    ----------
    photons : (k, h, w) or (h, w) ndarray
        Photon-converted frames (finite); camera counts when ``camera`` is given.
    read_var : (h, w) ndarray
        Read-noise variance, photons².
    settings : LocalizeSettings
    roi : int
    camera : (offset, adu_per_photon), optional
        (h, w) maps, ADU and ADU per photon: ``photons`` are camera counts of any
        numeric type, converted one frame at a time into one frame-sized buffer (no
        chunk-sized copy); a non-finite result is a missing pixel, filled by
        :func:`fill_missing` before detection and counted.

    Returns
    -------
    Candidates
        Every maximum above the threshold (difference of Gaussians in noise units, or
        the net gradient with ``detector="gradient"``), moved to the rounded centroid of
        the score in its (2 nms_radius_px + 1)² window, kept when a whole ROI fits and no
        other candidate is closer than ``min_separation_px``. Slow twin:
        ``tests/reference/detect_scipy.py``.
    """
    photons = np.asarray(photons) if camera is not None else np.asarray(photons, float)
    stack = photons[None] if photons.ndim == 2 else photons
    k, h, w = stack.shape
    read_var = np.ascontiguousarray(np.broadcast_to(np.asarray(read_var, float), (h, w)))
    if camera is not None:
        offset, gain = (np.ascontiguousarray(np.broadcast_to(a, (h, w)), float)
                        for a in camera)
        frame_buf = np.empty((1, h, w))
    r = settings.nms_radius_px
    half = roi // 2
    sep = float(settings.min_separation_px or (roi + 1) / 2)
    box = settings.box_px
    s1, s2 = settings.sigma_px
    w1, w2 = _gaussian_weights(s1), _gaussian_weights(s2)
    noise_scale = settings.threshold * math.sqrt(_dog_energy(s1, s2))
    scratch, line = np.empty((3, h, w)), np.empty((3, w + max(w1.size, w2.size) - 1))
    scratch32, line32 = np.empty((5, h, w), np.float32), np.empty(line.shape, np.float32)
    bg_memory = np.full((max(1, h // BACKGROUND_BLOCK_PX), max(1, w // BACKGROUND_BLOCK_PX), 2),
                        np.nan)  # the background blocks' values, a guess for the next frame
    rows = np.empty(h * w, np.int64)
    cols = np.empty(h * w, np.int64)
    ng = np.empty(h * w)
    out = [], [], [], []
    border = close = missing = float64_frames = 0
    if settings.detector == "gradient":
        limit = np.full((h, w), settings.min_net_gradient)
    for f in range(k):
        if camera is not None:
            bad = _detect.to_photons(stack[f:f + 1], offset, gain, frame_buf)
            img = frame_buf[0]
            if bad:
                missing += bad
                fill_missing(img)
        else:
            img = np.ascontiguousarray(stack[f])
        if settings.detector == "gradient":
            score = np.ascontiguousarray(net_gradient(img, box))
            n = _detect.local_maxima(score, limit, box // 2, rows, cols)
            m, nb, nc = _detect.finish_candidates(score, img, rows, cols, min(n, rows.size),
                                                  r, half, sep, box, ng)
        else:
            m, nb, nc, used32 = _detect.detect_frame(
                img, read_var, w1, w2, noise_scale, NOISE_FLOOR_PHOTONS, r,
                BACKGROUND_BLOCK_PX, BACKGROUND_PERCENTILE, scratch, line, scratch32, line32,
                rows, cols, (half, sep, box), ng, bg_memory)
            float64_frames += not used32
        border += nb
        close += nc
        for lst, v in zip(out, (np.full(m, f), rows[:m], cols[:m], ng[:m])):
            lst.append(v.copy())
    cat = [np.concatenate(v) if v else np.zeros(0, t)
           for v, t in zip(out, (np.int64, np.int64, np.int64, float))]
    return Candidates(*cat, border, close, missing, float64_frames)


def fill_missing(img) -> None:
    """Non-finite pixels of a frame set to the median of its finite ones (0 if none), in
    place."""
    bad = ~np.isfinite(img)
    img[bad] = np.median(img[~bad]) if not bad.all() else 0.0


def detect(photons, read_var, settings: LocalizeSettings, roi: int):
    """Candidates of one frame: :func:`detect_frames` of a (h, w) frame.

    Returns
    -------
    rows, cols : (k,) int arrays
        Kept candidates (pixel of the re-centred maximum).
    dropped_border, dropped_close : int
    """
    c = detect_frames(photons, read_var, settings, roi)
    return c.rows, c.cols, c.dropped_border, c.dropped_close


#: Background map for the detection threshold: this percentile of blocks of this size.
BACKGROUND_PERCENTILE = 30.0
BACKGROUND_BLOCK_PX = 32


def net_gradient(img, box: int) -> np.ndarray:
    """Picasso's net gradient at every pixel: Σ over the ``box`` x ``box`` neighbourhood
    (centre excluded) of the image gradient projected onto the unit vector pointing from
    that pixel to the centre. Large and positive at the centre of a spot."""
    gy, gx = np.gradient(img)
    h = box // 2
    ky, kx = np.mgrid[-h:h + 1, -h:h + 1].astype(float)
    norm = np.hypot(kx, ky)
    norm[h, h] = np.inf
    # the pixel at offset k from the centre contributes g(r + k) · (−k/|k|)
    return (ndimage.correlate(gx, -kx / norm, mode="nearest")
            + ndimage.correlate(gy, -ky / norm, mode="nearest"))


@functools.lru_cache(maxsize=8)
def _gaussian_weights(sigma):
    """scipy.ndimage.gaussian_filter's 1-D weights (truncated at 4 σ)."""
    radius = int(4.0 * sigma + 0.5)
    x = np.arange(-radius, radius + 1, dtype=float)
    phi = np.exp(-0.5 / (sigma * sigma) * x * x)
    return phi / phi.sum()


@functools.lru_cache(maxsize=8)
def _dog_energy(s1, s2):
    n = int(6 * s2) | 1
    delta = np.zeros((n, n))
    delta[n // 2, n // 2] = 1.0
    k = ndimage.gaussian_filter(delta, s1) - ndimage.gaussian_filter(delta, s2)
    return float(np.sum(k * k))


def extract_rois(frames, rows, cols, roi, frame=None):
    """(k, roi, roi) float64 cut-outs centred on the candidates (all inside): of the
    (h, w) ``frames``, or of frames ``frame`` (k,) of a (n, h, w) stack
    (:func:`psflut._roi.cut_out`)."""
    return cut_out(frames, rows, cols, roi, frame)


# -- orientation files -------------------------------------------------------------------
class OrientationTable:
    """Per-molecule orientations matched to candidates by position within a radius.

    The file: CSV with a header or HDF5 datasets; columns ``frame`` (0-based), ``x``,
    ``y`` (camera pixels, pixel centre = integer), ``theta``, ``phi`` (rad): matched in
    that frame; or ``id``, ``x``, ``y``, ``theta``, ``phi`` without ``frame``: one
    fixed molecule per id, matched in every frame (fixed dipoles do not move), and its id
    reported with each localization. Other columns (uncertainties, ...) are ignored.
    """

    COLUMNS = ("x", "y", "theta", "phi")

    def __init__(self, path, radius_px: float = 3.0):
        self.path = Path(path)
        cols = read_columns(self.path, self.COLUMNS, optional=("frame", "id"))
        #: One molecule per id, in every frame (no ``frame`` column).
        self.by_id = "frame" not in cols
        if self.by_id:
            if "id" not in cols:
                raise InputError(f"{self.path}: needs a 'frame' column (0-based) or an 'id' "
                                 "column (fixed molecules, matched in every frame)")
            cols["frame"] = np.zeros(cols["id"].size)
        f = cols["frame"]
        if np.any(f < 0) or np.any(f != np.round(f)):
            bad = f[(f < 0) | (f != np.round(f))][0]
            raise InputError(f"{self.path}: frame must be a whole number >= 0 (0-based), "
                             f"got {bad:g}")
        self.radius = float(radius_px)
        cols.setdefault("id", np.full(f.size, -1.0))
        order = np.argsort(cols["frame"], kind="stable")
        self.cols = {k: np.asarray(v, float)[order] for k, v in cols.items()}
        frames = self.cols["frame"].astype(np.int64)
        uniq, first = np.unique(frames, return_index=True)
        last = np.r_[first[1:], frames.size]
        self.starts = {int(fr): (int(a), int(b)) for fr, a, b in zip(uniq, first, last)}

    def match(self, frame, x, y):
        """(theta, phi, found, id) for candidates of one frame at pixel positions x, y."""
        n = len(x)
        theta, phi, found = np.zeros(n), np.zeros(n), np.zeros(n, bool)
        ids = np.full(n, -1, np.int64)
        key = 0 if self.by_id else frame
        if key not in self.starts or n == 0:
            return theta, phi, found, ids
        a, b = self.starts[key]
        fx, fy = self.cols["x"][a:b], self.cols["y"][a:b]
        d2 = (np.asarray(x)[:, None] - fx[None]) ** 2 + (np.asarray(y)[:, None] - fy[None]) ** 2
        j = d2.argmin(axis=1)
        found = d2[np.arange(n), j] <= self.radius ** 2
        theta = self.cols["theta"][a:b][j]
        phi = self.cols["phi"][a:b][j]
        ids = np.where(found, self.cols["id"][a:b][j], -1).astype(np.int64)
        return theta, phi, found, ids

    def match_frames(self, frames, x, y):
        """:meth:`match` for candidates of several frames: ``frames``, x, y (n,)."""
        frames = np.asarray(frames)
        if self.by_id:
            return self.match(0, x, y)
        n = frames.size
        theta, phi, found = np.zeros(n), np.zeros(n), np.zeros(n, bool)
        ids = np.full(n, -1, np.int64)
        x, y = np.asarray(x), np.asarray(y)
        for f in np.unique(frames):
            sel = np.flatnonzero(frames == f)
            theta[sel], phi[sel], found[sel], ids[sel] = self.match(int(f), x[sel], y[sel])
        return theta, phi, found, ids


# -- one chunk -----------------------------------------------------------------------------
def _file_stamp(path) -> tuple:
    """(resolved path, modification time, size): an input file as the caches know it."""
    p = Path(path).resolve()
    st = p.stat()
    return str(p), st.st_mtime_ns, st.st_size


#: Tables and orientation files opened in this process, by file stamp (the last few): a
#: run's own check of its inputs and every chunk share one open (a table's open checks
#: its pupil-power matrix against the optics, ~15 ms).
_OPENED: dict = {}


def _opened(kind, path, open_, *args):
    try:
        key = (kind, _file_stamp(path), args)
    except OSError:  # missing or unreadable: the opener says so in its own words
        return open_(path, *args)
    if key not in _OPENED:
        if len(_OPENED) >= 8:
            _OPENED.pop(next(iter(_OPENED)), None)
        _OPENED[key] = open_(path, *args)
    return _OPENED[key]


def _open_table(path):
    return _opened("table", path, PSFTable.open)


@functools.lru_cache(maxsize=4)
def _camera_maps(camera, shape, stamp):
    """The camera's maps, read once per process while the map files are unchanged
    (``stamp``: their paths and modification times); chunks use them read-only."""
    return camera.maps(shape)


def _map_stamp(camera):
    return tuple((str(p), p.stat().st_mtime_ns) for p in camera.map_paths() if p.exists())


def _open_orientations(path, radius):
    return _opened("orientations", path, OrientationTable, radius)


def polarization_orientations(i_a, i_b, i_max):
    """Orientation candidates from two orthogonal excitation polarisations (x, then y).

    Excitation ∝ cos²(angle to the field): I_A ∝ sin²θ cos²φ, I_B ∝ sin²θ sin²φ, so
    φ₀ = atan(√(I_B/I_A)) and sin²θ = (I_A + I_B)/I_max, with I_max the brightness of
    an in-plane dipole along a polarisation. Only |cos φ|, |sin φ| and |cos θ| are
    determined: the four axes φ ∈ {φ₀, −φ₀, π − φ₀, π + φ₀} at θ₀ look alike in
    intensity (±φ and the tilt sign) and differ in the PSF; the fit picks one.

    Returns
    -------
    theta : (n,) ndarray
    phis : (4, n) ndarray
    """
    i_a, i_b = (np.maximum(np.nan_to_num(i, nan=0.0), 0.0) for i in (i_a, i_b))
    phi0 = np.arctan2(np.sqrt(i_b), np.sqrt(i_a))
    theta = np.arcsin(np.sqrt(np.clip((i_a + i_b) / i_max, 0.0, 1.0)))
    return theta, np.stack([phi0, -phi0, np.pi - phi0, np.pi + phi0])


def _channel_photons(frames_adu, camera: CameraMaps, frame, rows, cols, roi):
    """Background-corrected photons of each ROI (rim median as background); ROIs of
    frames ``frame`` of the (n, h, w) stack ``frames_adu``."""
    photons = extract_rois(camera.photons(frames_adu), rows, cols, roi, frame)
    rim = np.concatenate([photons[:, 0], photons[:, -1], photons[:, 1:-1, 0],
                          photons[:, 1:-1, -1]], axis=1)
    return photons.sum(axis=(1, 2)) - np.median(rim, axis=1) * roi * roi


def _open_movie(path, settings: LocalizeSettings):
    return open_movie(path, settings.allow_external_data, settings.max_expansion)


def _external_content(paths, settings: LocalizeSettings) -> dict:
    """Fingerprints of the other files the movies' frames come from
    (``allow_external_data``): a resumed run refuses data that changed behind a link."""
    return {str(q): fingerprint(q) for p in paths
            for q in _open_movie(p, settings).sources}


def process_chunk(movie_path, table_path, camera: Camera, settings: LocalizeSettings,
                  start: int, stop: int, orientation_path=None, radius_px: float = 3.0,
                  polarization=None):
    """Detect, extract, fit frames ``start`` … ``stop − 1``; returns columns and counts.

    ``polarization``: two movie paths (excitation polarised along x, along y), frame for
    frame with the movie, instead of an orientation file or constants.
    """
    movie = _open_movie(movie_path, settings)
    table = _open_table(str(table_path))
    roi = settings.roi or table.config.roi_max_px
    maps = _camera_maps(camera, movie.shape, _map_stamp(camera))
    frames = movie.read(start, stop, dtype=None)   # camera counts, the file's type
    counts = {"candidates": 0, "dropped_border": 0, "dropped_close": 0,
              "no_orientation": 0, "refitted": 0, "missing_pixels": 0,
              "rois_with_missing_pixels": 0}
    orient = _open_orientations(str(orientation_path), radius_px) if orientation_path else None
    pol = None
    if polarization is not None:
        pol = [_open_movie(p, settings).read(start, stop) for p in polarization]
    offset_gain = maps.arrays()[:2]
    if settings.background == "median":  # of the photons, before missing pixels are filled
        photons = np.empty(frames.shape)
        n_missing = _detect.to_photons(frames, *(np.ascontiguousarray(np.broadcast_to(
            a, frames.shape[1:]), float) for a in offset_gain), photons)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a pixel missing in every frame
            median = np.nan_to_num(np.nanmedian(photons, axis=0))
        if n_missing:
            for k in np.flatnonzero(~np.isfinite(photons).all(axis=(1, 2))):
                fill_missing(photons[k])
        cand = detect_frames(photons, maps.read_variance_photons2, settings, roi)
        del photons
    else:  # converted frame by frame inside the detection
        median = None
        cand = detect_frames(frames, maps.read_variance_photons2, settings, roi,
                             camera=offset_gain)
        n_missing = cand.missing_pixels
    # missing data stays local to the ROIs that contain them (BAD_INPUT)
    counts["missing_pixels"] = n_missing
    counts["candidates"] = cand.frame.size + cand.dropped_border + cand.dropped_close
    counts["dropped_border"] = cand.dropped_border
    counts["dropped_close"] = cand.dropped_close
    local, rows, cols, ng = cand.frame, cand.rows, cand.cols, cand.net_gradient
    mol = np.full(rows.size, -1, np.int64)
    if pol is not None:  # brightness per channel; orientations from the whole chunk below
        theta = np.stack([_channel_photons(c, maps, local, rows, cols, roi) for c in pol])
        phi = np.zeros(rows.size)
    elif orient is not None:
        theta, phi, found, mol = orient.match_frames(start + local, cols, rows)
        counts["no_orientation"] = int(np.sum(~found))
        local, rows, cols, ng = local[found], rows[found], cols[found], ng[found]
        theta, phi, mol = theta[found], phi[found], mol[found]
    else:  # constants; for a fitted orientation without them, an uninformed start
        theta = np.full(rows.size, math.pi / 4 if settings.theta is None else settings.theta)
        phi = np.full(rows.size, math.pi / 4 if settings.phi is None else settings.phi)
    out = {c: np.zeros(0) for c in COLUMNS}
    if rows.size:
        frame_idx = start + local
        rois = extract_rois(frames, rows, cols, roi, local)
        if n_missing:
            counts["rois_with_missing_pixels"] = int(np.sum(
                ~np.isfinite(rois).all(axis=(1, 2))))
        cam = maps.cutouts(rows, cols, roi)
        bg = (np.maximum(extract_rois(median, rows, cols, roi).mean(axis=(1, 2)), 0.0)
              if median is not None else None)
        orient_free = "theta" in settings.params
        if pol is not None:
            theta, phis = polarization_orientations(theta[0], theta[1],
                                                    settings.polarization_max_photons)
            res, choice, margin = best_of([fit_rois(table, rois, theta, ph,
                                                    params=settings.params, camera=cam,
                                                    background=bg) for ph in phis])
            res.ambiguous = margin < 1.0  # the channels cannot tell φ from its mirror
            counts["orientation_ambiguous"] = int(res.ambiguous.sum())
            phi = phis[choice, np.arange(choice.size)]
        elif orient_free and settings.theta is None:
            res, ambiguous = fit_orientation(table, rois, params=settings.params, camera=cam,
                                             background=bg)
            counts["orientation_ambiguous"] = int(ambiguous.sum())
            theta, phi = res.theta, res.phi
        else:
            res = fit_rois(table, rois, *_orientation_args(orient, settings, theta, phi),
                           params=settings.params, camera=cam, background=bg)
        pix = table.optics.pixel_size_nm
        # A ROI whose fit reached the table's lateral offset bound was centred off the
        # emitter (the maximum of a donut-like PSF sits on its ring): re-centre it on the
        # fitted position and fit again, once.
        lim = table.max_offset_nm(roi) * (1 - 1e-6)
        redo = np.flatnonzero((res.status == FitStatus.HIT_BOUND)
                              & ((np.abs(res.x_nm) >= lim) | (np.abs(res.y_nm) >= lim)))
        if redo.size:
            half = roi // 2
            h, w = movie.shape
            nr = np.clip(rows[redo] + np.rint(res.y_nm[redo] / pix).astype(int), half,
                         h - half - 1)
            nc = np.clip(cols[redo] + np.rint(res.x_nm[redo] / pix).astype(int), half,
                         w - half - 1)
            new_rois = extract_rois(frames, nr, nc, roi, local[redo])
            new_cam = maps.cutouts(nr, nc, roi)
            init = (res.theta[redo], res.phi[redo]) if orient_free and settings.theta is None \
                else _orientation_args(orient if pol is None else pol, settings, theta[redo],
                                       phi[redo])
            again = fit_rois(table, new_rois, *init, params=settings.params, camera=new_cam,
                             background=None if bg is None else bg[redo])
            better = again.loglik > res.loglik[redo]
            take = redo[better]
            rows[take], cols[take] = nr[better], nc[better]
            res = _replace_rows(res, take, again, better)
        counts["refitted"] = int(redo.size)
        x_px = cols + res.x_nm / pix
        y_px = rows + res.y_nm / pix
        crb = res.crb
        out = {"frame": frame_idx, "x_px": x_px, "y_px": y_px, "x_nm": x_px * pix,
               "y_nm": y_px * pix, "z_nm": res.d_nm, "photons": res.photons,
               "background": res.background, "crb_x_nm": crb.get("x", 0 * x_px),
               "crb_y_nm": crb.get("y", 0 * x_px), "crb_z_nm": crb.get("d", 0 * x_px),
               "crb_photons": crb.get("photons", 0 * x_px),
               "crb_background": crb.get("background", 0 * x_px), "loglik": res.loglik,
               "p_value": res.p_value,
               "iterations": res.iterations, "status": res.status,
               "theta": res.theta if orient_free else theta,
               "phi": res.phi if orient_free else phi,
               "crb_theta": crb.get("theta", 0 * x_px), "crb_phi": crb.get("phi", 0 * x_px),
               "ambiguous": res.ambiguous, "gamma": res.gamma,
               "crb_gamma": crb.get("gamma", 0 * x_px),
               "molecule_id": mol, "net_gradient": ng}
    ints = ("frame", "iterations", "status", "molecule_id", "ambiguous")
    out = {k: np.asarray(v, np.int64 if k in ints else float) for k, v in out.items()}
    return out, counts


def _orientation_args(source, settings, theta, phi):
    """The orientation to hand to fit_rois: the scalars of a constant orientation (the
    table collapsed to one bank, whatever the chunk holds), else per-ROI arrays."""
    if source is None and settings.theta is not None:
        return settings.theta, settings.phi
    return theta, phi


def _replace_rows(res, idx, other, sel):
    """A copy of FitResult ``res`` with rows ``idx`` taken from ``other``'s rows ``sel``."""
    fields = {}
    for f in dataclasses.fields(res):
        v = getattr(res, f.name)
        if isinstance(v, np.ndarray):
            v = v.copy()
            v[idx] = getattr(other, f.name)[sel]
        elif isinstance(v, dict):
            v = {k: a.copy() for k, a in v.items()}
            for k in v:
                v[k][idx] = other.crb[k][sel]
        fields[f.name] = v
    return type(res)(**fields)


# -- the run ---------------------------------------------------------------------------------
def chunks(n_frames: int, chunk_frames: int):
    return [(a, min(a + chunk_frames, n_frames)) for a in range(0, n_frames, chunk_frames)]


def localize(movie_path, table_path, output, camera: Camera | None = None,
             settings: LocalizeSettings | None = None, orientation_path=None,
             executor: Executor | None = None, resume: bool = False, progress: bool = True,
             provenance: dict | None = None, echo=print, radius_px: float | None = None,
             polarization=None, formats=("native",), plot: bool = False,
             overwrite: bool = False, camera_given: bool | None = None,
             picasso_all_rows: bool = False) -> dict:
    """Localize a whole movie; writes ``output`` (native HDF5) and returns a summary.

    Parameters
    ----------
    movie_path : path
    table_path : path or str
        A table file, or a built-in recipe's name (its cached table: see
        :func:`psflut.table.table_path`).
    output : path
        Native HDF5 localization file (written at the end, atomically).
    camera : Camera, optional
        Default ``Camera()`` (ADU = photons).
    settings : LocalizeSettings, optional
    orientation_path : path, optional
        Per-molecule orientations (:class:`OrientationTable`); otherwise
        ``settings.theta``/``phi`` (required then, unless the orientation is fitted).
    executor : concurrent.futures.Executor, optional
        Runs :func:`process_chunk` calls; default threads in this process
        (:func:`pipeline_threads`).
    resume : bool
        Continue from the chunks finished by an interrupted run with the same output,
        inputs (checked by content) and settings.
    radius_px : float, optional
        Orientation-file match radius, pixels (default :func:`default_match_radius_px`).
    polarization : (path, path), optional
        Movies under excitation polarised along x and along y.
    formats : sequence of str
        ``native`` and names of :data:`psflut.io.OUTPUT_FORMATS`, written beside it.
    plot : bool
        Also write ``OUT.png`` (:func:`psflut.plots.plot_localizations`).
    overwrite : bool
        Replace existing outputs (never inputs).
    camera_given : bool, optional
        Whether the user gave a camera (for the dark-level check); default: ``camera``
        is not None.
    picasso_all_rows : bool
        The Picasso file keeps every fit, with its status (default: CONVERGED only).

    Returns
    -------
    dict
        ``frames``, ``candidates``, dropped counts, ``fits`` by status, ``poor_fits``,
        ``median_crb_x_nm``, ``localizations``, ``seconds`` and ``per_second`` (the
        run itself), ``kernel_warm_up_s`` (loading or compiling the numba kernels,
        before it), ``written`` (the output paths).
    """
    camera_given = camera is not None if camera_given is None else camera_given
    camera = Camera() if camera is None else camera
    settings = LocalizeSettings() if settings is None else settings
    if radius_px is not None:
        check_number(radius_px, "radius_px (--match-radius, px)", 0.0, low_open=True)
    formats = check_formats(formats)
    movie = _open_movie(movie_path, settings)            # one-line errors before any work
    table_path = table_path_of(table_path, echo=echo, progress=progress)
    table = _open_table(table_path)
    if radius_px is None:
        radius_px = default_match_radius_px(table.optics)
    roi = settings.roi or table.config.roi_max_px
    if table.max_offset_nm(roi) < 0:
        raise InputError(f"{table_path}: serves ROIs up to {table.config.roi_max_px} px, "
                         f"not {roi}")
    pix = table.optics.pixel_size_nm
    if movie.pixel_size_nm and abs(movie.pixel_size_nm / pix - 1) > 0.01:
        raise InputError(f"{movie_path}: pixel size {movie.pixel_size_nm:g} nm in the file, "
                         f"the table {table_path} is for {pix:g} nm")
    if min(movie.shape) < roi:
        raise InputError(f"{movie_path}: frames {movie.shape} are smaller than the {roi} px "
                         "ROI of the table")
    frame_bytes = CHUNK_BYTES_PER_PIXEL * (2 if settings.background == "median" else 1) \
        * int(np.prod(movie.shape))
    chunk = min(settings.chunk_frames, movie.n_frames)
    if chunk * frame_bytes > MAX_CHUNK_BYTES:
        fits = MAX_CHUNK_BYTES // frame_bytes
        raise InputError(f"{movie_path}: a chunk of {chunk} frames of {movie.shape[0]} x "
                         f"{movie.shape[1]} px needs {chunk * frame_bytes / 2**30:.1f} GiB; "
                         + (f"use --chunk-frames {fits} or fewer" if fits else
                            "a single frame exceeds the memory limit")
                         + f" (limit {MAX_CHUNK_BYTES >> 30} GiB a chunk)")
    maps = camera.maps(movie.shape)           # shape and unit checks of the map files
    orient_free = "theta" in settings.params
    if polarization is not None:
        if orientation_path is not None or len(polarization) != 2:
            raise InputError("--polarization takes two movies and excludes --orientation")
        for p in polarization:
            m = _open_movie(p, settings)
            if (m.n_frames, m.shape) != (movie.n_frames, movie.shape):
                raise InputError(f"{p}: {m.n_frames} frames of {m.shape}, the movie has "
                                 f"{movie.n_frames} of {movie.shape}")
    elif orientation_path is not None:
        _open_orientations(orientation_path, radius_px)  # missing columns fail here
    elif not orient_free and (settings.theta is None or settings.phi is None):
        raise InputError("give --theta and --phi (rad), --orientation FILE, or --fit-orientation "
                         "(the orientation fitted per molecule)")
    if not camera_given:
        _warn_dark_level(movie, echo)

    output = Path(output)
    if not output.parent.is_dir():
        raise InputError(f"{output}: folder {output.parent} does not exist")
    parts = output.with_name(output.name + ".parts")
    outputs = {"localization file": output, **format_paths(output, formats)}
    if plot:
        outputs["plot"] = output.with_suffix(".png")
    inputs = {"movie": movie_path, "table": table_path, "camera file": camera.source
              if camera.source != "camera" else None, "orientation file": orientation_path,
              **{f"camera {p.stem} map": p for p in camera.map_paths()},
              **{f"polarization movie {i + 1}": p for i, p in enumerate(polarization or ())}}
    check_outputs({**outputs, "parts folder": parts}, inputs, overwrite=True)
    check_outputs(outputs, {}, overwrite=overwrite)
    lock = _RunLock(parts, output) if parts.exists() else None
    before = {p: _stamp_of(p) for p in outputs.values()}
    created = False
    try:
        if parts.exists() and not resume:
            if not overwrite:
                raise InputError(f"{parts} exists from an interrupted run: use --resume to "
                                 "continue it, or --overwrite to start again")
            shutil.rmtree(parts)

        # The run's identity: a resumed run must be the same run, or parts would mix. Inputs
        # are identified by content (size, time, sampled hash), not only by path.
        movie_path, table_path = Path(movie_path).resolve(), Path(table_path).resolve()
        if orientation_path is not None:
            orientation_path = Path(orientation_path).resolve()
        if polarization is not None:
            polarization = tuple(Path(p).resolve() for p in polarization)
        if polarization is not None and settings.polarization_max_photons is None:
            settings = dataclasses.replace(settings, polarization_max_photons=(
                _polarization_max_photons(movie, polarization, maps, settings, roi)))
            echo(f"polarization: an in-plane dipole gives {settings.polarization_max_photons:.0f} "
                 "photons per channel (the 99th percentile of a sample of the movie; "
                 "--polarization-max-photons sets it)")
        identity = json.dumps({"movie": str(movie_path), "movie_content": fingerprint(movie_path),
                               "frames": movie.n_frames, "table": table.sha256,
                               "camera": camera.sha256(), "settings": dataclasses.asdict(settings),
                               "orientation": str(orientation_path),
                               "orientation_content": orientation_path and fingerprint(
                                   orientation_path),
                               "radius_px": radius_px, "polarization": str(polarization),
                               "polarization_content": [fingerprint(p) for p in
                                                        polarization or ()],
                               "external_content": _external_content(
                                   [movie_path, *(polarization or ())], settings)},
                              sort_keys=True)
        run_id = hashlib.sha256(identity.encode()).hexdigest()
        created = not parts.exists()
        parts.mkdir(exist_ok=True)
        if lock is None or created:  # one run at a time writes this output
            if lock is not None:
                lock.release()
            lock = _RunLock(parts, output)
        stamp = parts / "run.json"
        if stamp.exists() and stamp.read_text() != identity:
            raise InputError(f"{parts} belongs to a run with other inputs or settings (or its "
                             "inputs changed since); use --overwrite to start again")
        if not stamp.exists():
            with atomic_path(stamp) as tmp:
                tmp.write_text(identity)
        work = chunks(movie.n_frames, settings.chunk_frames)
        todo = []
        for i, (a, b) in enumerate(work):
            part = parts / f"chunk_{i:06d}.h5"
            if part.exists():
                problem = check_part(part, COLUMNS, run_id, i, a, b)
                if problem is None:
                    continue
                echo(f"redoing {part.name}: {problem}")
            todo.append((i, a, b))
        if resume:
            echo(f"resuming: {len(work) - len(todo)} of {len(work)} chunks done before")
        own = executor is None
        if own:
            # a chunk's frames as read, and as float64 photons with the median background
            per_px = 8 * (2 if settings.background == "median" else 1)
            workers, fit_threads = pipeline_threads(
                len(todo), chunk_bytes=settings.chunk_frames * int(np.prod(movie.shape)) * per_px)
            executor = ThreadPoolExecutor(max_workers=workers, initializer=_flags.set_threads,
                                          initargs=(fit_threads,))
        # The kernels compile (once per installation) or load from the cache here, outside
        # the timed run: a 2-frame chunk of the movie itself, so every kernel the run needs,
        # and the fitter on one ROI and on a parallel batch of the table's own.
        def warm_up():
            warm_up_fit(table, settings.params, orientation=orient_free)
            process_chunk(str(movie_path), str(table_path), camera, settings, 0,
                          min(2, movie.n_frames),
                          None if orientation_path is None else str(orientation_path), radius_px,
                          None if polarization is None else tuple(map(str, polarization)))
        try:
            warm_up_s = prepare_kernels(warm_up, echo if progress else (lambda *_: None),
                                        echo) if todo else 0.0
        except InputError as exc:
            if own:
                executor.shutdown(wait=False)
            if created:
                shutil.rmtree(parts, ignore_errors=True)
            raise InputError(f"frames 0..{min(2, movie.n_frames) - 1}: {exc}") from None
        t0 = time.perf_counter()
        fresh = {}  # chunk -> (columns, counts) of the chunks this run wrote
        try:
            futures = {executor.submit(process_chunk, str(movie_path), str(table_path), camera,
                                       settings, a, b, None if orientation_path is None
                                       else str(orientation_path), radius_px,
                                       None if polarization is None
                                       else tuple(map(str, polarization))): (i, a, b)
                       for i, a, b in todo}
            for fut in tqdm(_as_completed(futures), total=len(futures), desc="localize",
                            unit="chunk", disable=not progress):
                i, a, b = futures.pop(fut)  # a finished chunk leaves memory once written
                try:
                    cols, counts = fut.result()
                except InputError as exc:
                    # Bad input fails the same way again: report it where it happened, and
                    # leave nothing that would stand in the way of the corrected run.
                    for other in futures:
                        other.cancel()
                    if created:
                        shutil.rmtree(parts, ignore_errors=True)
                    raise InputError(f"frames {a}..{b - 1}: {exc}") from None
                write_part(parts / f"chunk_{i:06d}.h5", cols, counts,
                           {"run": run_id, "chunk": i, "start": a, "stop": b})
                fresh[i] = cols, {k: int(v) for k, v in counts.items()}
        finally:
            if own:
                executor.shutdown(wait=True, cancel_futures=True)
        seconds = time.perf_counter() - t0
        pieces, totals = [], {}
        for i in range(len(work)):  # this run's chunks as written, earlier runs' from disk
            cols, counts = fresh.pop(i) if i in fresh else read_part(
                parts / f"chunk_{i:06d}.h5", tuple(COLUMNS))
            pieces.append(cols)
            for k, v in counts.items():
                totals[k] = totals.get(k, 0) + v
        all_cols = {k: np.concatenate([p[k] for p in pieces]) for k in COLUMNS}
        order = np.lexsort((all_cols["x_px"], all_cols["y_px"], all_cols["frame"]))
        all_cols = {k: v[order] for k, v in all_cols.items()}
        fitted = all_cols["status"] != FitStatus.BAD_INPUT
        summary = {"frames": movie.n_frames, **totals,
                   "fits": {s.name: int(np.sum(all_cols["status"] == s)) for s in FitStatus},
                   "poor_fits": int(np.sum(fitted & (all_cols["p_value"] < POOR_FIT_P))),
                   "localizations": int(all_cols["frame"].size),
                   # over the fits that ran (a BAD_INPUT row has no CRB); 0 when none did
                   "median_crb_x_nm": float(np.median(all_cols["crb_x_nm"][fitted]))
                   if fitted.any() else 0.0,
                   "seconds": seconds, "kernel_warm_up_s": warm_up_s,
                   "per_second": float(all_cols["frame"].size / seconds) if todo and seconds > 0
                   else 0.0}
        meta = {"table_sha256": table.sha256, "camera": camera.to_dict(),
                "camera_sha256": camera.sha256(), "settings": dataclasses.asdict(settings),
                "movie": str(movie_path), "frame_shape": list(movie.shape),
                "frames": movie.n_frames, "roi_px": roi,
                "pixel_size_nm": table.optics.pixel_size_nm,
                "psf_sigma_nm": psf_sigma_nm(table.optics.wavelength_nm, table.optics.na),
                **(provenance or {})}
        write_localizations(output, all_cols, COLUMNS, meta, summary)
        written = write_formats(output, formats, picasso_all_rows=picasso_all_rows)
        if plot:
            written.append(plot_localizations(all_cols, meta, outputs["plot"]))
        shutil.rmtree(parts)
        summary["written"] = [str(p) for p in written]
        return summary
    except OSError as exc:
        if exc.errno not in NO_ROOM:
            raise
        raise _no_room(exc, parts, created, before) from None
    finally:
        if lock is not None:
            lock.release()


def _stamp_of(path: Path):
    return path.stat().st_mtime_ns if path.exists() else None


def _no_room(exc: OSError, parts: Path, created: bool, before: dict) -> OSError:
    """A full disk: what this run wrote of its outputs goes, its finished chunks stay for
    --resume (none: the parts folder it created goes too); one line that says so."""
    for p, stamp in before.items():
        if _stamp_of(p) != stamp:
            p.unlink(missing_ok=True)
    done = len(list(parts.glob("chunk_*.h5"))) if parts.is_dir() else 0
    if done == 0 and created:
        shutil.rmtree(parts, ignore_errors=True)
        kept = "nothing was kept"
    else:
        kept = (f"{done} finished chunk(s) are kept in {parts}: free space and continue with "
                "--resume")
    out = OSError(f"{exc}; {kept}")
    out.errno = exc.errno
    return out


class _RunLock:
    """An exclusive lock on a run's parts folder (``flock`` on the folder itself), held
    while the run writes there: a second run on the same output, or a ``--resume`` while
    the first still runs, is refused instead of mixing or deleting its parts."""

    def __init__(self, parts: Path, output: Path):
        self.fd = os.open(parts, os.O_RDONLY)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self.fd)
            raise InputError(f"{output}: another psflut localize run is writing it ({parts} "
                             "is locked); wait for it to finish, or choose another -o") \
                from None

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


#: Bytes a chunk holds per pixel of its frames (float64 photons; twice with the median
#: background), and the most one chunk may hold: a file that declares huge frames is
#: refused before any allocation, with the --chunk-frames that fits.
CHUNK_BYTES_PER_PIXEL = 8
MAX_CHUNK_BYTES = 16 << 30


#: Chunks in flight at most in the default pipeline (its memory is this many chunks).
MAX_PIPELINE_THREADS = 8
#: ... and beyond two chunks, no more than this many bytes of chunks in flight.
MAX_PIPELINE_BYTES = 2 << 30


def pipeline_threads(n_chunks: int, cores: int | None = None,
                     chunk_bytes: int = 0) -> tuple[int, int]:
    """(chunk threads, fitter threads per chunk) of the default pipeline: one chunk per
    core, each fitting its ROIs in cores // chunks threads: whole chunks side by side
    keep every core busy with detection and fits alike (3-6 % faster on 2 cores than two
    chunks whose fits each take both cores), and a movie of fewer chunks than cores still
    fits in parallel. At most :data:`MAX_PIPELINE_THREADS` chunks, and beyond two only
    as many as :data:`MAX_PIPELINE_BYTES` holds at ``chunk_bytes`` each (large frames:
    memory stays that of two chunks, as in a pipeline of two).
    ``cores``: numba's thread count (``NUMBA_NUM_THREADS``) by default."""
    cores = _flags.cores() if cores is None else cores
    fit_in_memory = MAX_PIPELINE_BYTES // chunk_bytes if chunk_bytes > 0 else cores
    workers = min(cores, MAX_PIPELINE_THREADS, n_chunks, max(2, fit_in_memory))
    workers = max(1, workers)
    return workers, max(1, cores // workers)


#: A warm-up still running after this many seconds is compiling: say so.
COMPILE_NOTE_AFTER_S = 3.0


def prepare_kernels(work, echo=print, report=None) -> float:
    """Run ``work()`` (a small job that calls every kernel a run needs) and return its
    seconds; when it takes longer than :data:`COMPILE_NOTE_AFTER_S`, numba is compiling
    (the first run after installing or upgrading) and ``echo`` says so meanwhile.
    ``report`` (default ``echo``) gets the line saying what was compiled or loaded
    (:func:`psflut._warmup.one_time`)."""
    done = threading.Event()

    def note():
        if not done.wait(COMPILE_NOTE_AFTER_S):
            echo("compiling the numba kernels (once per installation; a few minutes)...")
    threading.Thread(target=note, daemon=True).start()
    try:
        with one_time(echo if report is None else report) as out:
            work()
    finally:
        done.set()
    return out["seconds"]


def _as_completed(futures, poll_s: float = 0.2):
    """``as_completed`` that looks for a stop request while it waits."""
    pending = set(futures)
    while pending:
        done, pending = wait(pending, timeout=poll_s, return_when=FIRST_COMPLETED)
        _stop.check()
        yield from done


def _warn_dark_level(movie, echo) -> None:
    """One line when the movie looks like raw camera counts and no camera was given."""
    frame = movie.read(0, 1)[0]
    finite = frame[np.isfinite(frame)]
    if finite.size and np.percentile(finite, 5) > DARK_LEVEL_WARN_ADU:
        echo(f"warning: {movie.path}: the darkest pixels read ~{np.percentile(finite, 5):.0f}, "
             "as raw camera ADU with an offset would; without --camera they are taken as "
             "photons and the fits will be poor (give --camera with the baseline and "
             "sensitivity)")


def _polarization_max_photons(movie, polarization, maps, settings, roi,
                              n_sample: int = 100) -> float:
    """The 99th percentile of the summed channel brightness of candidates in up to
    ``n_sample`` frames spread over the movie (the same for every chunk)."""
    frames = np.unique(np.linspace(0, movie.n_frames - 1, min(n_sample, movie.n_frames))
                       .round().astype(int))
    channels = [_open_movie(p, settings) for p in polarization]
    read_var = maps.read_variance_photons2
    bright = []
    for f in frames:
        photons = np.nan_to_num(maps.photons(movie.read(f, f + 1)[0]))
        rows, cols, _, _ = detect(photons, read_var, settings, roi)
        if rows.size:
            bright.append(sum(_channel_photons(c.read(f, f + 1), maps, np.zeros_like(rows),
                                               rows, cols, roi)
                              for c in channels))
    if not bright:
        raise InputError(f"{movie.path}: no emitters found in {frames.size} sampled frames to "
                         "scale the polarisation channels; give --polarization-max-photons")
    return max(float(np.percentile(np.nan_to_num(np.concatenate(bright)), 99)), 1.0)


def dask_executor(workers: int | None = None, scheduler: str | None = None):
    """A Dask ``distributed`` executor: a local cluster of ``workers`` processes, or the
    scheduler at ``scheduler``. Returns (executor, close)."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise InputError("--workers/--scheduler need Dask: pip install 'psflut[dask]'") \
            from None
    if scheduler:
        client = Client(scheduler)
        cluster = None
    else:
        cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1,
                               processes=True, dashboard_address=None)
        client = Client(cluster)

    def close():
        client.close()
        if cluster is not None:
            cluster.close()
    return client.get_executor(), close


def match_localizations(truth_frame, truth_x, truth_y, frame, x, y, radius: float):
    """One-to-one matching of localizations to ground truth, per frame (EPFL 2016 rules:
    greedy by distance, pairs farther than ``radius`` are not matched).

    Parameters
    ----------
    truth_frame, truth_x, truth_y : (k,) arrays
    frame, x, y : (m,) arrays
        Same units as ``radius``.

    Returns
    -------
    (p, 2) int ndarray
        Index pairs (truth, localization).
    """
    pairs = []
    for f in np.unique(truth_frame):
        a = np.flatnonzero(truth_frame == f)
        b = np.flatnonzero(frame == f)
        if not b.size:
            continue
        dist = np.hypot(truth_x[a, None] - x[None, b], truth_y[a, None] - y[None, b])
        used_a, used_b = set(), set()
        for flat in np.argsort(dist, axis=None):
            i, j = divmod(int(flat), b.size)
            if dist[i, j] > radius:
                break
            if i not in used_a and j not in used_b:
                used_a.add(i)
                used_b.add(j)
                pairs.append((a[i], b[j]))
    return np.array(pairs, dtype=int).reshape(-1, 2)


def localize_movie(movie, table, output=None, camera: Camera | None = None,
                   settings: LocalizeSettings | None = None, **kwargs):
    """Localize a movie given as an array or a file; what ``psflut.localize(...)`` calls.

    Parameters
    ----------
    movie : (frames, height, width) array_like or path
        Camera counts (ADU), or a movie file as for :func:`localize`.
    table : PSFTable, path or str
        The table: an opened table's file, a table file, or a built-in recipe's name
        (``"default"``: its table, built once into the user cache folder).
    output : path, optional
        Native localization file (plus ``formats``); with None nothing is written (the
        run works in a temporary folder, removed afterwards).
    camera, settings, **kwargs
        As for :func:`localize` (``orientation_path``, ``formats``, ``progress``, …).

    Returns
    -------
    dict
        With ``output`` None: the localization columns (:data:`COLUMNS`, name -> (m,)
        array, sorted by frame, y, x). Otherwise :func:`localize`'s summary.

    Examples
    --------
    >>> import numpy as np, psflut
    >>> movie = np.random.default_rng(0).poisson(20, (2, 32, 32))
    >>> cols = psflut.localize(movie, "default", theta=1.0, phi=0.5)  # doctest: +SKIP
    """
    settings = LocalizeSettings() if settings is None else settings
    for key in ("theta", "phi"):  # the two settings a quick call most often needs
        if key in kwargs:
            settings = dataclasses.replace(settings, **{key: kwargs.pop(key)})
    if isinstance(table, PSFTable):
        if table.path is None:
            raise InputError("table: save the table first (PSFTable.save); the pipeline's "
                             "workers open it from its file")
        table = table.path
    kwargs.setdefault("progress", False)
    if not kwargs["progress"]:
        kwargs.setdefault("echo", lambda *a: None)

    def run(path):
        if output is not None:
            return localize(path, table, output, camera, settings, **kwargs)
        with tempfile.TemporaryDirectory(prefix="psflut-") as tmp:
            localize(path, table, Path(tmp) / "locs.h5", camera, settings, **kwargs)
            return read_localizations(Path(tmp) / "locs.h5")[0]

    if isinstance(movie, (str, Path)):
        return run(movie)
    arr = np.asarray(movie)
    if arr.ndim != 3 or not arr.size:
        raise InputError(f"movie: an array of (frames, height, width) counts, got shape "
                         f"{arr.shape}")
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise InputError(f"movie: numbers needed, got dtype {arr.dtype}")
    with tempfile.TemporaryDirectory(prefix="psflut-") as tmp:
        np.save(Path(tmp) / "movie.npy", arr)
        return run(Path(tmp) / "movie.npy")


class _CallableModule(types.ModuleType):
    """``psflut.localize`` is this module and, called, :func:`localize_movie`."""

    def __call__(self, *args, **kwargs):
        return localize_movie(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
