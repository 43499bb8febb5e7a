"""Orientation sources: an orientation file matched to candidates by position, two
polarisation channels, and the match radius that follows the PSF."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..camera import CameraMaps
from ..errors import InputError
from .._roi import rim
from ..io import read_columns
from .detection import extract_rois

__all__ = ["OrientationTable", "polarization_orientations", "default_match_radius_px"]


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
        """(theta, phi, found, id) for candidates of one frame at pixel positions x, y:
        one file entry per candidate and one candidate per entry, the pairs within the
        radius that minimise the sum of squared distances (a candidate between two close
        emitters would otherwise take its neighbour's orientation too; a second
        candidate on one emitter gets none)."""
        n = len(x)
        theta, phi = np.zeros(n), np.zeros(n)
        j, found, entries = self._assign(frame, x, y)
        if entries is None:
            return theta, phi, found, np.full(n, -1, np.int64)
        theta = self.cols["theta"][entries][j]
        phi = self.cols["phi"][entries][j]
        ids = np.where(found, self.cols["id"][entries][j], -1).astype(np.int64)
        return theta, phi, found, ids

    def matched_positions(self, frames, x, y):
        """Positions (x, y, camera pixels) of the entries :meth:`match_frames` gives to
        candidates ``frames``, x, y (n,), and whether each has one (n,)."""
        frames, x, y = np.asarray(frames), np.asarray(x), np.asarray(y)
        ex, ey, found = np.zeros(frames.size), np.zeros(frames.size), np.zeros(frames.size, bool)
        for f in np.unique(frames):
            sel = np.flatnonzero(frames == f)
            j, found[sel], entries = self._assign(int(f), x[sel], y[sel])
            if entries is not None and sel.size:
                ex[sel], ey[sel] = self.cols["x"][entries][j], self.cols["y"][entries][j]
        return ex, ey, found

    def unmatched(self, frame, x, y) -> dict:
        """The entries of one frame that :meth:`match` gives to none of the emitters at
        pixel positions x, y: ``x``, ``y``, ``theta``, ``phi``, ``id`` (k,)."""
        keys = ("x", "y", "theta", "phi", "id")
        j, found, entries = self._assign(frame, x, y)
        if entries is None:
            return {k: np.zeros(0) for k in keys}
        free = np.ones(entries.stop - entries.start, bool)
        free[j[found]] = False
        return {k: self.cols[k][entries][free] for k in keys}

    def _assign(self, frame, x, y):
        """The one-to-one assignment of :meth:`match`: for each position the index of its
        entry among the frame's (n,), whether it has one (n,), and the slice of the
        frame's entries (None: the file has none for that frame)."""
        n = len(x)
        key = 0 if self.by_id else frame
        if key not in self.starts:
            return np.zeros(n, np.int64), np.zeros(n, bool), None
        a, b = self.starts[key]
        if n == 0:
            return np.zeros(0, np.int64), np.zeros(0, bool), slice(a, b)
        fx, fy = self.cols["x"][a:b], self.cols["y"][a:b]
        d2 = (np.asarray(x)[:, None] - fx[None]) ** 2 + (np.asarray(y)[:, None] - fy[None]) ** 2
        far = d2 > self.radius ** 2
        j = d2.argmin(axis=1)
        if np.any(np.bincount(j[~far[np.arange(n), j]], minlength=fx.size) > 1):
            # an entry nearest to two candidates: assign one to one (costs beyond the
            # radius are too large for any assignment to choose them over a nearer one)
            rows, cols = linear_sum_assignment(np.where(far, 1e6 * (1.0 + d2.max()), d2))
            j = np.zeros(n, np.int64)
            j[rows] = cols
            taken = np.zeros(n, bool)
            taken[rows] = True
            far[~taken] = True
        return j, ~far[np.arange(n), j], slice(a, b)

    def match_frames(self, frames, x, y):
        """:meth:`match` for candidates of several frames: ``frames``, x, y (n,)."""
        frames = np.asarray(frames)
        n = frames.size
        theta, phi, found = np.zeros(n), np.zeros(n), np.zeros(n, bool)
        ids = np.full(n, -1, np.int64)
        x, y = np.asarray(x), np.asarray(y)
        for f in np.unique(frames):
            sel = np.flatnonzero(frames == f)
            theta[sel], phi[sel], found[sel], ids[sel] = self.match(int(f), x[sel], y[sel])
        return theta, phi, found, ids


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
    return photons.sum(axis=(1, 2)) - np.median(rim(photons), axis=1) * roi * roi
