import math

import numpy as np
import pytest
from scipy.special import gammaln

from psflut import InputError
from psflut.crb import crb_direct, expected_counts
from psflut.fit import fit_direct
from psflut.simulate import simulate_rois
from psflut.status import FitStatus
from tolerances import BIAS_SIGMAS, Q3_DEFOCUS_BIAS_NM, Q3_PHOTON_BIAS_REL, SIGMA_OVER_CRB


def errors(res, truth):
    return {"x": res.x_nm - truth.x_nm, "y": res.y_nm - truth.y_nm, "d": res.d_nm - truth.d_nm}


def test_paper_mode_fit_reaches_the_crb(model):
    # The acceptance case: theta = pi/2, N = 5e5, b = 0, d = -300 nm, 200 fits.
    n, theta, phi, d = 200, math.pi / 2, math.pi / 4, -300.0
    rois, truth = simulate_rois(None, n, theta, phi, d, 5e5, background=0.0, rng=7, model=model)
    res = fit_direct(model, rois, theta, phi, params="xyd", background=0.0)
    assert np.all(res.status == FitStatus.CONVERGED)
    # Paper mode fixes N to the ROI sum: the matching bound is the ROI-normalised one.
    n_roi = 5e5 * model.roi(theta, phi, 0, 0, d).sum()
    crb = crb_direct(model, theta, phi, 0, 0, d, n_roi, 0.0, params="xyd", photons_in_roi=True)
    for key, err in errors(res, truth).items():
        allowed = BIAS_SIGMAS * err.std() / math.sqrt(n)
        if key == "d":
            allowed += Q3_DEFOCUS_BIAS_NM
        assert abs(err.mean()) < allowed, key
        assert SIGMA_OVER_CRB[0] < err.std() / crb[key] < SIGMA_OVER_CRB[1], key
    # The reported per-fit CRB is the bound at the estimate.
    assert np.median(res.crb["x"]) == pytest.approx(crb["x"], rel=0.05)


def test_full_fit_with_background_reaches_the_crb(model):
    n, theta, phi, d, b = 100, math.pi / 3, math.pi / 4, 200.0, 100.0
    rois, truth = simulate_rois(None, n, theta, phi, d, 5e5, background=b ** 2, rng=11, model=model)
    res = fit_direct(model, rois, theta, phi, params="xydNb")
    assert np.all(res.status == FitStatus.CONVERGED)
    crb = crb_direct(model, theta, phi, 0, 0, d, 5e5, b * b, params="xydNb")
    errs = errors(res, truth)
    errs["photons"] = res.photons - truth.photons
    errs["background"] = res.background - truth.background
    q3_allowance = {"d": Q3_DEFOCUS_BIAS_NM, "photons": Q3_PHOTON_BIAS_REL * 5e5}
    for key, err in errs.items():
        assert abs(err.mean()) < (BIAS_SIGMAS * err.std() / math.sqrt(n)
                                  + q3_allowance.get(key, 0.0)), key
        # 100 fits: the sample sigma has a 7 % standard error; allow 3 of them.
        assert 0.79 < err.std() / crb[key] < 1.21, key


def test_loglik_is_the_poisson_log_likelihood_at_the_estimate(model):
    rois, _ = simulate_rois(None, 3, 1.0, 0.5, 100.0, 1e5, background=100.0, rng=1, model=model)
    res = fit_direct(model, rois, 1.0, 0.5, params="xydNb")
    mu, _ = expected_counts(model, res.theta, res.phi, res.x_nm, res.y_nm, res.d_nm,
                            res.photons, res.background, 17, 3)
    ll = np.sum(rois * np.log(mu) - mu - gammaln(rois + 1), axis=(1, 2))
    assert np.allclose(res.loglik, ll, rtol=1e-12)


def test_paper_start_converges_on_easy_data(model):
    rois, truth = simulate_rois(None, 10, math.pi / 2, math.pi / 4, -200.0, 5e5,
                                background=0.0, rng=4, model=model)
    res = fit_direct(model, rois, math.pi / 2, math.pi / 4, params="xyd", background=0.0,
                     start="paper", rng=1)
    crb = crb_direct(model, math.pi / 2, math.pi / 4, 0, 0, -200.0, 5e5, 0.0, params="xyd")
    assert np.median(np.abs(res.x_nm - truth.x_nm)) < 3 * crb["x"]
    assert np.mean(res.status == FitStatus.CONVERGED) >= 0.9


def test_bad_rois_get_a_status_not_a_crash(model):
    rois, _ = simulate_rois(None, 5, 1.0, 0.0, 0.0, 1e5, background=100.0, rng=2, model=model,
                            roi=11)
    rois[0, 3, 3] = np.nan
    rois[1, 0, 0] = -5.0
    rois[2] = 0.0
    rois[3, 4, 4] = np.inf
    res = fit_direct(model, rois, 1.0, 0.0, params="xydNb")
    assert list(res.status[:4]) == [FitStatus.BAD_INPUT] * 4
    assert res.status[4] == FitStatus.CONVERGED
    for arr in (res.x_nm, res.y_nm, res.d_nm, res.photons, res.loglik):
        assert np.all(np.isfinite(arr))


@pytest.mark.parametrize("kwargs, match", [
    ({"rois": np.zeros((2, 5, 7))}, "shape"),
    ({"rois": np.zeros((2, 4, 4))}, "odd"),
    ({"theta": np.zeros(3)}, "theta must be a scalar or an array of length 2"),
    ({"params": "xydN"}, "params"),
    ({"start": "random"}, "start"),
    ({"background": -1.0}, "background"),
])
def test_bad_arguments(model, kwargs, match):
    args = dict(rois=np.ones((2, 5, 5)), theta=1.0, phi=0.0)
    args.update(kwargs)
    with pytest.raises(InputError, match=match):
        fit_direct(model, **args)
