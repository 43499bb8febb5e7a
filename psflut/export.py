"""Export one orientation of a table as a cubic-spline calibration, in two formats.

``voxels`` (the default): one cubic polynomial per table voxel, 64 coefficients each,
``f(x, y, z) = Σ c[i + 4j + 16k] · x^i y^j z^k`` with x, y, z the fractional position
inside the voxel (0 … 1). A psflut table holds uniform cubic B-spline coefficients;
within each voxel that B-spline *is* such a polynomial, so the conversion is exact (up to
float32 storage): the power-basis coefficients of a voxel are the 4 × 4 × 4 neighbouring
B-spline coefficients multiplied by the B-spline basis matrix along each axis. File
layout (HDF5, written atomically): dataset ``coeff`` (64, nx − 1, ny − 1, nz − 1) float32
over the table's usable range, x along image columns (the pixel-minus-emitter offset u),
y along rows (v), z the defocus; root attributes ``dx_px`` (voxel size along x and y,
pixels), ``x0_px`` (offset u of the first voxel's corner, pixels; the same for y),
``dz_nm``, ``z0_nm`` (defocus of the first voxel's corner), ``pixel_size_nm``, ``theta``,
``phi`` (rad), ``normalization`` and provenance (``source_table``, ``table_sha256``,
``psflut_version``). Values are the pixel-integrated PSF normalised over the whole image
plane. No other program reads this layout as it is; it is the table's exact polynomial
form for one's own code.

``picasso``: a ``spline-3d`` calibration that Picasso (``picasso.io.
load_spline_calibration``, its spline and spline-MLE fits) reads as its own. Picasso's
model of a ROI pixel (column i, row j) is ``amp · φ(i − x_shift, j − y_shift, −z_shift)
+ bg``, with φ a tricubic spline whose knots are the integers: one knot per camera pixel
laterally, the template centred on the box, and z knots ``z_step_nm`` apart, running
the other way from its ``z``: Picasso reports ``z = (z_shift + z_center) · z_step_nm``
(with ``magnification_factor`` 1, as written here) and ``photons = amp · photon_scale``.
So knot k along z holds the PSF at defocus ``d = d_max − k · dd`` (``z_center = d_max /
dd``), which makes Picasso's ``z`` psflut's d; the template is the table's PSF divided
by its largest pixel value P (Picasso's amplitude start, the spot's max − min, assumes a
unit-peak template) and ``photon_scale = 1 / P``, which makes Picasso's ``photons``
psflut's N (all photons collected, not those inside the box) and its ``bg`` psflut's
background per pixel.

Laterally the table's spline (``nodes_per_px`` nodes per pixel) is resampled onto the
one-knot-per-pixel grid: a cubic B-spline on that grid fitted by least squares to the
table at 4 samples per table node over the whole usable offset range ``±U`` (so it also
covers the half-pixels beyond the box's outer knots that Picasso reaches by extending the
boundary polynomial when an emitter is off the box centre). Along z the table's own
B-spline is kept, exactly. The resampling error, max and RMS of |Picasso's spline −
the table| relative to P over emitter offsets up to the table's limit for the box
(every 1/8 px) and defocus at the z knots and midway between them, is computed at export
and stored in the metadata (``resampling_max_error_rel_peak``,
``resampling_rms_error_rel_peak``). File layout (Picasso's): dataset ``coefficients``
float32 of shape (64, nix, niy, niz) whose C-order buffer is (niz, niy, nix, 64) with
``c[xp + 4 yp + 16 zp]`` the coefficient of ``fx^xp fy^yp fz^zp``; attribute
``metadata``, a JSON string with Picasso's keys (``model``, ``n_data``, ``n_intervals``,
``oversampling``, ``lateral_centered``, ``z_center``, ``z_init``, ``z_step_nm``,
``magnification_factor``, ``photon_scale``, ``box``, ``pixelsize``, ``n_channels`` …)
and psflut's (orientation, provenance, the resampling error). The box is the table's
``roi_max_px``; fit with that box (Picasso crops a calibration to a smaller box, where
the boundary extension is no longer fitted to the table).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from ._files import atomic_hdf5, read_hdf5
from ._version import __version__
from .errors import InputError

__all__ = ["export_spline", "read_spline", "evaluate_spline", "picasso_calibration",
           "read_picasso_spline", "EXPORT_FORMATS", "BSPLINE_TO_POWER"]

#: ``format`` values of :func:`export_spline`.
EXPORT_FORMATS = ("voxels", "picasso")
#: Samples per table node (along each axis) of the lateral least-squares resampling.
_FIT_SAMPLES_PER_NODE = 4
#: Spacing of the emitter offsets at which the resampling error is measured, px.
_ERROR_STEP_PX = 0.125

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


def _check_orientation(theta, phi) -> None:
    for name, value in (("theta", theta), ("phi", phi)):
        if not np.isfinite(value):
            raise InputError(f"{name} must be finite, got {value!r}")


def export_spline(table, theta: float, phi: float, path, format: str = "voxels") -> Path:
    """Write one orientation of ``table`` as a cubic-spline calibration (see module).

    Parameters
    ----------
    table : PSFTable
    theta, phi : float
        Orientation, rad.
    path : str or Path
        Output file; for ``format="picasso"`` it must end in ``.hdf5`` or ``.h5`` (Picasso
        tells spline calibrations from YAML ones by the extension), conventionally
        ``*_spline_calib.hdf5``.
    format : {"voxels", "picasso"}
        ``voxels``: the table's exact per-voxel polynomials; ``picasso``: a Picasso
        ``spline-3d`` calibration (one knot per pixel, resampled).

    Returns
    -------
    Path
    """
    if format not in EXPORT_FORMATS:
        raise InputError(f"format must be one of {', '.join(EXPORT_FORMATS)}, got {format!r}")
    _check_orientation(theta, phi)
    path = Path(path)
    if format == "picasso":
        if path.suffix.lower() not in (".hdf5", ".h5"):
            raise InputError(f"{path}: a Picasso spline calibration must end in .hdf5 or .h5 "
                             "(Picasso tells it from a YAML calibration by the extension; "
                             "e.g. NAME_spline_calib.hdf5)")
        cal = picasso_calibration(table, theta, phi)
        cal["Path"] = str(path)
        coefficients = cal.pop("coefficients")
        with atomic_hdf5(path) as f:
            f.create_dataset("coefficients", data=coefficients)
            f.attrs["metadata"] = json.dumps(cal)
        return path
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


def _bspline(x: np.ndarray) -> np.ndarray:
    """The centred cubic B-spline β₃(x)."""
    x = np.abs(x)
    return np.where(x < 1, 2.0 / 3.0 - x ** 2 + 0.5 * x ** 3,
                    np.where(x < 2, (2.0 - np.minimum(x, 2.0)) ** 3 / 6.0, 0.0))


def _knot_design(t: np.ndarray, n_knots: int) -> np.ndarray:
    """Values at positions ``t`` (knot units, knots 0 … n_knots − 1) of the n_knots + 2
    cubic B-splines of a knot grid, evaluated the way Picasso evaluates its spline: the
    polynomial of interval clip(floor(t), 0, n_knots − 2) at the true fraction, so beyond
    the outer knots the boundary polynomial is extended. (len(t), n_knots + 2)."""
    i = np.clip(np.floor(t).astype(int), 0, n_knots - 2)
    frac = t - i
    w = np.stack([frac ** p for p in range(4)], axis=-1) @ BSPLINE_TO_POWER.T  # (n, 4)
    out = np.zeros((t.size, n_knots + 2))
    rows = np.arange(t.size)
    for a in range(4):
        out[rows, i + a] = w[:, a]
    return out


def _lateral_resampler(grid, box: int) -> np.ndarray:
    """(box + 2, nu): table coefficients along u (or v) -> B-spline coefficients on the
    one-knot-per-pixel grid of a ``box``, least squares over offsets |u| <= U."""
    s = grid.nodes_per_px
    n = int(np.floor(grid.usable_px * s * _FIT_SAMPLES_PER_NODE + 1e-9))
    u = np.arange(-n, n + 1) / (s * _FIT_SAMPLES_PER_NODE)  # px, pixel minus emitter
    table_design = _bspline(u[:, None] * s + grid.half_nodes - np.arange(grid.nu)[None, :])
    knot_design = _knot_design(u + (box - 1) / 2.0, box)
    return np.linalg.lstsq(knot_design, table_design, rcond=None)[0]


def _picasso_values(c6: np.ndarray, pos_x: np.ndarray, pos_y: np.ndarray,
                    pos_z: float) -> np.ndarray:
    """Picasso's spline φ at (pos_x[n, col], pos_y[n, row], pos_z): (n, rows, cols).

    ``c6`` is the coefficient buffer viewed as (niz, niy, nix, 4, 4, 4) (z, y, x powers);
    interval indices are clamped and the fractions kept, as Picasso does."""
    niz, niy, nix = c6.shape[:3]

    def interval(pos, n_int):
        i = np.clip(np.floor(pos).astype(int), 0, n_int - 1)
        return i, pos - i

    zi, fz = interval(np.asarray(pos_z, float), niz)
    cz = np.einsum("yxkji,k->yxji", c6[int(zi)], fz ** np.arange(4))  # (niy, nix, yp, xp)
    xi, fx = interval(pos_x, nix)
    yi, fy = interval(pos_y, niy)
    block = cz[yi[:, :, None], xi[:, None, :]]  # (n, rows, cols, yp, xp)
    px = fx[..., None] ** np.arange(4)  # (n, cols, 4)
    py = fy[..., None] ** np.arange(4)  # (n, rows, 4)
    return np.einsum("nrcji,nci,nrj->nrc", block, px, py)


def picasso_calibration(table, theta: float, phi: float) -> dict:
    """One orientation of ``table`` as a Picasso ``spline-3d`` calibration (see module).

    Parameters
    ----------
    table : PSFTable
    theta, phi : float
        Orientation, rad.

    Returns
    -------
    dict
        Picasso's calibration dictionary: ``coefficients`` (64, nix, niy, niz) float32
        and the metadata keys, as ``picasso.io.load_spline_calibration`` returns them.
    """
    _check_orientation(theta, phi)
    theta, phi = float(theta), float(phi)
    g = table.grid
    box = int(table.config.roi_max_px)
    n_z = int(round((g.usable_d_max_nm - g.usable_d_min_nm) / g.dd_nm)) + 1
    if n_z < 2:
        raise InputError("the table's usable defocus range holds fewer than two nodes: "
                         "no z axis to export")
    m = table.config.margin_nodes
    combined = table.combined(theta, phi)[0].astype(float)  # (nd, nv, nu)
    # Usable z nodes plus the one-node stencil margin on each side, reversed: Picasso's
    # knot k is at d = d_max - k dd (a uniform B-spline reverses with its coefficients).
    sub = combined[m - 1:m + n_z + 1][::-1]
    lat = _lateral_resampler(g, box)
    coarse = np.einsum("vj,djk,uk->dvu", lat, sub, lat, optimize=True)
    z_knots = g.usable_d_max_nm - g.dd_nm * np.arange(n_z)
    peak = float(table.roi(theta, phi, 0.0, 0.0, z_knots, roi=box).max())
    power = _power_coefficients(coarse / peak)  # (64, nix, niy, niz), c[xp + 4yp + 16zp]
    nix, niy, niz = power.shape[1:]
    # Picasso's buffer: (niz, niy, nix, 64) in C order, under the nominal shape
    # (64, nix, niy, niz) (a reshape, not a transpose).
    buf = np.ascontiguousarray(np.transpose(power, (3, 2, 1, 0)), dtype=np.float32)
    max_err, rms_err = _resampling_error(table, theta, phi, buf, peak, box)
    z_center = g.usable_d_max_nm / g.dd_nm
    z_init = float(np.clip(round(z_center), 0, n_z - 1))  # the knot nearest focus
    return {
        "coefficients": buf.reshape(64, nix, niy, niz),
        "model": "spline-3d",
        "n_data": [box, box, n_z],
        "n_intervals": [int(nix), int(niy), int(niz)],
        "oversampling": 1.0,
        "lateral_centered": True,
        "z_center": float(z_center),
        "z_init": z_init,
        "z_step_nm": float(g.dd_nm),
        "magnification_factor": 1.0,
        "correct_z_bias": False,
        "photon_scale": 1.0 / peak,
        "box": box,
        "pixelsize": float(table.optics.pixel_size_nm),
        "n_channels": 1,
        "n_beads": 0,
        "n_beads_used": 0,
        "Generated by": f"psflut {__version__} export-spline --format picasso",
        "Path": "N/A",
        "psflut_theta": theta,
        "psflut_phi": phi,
        "psflut_z": "Picasso's z is psflut's defocus d, nm (z_center = d_max / z_step_nm)",
        "psflut_photons": "photons = amplitude * photon_scale is psflut's N, all photons "
                          "collected; bg is background photons per pixel",
        "psflut_peak": peak,
        "psflut_defocus_range_nm": [float(g.usable_d_min_nm), float(g.usable_d_max_nm)],
        "psflut_max_offset_px": float(g.max_offset_px(box)),
        "resampling_max_error_rel_peak": max_err,
        "resampling_rms_error_rel_peak": rms_err,
        "resampling": "lateral: cubic B-spline with one knot per pixel, least squares to "
                      "the table over offsets |u|, |v| <= usable_px; z: the table's own "
                      "spline; error over emitter offsets up to psflut_max_offset_px every "
                      "1/8 px and defocus at the z knots and midway, relative to "
                      "psflut_peak",
        "source_table": str(table.path) if table.path else "",
        "table_sha256": table.sha256,
        "psflut_version": __version__,
    }


def _resampling_error(table, theta, phi, buf, peak, box) -> tuple[float, float]:
    """Max and RMS of |Picasso's spline − table| / peak (see module), evaluated with
    Picasso's rule against the table's own kernel."""
    g = table.grid
    c6 = buf.reshape(buf.shape[:3] + (4, 4, 4))
    lim = g.max_offset_px(box)
    k = int(np.floor(lim / _ERROR_STEP_PX + 1e-9))
    off = np.arange(-k, k + 1) * _ERROR_STEP_PX
    ox, oy = (a.ravel() for a in np.meshgrid(off, off))
    pix = np.arange(box, dtype=float)
    pix_nm = table.optics.pixel_size_nm
    worst, sq, count = 0.0, 0.0, 0
    for d in np.arange(2 * (buf.shape[0]) + 1) * (g.dd_nm / 2) + g.usable_d_min_nm:
        ref = table.roi(theta, phi, ox * pix_nm, oy * pix_nm, np.full(ox.size, d), roi=box)
        val = _picasso_values(c6, pix[None, :] - ox[:, None], pix[None, :] - oy[:, None],
                              (g.usable_d_max_nm - d) / g.dd_nm)
        err = np.abs(val - ref / peak)
        worst = max(worst, float(err.max()))
        sq += float(np.sum(err ** 2))
        count += err.size
    return worst, float(np.sqrt(sq / count))


def read_picasso_spline(path) -> dict:
    """Read a Picasso spline calibration the way Picasso does: the ``coefficients``
    dataset and the JSON ``metadata`` attribute, as one dictionary."""
    path = Path(path)
    try:
        with read_hdf5(path) as f:
            cal = json.loads(f.attrs["metadata"])
            cal["coefficients"] = f["coefficients"][...].astype(np.float32)
    except (OSError, KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: not a Picasso spline calibration ({exc})") from None
    return cal


def read_spline(path) -> tuple[np.ndarray, dict]:
    """Read a file written by :func:`export_spline`: (coeff, attributes)."""
    path = Path(path)
    try:
        with read_hdf5(path) as f:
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
