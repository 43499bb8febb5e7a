"""Spline-calibration export: the per-voxel polynomials reproduce the table; the Picasso
calibration reproduces it within its stated resampling error, at Picasso's conventions."""

import json
import math

import h5py
import numpy as np
import pytest

from psflut import PSFTable
from psflut.cli import main
from psflut.export import evaluate_spline, read_spline


def test_export_spline_round_trip(tmp_path, default_table_file, capsys):
    """The exported per-voxel polynomials reproduce the table (exact conversion, float32)."""
    out = tmp_path / "calib.hdf5"
    assert main(["export-spline", str(default_table_file), "--theta", "pi/3", "--phi",
                 "0.4", "-o", str(out)]) == 0
    coeff, attrs = read_spline(out)
    t = PSFTable.open(default_table_file)
    g = t.grid
    n_xy = int(round(2 * g.usable_px * g.nodes_per_px))
    n_z = int(round((g.usable_d_max_nm - g.usable_d_min_nm) / g.dd_nm))
    assert coeff.shape == (64, n_xy, n_xy, n_z)
    rng = np.random.default_rng(5)
    for x, y, d in zip(*rng.uniform(-150, 150, (2, 5)), rng.uniform(-600, 600, 5)):
        img = t.roi(math.pi / 3, 0.4, x, y, d)
        grid = np.arange(17) - 8.0
        val = evaluate_spline(coeff, attrs, grid[None, :] - x / 108.0, grid[:, None] - y / 108.0,
                              d)
        np.testing.assert_allclose(val, img, rtol=0, atol=1e-6 * img.max())
    with pytest.raises(SystemExit) as exc:
        main(["export-spline", str(default_table_file), "--theta", "1", "-o", str(out)])
    assert exc.value.code == 2 and "--phi" in capsys.readouterr().err


# -- Picasso spline-3d export --------------------------------------------------------
# Picasso's rules, as its spline-3d fit applies them (picasso.fitting.splinefit,
# picasso.localize.locs_from_fits_spline): ROI pixel (column i, row j) has the model
# amp · φ(i − x_shift, j − y_shift, −z_shift) + bg; φ's knots are the integers, its
# coefficient buffer in C order is (niz, niy, nix, 64) with c[xp + 4 yp + 16 zp] the
# coefficient of fx^xp fy^yp fz^zp, interval indices clamped and fractions kept; x =
# x_shift / oversampling + (box − 1)/2 + x_detection − box // 2 (likewise y), z =
# (z_shift + z_init) · z_step_nm · magnification_factor + (z_center − z_init) ·
# z_step_nm and photons = amp · photon_scale. The evaluator below is written from those
# rules alone, independently of psflut.export.

THETA, PHI = math.pi / 3, 0.4


def _picasso_phi(coefficients, pos_x, pos_y, pos_z):
    """Picasso's φ at scalar positions, term by term over the 64 coefficients."""
    _, nix, niy, niz = coefficients.shape
    buf = coefficients.reshape(niz, niy, nix, 64)
    idx = []
    for pos, n in ((pos_x, nix), (pos_y, niy), (pos_z, niz)):
        i = min(max(int(math.floor(pos)), 0), n - 1)
        idx.append((i, pos - i))
    (xi, fx), (yi, fy), (zi, fz) = idx
    c = buf[zi, yi, xi].astype(float)
    return sum(c[xp + 4 * yp + 16 * zp] * fx ** xp * fy ** yp * fz ** zp
               for zp in range(4) for yp in range(4) for xp in range(4))


def _picasso_roi(cal, x_nm, y_nm, d_nm, pixel_nm):
    """φ over the box for an emitter x_nm, y_nm from the box's central pixel centre at
    defocus d_nm, the shifts chosen so that Picasso would report x, y, z = the truth."""
    box = cal["box"]
    assert box % 2 == 1  # for an odd box (the table's ROI) the centre offsets cancel
    x_shift = x_nm / pixel_nm * cal["oversampling"]
    y_shift = y_nm / pixel_nm * cal["oversampling"]
    step, mag = cal["z_step_nm"], cal["magnification_factor"]
    z_shift = (d_nm - (cal["z_center"] - cal["z_init"]) * step) / (step * mag) - cal["z_init"]
    return np.array([[_picasso_phi(cal["coefficients"], i - x_shift, j - y_shift, -z_shift)
                      for i in range(box)] for j in range(box)])


@pytest.fixture(scope="module")
def picasso_export(default_table_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("picasso") / "psf_spline_calib.hdf5"
    assert main(["export-spline", str(default_table_file), "--theta", "pi/3", "--phi", "0.4",
                 "--format", "picasso", "-o", str(out)]) == 0
    with h5py.File(out, "r") as f:  # Picasso's loader: a dataset and a JSON attribute
        cal = json.loads(f.attrs["metadata"])
        cal["coefficients"] = f["coefficients"][...]
    return cal, PSFTable.open(default_table_file)


def test_picasso_export_reproduces_the_table(picasso_export):
    """Picasso's spline at its own x, y, z conventions reproduces the table's PSF (an
    independent evaluation) within the resampling error the file states; photons = N."""
    cal, t = picasso_export
    assert cal["model"] == "spline-3d" and cal["box"] == t.config.roi_max_px
    assert cal["coefficients"].dtype == np.float32
    # 17 knots (one per pixel) along x and y, 25 along z: 16, 16, 24 intervals
    assert cal["coefficients"].shape == (64, 16, 16, 24)
    # Measured 1.02e-3 of the peak for this orientation (2 table nodes per pixel resampled
    # to 1); interpolating the pixel samples with natural ends instead gave 5e-2.
    assert 2e-4 < cal["resampling_max_error_rel_peak"] < 2e-3
    peak = cal["psflut_peak"]
    assert cal["photon_scale"] == pytest.approx(1 / peak, rel=1e-12)
    rng = np.random.default_rng(7)
    pix = t.optics.pixel_size_nm
    lim = t.grid.max_offset_px(cal["box"]) * pix
    worst = 0.0
    for x, y, d in zip(*rng.uniform(-lim, lim, (2, 6)), rng.uniform(-600, 600, 6)):
        ref = t.roi(THETA, PHI, x, y, d, roi=cal["box"])
        worst = max(worst, np.abs(_picasso_roi(cal, x, y, d, pix) - ref / peak).max())
        # photons: amp = N / photon_scale makes amp·φ + bg the table's N·PSF + bg
        n_photons, bg = 5e5, 100.0
        model = n_photons / cal["photon_scale"] * _picasso_roi(cal, x, y, d, pix) + bg
        np.testing.assert_allclose(model, n_photons * ref + bg, rtol=0,
                                   atol=1.5 * cal["resampling_max_error_rel_peak"]
                                   * n_photons * peak)
    # The stated error is measured every 1/8 px; random points may sit a little above
    # it but not by more than the half-step variation of a smooth error (factor 1.5).
    assert worst <= 1.5 * cal["resampling_max_error_rel_peak"]
    # Unit-peak template: the largest knot value over the z knots at zero offset is 1
    # (float32 coefficients).
    assert np.max([_picasso_roi(cal, 0, 0, d, pix).max()
                   for d in (-600, -300, 0, 300, 600)]) <= 1 + 2e-3


def test_picasso_export_z_runs_the_right_way(picasso_export):
    """Picasso's z = +300 nm is psflut's d = +300, not −300: the astigmatic PSF tells
    them apart by far more than the resampling error."""
    cal, t = picasso_export
    pix, peak = t.optics.pixel_size_nm, cal["psflut_peak"]
    val = _picasso_roi(cal, 20.0, -30.0, 300.0, pix)
    same = np.abs(val - t.roi(THETA, PHI, 20.0, -30.0, 300.0) / peak).max()
    flipped = np.abs(val - t.roi(THETA, PHI, 20.0, -30.0, -300.0) / peak).max()
    assert same <= 1.5 * cal["resampling_max_error_rel_peak"]
    assert flipped > 50 * cal["resampling_max_error_rel_peak"]
    # x along columns, y along rows: swapping them is also far off
    swapped = np.abs(val - t.roi(THETA, PHI, -30.0, 20.0, 300.0) / peak).max()
    assert swapped > 10 * cal["resampling_max_error_rel_peak"]


def test_export_spline_cli_errors(default_table_file, tmp_path, capsys):
    """Bad --format, a Picasso file name Picasso would not read as HDF5, an existing
    output: one line each, exit 2, nothing written."""
    with pytest.raises(SystemExit) as exc:
        main(["export-spline", str(default_table_file), "--theta", "1", "--phi", "0",
              "--format", "smap", "-o", str(tmp_path / "a.hdf5")])
    assert exc.value.code == 2 and "--format" in capsys.readouterr().err
    bad = tmp_path / "calib.yaml"
    assert main(["export-spline", str(default_table_file), "--theta", "1", "--phi", "0",
                 "--format", "picasso", "-o", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "calib.yaml" in err and ".hdf5" in err
    assert not bad.exists()
    old = tmp_path / "old_spline_calib.hdf5"
    old.write_bytes(b"earlier output")
    assert main(["export-spline", str(default_table_file), "--theta", "1", "--phi", "0",
                 "--format", "picasso", "-o", str(old)]) == 2
    assert "exists" in capsys.readouterr().err and old.read_bytes() == b"earlier output"
