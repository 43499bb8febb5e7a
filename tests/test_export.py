"""Spline-calibration export: the per-voxel polynomials reproduce the table."""

import math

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
