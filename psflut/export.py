"""Export one orientation of a table as a per-voxel cubic-polynomial spline calibration.

Cubic-spline PSF fitters in the SMAP / Picasso family store a PSF as one cubic polynomial
per voxel, 64 coefficients each: ``f(x, y, z) = Σ c[i + 4j + 16k] · x^i y^j z^k`` with
x, y, z the fractional position inside the voxel (0 … 1). A psflut table holds uniform
cubic B-spline coefficients; within each voxel that B-spline *is* such a polynomial, so
the conversion is exact (up to float32 storage): the power-basis coefficients of a voxel
are the 4 × 4 × 4 neighbouring B-spline coefficients multiplied by the B-spline basis
matrix along each axis.

File layout (HDF5, written atomically): dataset ``coeff`` (64, nx − 1, ny − 1, nz − 1)
float32 over the table's usable range, x along image columns (the pixel-minus-emitter
offset u), y along rows (v), z the defocus; root attributes ``dx_px`` (voxel size along
x and y, pixels), ``x0_px`` (offset u of the first voxel's corner, pixels; the same for
y), ``dz_nm``, ``z0_nm`` (defocus of the first voxel's corner), ``pixel_size_nm``,
``theta``, ``phi`` (rad), ``normalization`` and provenance (``source_table``,
``table_sha256``, ``psflut_version``). Values are the pixel-integrated PSF normalised
over the whole image plane.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from ._files import atomic_hdf5
from ._version import __version__
from .errors import InputError

__all__ = ["export_spline", "read_spline", "evaluate_spline", "BSPLINE_TO_POWER"]

#: M[a, i]: coefficient of t^i in the cubic B-spline weight of node k − 1 + a on [k, k+1).
BSPLINE_TO_POWER = np.array([[1.0, -3.0, 3.0, -1.0],
                             [4.0, 0.0, -6.0, 3.0],
                             [1.0, 3.0, 3.0, -3.0],
                             [0.0, 0.0, 0.0, 1.0]]) / 6.0


def _power_coefficients(coef: np.ndarray) -> np.ndarray:
    """(nd, nv, nu) B-spline coefficients -> (64, nu − 3, nv − 3, nd − 3) voxel polynomials.

    Voxel (x, y, z) spans nodes [x + 1, x + 2) etc. of the input.
    """
    win = sliding_window_view(coef, (4, 4, 4))  # (z, y, x, c, b, a)
    M = BSPLINE_TO_POWER
    p = np.einsum("zyxcba,ai,bj,ck->xyzkji", win, M, M, M, optimize=True)
    return np.moveaxis(p.reshape(p.shape[:3] + (64,)), -1, 0)


def export_spline(table, theta: float, phi: float, path) -> Path:
    """Write one orientation of ``table`` as a per-voxel spline calibration (see module).

    Parameters
    ----------
    table : PSFTable
    theta, phi : float
        Orientation, rad.
    path : str or Path

    Returns
    -------
    Path
    """
    for name, value in (("theta", theta), ("phi", phi)):
        if not np.isfinite(value):
            raise InputError(f"{name} must be finite, got {value!r}")
    g = table.grid
    s = g.nodes_per_px
    n_use = int(round(g.usable_px * s))
    if abs(n_use - g.usable_px * s) > 1e-9:
        raise InputError("the table's usable half-width is not a whole number of nodes")
    m = table.config.margin_nodes
    combined = table.combined(float(theta), float(phi))[0].astype(float)
    # Usable nodes plus the one-node stencil margin on each side.
    lo, hi = g.half_nodes - n_use - 1, g.half_nodes + n_use + 2
    sub = combined[m - 1:g.nd - m + 1, lo:hi, lo:hi]
    coeff = _power_coefficients(sub).astype(np.float32)
    path = Path(path)
    with atomic_hdf5(path) as f:
        f.create_dataset("coeff", data=coeff)
        a = f.attrs
        a["layout"] = "coeff[i + 4j + 16k] of x^i y^j z^k, (64, nx-1, ny-1, nz-1)"
        a["dx_px"] = 1.0 / s
        a["x0_px"] = -float(n_use) / s
        a["dz_nm"] = g.dd_nm
        a["z0_nm"] = g.usable_d_min_nm
        a["pixel_size_nm"] = table.optics.pixel_size_nm
        a["theta"] = float(theta)
        a["phi"] = float(phi)
        a["normalization"] = "pixel-integrated PSF, integral 1 over the whole image plane"
        a["source_table"] = str(table.path) if table.path else ""
        a["table_sha256"] = table.sha256
        a["psflut_version"] = __version__
    return path


def read_spline(path) -> tuple[np.ndarray, dict]:
    """Read a file written by :func:`export_spline`: (coeff, attributes)."""
    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            return f["coeff"][...], dict(f.attrs)
    except (OSError, KeyError) as exc:
        raise InputError(f"{path}: not a spline calibration ({exc})") from None


def evaluate_spline(coeff: np.ndarray, attrs: dict, u_px, v_px, d_nm) -> np.ndarray:
    """Evaluate the per-voxel polynomials at offsets u, v (pixels) and defocus d (nm).

    Parameters
    ----------
    u_px, v_px, d_nm : array_like, broadcast together

    Returns
    -------
    ndarray, the broadcast shape
    """
    u, v, d = np.broadcast_arrays(*(np.asarray(a, float) for a in (u_px, v_px, d_nm)))
    tx = (u - attrs["x0_px"]) / attrs["dx_px"]
    ty = (v - attrs["x0_px"]) / attrs["dx_px"]
    tz = (d - attrs["z0_nm"]) / attrs["dz_nm"]
    idx = []
    frac = []
    for t, n in zip((tx, ty, tz), coeff.shape[1:]):
        i = np.clip(np.floor(t).astype(int), 0, n - 1)
        idx.append(i)
        frac.append(t - i)
    c = coeff[:, idx[0], idx[1], idx[2]].reshape((4, 4, 4) + u.shape)  # (k, j, i, ...)
    powers = [np.stack([f ** p for p in range(4)]) for f in frac]  # (4, ...)
    return np.einsum("kji...,i...,j...,k...->...", c, powers[0], powers[1], powers[2])
