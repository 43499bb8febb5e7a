"""PSF tables: spline kernel exactness, table vs direct model, layouts, files, faults."""

import math
import subprocess
import sys

import h5py
import numba
import numpy as np
import pytest
from reference.spline import roi_twin
from tolerances import (CUBIC_REL, NONNEG_REL, SHIFT_TABLE_REL, TABLE_CRB_REL,
                        TABLE_DERIV_REL, TABLE_FLOAT32_REL, TABLE_VALUE_REL, TWIN_SPLINE_REL)

from psflut import DirectPSF, PSFTable, Recipe, build_table
from psflut._kernels import spline as K
from psflut.crb import crb_direct, crb_table
from psflut.errors import ConfigError, InputError, TableError
from psflut.table import TOLERANCES, TableGrid, basis_node_values

SMALL = dict(roi_max_px=9, emitter_max_px=1.0, nodes_per_px=4, defocus_min_nm=-300.0,
             defocus_max_nm=300.0, defocus_step_nm=25.0)
GRID = dict(SMALL, layout="orientation-grid", theta_step_deg=15.0, phi_step_deg=30.0)


@pytest.fixture(scope="session")
def table():
    return build_table(progress=False, **SMALL)


@pytest.fixture(scope="session")
def grid_table():
    return build_table(progress=False, **GRID)


@pytest.fixture(scope="session")
def table_file(table, tmp_path_factory):
    path = tmp_path_factory.mktemp("tables") / "small.h5"
    table.validate(n=20)
    table.save(path)
    return path


def random_queries(table, n, seed, roi):
    rng = np.random.default_rng(seed)
    lim = table.max_offset_nm(roi)
    g = table.grid
    return (np.arccos(rng.uniform(-1, 1, n)), rng.uniform(0, 2 * np.pi, n),
            *rng.uniform(-lim, lim, (2, n)), rng.uniform(g.usable_d_min_nm, g.usable_d_max_nm, n))


# -- kernel exactness -------------------------------------------------------------------
@pytest.mark.parametrize("s", [1, 2, 3, 4, 5])
def test_kernel_matches_explicit_basis_twin(s):
    rng = np.random.default_rng(s)
    roi = 5
    coef = rng.standard_normal((3, 8, s * roi + 8, s * roi + 8))
    banks = np.array([2, 0, 1])
    wts = rng.standard_normal((3, 3))
    nodes = K.node_map(s, roi)
    tu, tv, td = 1.0 + rng.random(3) * np.array([3, 3, 4])
    out = np.empty((6, roi, roi))
    scratch = K.eval_scratch(nodes.offs.size, roi, 3, 3)
    assert K.roi_eval(coef, banks, wts, (tu, tv, td), nodes, True, scratch, out) == K.OK
    ref = roi_twin(coef, banks, wts, tu, tv, td, s, roi)
    np.testing.assert_allclose(out, ref, rtol=0, atol=TWIN_SPLINE_REL * np.abs(ref).max())


@pytest.mark.parametrize("s", [1, 2, 3, 5])
def test_stored_defocus_planes_equal_the_full_evaluation(s):
    # The fitter's start scan evaluates a ROI at fixed defocus values from the defocus
    # B-spline summed once per value (defocus_planes + plane_eval): the same spline as
    # roi_eval and the explicit-basis twin, up to the order of the sums. Weights of
    # every bank nonzero and one zero (skipped), at nodes and between them.
    rng = np.random.default_rng(10 + s)
    roi = 5
    coef = rng.standard_normal((3, 9, s * roi + 8, s * roi + 8)).astype(np.float32)
    banks = np.array([2, 0, 1])
    wts = rng.standard_normal((1, 3))
    wts[0, 1] = 0.0
    nodes = K.node_map(s, roi)
    td = np.array([1.0, 3.0, 4.37, 5.999])
    planes = np.empty((3, td.size) + coef.shape[2:])
    K.defocus_planes(coef, td, planes)
    scratch = K.eval_scratch(nodes.offs.size, roi, 1, 3)
    for i, d in enumerate(td):
        tu, tv = 1.0 + rng.random(2) * 3
        out = np.empty((4, roi, roi))
        assert K.plane_eval(planes, i, banks, wts, tu, tv, nodes, scratch, out) == K.OK
        ref = np.empty((4, roi, roi))
        assert K.roi_eval(coef, banks, wts, (tu, tv, d), nodes, False, scratch, ref) == K.OK
        twin = roi_twin(coef.astype(float), banks, wts, tu, tv, d, s, roi)[0]
        scale = np.abs(ref[0]).max()
        np.testing.assert_allclose(out[0], ref[0], rtol=0, atol=TWIN_SPLINE_REL * scale)
        np.testing.assert_allclose(out[0], twin, rtol=0, atol=TWIN_SPLINE_REL * scale)
    # a stencil beyond the stored grid, and a plane index beyond the table, are refused
    last = coef.shape[3] - (nodes.offs[-1] + 1)
    assert K.plane_eval(planes, 0, banks, wts, last + 1.5, 2.0, nodes, scratch, out) == K.OK
    assert K.plane_eval(planes, 0, banks, wts, last + 2.5, 2.0, nodes, scratch, out) == K.OUTSIDE
    assert K.plane_eval(planes, td.size, banks, wts, 2.0, 2.0, nodes, scratch, out) == K.OUTSIDE


def _cubic(t, a):
    return a[0] + a[1] * t + a[2] * t ** 2 + a[3] * t ** 3


def _cubic_coef(k, a):
    # B-spline coefficients of a cubic: c = f − f''/6 (exact, f'''' = 0).
    return _cubic(k, a) - (2 * a[2] + 6 * a[3] * k) / 6


def test_kernel_reproduces_cubic_polynomials():
    rng = np.random.default_rng(3)
    s, roi = 2, 5
    n = s * roi + 10
    ad, av, au = rng.standard_normal((3, 4))
    k = np.arange(n, dtype=float)
    coef = np.einsum("d,v,u->dvu", _cubic_coef(k[:12], ad), _cubic_coef(k, av),
                     _cubic_coef(k, au))[None]
    nodes = K.node_map(s, roi)
    for tu, tv, td in rng.uniform(1.0, 5.0, (10, 3)):
        out = np.empty((4, roi, roi))
        scratch = K.eval_scratch(nodes.offs.size, roi, 1, 1)
        K.roi_eval(coef, np.array([0]), np.ones((1, 1)), (tu, tv, td), nodes, True, scratch,
                   out)
        u = tu + s * np.arange(roi)
        v = tv + s * np.arange(roi)
        fu, fv, fd = _cubic(u, au), _cubic(v, av), _cubic(td, ad)
        du = au[1] + 2 * au[2] * u + 3 * au[3] * u ** 2
        dv = av[1] + 2 * av[2] * v + 3 * av[3] * v ** 2
        dd = ad[1] + 2 * ad[2] * td + 3 * ad[3] * td ** 2
        for got, want in ((out[0], fd * np.outer(fv, fu)), (out[1], fd * np.outer(fv, du)),
                          (out[2], fd * np.outer(dv, fu)), (out[3], dd * np.outer(fv, fu))):
            np.testing.assert_allclose(got, want, rtol=0, atol=CUBIC_REL * np.abs(want).max())


def test_kernel_stencil_limits_are_exact():
    """The last legal stencil evaluates; one node further is OUTSIDE, on every axis."""
    s, roi, nu, nd = 2, 3, 12, 6
    coef = np.ones((1, nd, nu, nu), np.float32)
    nodes = K.node_map(s, roi)
    scratch = K.eval_scratch(nodes.offs.size, roi, 1, 1)
    hi_uv = nu - 1 - 2 - s * (roi - 1)  # base + offs[-1] = t - 1 + s(roi-1) + 3 <= nu - 1
    hi_d = nd - 3  # floor(td) + 2 <= nd - 1
    for tu, tv, td, ok in ((1.0, 1.0, 1.0, True), (hi_uv + 0.999, hi_uv + 0.999, hi_d + 0.999,
                                                    True),
                           (0.999, 1.0, 1.0, False), (1.0, 0.999, 1.0, False),
                           (1.0, 1.0, 0.999, False), (hi_uv + 1.0, 1.0, 1.0, False),
                           (1.0, hi_uv + 1.0, 1.0, False), (1.0, 1.0, hi_d + 1.0, False)):
        out = np.empty((4, roi, roi))
        status = K.roi_eval(coef, np.array([0]), np.ones((1, 1)), (tu, tv, td), nodes, True,
                            scratch, out)
        assert (status == K.OK) == ok, (tu, tv, td)
        if ok:  # a constant spline: value 1, derivatives 0
            np.testing.assert_allclose(out[0], 1.0, rtol=1e-6)


def test_kernel_flags_stencil_outside_grid():
    coef = np.ones((1, 6, 12, 12), np.float32)
    nodes = K.node_map(2, 3)
    out = np.full((4, 3, 3), 7.0)
    scratch = K.eval_scratch(nodes.offs.size, 3, 1, 1)
    for tu, tv, td in ((0.5, 3.0, 2.0), (3.0, 9.5, 2.0), (3.0, 3.0, 4.5), (math.nan, 3, 2)):
        status = K.roi_eval(coef, np.array([0]), np.ones((1, 1)), (tu, tv, td), nodes, True,
                            scratch, out)
        assert status == K.OUTSIDE and not out.any()


def test_parallel_equals_serial(table):
    args = random_queries(table, 64, 5, 9)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        serial = table.roi(*args, roi=9, derivatives=True)
        numba.set_num_threads(max(2, before))
        parallel = table.roi(*args, roi=9, derivatives=True)
    finally:
        numba.set_num_threads(before)
    assert np.array_equal(serial[0], parallel[0])
    for key in serial[1]:
        assert np.array_equal(serial[1][key], parallel[1][key])


# -- the table against the direct model --------------------------------------------------
def test_nodes_reproduce_the_tabulated_values(table):
    """At node offsets and node defocus the spline interpolates: the builder's samples."""
    cfg, g = table.config, table.grid
    model = DirectPSF(table.optics)
    d = g.d0_nm + 7 * g.dd_nm
    vals = basis_node_values(model, cfg, d)  # (6, nu, nu), node k at u0 + k/s px
    s, p, roi = cfg.nodes_per_px, table.optics.pixel_size_nm, 5
    x_nm = -2.0 / s * p  # pixel centres land on nodes
    img = table.roi(1.1, 0.4, x_nm, 0.0, d, roi=roi)
    from psflut.direct import basis_to_psf
    c = (roi - 1) // 2
    iu = g.half_nodes + s * (np.arange(roi) - c) + 2  # u = j − c − x/p
    iv = g.half_nodes + s * (np.arange(roi) - c)
    want = basis_to_psf(vals[:, iv][:, :, iu], model.pupil_power(), 1.1, 0.4)
    np.testing.assert_allclose(img, want, rtol=0, atol=TABLE_FLOAT32_REL * want.max())


def test_table_matches_direct_model(table):
    rep = table.validate(n=60, seed=1)
    assert rep["passed"], table.validation_summary()
    for key in ("value_max_rel", "deriv_x_max_rel", "deriv_d_max_rel", "crb_x_max_dev"):
        assert rep[key] <= TOLERANCES[key]
    # θ, φ derivatives of the basis layout are exact in the orientation.
    assert rep["deriv_theta_max_rel"] <= TABLE_DERIV_REL
    assert rep["deriv_phi_max_rel"] <= TABLE_DERIV_REL


def test_basis_layout_has_no_orientation_error(table, model):
    """Orientations far from any grid: the error stays at the spatial level."""
    for theta, phi in ((0.0, 0.0), (0.123, 4.56), (math.pi / 2, 0.77), (2.9, 1.3)):
        direct = model.roi(theta, phi, 20.0, -35.0, 111.0, roi=9, oversampling=12)
        tab = table.roi(theta, phi, 20.0, -35.0, 111.0, roi=9)
        assert np.abs(tab - direct).max() <= TABLE_VALUE_REL * direct.max()


def test_crb_table_matches_crb_direct(table, model):
    for params in ("xyd", "xydNb"):
        for b2 in (1.0, 1e4):
            ct = crb_table(table, 1.0, 0.7, 30.0, -20.0, -150.0, 5e5, b2, roi=9, params=params)
            cd = crb_direct(model, 1.0, 0.7, 30.0, -20.0, -150.0, 5e5, b2, roi=9,
                            params=params, oversampling=12)
            for k in ("x", "y", "d"):
                assert ct[k] == pytest.approx(cd[k], rel=TABLE_CRB_REL)


def test_default_table_meets_the_validation_targets(default_table_file):
    """The default recipe: 500 random configurations, 17 x 17, every validation target."""
    t = PSFTable.open(default_table_file)
    assert t.recipe == Recipe() and t.nbytes <= 100e6
    rep = t.validation
    assert rep["n"] == 500 and rep["roi"] == 17
    assert rep["passed"], t.validation_summary()
    for key, tol in TOLERANCES.items():
        assert rep[key] <= tol
    assert rep["min_value_rel"] > -NONNEG_REL


def test_integer_pixel_shift_invariance(table):
    p = table.optics.pixel_size_nm
    a = table.roi(0.8, 2.0, -40.0, 10.0, 75.0, roi=7)
    b = table.roi(0.8, 2.0, -40.0 + p, 10.0 + p, 75.0, roi=7)
    np.testing.assert_allclose(b[1:, 1:], a[:-1, :-1], rtol=0, atol=SHIFT_TABLE_REL * a.max())


def test_table_is_nonnegative_in_range(table):
    args = random_queries(table, 3000, 7, 9)
    args[0][:500] = 0.0  # the θ = 0 donut has the darkest centre
    img = table.roi(*args, roi=9)
    assert (img.min(axis=(1, 2)) / img.max(axis=(1, 2))).min() > -NONNEG_REL


def test_roi_normalisation_and_shapes(table, model):
    img, grads = table.roi(1.2, 0.3, 10.0, 5.0, 0.0, roi=9, derivatives=True,
                           normalize="roi")
    assert img.shape == (9, 9) and img.sum() == pytest.approx(1.0, rel=1e-12)
    direct, dg = model.roi(1.2, 0.3, 10.0, 5.0, 0.0, roi=9, oversampling=12,
                           derivatives=True, normalize="roi")
    assert set(grads) == set(dg)
    assert np.abs(img - direct).max() <= TABLE_VALUE_REL * direct.max()
    imgs = table.roi([1.0, 1.1], 0.2, 0.0, [0.0, 10.0], 0.0, roi=5)
    assert imgs.shape == (2, 5, 5)


# -- orientation grid --------------------------------------------------------------------
def test_grid_at_nodes_equals_basis(table, grid_table):
    for theta, phi in ((0.0, 0.0), (math.radians(45), math.radians(120)),
                       (math.pi / 2, math.radians(330))):
        a = grid_table.roi(theta, phi, 12.0, -7.0, 40.0, roi=9)
        b = table.roi(theta, phi, 12.0, -7.0, 40.0, roi=9)
        np.testing.assert_allclose(a, b, rtol=0, atol=TABLE_FLOAT32_REL * b.max())


def test_grid_symmetries(grid_table):
    """PSF(θ, φ) = PSF(π − θ, φ + π) = PSF(−θ, φ + π), also between grid nodes."""
    theta, phi = 0.3, 1.0
    ref = grid_table.roi(theta, phi, 5.0, 5.0, 0.0, roi=7)
    for t2, p2 in ((math.pi - theta, phi + math.pi), (-theta, phi + math.pi),
                   (theta + 2 * math.pi, phi - 2 * math.pi)):
        np.testing.assert_allclose(grid_table.roi(t2, p2, 5.0, 5.0, 0.0, roi=7), ref,
                                   rtol=0, atol=1e-12 * ref.max())


def _catmull_rom(f):
    return 0.5 * np.array([-f ** 3 + 2 * f ** 2 - f, 3 * f ** 3 - 5 * f ** 2 + 2,
                           -3 * f ** 3 + 4 * f ** 2 + f, f ** 3 - f ** 2])


@pytest.mark.parametrize("theta,phi", [(0.1, 0.4), (math.pi / 2 - 0.07, 5.9), (0.3, 3.0)])
def test_grid_weights_against_a_twin(table, grid_table, theta, phi):
    """Catmull-Rom over raw (θ, φ) nodes, including θ < 0 and θ > π/2 (no mirroring:
    the exact basis table takes any θ), equals the grid layout's mirrored nodes."""
    cfg = grid_table.config
    dt, dp = math.radians(cfg.theta_step_deg), math.radians(cfg.phi_step_deg)
    i, j = min(int(theta // dt), round(90 / cfg.theta_step_deg) - 1), int(phi // dp)
    wt, wp = _catmull_rom(theta / dt - i), _catmull_rom(phi / dp - j)
    args = (12.0, -7.0, 40.0)
    want = sum(wt[a] * wp[b] * table.roi((i - 1 + a) * dt, (j - 1 + b) * dp, *args, roi=9)
               for a in range(4) for b in range(4))
    got = grid_table.roi(theta, phi, *args, roi=9)
    np.testing.assert_allclose(got, want, rtol=0, atol=TABLE_FLOAT32_REL * want.max())


def test_grid_orientation_error_converges_as_a_cubic():
    """Halving the θ/φ steps cuts the orientation-interpolation error ~8x (Catmull-Rom).

    Measured max error (100 configurations) 0.24, 0.061, 0.010, 1.2e-3 at 30, 15, 7.5 and
    3.75 degrees: the asymptotic ratio 8 sets in below 15 degrees, so the last pair is
    checked (ratio 8.9).
    """
    errs = []
    for step in (7.5, 3.75):
        t = build_table(progress=False, **dict(GRID, nodes_per_px=2, theta_step_deg=step,
                                               phi_step_deg=2 * step, defocus_step_nm=100.0))
        errs.append(t.validate(n=40, seed=2)["orientation_value_max_rel"])
    assert errs[0] / errs[1] > 5.0, errs


# -- files ----------------------------------------------------------------------------------
def test_save_open_round_trip(table, table_file):
    t2 = PSFTable.open(table_file)
    assert np.array_equal(t2.coefficients, table.coefficients)
    assert t2.sha256 == table.sha256 and t2.recipe == table.recipe
    assert t2.validation["passed"] == table.validation["passed"]
    assert not t2.coefficients.flags.writeable
    args = (0.9, 1.9, 15.0, 25.0, -120.0)
    assert np.array_equal(t2.roi(*args, roi=9), table.roi(*args, roi=9))
    with h5py.File(table_file, "r") as f:
        assert f.attrs["format"] == "psflut-table"
        assert f["coefficients"].chunks == (1, 1) + table.coefficients.shape[2:]
        assert set(f["grid"].attrs) >= {"u0", "du", "nu", "v0", "dv", "nv", "d0", "dd", "nd"}
        assert Recipe.from_toml_text(f.attrs["recipe"]) == table.recipe


def test_grid_table_round_trip(grid_table, tmp_path):
    path = grid_table.save(tmp_path / "grid.h5")
    t2 = PSFTable.open(path)
    assert t2.layout == "orientation-grid" and t2.banks.shape == (grid_table.n_banks, 2)
    assert np.array_equal(t2.roi(0.4, 5.0, 0, 0, 0, roi=9), grid_table.roi(0.4, 5.0, 0, 0, 0,
                                                                            roi=9))


def _copy(src, dst):
    dst.write_bytes(src.read_bytes())
    return dst


def test_truncated_file(table_file, tmp_path):
    data = table_file.read_bytes()
    bad = tmp_path / "trunc.h5"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(TableError, match="trunc.h5"):
        PSFTable.open(bad)


def test_bit_flip_in_coefficients_is_caught(table_file, tmp_path):
    bad = _copy(table_file, tmp_path / "flip.h5")
    with h5py.File(bad, "r") as f:
        offset = f["coefficients"].id.get_chunk_info(3).byte_offset
    raw = bytearray(bad.read_bytes())
    raw[offset + 101] ^= 0x10
    bad.write_bytes(bytes(raw))
    with pytest.raises(TableError, match="checksum"):
        PSFTable.open(bad)


def test_bit_flips_anywhere_never_go_unnoticed(table, table_file, tmp_path):
    """A flipped bit anywhere either raises TableError or leaves the content intact."""
    raw0 = table_file.read_bytes()
    rng = np.random.default_rng(11)
    outcomes = set()
    for pos in rng.integers(0, len(raw0), 12):
        raw = bytearray(raw0)
        raw[pos] ^= 1 << int(rng.integers(0, 8))
        bad = tmp_path / "any.h5"
        bad.write_bytes(bytes(raw))
        try:
            t2 = PSFTable.open(bad)
        except TableError:
            outcomes.add("error")
            continue
        assert np.array_equal(t2.coefficients, table.coefficients)
        assert t2.recipe == table.recipe and np.array_equal(t2.P, table.P)
        args = (0.7, 2.2, 10.0, -15.0, 60.0)
        assert np.array_equal(t2.roi(*args, roi=9), table.roi(*args, roi=9))
        outcomes.add("intact")
    assert "error" in outcomes


@pytest.mark.parametrize("version,match", [(2, "format version 2"), (1.5, "format version")])
def test_wrong_format_version(table_file, tmp_path, version, match):
    """Another version, or a non-integer one (1.5 must not pass as 1)."""
    bad = _copy(table_file, tmp_path / "v.h5")
    with h5py.File(bad, "r+") as f:
        f.attrs["format_version"] = version
    with pytest.raises(TableError, match=match):
        PSFTable.open(bad)


def test_not_a_table(tmp_path, table_file):
    plain = tmp_path / "plain.h5"
    with h5py.File(plain, "w") as f:
        f["x"] = np.zeros(3)
    with pytest.raises(TableError, match="not a psflut table"):
        PSFTable.open(plain)
    text = tmp_path / "notes.h5"
    text.write_text("hello")
    with pytest.raises(TableError, match="not a readable HDF5"):
        PSFTable.open(text)
    with pytest.raises(TableError, match="no such table"):
        PSFTable.open(tmp_path / "missing.h5")


def test_tampered_metadata(table_file, tmp_path):
    bad = _copy(table_file, tmp_path / "meta.h5")
    with h5py.File(bad, "r+") as f:
        f.attrs["recipe"] = f.attrs["recipe"].replace("na = 0.7", "na = 0.75")
    with pytest.raises(TableError, match="optics_sha256"):
        PSFTable.open(bad)
    bad = _copy(table_file, tmp_path / "grid.h5")
    with h5py.File(bad, "r+") as f:
        f["grid"].attrs["dd"] = 20.0
    with pytest.raises(TableError, match="grid attribute dd"):
        PSFTable.open(bad)


def test_tampered_pupil_power(table_file, tmp_path):
    """P is not covered by the coefficient checksum: it is recomputed from the optics."""
    for change in (lambda P: P * 1.3, lambda P: -P, lambda P: P + 1e-6 * P[0, 0]):
        bad = _copy(table_file, tmp_path / "P.h5")
        with h5py.File(bad, "r+") as f:
            f["P"][...] = change(f["P"][...])
        with pytest.raises(TableError, match="pupil-power matrix"):
            PSFTable.open(bad)
    # Round-off in the off-diagonal zeros (1e-17, different in every digit between
    # equivalent formulas, e.g. a table from an earlier psflut) is not corruption.
    ok = _copy(table_file, tmp_path / "P_roundoff.h5")
    with h5py.File(ok, "r+") as f:
        P = f["P"][...]
        f["P"][...] = P + 3e-17 * np.array([[0, 1, -1], [1, 0, 2], [-1, 2, 0]])
    assert PSFTable.open(ok).P[0, 1] != 0.0


def test_size_is_checked_against_stored_bytes(table_file, tmp_path):
    """A small file declaring a huge coefficient array must not be allocated."""
    bad = _copy(table_file, tmp_path / "bomb.h5")
    with h5py.File(bad, "r+") as f:
        shape = f["coefficients"].shape
        del f["coefficients"]
        f.create_dataset("coefficients", shape=shape, dtype=np.float32,
                         chunks=(1, 1) + shape[2:])  # declared, never written
    with pytest.raises(TableError, match="expected .* uncompressed"):
        PSFTable.open(bad)


def test_store_validation_replaces_the_file_atomically(table, table_file, tmp_path):
    path = _copy(table_file, tmp_path / "val.h5")
    t = PSFTable.open(path)
    t.validate(n=5, seed=9)
    t.store_validation()
    assert not list(tmp_path.glob(".*.part"))
    t2 = PSFTable.open(path)
    assert t2.validation["n"] == 5 and t2.sha256 == table.sha256


def test_saved_files_follow_the_umask_not_mkstemp(table, tmp_path):
    # mkstemp's 0600 would keep a shared table from other users and cluster workers
    import os
    old = os.umask(0o022)
    os.umask(old)
    mode = table.save(tmp_path / "shared.h5").stat().st_mode & 0o777
    assert mode == 0o666 & ~old


def test_build_or_open_never_overwrites_another_recipe(table_file, tmp_path):
    from psflut.table import build_or_open
    path = _copy(table_file, tmp_path / "other.h5")
    with pytest.raises(InputError, match="another recipe"):
        build_or_open(None, path)
    again, built = build_or_open(Recipe().replace_table(**SMALL), path)
    assert not built and again.sha256 == PSFTable.open(table_file).sha256


def test_oversized_recipe_is_refused_before_building():
    with pytest.raises(InputError, match="GB limit"):
        build_table(progress=False, layout="orientation-grid", roi_max_px=101,
                    theta_step_deg=1.0, phi_step_deg=1.0)


def test_optics_assertion(table_file):
    from psflut import OpticalSystem
    PSFTable.open(table_file, optics=OpticalSystem(), axial_term="exact")
    with pytest.raises(TableError, match="pixel_size_nm 108.0"):
        PSFTable.open(table_file, optics=OpticalSystem(pixel_size_nm=100.0))
    with pytest.raises(TableError, match="hinterer2022"):
        PSFTable.open(table_file, axial_term="hinterer2022")


_READER = """
import sys, hashlib
from psflut import PSFTable
t = PSFTable.open(sys.argv[1])
img = t.roi(1.0, 0.5, 10.0, 20.0, 30.0, roi=9)
print(hashlib.sha256(img.tobytes()).hexdigest())
"""


def test_two_processes_read_one_table(table, table_file):
    with h5py.File(table_file, "r"):  # a third reader holds the file open meanwhile
        procs = [subprocess.Popen([sys.executable, "-c", _READER, str(table_file)],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for _ in range(2)]
        outs = [p.communicate(timeout=300) for p in procs]
    import hashlib
    want = hashlib.sha256(table.roi(1.0, 0.5, 10.0, 20.0, 30.0, roi=9).tobytes()).hexdigest()
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err
        assert out.strip() == want


# -- bounds policy and bad input ----------------------------------------------------------
def test_bad_orientations_and_empty_queries(table, grid_table):
    with pytest.raises(InputError, match="finite"):
        grid_table.bank_weights(np.array([math.nan]), np.array([0.0]))
    with pytest.raises(InputError, match="no emitters"):
        table.roi([], [], roi=9)
    with pytest.raises(InputError, match="roi 13 exceeds"):
        table.validate(n=3, roi=13)


def test_kernel_rejects_bank_indices_out_of_range():
    from psflut._kernels import weights as W
    coef = np.ones((2, 8, 12, 12), np.float32)
    nodes = K.node_map(1, 3)
    out = np.full((4, 3, 3), 7.0)
    scratch = K.eval_scratch(nodes.offs.size, 3, 1, 16)
    banks = np.zeros(16, np.int64)
    w = np.zeros((3, 16))
    W.grid_bank_weights(math.nan, 0.0, 0.1, 0.2, 5, 10, banks, w)
    assert (banks == -1).all()
    assert K.roi_eval(coef, banks, w[:1].copy(), (4.0, 4.0, 3.0), nodes, True, scratch,
                      out) == K.OUTSIDE and not out.any()


def test_queries_outside_the_usable_range_raise(table):
    lim = table.max_offset_nm(9)
    with pytest.raises(InputError, match="x_nm"):
        table.roi(1.0, 0.0, lim + 1.0, 0.0, 0.0, roi=9)
    with pytest.raises(InputError, match="y_nm"):
        table.roi(1.0, 0.0, 0.0, [0.0, -lim - 1.0], 0.0, roi=9)
    with pytest.raises(InputError, match="d_nm = 301"):
        table.roi(1.0, 0.0, 0.0, 0.0, 301.0, roi=9)
    with pytest.raises(InputError, match="roi 13 exceeds"):
        table.roi(1.0, 0.0, 0.0, 0.0, 0.0, roi=13)
    with pytest.raises(InputError, match="odd"):
        table.roi(1.0, 0.0, 0.0, 0.0, 0.0, roi=8)
    with pytest.raises(InputError, match="finite"):
        table.roi(math.nan, 0.0, 0.0, 0.0, 0.0, roi=9)
    # Exactly at the edge is usable; smaller ROIs allow larger offsets.
    table.roi(1.0, 0.0, lim, -lim, 300.0, roi=9)
    table.roi(1.0, 0.0, lim + 100.0, 0.0, -300.0, roi=7)


@pytest.mark.parametrize("key,value,match", [
    ("defocus_step_nm", -10.0, "defocus_step_nm must be > 0"),
    ("roi_max_px", 16, "roi_max_px must be odd"),
    ("margin_nodes", 2, "margin_nodes must be an integer in 3..16"),
    ("subsamples_per_node", 10**6, "subsamples_per_node must be an integer in 1..64"),
    ("defocus_step_nm", 7.0, "whole number"),
    ("phi_step_deg", 25.0, "180 / phi_step_deg"),
    ("layout", "spline", "layout must be one of"),
    ("colour", 1, "unknown table key"),
])
def test_recipe_rejects_bad_table_values(tmp_path, key, value, match):
    text = Recipe().to_toml_text().replace("[table]\n", "[table]\n" + _kv(key, value), 1)
    text = "\n".join(ln for ln in text.splitlines()
                     if not (ln.startswith(key + " ") and ln != _kv(key, value).strip()))
    path = tmp_path / "r.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match) as exc:
        Recipe.from_toml(path)
    assert "r.toml" in str(exc.value)


def _kv(key, value):
    return f'{key} = "{value}"\n' if isinstance(value, str) else f"{key} = {value}\n"


def test_recipe_rejects_bad_optics(tmp_path):
    path = tmp_path / "r.toml"
    path.write_text("[optics]\nna = 1.2\n[table]\nroi_max_px = 9\n")
    with pytest.raises(ConfigError, match="n_immersion"):
        Recipe.from_toml(path)
    path.write_text("[optics]\n[table]\n[extra]\n")
    with pytest.raises(ConfigError, match="unknown section"):
        Recipe.from_toml(path)


def test_wide_roi_table_works():
    """ROIs up to 41 px (the paper's ROI-size study), on a short defocus range."""
    t = build_table(progress=False, roi_max_px=41, defocus_min_nm=-100.0,
                    defocus_max_nm=100.0, defocus_step_nm=50.0)
    assert TableGrid.from_config(t.config).max_offset_px(41) == pytest.approx(1.5)
    rep = t.validate(n=10, seed=3, roi=41)
    assert rep["passed"], t.validation_summary()
