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
import functools
import json
import math
import shutil
import time
from concurrent.futures import Executor, ThreadPoolExecutor, as_completed
from pathlib import Path

import numpy as np
from scipy import ndimage
from tqdm import tqdm

from ._files import atomic_path
from .camera import Camera, CameraMaps
from .errors import InputError
from .fit import fit_rois
from .io import read_columns, read_part, write_localizations, write_part
from .movie import open_movie
from .status import FitStatus
from .table import PSFTable

__all__ = ["LocalizeSettings", "detect", "extract_rois", "process_chunk", "localize",
           "dask_executor", "match_localizations", "COLUMNS"]

#: Native columns: name -> unit / meaning.
COLUMNS = {
    "frame": "0-based frame index", "x_px": "camera pixels (pixel centre = integer)",
    "y_px": "camera pixels", "x_nm": "nm (x_px · pixel size)", "y_nm": "nm",
    "z_nm": "fitted defocus, nm", "photons": "photons", "background": "photons per pixel",
    "crb_x_nm": "nm", "crb_y_nm": "nm", "crb_z_nm": "nm", "crb_photons": "photons",
    "crb_background": "photons per pixel", "loglik": "log-likelihood",
    "iterations": "", "status": "psflut.status.FitStatus", "theta": "rad (used)",
    "phi": "rad (used)", "molecule_id": "id from the orientation file, or -1",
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

    def __post_init__(self):
        if self.detector not in ("dog", "gradient"):
            raise InputError(f"detector must be 'dog' or 'gradient', got {self.detector!r}")
        if not (isinstance(self.box_px, int) and self.box_px >= 3 and self.box_px % 2):
            raise InputError(f"box_px must be an odd integer >= 3, got {self.box_px!r}")
        if self.background not in ("rim", "median"):
            raise InputError(f"background must be 'rim' or 'median', got {self.background!r}")
        if not (isinstance(self.chunk_frames, int) and self.chunk_frames >= 1):
            raise InputError(f"chunk_frames must be a positive integer, got {self.chunk_frames!r}")
        if not (math.isfinite(self.threshold) and self.threshold > 0):
            raise InputError(f"threshold must be > 0 (noise units), got {self.threshold!r}")


# -- detection ---------------------------------------------------------------------------
def detect(photons, read_var, settings: LocalizeSettings, roi: int):
    """Candidates of one frame.

    Parameters
    ----------
    photons : (h, w) ndarray
        Photon-converted frame.
    read_var : (h, w) ndarray
        Read-noise variance, photons².
    settings : LocalizeSettings
    roi : int

    Returns
    -------
    rows, cols : (k,) int arrays
        Kept candidates (pixel of the filtered maximum).
    dropped_border, dropped_close : int
    """
    r = settings.nms_radius_px
    if settings.detector == "gradient":
        score = net_gradient(photons, settings.box_px)
        size = settings.box_px
        limit = settings.min_net_gradient
    else:
        s1, s2 = settings.sigma_px
        score = ndimage.gaussian_filter(photons, s1) - ndimage.gaussian_filter(photons, s2)
        # Local background: a smooth low-percentile map (robust to the emitters), then
        # the noise of the filtered image from the DoG kernel's energy.
        bg = _background_map(photons)
        limit = settings.threshold * np.sqrt(np.maximum(bg, 0.0) + read_var) * math.sqrt(
            _dog_energy(s1, s2))
        size = 2 * r + 1
    peak = ndimage.maximum_filter(score, size=size, mode="nearest")
    rows, cols = np.nonzero((score == peak) & (score > limit))
    rows, cols = _recentre(np.maximum(score, 0.0), rows, cols, r)
    half = roi // 2
    h, w = photons.shape
    inside = (rows >= half) & (rows < h - half) & (cols >= half) & (cols < w - half)
    sep = settings.min_separation_px or (roi + 1) / 2
    close = np.zeros(rows.size, bool)
    if rows.size > 1:
        d2 = (rows[:, None] - rows[None]) ** 2 + (cols[:, None] - cols[None]) ** 2
        np.fill_diagonal(d2, np.iinfo(d2.dtype).max)
        close = d2.min(axis=1) < sep * sep
    keep = inside & ~close
    return rows[keep], cols[keep], int(np.sum(~inside)), int(np.sum(inside & close))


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


def _recentre(img, rows, cols, r):
    """Move each maximum to the rounded centroid of ``img`` in its (2r+1)² window: the
    maximum of an elongated, defocused PSF can sit more than a pixel off its centre."""
    h, w = img.shape
    out_r, out_c = rows.copy(), cols.copy()
    for i, (a, b) in enumerate(zip(rows, cols)):
        r0, r1, c0, c1 = max(a - r, 0), min(a + r + 1, h), max(b - r, 0), min(b + r + 1, w)
        win = img[r0:r1, c0:c1]
        s = win.sum()
        if s > 0:
            yy, xx = np.mgrid[r0:r1, c0:c1]
            out_r[i] = int(round(float((yy * win).sum() / s)))
            out_c[i] = int(round(float((xx * win).sum() / s)))
    return out_r, out_c


@functools.lru_cache(maxsize=8)
def _dog_energy(s1, s2):
    n = int(6 * s2) | 1
    delta = np.zeros((n, n))
    delta[n // 2, n // 2] = 1.0
    k = ndimage.gaussian_filter(delta, s1) - ndimage.gaussian_filter(delta, s2)
    return float(np.sum(k * k))


def _background_map(photons, block=32):
    """Smooth background: the 30th percentile of blocks, bilinearly interpolated."""
    h, w = photons.shape
    nb_r, nb_c = max(1, h // block), max(1, w // block)
    edges_r = np.linspace(0, h, nb_r + 1).astype(int)
    edges_c = np.linspace(0, w, nb_c + 1).astype(int)
    grid = np.array([[np.percentile(photons[edges_r[i]:edges_r[i + 1],
                                            edges_c[j]:edges_c[j + 1]], 30)
                      for j in range(nb_c)] for i in range(nb_r)])
    if grid.size == 1:
        return np.full((h, w), grid[0, 0])
    return ndimage.zoom(grid, (h / nb_r, w / nb_c), order=1, mode="nearest",
                        grid_mode=True)[:h, :w]


def extract_rois(frame, rows, cols, roi):
    """(k, roi, roi) cut-outs of ``frame`` centred on the candidates (all inside)."""
    half = roi // 2
    idx = np.arange(-half, half + 1)
    return frame[(rows[:, None] + idx)[:, :, None], (cols[:, None] + idx)[:, None, :]]


# -- orientation files -------------------------------------------------------------------
class OrientationTable:
    """Per-molecule orientations matched to candidates by position within a radius.

    The file: CSV with a header or HDF5 datasets; columns ``frame`` (0-based), ``x``,
    ``y`` (camera pixels, pixel centre = integer), ``theta``, ``phi`` (rad): matched in
    that frame; or ``id``, ``x``, ``y``, ``theta``, ``phi`` without ``frame``: one
    fixed molecule per id, matched in every frame (fixed dipoles do not move), and its id
    reported with each localization. Other columns (uncertainties, ...) are ignored.
    """

    REQUIRED = ("frame", "x", "y", "theta", "phi")
    BY_ID = ("id", "x", "y", "theta", "phi")

    def __init__(self, path, radius_px: float = 3.0):
        self.path = Path(path)
        try:
            cols = read_columns(self.path, self.REQUIRED)
        except InputError as exc:
            if "missing 'frame'" not in str(exc):
                raise
            try:
                cols = read_columns(self.path, self.BY_ID)
            except InputError:
                raise exc from None
            cols["frame"] = np.full(cols["id"].size, -1.0)  # every frame
        self.radius = float(radius_px)
        cols.setdefault("id", np.full(cols["frame"].size, -1.0))
        order = np.argsort(cols["frame"], kind="stable")
        self.cols = {k: np.asarray(v, float)[order] for k, v in cols.items()}
        frames = self.cols["frame"].astype(np.int64)
        uniq, first = np.unique(frames, return_index=True)
        last = np.r_[first[1:], frames.size]
        self.starts = {int(f): (int(a), int(b)) for f, a, b in zip(uniq, first, last)}

    def match(self, frame, x, y):
        """(theta, phi, found, id) for candidates of one frame at pixel positions x, y."""
        n = len(x)
        theta, phi, found = np.zeros(n), np.zeros(n), np.zeros(n, bool)
        ids = np.full(n, -1, np.int64)
        key = -1 if -1 in self.starts else frame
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


# -- one chunk -----------------------------------------------------------------------------
@functools.lru_cache(maxsize=4)
def _open_table(path):
    return PSFTable.open(path)


@functools.lru_cache(maxsize=4)
def _camera_maps(camera, shape, stamp):
    """The camera's maps, read once per process while the map files are unchanged
    (``stamp``: their paths and modification times); chunks use them read-only."""
    return camera.maps(shape)


def _map_stamp(camera):
    return tuple((str(p), p.stat().st_mtime_ns) for p in camera.map_paths() if p.exists())


@functools.lru_cache(maxsize=4)
def _open_orientations(path, radius):
    return OrientationTable(path, radius)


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
    i_a, i_b = np.maximum(i_a, 0.0), np.maximum(i_b, 0.0)
    phi0 = np.arctan2(np.sqrt(i_b), np.sqrt(i_a))
    theta = np.arcsin(np.sqrt(np.clip((i_a + i_b) / i_max, 0.0, 1.0)))
    return theta, np.stack([phi0, -phi0, np.pi - phi0, np.pi + phi0])


def _channel_photons(frame_adu, camera: CameraMaps, rows, cols, roi):
    """Background-corrected photons of each ROI (rim median as background)."""
    photons = extract_rois(camera.photons(frame_adu), rows, cols, roi)
    rim = np.concatenate([photons[:, 0], photons[:, -1], photons[:, 1:-1, 0],
                          photons[:, 1:-1, -1]], axis=1)
    return photons.sum(axis=(1, 2)) - np.median(rim, axis=1) * roi * roi


def process_chunk(movie_path, table_path, camera: Camera, settings: LocalizeSettings,
                  start: int, stop: int, orientation_path=None, radius_px: float = 3.0,
                  polarization=None):
    """Detect, extract, fit frames ``start`` … ``stop − 1``; returns columns and counts.

    ``polarization``: two movie paths (excitation polarised along x, along y), frame for
    frame with the movie, instead of an orientation file or constants.
    """
    movie = open_movie(movie_path)
    table = _open_table(str(table_path))
    roi = settings.roi or table.config.roi_max_px
    maps = _camera_maps(camera, movie.shape, _map_stamp(camera))
    frames = movie.read(start, stop)
    pieces, counts = [], {"candidates": 0, "dropped_border": 0, "dropped_close": 0,
                          "no_orientation": 0, "refitted": 0}
    orient = _open_orientations(str(orientation_path), radius_px) if orientation_path else None
    mol_ids = []
    pol = None
    if polarization is not None:
        pol = [open_movie(p).read(start, stop) for p in polarization]
    median = None
    if settings.background == "median":
        median = np.median(maps.photons(frames), axis=0)
    read_var = maps.read_variance_photons2
    for k in range(frames.shape[0]):
        rows, cols, nb, nc = detect(maps.photons(frames[k]), read_var, settings, roi)
        counts["candidates"] += rows.size + nb + nc
        counts["dropped_border"] += nb
        counts["dropped_close"] += nc
        if pol is not None:  # filled in below, with the whole chunk's brightness
            theta = np.stack([_channel_photons(c[k], maps, rows, cols, roi) for c in pol])
            phi = np.zeros(rows.size)
        elif orient is not None:
            theta, phi, found, mol = orient.match(start + k, cols, rows)
            counts["no_orientation"] += int(np.sum(~found))
            rows, cols, theta, phi = rows[found], cols[found], theta[found], phi[found]
            mol = mol[found]
        else:  # constants; for a fitted orientation without them, an uninformed start
            theta = np.full(rows.size, math.pi / 4 if settings.theta is None
                            else settings.theta)
            phi = np.full(rows.size, math.pi / 4 if settings.phi is None else settings.phi)
        if orient is None:
            mol = np.full(rows.size, -1, np.int64)
        if rows.size:
            mol_ids.append(mol)
            bg = (extract_rois(median, rows, cols, roi).mean(axis=(1, 2)) if median is not None
                  else np.full(rows.size, np.nan))
            pieces.append((start + k, rows, cols, theta, phi,
                           extract_rois(frames[k], rows, cols, roi),
                           maps.cutouts(rows, cols, roi), np.maximum(bg, 0.0)))
    out = {c: np.zeros(0) for c in COLUMNS}
    if pieces:
        frame_idx = np.concatenate([np.full(p[1].size, p[0]) for p in pieces])
        rows = np.concatenate([p[1] for p in pieces])
        cols = np.concatenate([p[2] for p in pieces])
        rois = np.concatenate([p[5] for p in pieces])
        cam = pieces[0][6].concatenate([p[6] for p in pieces[1:]])
        bg = np.concatenate([p[7] for p in pieces]) if median is not None else None
        phi = np.concatenate([p[4] for p in pieces])
        if pol is None:
            theta = np.concatenate([p[3] for p in pieces])
            res = fit_rois(table, rois, theta, phi, params=settings.params, camera=cam,
                           background=bg)
        else:
            bright = np.concatenate([p[3] for p in pieces], axis=1)  # (2, n)
            i_max = settings.polarization_max_photons or float(
                np.percentile(bright.sum(axis=0), 99))
            theta, phis = polarization_orientations(bright[0], bright[1], i_max)
            fits = [fit_rois(table, rois, theta, ph, params=settings.params, camera=cam,
                             background=bg) for ph in phis]
            ll = np.stack([f.loglik for f in fits])
            ll[np.stack([f.status for f in fits]) >= FitStatus.BAD_INPUT] = -np.inf
            best = ll.argmax(axis=0)
            second = np.sort(ll, axis=0)[-2]
            counts["orientation_ambiguous"] = int(np.sum(ll.max(axis=0) - second < 1.0))
            res = fits[0]
            for c in range(1, 4):
                sel = best == c
                res = _replace_rows(res, np.flatnonzero(sel), fits[c], sel)
            phi = phis[best, np.arange(best.size)]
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
            local = frame_idx[redo] - start
            new_rois = np.stack([extract_rois(frames[f], nr[i:i + 1], nc[i:i + 1], roi)[0]
                                 for i, f in enumerate(local)])
            new_cam = maps.cutouts(nr, nc, roi)
            again = fit_rois(table, new_rois, theta[redo], phi[redo], params=settings.params,
                             camera=new_cam, background=None if bg is None else bg[redo])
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
               "iterations": res.iterations, "status": res.status,
               "theta": res.theta if "theta" in settings.params else theta,
               "phi": res.phi if "phi" in settings.params else phi,
               "molecule_id": np.concatenate(mol_ids)}
    ints = ("frame", "iterations", "status", "molecule_id")
    out = {k: np.asarray(v, np.int64 if k in ints else float) for k, v in out.items()}
    return out, counts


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
             provenance: dict | None = None, echo=print, radius_px: float = 3.0,
             polarization=None) -> dict:
    """Localize a whole movie; writes ``output`` (native HDF5) and returns a summary.

    Parameters
    ----------
    movie_path, table_path : path
    output : path
        Native HDF5 localization file (written at the end, atomically).
    camera : Camera, optional
        Default ``Camera()`` (ADU = photons).
    settings : LocalizeSettings, optional
    orientation_path : path, optional
        Per-molecule orientations (:class:`OrientationTable`); otherwise
        ``settings.theta``/``phi`` (required then, unless the orientation is fitted).
    executor : concurrent.futures.Executor, optional
        Runs :func:`process_chunk` calls; default two threads in this process.
    resume : bool
        Continue from the chunks finished by an interrupted run with the same output.

    Returns
    -------
    dict
        ``frames``, ``candidates``, dropped counts, ``fits`` by status, ``median_crb_x_nm``,
        ``localizations``, ``seconds``, ``per_second``.
    """
    camera = Camera() if camera is None else camera
    settings = LocalizeSettings() if settings is None else settings
    movie = open_movie(movie_path)            # one-line errors before any work
    table = PSFTable.open(table_path)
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
    camera.maps(movie.shape)                  # shape and unit checks of the map files
    orient_free = "theta" in settings.params
    if polarization is not None:
        if orientation_path is not None or len(polarization) != 2:
            raise InputError("--polarization takes two movies and excludes --orientation")
        for p in polarization:
            m = open_movie(p)
            if (m.n_frames, m.shape) != (movie.n_frames, movie.shape):
                raise InputError(f"{p}: {m.n_frames} frames of {m.shape}, the movie has "
                                 f"{movie.n_frames} of {movie.shape}")
    elif orientation_path is not None:
        OrientationTable(orientation_path, radius_px)  # missing columns fail here
    elif not orient_free and (settings.theta is None or settings.phi is None):
        raise InputError("give --theta and --phi, an orientation file, or fit the orientation")
    output = Path(output)
    if not output.parent.is_dir():
        raise InputError(f"{output}: folder {output.parent} does not exist")
    parts = output.with_name(output.name + ".parts")
    if parts.exists() and not resume:
        raise InputError(f"{parts} exists from an interrupted run: use --resume to continue "
                         "it, or delete it to start again")
    # The run's identity: a resumed run must be the same run, or parts would mix.
    movie_path, table_path = Path(movie_path).resolve(), Path(table_path).resolve()
    if orientation_path is not None:
        orientation_path = Path(orientation_path).resolve()
    if polarization is not None:
        polarization = tuple(Path(p).resolve() for p in polarization)
    identity = json.dumps({"movie": str(movie_path), "frames": movie.n_frames,
                           "table": table.sha256, "camera": camera.sha256(),
                           "settings": dataclasses.asdict(settings),
                           "orientation": str(orientation_path), "radius_px": radius_px,
                           "polarization": str(polarization)}, sort_keys=True)
    parts.mkdir(exist_ok=True)
    stamp = parts / "run.json"
    if stamp.exists() and stamp.read_text() != identity:
        raise InputError(f"{parts} belongs to a run with other inputs or settings; delete it "
                         "to start again")
    if not stamp.exists():
        with atomic_path(stamp) as tmp:
            tmp.write_text(identity)
    work = chunks(movie.n_frames, settings.chunk_frames)
    todo = [(i, a, b) for i, (a, b) in enumerate(work)
            if not (parts / f"chunk_{i:06d}.h5").exists()]
    if resume:
        echo(f"resuming: {len(work) - len(todo)} of {len(work)} chunks done before")
    own = executor is None
    executor = ThreadPoolExecutor(max_workers=2) if own else executor
    t0 = time.perf_counter()
    try:
        futures = {executor.submit(process_chunk, str(movie_path), str(table_path), camera,
                                   settings, a, b, None if orientation_path is None
                                   else str(orientation_path), radius_px,
                                   None if polarization is None
                                   else tuple(map(str, polarization))): i
                   for i, a, b in todo}
        for fut in tqdm(as_completed(futures), total=len(futures), desc="localize",
                        unit="chunk", disable=not progress):
            cols, counts = fut.result()
            write_part(parts / f"chunk_{futures[fut]:06d}.h5", cols, counts)
    finally:
        if own:
            executor.shutdown(wait=True, cancel_futures=True)
    seconds = time.perf_counter() - t0
    pieces, totals = [], {}
    for i in range(len(work)):
        cols, counts = read_part(parts / f"chunk_{i:06d}.h5", tuple(COLUMNS))
        pieces.append(cols)
        for k, v in counts.items():
            totals[k] = totals.get(k, 0) + v
    all_cols = {k: np.concatenate([p[k] for p in pieces]) for k in COLUMNS}
    order = np.lexsort((all_cols["x_px"], all_cols["y_px"], all_cols["frame"]))
    all_cols = {k: v[order] for k, v in all_cols.items()}
    summary = {"frames": movie.n_frames, **totals,
               "fits": {s.name: int(np.sum(all_cols["status"] == s)) for s in FitStatus},
               "localizations": int(all_cols["frame"].size),
               "median_crb_x_nm": float(np.median(all_cols["crb_x_nm"]))
               if all_cols["frame"].size else 0.0,
               "seconds": seconds,
               "per_second": float(all_cols["frame"].size / seconds) if todo and seconds > 0
               else 0.0}
    meta = {"table_sha256": table.sha256, "camera": camera.to_dict(),
            "camera_sha256": camera.sha256(), "settings": dataclasses.asdict(settings),
            "movie": str(movie_path), "frame_shape": list(movie.shape),
            "frames": movie.n_frames,
            "pixel_size_nm": table.optics.pixel_size_nm, **(provenance or {})}
    write_localizations(output, all_cols, COLUMNS, meta, summary)
    shutil.rmtree(parts)
    return summary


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
