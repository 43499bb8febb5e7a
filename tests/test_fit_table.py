"""The table fitter fit_rois: Monte Carlo against the CRB, agreement with fit_direct,
parameter sets, camera model, robustness, parallel equals serial, fuzzing."""

import math

import numba
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tolerances import BIAS_SIGMAS, Q3_DEFOCUS_BIAS_NM, SIGMA_OVER_CRB

from psflut import build_table
from psflut._kernels import mle
from psflut.camera import CameraMaps
from psflut.crb import crb_table
from psflut.errors import InputError
from psflut.fit import fit_direct, fit_rois
from psflut.params import PARAM_NAMES
from psflut.simulate import simulate_rois
from psflut.status import FitStatus

# A 17 px table over the paper's defocus range, coarse in d (the PSF is smooth in d:
# 25 nm steps give the same error as 10 or 50 nm) so that it builds in a few seconds.
RECIPE = dict(defocus_min_nm=-600.0, defocus_max_nm=600.0, defocus_step_nm=25.0)
PHI = math.pi / 4


@pytest.fixture(scope="module")
def table():
    return build_table(progress=False, **RECIPE)


def _check_mc(res, truth, crb, n, sigma_window=SIGMA_OVER_CRB):
    ok = res.status == FitStatus.CONVERGED
    assert ok.mean() >= 0.995, res.status_counts()
    for key, true in (("x", truth.x_nm), ("y", truth.y_nm), ("d", truth.d_nm)):
        err = getattr(res, f"{key}_nm")[ok] - true[ok]
        sigma = err.std()
        # d: the table integrates pixels with 12 sub-samples, the simulation with 9; the
        # q mismatch shifts d by a few tenths of a nm (tolerances.Q3_DEFOCUS_BIAS_NM).
        floor = 0.1 if key != "d" else 2 * Q3_DEFOCUS_BIAS_NM
        assert abs(err.mean()) <= max(floor, BIAS_SIGMAS * sigma / math.sqrt(ok.sum())), \
            (key, err.mean(), sigma)
        assert sigma_window[0] <= sigma / crb[key] <= sigma_window[1], (key, sigma / crb[key])


def test_layout_constants_match_params():
    assert (mle.X, mle.Y, mle.D, mle.PHOTONS, mle.BACKGROUND, mle.THETA, mle.PHI,
            mle.GAMMA) == tuple(
        PARAM_NAMES.index(k) for k in PARAM_NAMES)
    assert [s.value for s in FitStatus] == [mle.CONVERGED, mle.MAX_ITERATIONS, mle.HIT_BOUND,
                                            mle.BAD_INPUT, mle.FAILED]


@pytest.mark.parametrize("theta,d,b", [(math.pi / 2, -400.0, 100.0), (math.pi / 6, 300.0, 0.0),
                                       (0.0, 0.0, 100.0)])
def test_monte_carlo_xydnb_reaches_the_crb(table, model, theta, d, b):
    """Direct-model simulations (never table-made data), 400 fits per point."""
    n = 400
    rois, truth = simulate_rois(table.optics, n, theta, PHI, d, 5e5, background=b ** 2, rng=7,
                                model=model)
    res = fit_rois(table, rois, theta, PHI, params="xydNb")
    crb = crb_table(table, theta, PHI, 0.0, 0.0, d, 5e5, b * b, params="xydNb")
    _check_mc(res, truth, crb, n)
    assert np.all(res.crb_x[res.status == 0] > 0)


def test_monte_carlo_paper_mode(table, model):
    n = 400
    rois, truth = simulate_rois(table.optics, n, math.pi / 3, PHI, -200.0, 5e5, background=1e4,
                                rng=8, model=model, photons_in_roi=True)
    res = fit_rois(table, rois, math.pi / 3, PHI, params="xyd", background=1e4)
    crb = crb_table(table, math.pi / 3, PHI, 0.0, 0.0, -200.0, 5e5, 1e4, params="xyd",
                    photons_in_roi=True)
    _check_mc(res, truth, crb, n)
    assert set(res.crb) == {"x", "y", "d"}


def test_table_fit_agrees_with_direct_fit(table, model):
    rois, truth = simulate_rois(table.optics, 40, 1.0, PHI, 250.0, 5e5, background=1e4, rng=3,
                                model=model)
    a = fit_rois(table, rois, 1.0, PHI, params="xydNb")
    b = fit_direct(model, rois, 1.0, PHI, params="xydNb", oversampling=12)
    ok = (a.status == 0) & (b.status == 0)
    assert ok.mean() > 0.95
    assert np.median(np.abs(a.x_nm[ok] - b.x_nm[ok])) < 0.05
    assert np.median(np.abs(a.y_nm[ok] - b.y_nm[ok])) < 0.05
    assert np.median(np.abs(a.d_nm[ok] - b.d_nm[ok])) < 0.2


def test_orientation_fit(table, model):
    rois, truth = simulate_rois(table.optics, 60, 1.1, 0.9, -300.0, 5e5, background=100.0, rng=4,
                                model=model)
    res = fit_rois(table, rois, 1.0, 0.8, params="xydNb+thetaphi")
    ok = res.status == 0
    assert ok.mean() > 0.95
    assert abs(np.median(res.theta[ok]) - 1.1) < 0.02
    assert abs(np.median(res.phi[ok]) - 0.9) < 0.02
    res = fit_rois(table, rois, 1.0, 0.9, params="xydNb+theta")
    assert abs(np.median(res.theta[res.status == 0]) - 1.1) < 0.02
    assert np.all(res.phi == 0.9)


def test_per_roi_orientations_equal_the_shared_path(table, model):
    """Per-ROI weights (six banks) and the precombined single bank give the same fits."""
    rois, _ = simulate_rois(table.optics, 16, 0.7, PHI, 100.0, 5e5, background=100.0, rng=5,
                            model=model)
    a = fit_rois(table, rois, 0.7, PHI)
    b = fit_rois(table, rois, np.full(16, 0.7), np.r_[np.full(15, PHI), PHI + 2 * math.pi])
    np.testing.assert_allclose(a.x_nm, b.x_nm, atol=1e-3)
    np.testing.assert_allclose(a.d_nm, b.d_nm, atol=1e-2)


def test_camera_model(table, model):
    """ADU with offset and gain, sCMOS read noise: same estimates as photon data."""
    rois, truth = simulate_rois(table.optics, 50, 1.2, PHI, -100.0, 5e5, background=900.0, rng=6,
                                model=model)
    rng = np.random.default_rng(1)
    gain, offset, var = 2.0, 100.0, rng.uniform(1, 4, rois.shape[1:])
    adu = offset + gain * rois
    a = fit_rois(table, rois, 1.2, PHI)
    b = fit_rois(table, adu, 1.2, PHI, camera={"offset_adu": offset, "adu_per_photon": gain,
                                                "variance_adu2": var * 0})
    np.testing.assert_allclose(a.x_nm, b.x_nm, atol=1e-6)
    c = fit_rois(table, adu, 1.2, PHI, camera=CameraMaps(offset, gain, var))
    assert np.median(np.abs(c.x_nm - a.x_nm)) < 0.1
    assert not np.array_equal(c.x_nm, a.x_nm)  # the read noise is used ...
    assert np.all(c.crb_x > a.crb_x)  # ... and costs precision
    with pytest.raises(InputError, match="unknown key"):
        fit_rois(table, adu, 1.2, PHI, camera={"offest": 1.0})
    with pytest.raises(InputError, match="adu_per_photon must be > 0"):
        fit_rois(table, adu, 1.2, PHI, camera={"adu_per_photon": 0.0})
    with pytest.raises(InputError, match="mapping"):
        fit_rois(table, adu, 1.2, PHI, camera=["gain"])
    with pytest.raises(InputError, match="numeric"):
        fit_rois(table, adu, 1.2, PHI, camera={"adu_per_photon": "abc"})
    with pytest.raises(InputError, match="do not fit"):
        fit_rois(table, adu, 1.2, PHI, camera={"offset_adu": np.ones(17)})


def test_bad_rois_get_status_codes(table, model):
    rois, _ = simulate_rois(table.optics, 8, 1.0, PHI, 0.0, 5e5, background=100.0, rng=2,
                            model=model)
    rois[0, 3, 3] = np.nan
    rois[1, 5, 5] = np.inf
    rois[2, 0, 0] = -1.0
    rois[3] = 0.0
    rng = np.random.default_rng(0)
    rois[4] = rng.poisson(100.0, rois.shape[1:])  # no emitter
    rois[5] = np.minimum(rois[5], 2000.0)  # saturated
    rois[6] = np.roll(rois[6], 7, axis=1)  # emitter at the ROI edge
    res = fit_rois(table, rois, 1.0, PHI)
    assert list(res.status[:4]) == [FitStatus.BAD_INPUT] * 4
    assert np.all(res.x_nm[:4] == 0)
    for name in ("x_nm", "y_nm", "d_nm", "photons", "background", "loglik"):
        assert np.all(np.isfinite(getattr(res, name)))
    # Off-centre by 7 px: beyond the usable ±1.5 px (HIT_BOUND), or, when the PSF on the
    # rim lifts the background estimate above the signal, BAD_INPUT.
    assert res.status[6] in (FitStatus.HIT_BOUND, FitStatus.BAD_INPUT)
    res6 = fit_rois(table, rois[6:7], 1.0, PHI, background=10.0 ** 2)
    assert res6.status[0] == FitStatus.HIT_BOUND
    assert res.status[7] == FitStatus.CONVERGED
    assert set(res.status) <= {s.value for s in FitStatus}


def test_bad_arguments(table):
    rois = np.ones((2, 17, 17))
    with pytest.raises(InputError, match="rois must have shape"):
        fit_rois(table, np.ones((2, 17, 15)), 1.0, 0.0)
    with pytest.raises(InputError, match="odd"):
        fit_rois(table, np.ones((2, 16, 16)), 1.0, 0.0)
    with pytest.raises(InputError, match="theta"):
        fit_rois(table, rois, [1.0, 2.0, 3.0], 0.0)
    with pytest.raises(InputError, match="finite"):
        fit_rois(table, rois, math.nan, 0.0)
    with pytest.raises(InputError, match="exceeds"):
        fit_rois(table, np.ones((2, 21, 21)), 1.0, 0.0)
    with pytest.raises(InputError, match="params"):
        fit_rois(table, rois, 1.0, 0.0, params="xy")
    with pytest.raises(InputError, match="max_iter"):
        fit_rois(table, rois, 1.0, 0.0, max_iter=0)
    with pytest.raises(InputError, match="params must be a string"):
        fit_rois(table, rois, 1.0, 0.0, params=["xyd"])
    with pytest.raises(InputError, match="d_start_nm"):
        fit_rois(table, rois, 1.0, 0.0, d_start_nm="x")
    with pytest.raises(InputError, match="usable range"):
        fit_rois(table, rois, 1.0, 0.0, d_start_nm=[0.0, 1e4])
    with pytest.raises(InputError, match="d_start_nm must be a scalar"):
        fit_rois(table, rois, 1.0, 0.0, d_start_nm=[0.0, 1.0, 2.0])
    with pytest.raises(InputError, match="scan_step_nm"):
        fit_rois(table, rois, 1.0, 0.0, scan_step_nm=1e-3)
    with pytest.raises(InputError, match="background"):
        fit_rois(table, rois, 1.0, 0.0, background="a")


def test_per_roi_defocus_starts(table, model):
    # Per-ROI starts must reach each ROI's fit: the same result as a scalar start per ROI.
    rois, _ = simulate_rois(table.optics, 6, 1.0, PHI, 200.0, 5e5, background=100.0, rng=8,
                            model=model)
    starts = np.array([-400.0, -100.0, 0.0, 150.0, 300.0, 450.0])
    res = fit_rois(table, rois, 1.0, PHI, d_start_nm=starts)
    for i, d0 in enumerate(starts):
        one = fit_rois(table, rois[i:i + 1], 1.0, PHI, d_start_nm=d0)
        assert one.x_nm[0] == res.x_nm[i] and one.d_nm[0] == res.d_nm[i]


def test_symmetric_psf_without_astigmatism_never_fails():
    """Without astigmatism L(d) = L(−d), so d = 0 is a stationary point with no
    information; a scan start landing there must be retried, not reported FAILED."""
    from psflut import DirectPSF, OpticalSystem
    optics = OpticalSystem(zernike={})
    t = build_table(optics, progress=False, roi_max_px=11, defocus_min_nm=-400.0,
                    defocus_max_nm=400.0, defocus_step_nm=50.0)
    m = DirectPSF(optics)
    for d, theta in ((-300.0, 0.0), (0.0, math.pi / 2)):
        rois, truth = simulate_rois(optics, 200, theta, PHI, d, 5e5, background=9e4, roi=11, rng=4,
                                    model=m, photons_in_roi=True)
        res = fit_rois(t, rois, theta, PHI, params="xyd", background=9e4)
        assert np.count_nonzero(res.status == FitStatus.FAILED) == 0, res.status_counts()
        # the mirror image ±d is equally likely: |d| is what the data determine
        assert abs(np.median(np.abs(res.d_nm)) - abs(d)) < 30.0


def test_small_rois(table, model):
    for roi in (3, 5, 11):
        rois, truth = simulate_rois(table.optics, 30, math.pi / 2, PHI, -200.0, 5e5,
                                    background=100.0,
                                    roi=roi, rng=roi, model=model)
        res = fit_rois(table, rois, math.pi / 2, PHI)
        ok = res.status == 0
        assert ok.mean() > 0.9, (roi, res.status_counts())
        assert np.median(np.abs(res.x_nm[ok] - truth.x_nm[ok])) < 5.0


def test_noise_free_fits_recover_the_truth_and_the_crb(table):
    """On the model itself the fit must land on the truth, and its CRB equal crb_table's."""
    truth = dict(theta=0.9, phi=0.6, x_nm=23.0, y_nm=-31.0, d_nm=-170.0)
    img = table.roi(**truth)
    for params, kw in (("xydNb", {}), ("xydNb+thetaphi", {}), ("xyd", {"photons": 5e5})):
        res = fit_rois(table, (5e5 * img + 100.0)[None], 0.85 if "theta" in params else 0.9,
                       0.65 if "phi" in params else 0.6, params=params,
                       **({"background": 100.0} if params == "xyd" else {}), **kw)
        assert res.status[0] == FitStatus.CONVERGED, params
        assert abs(res.x_nm[0] - 23.0) < 1e-3 and abs(res.d_nm[0] + 170.0) < 1e-2, params
        crb = crb_table(table, 0.9, 0.6, 23.0, -31.0, -170.0, 5e5, 100.0,
                        params=params if params != "xyd" else "xyd")
        for k in res.crb:
            assert res.crb[k][0] == pytest.approx(crb[k], rel=1e-3), (params, k)


def test_orientation_fit_from_theta_zero(table, model):
    """θ = 0 carries no φ information (dPSF/dφ = 0): the fit must still go on."""
    rois, _ = simulate_rois(table.optics, 16, 0.6, 0.9, 100.0, 5e5, background=100.0, rng=12,
                            model=model)
    res = fit_rois(table, rois, 0.0, 0.0, params="xydNb+thetaphi")
    assert np.mean(res.status == FitStatus.CONVERGED) > 0.9, res.status_counts()
    assert abs(np.median(res.theta[res.status == 0]) - 0.6) < 0.02


def _assert_same_fits(a, b, rows=slice(None)):
    """Every field of two FitResults equal bit for bit (b's rows ``rows``)."""
    for name, value in a.__dict__.items():
        if isinstance(value, np.ndarray):
            assert np.array_equal(value, getattr(b, name)[rows]), name
        elif isinstance(value, dict):
            for k in value:
                assert np.array_equal(value[k], b.crb[k][rows]), f"crb {k}"


@pytest.mark.parametrize("params", ["xydNb", "xydNb+thetaphi"])
def test_results_do_not_depend_on_batch_position_size_or_threads(table, model, params):
    """A ROI's fit is the same, bit for bit, whatever else is in its batch, wherever it
    sits in it, whichever thread fits it, and from whatever scratch state."""
    rois, _ = simulate_rois(table.optics, 24, 0.8, PHI, -250.0, 5e5, background=900.0, rng=13,
                            model=model)
    rois[2, 4, 4] = np.nan
    rois[5] = np.roll(rois[5], 6, axis=0)
    theta = np.linspace(0.2, 1.5, 24)
    ref = fit_rois(table, rois, theta, PHI, params=params)
    before = numba.get_num_threads()
    try:
        for threads in (1, 2):
            numba.set_num_threads(threads)
            order = np.random.default_rng(threads).permutation(24)
            _assert_same_fits(fit_rois(table, rois[order], theta[order], PHI, params=params),
                              ref, order)
            for size in (1, 5, 11):
                for lo in range(0, 24, size):
                    part = fit_rois(table, rois[lo:lo + size], theta[lo:lo + size], PHI,
                                    params=params)
                    _assert_same_fits(part, ref, slice(lo, lo + size))
    finally:
        numba.set_num_threads(before)


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.lists(st.one_of(st.floats(min_value=-1e3, max_value=1e7),
                               st.sampled_from([math.nan, math.inf, -math.inf, 0.0])),
                     min_size=9, max_size=9),
       theta=st.floats(-10, 10), phi=st.floats(-10, 10),
       params=st.sampled_from(["xyd", "xydNb", "xydNb+theta", "xydNb+thetaphi"]))
def test_fuzz_never_crashes(table, data, theta, phi, params):
    roi = np.resize(np.asarray(data), (5, 5))
    res = fit_rois(table, roi[None], theta, phi, params=params)
    assert res.status[0] in {s.value for s in FitStatus}
    for name in ("x_nm", "y_nm", "d_nm", "photons", "background", "loglik", "theta", "phi"):
        assert np.isfinite(getattr(res, name)[0]), name
    for value in res.crb.values():
        assert np.isfinite(value[0]) and value[0] >= 0
