"""Goodness of fit: the deviance moments against Monte Carlo and the χ² limit, the kernel's
deviance against the formula, calibrated p-values for correct models, and p < 1e-3 for
the mistakes users make (a hot pixel, a table for another pixel size, a wrong
orientation, ADU fitted as photons)."""

import math

import numpy as np
import pytest

from psflut import build_table, gof
from psflut.fit import fit_direct, fit_rois
from psflut.simulate import simulate_rois

THETA, PHI = 1.0, 0.7


@pytest.fixture(scope="module")
def table():
    return build_table(progress=False, defocus_min_nm=-600.0, defocus_max_nm=600.0,
                       defocus_step_nm=50.0)


@pytest.mark.parametrize("mu", [0.05, 0.7, 3.0, 25.0, 400.0])
def test_deviance_moments_match_monte_carlo(mu):
    rng = np.random.default_rng(int(mu * 100))
    z = rng.poisson(mu, 400_000).astype(float)
    d = np.array([gof.deviance(v, mu) for v in (0.0, 1.0)])  # scalar formula sanity
    assert d[0] == pytest.approx(2 * mu) and d[1] == pytest.approx(2 * (math.log(1 / mu)
                                                                         - 1 + mu))
    dev = 2 * np.where(z > 0, z * np.log(np.maximum(z, 1) / mu), 0) - 2 * (z - mu)
    mean, var = gof.deviance_moments(mu)
    se_mean = dev.std() / math.sqrt(z.size)
    assert abs(dev.mean() - mean) < 4 * se_mean  # 4 standard errors: seeded, never flaky
    assert var == pytest.approx(dev.var(), rel=0.03)  # the variance's sampling error ~1 %


def test_deviance_moments_reach_the_chi2_limit():
    mean, var = gof.deviance_moments(np.array([1e3, 1e5, 1e7]))
    np.testing.assert_allclose(mean, 1 + 1 / (6 * np.array([1e3, 1e5, 1e7])), rtol=1e-6)
    np.testing.assert_allclose(var, 2.0, rtol=1e-3)
    # the table and its series meet continuously at the table's top (μ = 100)
    m, v = gof.deviance_moments(np.array([99.999, 100.001]))
    assert abs(m[0] - m[1]) < 1e-6 and abs(v[0] - v[1]) < 1e-5


def _correct_model_rois(table, n, photons, bg, seed):
    """ROIs drawn from the table's own model: the fitted model is the true one."""
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(-100, 100, (2, n))
    d = rng.uniform(-500, 500, n)
    psf = table.roi(np.full(n, THETA), PHI, x, y, d)
    return rng.poisson(photons * psf + bg).astype(float)


@pytest.mark.parametrize("bg", [10.0, 100.0, 1e4])
def test_p_values_are_uniform_for_the_correct_model(table, bg):
    rois = _correct_model_rois(table, 3000, 2e5, bg, seed=int(bg))
    res = fit_rois(table, rois, THETA, PHI)
    p = res.p_value[res.status == 0]
    assert p.size >= 2900
    # the issue's ±2 points; the sampling error is 0.2 (1 %) and 0.4 (5 %) points
    assert abs(np.mean(p < 0.01) - 0.01) <= 0.02 and abs(np.mean(p < 0.05) - 0.05) <= 0.02


def test_p_values_count_the_fitted_parameters(table):
    """Small ROIs, many parameters: 9 × 9 pixels and seven fitted parameters (x, y, d, N,
    bg, θ, φ) leave a mean deviance of 81 − 7. The p-values stay uniform only if the
    deviance's mean and variance are reduced by the parameters (mean − 7, var − 14);
    without that correction the mean p-value is ~0.6 and p < 0.05 becomes ~1.5 %."""
    n = 2000
    rng = np.random.default_rng(17)
    x, y = rng.uniform(-60, 60, (2, n))
    d = rng.uniform(-400, 400, n)
    psf = table.roi(np.full(n, THETA), PHI, x, y, d, roi=9)
    rois = rng.poisson(2e5 * psf + 100.0).astype(float)
    res = fit_rois(table, rois, THETA, PHI, params="xydNb+thetaphi")
    p = res.p_value[res.status == 0]
    assert p.size >= 0.95 * n
    # sampling errors: mean 0.29/√n = 0.0066, fraction below 0.05: 0.0049
    assert abs(p.mean() - 0.5) < 0.03, p.mean()
    assert abs(np.mean(p < 0.05) - 0.05) < 0.02, np.mean(p < 0.05)


def test_kernel_deviance_is_the_formula_at_the_estimate(table):
    rois = _correct_model_rois(table, 20, 5e4, 30.0, seed=3)
    res = fit_rois(table, rois, THETA, PHI)
    psf = table.roi(np.full(20, THETA), PHI, res.x_nm, res.y_nm, res.d_nm)
    mu = res.photons[:, None, None] * psf + res.background[:, None, None]
    # the fitter evaluates the table collapsed to one float32 bank, table.roi the six
    # banks in float64: the models differ by float32 rounding (~1e-8 of the deviance)
    np.testing.assert_allclose(res.deviance, gof.deviance(rois, mu, axis=(1, 2)), rtol=1e-6)
    mean, var = (m.sum(axis=(1, 2)) for m in gof.deviance_moments(mu))
    np.testing.assert_allclose(res.p_value, gof.p_value(res.deviance, mean, var, 5),
                               rtol=1e-7)


def test_mistakes_land_below_one_in_a_thousand(table, model):
    rng = np.random.default_rng(5)
    flat = rng.poisson(100.0, (50, 17, 17)).astype(float)
    flat[:, 8, 8] += 3000.0  # a hot pixel on a flat ROI fits as an "emitter"
    res = fit_rois(table, flat, THETA, PHI)
    assert np.all(res.p_value < 1e-3), res.status_counts()
    wide = table.optics.replace(pixel_size_nm=216.0)  # a table for another microscope
    rois, _ = simulate_rois(wide, 50, THETA, PHI, -200.0, 2e5, background=100.0, rng=6)
    assert np.all(fit_rois(table, rois, THETA, PHI).p_value < 1e-3)
    rois, _ = simulate_rois(table.optics, 50, THETA, PHI, -200.0, 2e5, background=100.0, rng=7,
                            model=model)
    assert np.mean(fit_rois(table, rois, THETA, PHI).p_value < 1e-3) == 0.0
    wrong = fit_rois(table, rois, THETA + math.radians(20), PHI)  # a wrong orientation
    assert np.all(wrong.p_value < 1e-3)
    adu = fit_rois(table, 2.0 * rois + 100.0, THETA, PHI)  # ADU without the camera
    assert np.all(adu.p_value < 1e-3)


def test_direct_fitter_reports_the_same_p_value(table, model):
    rois, _ = simulate_rois(table.optics, 4, THETA, PHI, -200.0, 5e4, background=100.0, rng=8,
                            model=model)
    a = fit_rois(table, rois, THETA, PHI)
    b = fit_direct(model, rois, THETA, PHI, params="xydNb", oversampling=12)
    np.testing.assert_allclose(a.p_value, b.p_value, atol=0.02)
    assert np.all(b.p_value > 1e-3)
