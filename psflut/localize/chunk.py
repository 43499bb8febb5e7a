"""One chunk of frames: detect, cut out, match or fit the orientation, fit, re-centre what
hit the ROI's edge; returns the native columns and the chunk's counts.

:func:`process_chunk` is a plain function of paths and plain settings, so it runs the
same in a thread, a process or on a Dask worker, which opens the movie and the table
itself, read-only.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np

from .._kernels import detect as _detect
from ..camera import Camera
from ..fit import best_of, fit_orientation, fit_rois
from ..status import FitStatus
from . import crowded
from .detection import Candidates, detect_frames, extract_rois, fill_missing
from .inputs import _camera_maps, _map_stamp, _open_movie, _open_orientations, _open_table
from .orientations import _channel_photons, polarization_orientations
from .settings import COLUMNS, LocalizeSettings

__all__ = ["process_chunk"]

#: Integer columns of the native output.
INT_COLUMNS = ("frame", "iterations", "status", "molecule_id", "ambiguous", "group_size")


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
    orient = _open_orientations(str(orientation_path), radius_px) if orientation_path else None
    pol = None
    if polarization is not None:
        pol = [_open_movie(p, settings).read(start, stop) for p in polarization]
    cand, median = _detect_chunk(frames, maps, settings, roi)
    # missing data stays local to the ROIs that contain them (BAD_INPUT)
    counts = {"candidates": cand.frame.size + cand.dropped_border + cand.dropped_close,
              "dropped_border": cand.dropped_border, "dropped_close": cand.dropped_close,
              "no_orientation": 0, "refitted": 0, "missing_pixels": cand.missing_pixels,
              "rois_with_missing_pixels": 0}
    spots = _orientation_sources(cand, start, orient, pol, maps, settings, roi, counts)
    out = {c: np.zeros(0) for c in COLUMNS}
    if spots["rows"].size:
        out = _fit_spots(spots, start, frames, median, table, maps, orient, pol, settings,
                         roi, counts)
    out = {k: np.asarray(v, np.int64 if k in INT_COLUMNS else float) for k, v in out.items()}
    return out, counts


def _detect_chunk(frames, maps, settings: LocalizeSettings, roi: int):
    """Candidates of a chunk's frames (camera counts), and the per-pixel temporal median
    of the photons with ``background="median"`` (else None). The candidates'
    ``missing_pixels`` counts the non-finite photon values either way."""
    if settings.background != "median":  # converted frame by frame inside the detection
        return detect_frames(frames, maps.read_variance_photons2, settings, roi,
                             camera=maps.arrays()[:2]), None
    # the median of the photons, before missing pixels are filled
    photons, n_missing = _photons(frames, maps)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a pixel missing in every frame
        median = np.nan_to_num(np.nanmedian(photons, axis=0))
    if n_missing:
        for k in np.flatnonzero(~np.isfinite(photons).all(axis=(1, 2))):
            fill_missing(photons[k])
    cand = detect_frames(photons, maps.read_variance_photons2, settings, roi)
    return cand._replace(missing_pixels=n_missing), median


def _photons(frames, maps):
    """A chunk's frames (camera counts) in photons, NaN where missing; and how many are."""
    photons = np.empty(frames.shape)
    n_missing = _detect.to_photons(frames, *(np.ascontiguousarray(np.broadcast_to(
        a, frames.shape[1:]), float) for a in maps.arrays()[:2]), photons)
    return photons, n_missing


def _photons_of(frames, maps):
    """``region(f, r0, r1, c0, c1)``: that part of frame ``f`` (camera counts) in photons,
    NaN where missing, as :func:`_photons` converts."""
    offset, gain = (np.broadcast_to(a, frames.shape[1:]) for a in maps.arrays()[:2])

    def region(f, r0, r1, c0, c1):
        sl = (slice(r0, r1), slice(c0, c1))
        out = np.empty((1, r1 - r0, c1 - c0))
        _detect.to_photons(np.ascontiguousarray(frames[f:f + 1, r0:r1, c0:c1]),
                           *(np.ascontiguousarray(a[sl], float) for a in (offset, gain)), out)
        return out[0]
    return region


def _orientation_sources(cand, start, orient, pol, maps, settings, roi, counts) -> dict:
    """The candidates to fit with their orientation: matched from the file (unmatched
    ones dropped and counted), the two channels' brightness (``theta`` then holds both;
    the orientations follow in the fit), or the constants (for a fitted orientation
    without them, an uninformed start)."""
    n = cand.rows.size
    spots = {"local": cand.frame, "rows": cand.rows, "cols": cand.cols,
             "ng": cand.net_gradient, "mol": np.full(n, -1, np.int64), "which": np.arange(n)}
    if pol is not None:
        spots["theta"] = np.stack([_channel_photons(c, maps, cand.frame, cand.rows, cand.cols,
                                                    roi) for c in pol])
        spots["phi"] = np.zeros(n)
    elif orient is not None:
        theta, phi, found, mol = orient.match_frames(start + cand.frame, cand.cols, cand.rows)
        counts["no_orientation"] = int(np.sum(~found))
        spots = {k: v[found] for k, v in {**spots, "theta": theta, "phi": phi,
                                          "mol": mol}.items()}
    else:
        spots["theta"] = np.full(n, math.pi / 4 if settings.theta is None else settings.theta)
        spots["phi"] = np.full(n, math.pi / 4 if settings.phi is None else settings.phi)
    return spots


def _fit_spots(spots, start, frames, median, table, maps, orient, pol, settings, roi,
               counts) -> dict:
    """Fit the candidates' ROIs with the orientation source's rule, re-centre those that
    hit the ROI's edge, fit overlapping ones together and add emitters where the
    residual asks for it (:mod:`.crowded`); return the native columns."""
    local, rows, cols = spots["local"], spots["rows"], spots["cols"]
    rois = extract_rois(frames, rows, cols, roi, local)
    if counts["missing_pixels"]:
        counts["rois_with_missing_pixels"] = int(np.sum(~np.isfinite(rois).all(axis=(1, 2))))
    cam = maps.cutouts(rows, cols, roi)
    bg = (np.maximum(extract_rois(median, rows, cols, roi).mean(axis=(1, 2)), 0.0)
          if median is not None else None)
    res, theta, phi = _fit_by_source(rois, cam, bg, spots["theta"], spots["phi"], table,
                                     orient, pol, settings, counts)
    spots = {**spots, "theta": theta, "phi": phi}
    res = _recentre(res, spots, frames, bg, table, maps, orient if pol is None else pol,
                    settings, roi, counts)
    size = np.ones(res.x_nm.size, np.int64)
    if settings.multi_emitter:
        fit_new = _new_emitter_fits(start, table, maps, orient, pol, settings, roi)
        listed = not (orient is None or pol is not None or "theta" in settings.params)
        res, spots, size = crowded.refine(
            res, spots, _photons_of(frames, maps), frames.shape[1:],
            maps.read_variance_photons2, table, settings, roi, fit_new, counts,
            _ChunkListing(orient, start) if listed else None)
    return _columns(res, spots, start, table.optics.pixel_size_nm, "theta" in settings.params,
                    size)


class _ChunkListing:
    """An orientation file seen from a chunk (frames by their index in it), as
    :func:`.crowded.refine` asks for it."""

    def __init__(self, orient, start: int):
        self.orient, self.start = orient, start

    def match(self, local, x, y):
        return self.orient.match_frames(self.start + np.asarray(local), x, y)

    def positions(self, local, x, y):
        return self.orient.matched_positions(self.start + np.asarray(local), x, y)

    def unmatched(self, local, x, y) -> dict:
        return self.orient.unmatched(self.start + int(local), x, y)


def _new_emitter_fits(start, table, maps, orient, pol, settings, roi):
    """The crowded stage's ``fit_new`` (:func:`.crowded.refine`) for this chunk's
    orientation source."""
    def fit_new(new_local, new_rows, new_cols, new_rois, taken):
        """Single-emitter fits of residual ROIs (photons) at new candidates; from an
        orientation file, only the entries that none of the emitters ``taken``
        (local frames, x_px, y_px) is matched to."""
        cand = Candidates(new_local, new_rows, new_cols, np.full(new_rows.size, np.nan),
                          0, 0, 0, 0)
        sp = _orientation_sources(cand, start, orient, pol, maps, settings, roi, {})
        if orient is not None and pol is None and sp["which"].size:
            k = taken[0].size
            th, ph, found, _ = orient.match_frames(
                start + np.r_[taken[0], sp["local"]], np.r_[taken[1], sp["cols"]],
                np.r_[taken[2], sp["rows"]])
            free = found[k:] & (th[k:] == sp["theta"]) & (ph[k:] == sp["phi"])
            sp = {key: v[free] for key, v in sp.items()}
        if not sp["which"].size:  # the orientation file knows none of them
            return sp, None
        var = maps.cutouts(sp["rows"], sp["cols"], roi).read_variance_photons2
        r, th, ph = _fit_by_source(new_rois[sp["which"]], {"variance_adu2": var}, None,
                                   sp["theta"], sp["phi"], table, orient, pol, settings,
                                   {})
        return {**sp, "theta": th, "phi": ph}, r

    return fit_new


def _fit_by_source(rois, cam, bg, theta, phi, table, orient, pol, settings, counts):
    """Single-emitter fits of ``rois`` with the orientation source's rule: the
    polarisation channels' candidates (``theta`` then holds both channels' photons), a
    fitted orientation, or the one given (file or constants). Returns the FitResult and
    the orientation used (θ, φ per ROI)."""
    orient_free = "theta" in settings.params
    if pol is not None:
        theta, phis = polarization_orientations(theta[0], theta[1],
                                                settings.polarization_max_photons)
        res, choice, margin = best_of([fit_rois(table, rois, theta, ph, params=settings.params,
                                                camera=cam, background=bg) for ph in phis])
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
    return res, theta, phi


def _recentre(res, spots, frames, bg, table, maps, source, settings, roi, counts):
    """A ROI whose fit reached the table's lateral offset bound was centred off the
    emitter (the maximum of a donut-like PSF sits on its ring): re-centre it on the
    fitted position and fit again, once; the better likelihood is kept (``spots``' rows
    and columns follow, in place)."""
    rows, cols, local = spots["rows"], spots["cols"], spots["local"]
    pix = table.optics.pixel_size_nm
    lim = table.max_offset_nm(roi) * (1 - 1e-6)
    redo = np.flatnonzero((res.status == FitStatus.HIT_BOUND)
                          & ((np.abs(res.x_nm) >= lim) | (np.abs(res.y_nm) >= lim)))
    counts["refitted"] = int(redo.size)
    if not redo.size:
        return res
    half = roi // 2
    h, w = frames.shape[1:]
    nr = np.clip(rows[redo] + np.rint(res.y_nm[redo] / pix).astype(int), half, h - half - 1)
    nc = np.clip(cols[redo] + np.rint(res.x_nm[redo] / pix).astype(int), half, w - half - 1)
    new_rois = extract_rois(frames, nr, nc, roi, local[redo])
    new_cam = maps.cutouts(nr, nc, roi)
    free = "theta" in settings.params and settings.theta is None
    init = (res.theta[redo], res.phi[redo]) if free else _orientation_args(
        source, settings, spots["theta"][redo], spots["phi"][redo])
    again = fit_rois(table, new_rois, *init, params=settings.params, camera=new_cam,
                     background=None if bg is None else bg[redo])
    better = again.loglik > res.loglik[redo]
    take = redo[better]
    rows[take], cols[take] = nr[better], nc[better]
    return _replace_rows(res, take, again, better)


def _columns(res, spots, start, pix, orient_free, group_size) -> dict:
    """The native columns of a chunk's fits (:data:`COLUMNS`)."""
    x_px = spots["cols"] + res.x_nm / pix
    y_px = spots["rows"] + res.y_nm / pix
    crb = res.crb
    zero = 0 * x_px
    return {"frame": start + spots["local"], "x_px": x_px, "y_px": y_px, "x_nm": x_px * pix,
            "y_nm": y_px * pix, "z_nm": res.d_nm, "photons": res.photons,
            "background": res.background, "crb_x_nm": crb.get("x", zero),
            "crb_y_nm": crb.get("y", zero), "crb_z_nm": crb.get("d", zero),
            "crb_photons": crb.get("photons", zero),
            "crb_background": crb.get("background", zero), "loglik": res.loglik,
            "p_value": res.p_value, "iterations": res.iterations, "status": res.status,
            "theta": res.theta if orient_free else spots["theta"],
            "phi": res.phi if orient_free else spots["phi"],
            "crb_theta": crb.get("theta", zero), "crb_phi": crb.get("phi", zero),
            "ambiguous": res.ambiguous, "gamma": res.gamma, "crb_gamma": crb.get("gamma", zero),
            "molecule_id": spots["mol"], "net_gradient": spots["ng"],
            "group_size": group_size}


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


