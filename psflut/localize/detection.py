"""Detection: candidates of photon-converted frames (numba kernels with a scipy twin in
tests/reference/detect_scipy.py), and the ROIs cut out around them."""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np
from scipy import ndimage

from .._kernels import detect as _detect
from .._roi import cut_out
from .settings import NOISE_FLOOR_PHOTONS, LocalizeSettings

__all__ = ["Candidates", "detect_frames", "detect", "fill_missing", "net_gradient",
           "extract_rois"]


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
    sep = separation_px(settings, roi)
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


def separation_px(settings, roi: int) -> float:
    """Candidates closer than this to another are dropped as a close pair:
    ``settings.min_separation_px``, by default none when overlapping ROIs are fitted
    together (``multi_emitter``), else (roi + 1)/2."""
    if settings.min_separation_px is not None:
        return float(settings.min_separation_px)
    return 0.0 if settings.multi_emitter else (roi + 1) / 2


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
