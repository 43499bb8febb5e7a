"""Exact, noise-free checks of the table fitter in every mode, the forced status paths,
and the direct fitter's background estimate. On data equal to the model (no noise) an ML
fit must return the truth in every fitted parameter, its CRB must be the table's CRB
(1e-4: Monte-Carlo windows cannot see a 5 % error), and its log-likelihood the Poisson
formula at the estimate. These catch what statistical tests cannot: a scaled
likelihood, a wrong read-noise term, a sign in the ROI-normalised model."""

import math

import numpy as np
import pytest
from scipy.special import gammaln

from psflut import DirectPSF, PSFTable, build_table
from psflut.camera import CameraMaps
from psflut.crb import crb_from_fisher, crb_table, expected_counts, poisson_fisher
from psflut.fit import estimate_background, fit_direct, fit_rois
from psflut.params import PARAM_NAMES, param_indices
from psflut.status import FitStatus

TRUTH = dict(theta=0.9, phi=0.6, x_nm=23.0, y_nm=-31.0, d_nm=-170.0)
N, BG = 3e5, 80.0
#: The fit of data equal to the model stops where a full Newton step would gain less than
#: 2e-6 in log-likelihood: within ~0.002 CRB of the optimum, which is the truth.
TRUTH_TOL_CRB = 3e-3
#: The fitter evaluates the table collapsed to one float32 bank (scalar orientation) or
#: the six banks (free orientation); crb_table the six banks in float64: ~1e-7 apart.
CRB_REL = 1e-4


@pytest.fixture(scope="module")
def table():
    return build_table(progress=False, defocus_min_nm=-600.0, defocus_max_nm=600.0,
                       defocus_step_nm=50.0)


def _value(res, name):
    return getattr(res, name if name in ("photons", "background", "theta", "phi")
                   else f"{name}_nm")[0]


def _check(res, params, crb, truth=None):
    truth = {**{k[:-3] if k.endswith("_nm") else k: v for k, v in TRUTH.items()},
             "photons": N, "background": BG, **(truth or {})}
    assert res.status[0] == FitStatus.CONVERGED, res.status_counts()
    for i in param_indices(params):
        name = PARAM_NAMES[i]
        assert abs(_value(res, name) - truth[name]) <= TRUTH_TOL_CRB * crb[name], (params, name)
        assert res.crb[name][0] == pytest.approx(crb[name], rel=CRB_REL), (params, name)


def _loglik(z, mu):
    return float(np.sum(z * np.log(mu) - mu - gammaln(z + 1)))


def test_xydnb_returns_the_truth_the_crb_and_the_poisson_loglik(table):
    mu = N * table.roi(**TRUTH) + BG
    res = fit_rois(table, mu[None], TRUTH["theta"], TRUTH["phi"])
    _check(res, "xydNb", crb_table(table, *TRUTH.values(), N, BG, params="xydNb"))
    fitted = (res.photons[0] * table.roi(TRUTH["theta"], TRUTH["phi"], res.x_nm[0],
                                         res.y_nm[0], res.d_nm[0]) + res.background[0])
    assert res.loglik[0] == pytest.approx(_loglik(mu, fitted), rel=1e-9)
    assert res.deviance[0] < 1e-6 and res.p_value[0] == pytest.approx(1.0, abs=1e-6)


def test_paper_mode_n_from_the_roi_sum(table):
    """``xyd`` without photons: N = sum(ROI − bg), the model renormalised over the ROI."""
    psf = table.roi(**TRUTH, normalize="roi")
    n_roi = N * table.roi(**TRUTH).sum()
    res = fit_rois(table, (n_roi * psf + BG)[None], TRUTH["theta"], TRUTH["phi"],
                   params="xyd", background=BG)
    crb = crb_table(table, *TRUTH.values(), n_roi, BG, params="xyd", photons_in_roi=True)
    _check(res, "xyd", crb)
    assert res.photons[0] == pytest.approx(n_roi, rel=1e-12)


def test_xyd_with_photons_given(table):
    mu = N * table.roi(**TRUTH) + BG
    res = fit_rois(table, mu[None], TRUTH["theta"], TRUTH["phi"], params="xyd",
                   background=BG, photons=N)
    _check(res, "xyd", crb_table(table, *TRUTH.values(), N, BG, params="xyd"))


def test_camera_read_noise_enters_data_and_model(table):
    """ADU = offset + g·photons; the read noise var/g² (photons²) is added to data and
    model, so the Fisher information weighs each pixel by 1/(μ + var/g²)."""
    rng = np.random.default_rng(3)
    cam = CameraMaps(100 + rng.uniform(-3, 3, (17, 17)), 2.0 + rng.uniform(-0.1, 0.1, (17, 17)),
                     rng.uniform(2.0, 30.0, (17, 17)))
    mu = N * table.roi(**TRUTH) + BG
    res = fit_rois(table, cam.adu(mu)[None], TRUTH["theta"], TRUTH["phi"], camera=cam)
    m, jac = expected_counts(table, TRUTH["theta"], TRUTH["phi"], TRUTH["x_nm"],
                             TRUTH["y_nm"], TRUTH["d_nm"], N, BG, roi=17, oversampling=None,
                             params="xydNb")
    sd = crb_from_fisher(poisson_fisher(jac, m + cam.read_variance_photons2))[0]
    _check(res, "xydNb", dict(zip(("x", "y", "d", "photons", "background"), sd)))
    without = crb_table(table, *TRUTH.values(), N, BG, params="xydNb")
    assert res.crb["x"][0] > without["x"] * (1 + 1e-3)  # read noise costs precision


@pytest.mark.parametrize("params", ["xydNb+theta", "xydNb+thetaphi"])
def test_free_orientation(table, params):
    mu = N * table.roi(**TRUTH) + BG
    start_phi = TRUTH["phi"] + (0.04 if "phi" in params else 0.0)
    res = fit_rois(table, mu[None], TRUTH["theta"] - 0.05, start_phi, params=params)
    _check(res, params, crb_table(table, *TRUTH.values(), N, BG, params=params))


def test_forced_status_paths(table):
    rng = np.random.default_rng(4)
    mu = N * table.roi(**TRUTH) + BG
    res = fit_rois(table, rng.poisson(mu)[None].astype(float), TRUTH["theta"], TRUTH["phi"],
                   max_iter=1, d_start_nm=400.0)
    assert res.status[0] == FitStatus.MAX_ITERATIONS and res.iterations[0] == 1
    assert res.p_value[0] >= 0 and np.isfinite(res.x_nm[0])
    # A model without any position information (a blank table): the Fisher matrix is
    # singular at every estimate, so there is no CRB and the fit is FAILED, not converged.
    blank = PSFTable(table.recipe, table.grid, np.zeros_like(table.coefficients),
                     table.banks, table.P, {})
    res = fit_rois(blank, mu[None], TRUTH["theta"], TRUTH["phi"])
    assert res.status[0] == FitStatus.FAILED
    assert all(res.crb[k][0] == 0.0 for k in res.crb)
    res = fit_rois(table, np.full((1, 17, 17), 50.0), TRUTH["theta"], TRUTH["phi"],
                   background=60.0)  # no signal above the background
    assert res.status[0] == FitStatus.BAD_INPUT and res.x_nm[0] == 0.0


def test_direct_fitter_rim_background():
    """``fit_direct`` takes the background from the one-pixel rim when none is given."""
    rng = np.random.default_rng(5)
    rois = rng.uniform(0, 50, (3, 7, 7))
    rim = np.concatenate([rois[:, 0, :], rois[:, -1, :], rois[:, 1:-1, 0],
                          rois[:, 1:-1, -1]], axis=1)
    assert np.array_equal(estimate_background(rois), rim.mean(axis=1))
    model = DirectPSF()
    mu = N * model.roi(**TRUTH, oversampling=3) + BG
    a = fit_direct(model, mu[None], TRUTH["theta"], TRUTH["phi"], params="xyd")
    b = fit_direct(model, mu[None], TRUTH["theta"], TRUTH["phi"], params="xyd",
                   background=estimate_background(mu[None]))
    assert a.background[0] == b.background[0] == pytest.approx(
        estimate_background(mu[None])[0], rel=1e-12)
    assert a.x_nm[0] == b.x_nm[0]
    assert math.isfinite(a.p_value[0])


def test_vectorised_log_is_within_one_ulp_of_numpys():
    """The fitter's own logarithm (the likelihood's ln μ, the deviance's ln z): within 1
    ulp of numpy's over the normal float64 range, exact at powers of two, and it refuses
    (the caller then uses the library log) what it does not handle."""
    from psflut._kernels import mle

    rng = np.random.default_rng(3)
    x = np.concatenate([np.exp(rng.uniform(-700, 700, 100_000)),
                        rng.uniform(0.5, 2.0, 100_000), 1 + rng.normal(0, 1e-9, 20_000),
                        rng.uniform(1, 1e6, 100_000), 2.0 ** np.arange(-1022, 1024),
                        [np.sqrt(2), np.nextafter(np.sqrt(2), 2), np.finfo(float).tiny,
                         np.finfo(float).max]])
    out, work = np.empty_like(x), np.empty_like(x)
    assert mle._log_many(x, out, work)
    ref = np.log(x)
    ulp = np.abs(out - ref) / np.spacing(np.maximum(np.abs(ref), np.finfo(float).tiny))
    assert ulp.max() <= 1.0, ulp.max()
    assert np.mean(out == ref) > 0.95  # mostly the correctly rounded value itself
    assert mle.LN2_HI + mle.LN2_LO == math.log(2.0)
    assert (mle.LN2_HI * 2 ** 32) % 1 == 0  # 32 bits: e · LN2_HI is exact for any exponent
    for bad in (0.0, -1.0, np.inf, np.nan, 1e-310):
        assert not mle._log_many(np.array([1.0, bad]), np.empty(2), np.empty(2)), bad
