"""Conventions shared by the two PSF models (:class:`DirectPSF` and :class:`PSFTable`):
per-emitter arguments, sub-sample grids, the ROI normalisation and its derivatives."""

from __future__ import annotations

import numpy as np

from ._checks import check_choice, check_int, finite
from ._kernels import detect as _kernels
from .errors import InputError

__all__ = ["NORMALIZATIONS", "DERIVATIVE_KEYS", "check_normalize", "check_oversampling",
           "subsample_offsets", "broadcast_emitters", "finish_roi", "cut_out", "rim"]

#: Normalisations of a ROI: the whole image plane (default) or the ROI (the paper's).
NORMALIZATIONS = ("plane", "roi")
#: Keys of the derivative dict, in this order: per nm for x, y, d, per rad for θ, φ.
DERIVATIVE_KEYS = ("x", "y", "d", "theta", "phi")


def check_normalize(normalize: str) -> None:
    """Validate the ``normalize`` argument shared by the PSF models."""
    check_choice(normalize, "normalize", NORMALIZATIONS)


def check_oversampling(q) -> int:
    """Validate a positive sub-sample count per pixel and axis and return it as int."""
    return check_int(q, "oversampling", 1)


def subsample_offsets(roi: int, oversampling: int, pixel_nm: float) -> np.ndarray:
    """Sub-sample centres of a ROI along one axis, nm from the central pixel's centre.

    Returns
    -------
    (roi * oversampling,) ndarray
        Pixel i (0-based) owns entries ``i*q … i*q+q-1``.
    """
    m = roi * oversampling
    return (np.arange(m) - (m - 1) / 2.0) * (pixel_nm / oversampling)


def broadcast_emitters(theta, phi, x_nm, y_nm, d_nm):
    """Broadcast per-emitter arguments to (n,) float arrays; scalars give n = 1."""
    names = ("theta", "phi", "x_nm", "y_nm", "d_nm")
    arrs = [finite(n, v) for n, v in zip(names, (theta, phi, x_nm, y_nm, d_nm))]
    try:
        b = np.broadcast_arrays(*arrs)
    except ValueError:
        raise InputError("theta, phi, x_nm, y_nm, d_nm must be scalars or arrays of "
                         "one common length") from None
    if b[0].ndim > 1:
        raise InputError("theta, phi, x_nm, y_nm, d_nm must be scalars or 1-D arrays")
    return [np.atleast_1d(a).astype(float) for a in b]


def finish_roi(img, grads, normalize, scalar):
    """Apply the ROI normalisation (quotient rule for derivatives) and drop n for scalars.

    Parameters
    ----------
    img : (n, roi, roi) ndarray
    grads : dict of str to (n, roi, roi) ndarray
    normalize : {"plane", "roi"}
    scalar : bool

    Returns
    -------
    img, grads
    """
    if normalize == "roi":
        total = img.sum(axis=(1, 2))[:, None, None]
        img = img / total
        grads = {k: v / total - img * v.sum(axis=(1, 2))[:, None, None] / total
                 for k, v in grads.items()}
    if scalar:
        img = img[0]
        grads = {k: v[0] for k, v in grads.items()}
    return img, grads


def cut_out(frames, rows, cols, roi: int, frame=None) -> np.ndarray:
    """(k, roi, roi) float64 windows centred on pixels (``rows``, ``cols``) (k,): of the
    (h, w) ``frames``, or of frames ``frame`` (k,) of a (n, h, w) stack; every window
    must lie inside (ValueError otherwise). A numba kernel (numpy's fancy indexing cost
    a few per cent of a movie's localization)."""
    frames = np.asarray(frames)
    if frames.dtype.kind not in "iuf":
        frames = frames.astype(float)
    stack = np.ascontiguousarray(frames[None] if frame is None else frames)
    rows = np.ascontiguousarray(rows, np.int64)
    cols = np.ascontiguousarray(cols, np.int64)
    idx = (np.zeros(rows.size, np.int64) if frame is None
           else np.ascontiguousarray(frame, np.int64))
    half = roi // 2
    h, w = stack.shape[1:]
    if rows.size and not (rows.min() >= half and rows.max() < h - half and cols.min() >= half
                          and cols.max() < w - half and idx.min() >= 0
                          and idx.max() < stack.shape[0]):
        raise ValueError("cut_out: a window reaches outside the frames")
    out = np.empty((rows.size, roi, roi))
    _kernels.cut_rois(stack, idx, rows, cols, half, out)
    return out


def rim(rois) -> np.ndarray:
    """The one-pixel rim of ROIs (..., R, R): (..., 4R − 4), the first row, the last,
    then the first and last columns without the corners."""
    return np.concatenate([rois[..., 0, :], rois[..., -1, :], rois[..., 1:-1, 0],
                           rois[..., 1:-1, -1]], axis=-1)
