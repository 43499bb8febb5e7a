"""The orientation fit's moment start, the mobility (γ) fit and known moment tensors.

References: the moment algebra in numpy (c(M) / tr(PM), docs/physics.md §6), central
differences, a Monte-Carlo cone average, numpy's eigensolver, and ROIs simulated with
the direct model (its six basis images, exact to the model) fitted against the truth and
the CRB.
"""

import math

import numpy as np
import pytest
from tolerances import BIAS_SIGMAS, DERIV_REL, SIGMA_OVER_CRB

from psflut import build_table
from psflut._kernels import mle
from psflut._kernels.weights import basis_bank_weights
from psflut.crb import crb_table
from psflut.errors import InputError
from psflut.fit import ORIENTATION_STARTS, fit_orientation, fit_rois
from psflut.orientation import cone_gamma, dipole_vector, mobile_moments, moment_weights
from psflut.simulate import simulate_rois

RECIPE = dict(defocus_min_nm=-600.0, defocus_max_nm=600.0, defocus_step_nm=25.0)


@pytest.fixture(scope="module")
def table():
    return build_table(progress=False, **RECIPE)


def test_gamma_weights_are_the_moment_algebra_and_their_derivatives(table):
    rng = np.random.default_rng(0)
    P = table.P
    for theta, phi, gamma in zip(rng.uniform(0, math.pi, 20), rng.uniform(0, 6.3, 20),
                                 rng.uniform(0, 1, 20)):
        out = np.empty((4, 6))
        basis_bank_weights(theta, phi, gamma, P, out)
        mu = dipole_vector(theta, phi)[0]
        m = mobile_moments(mu, gamma)
        ref = moment_weights(m) / np.trace(P @ m)
        np.testing.assert_allclose(out[0], ref, rtol=1e-12, atol=1e-15)
        for row, step in ((1, (1e-6, 0, 0)), (2, (0, 1e-6, 0)), (3, (0, 0, 1e-6))):
            hi, lo = np.empty((4, 6)), np.empty((4, 6))
            basis_bank_weights(theta + step[0], phi + step[1], gamma + step[2], P, hi)
            basis_bank_weights(theta - step[0], phi - step[1], gamma - step[2], P, lo)
            num = (hi[0] - lo[0]) / 2e-6
            np.testing.assert_allclose(out[row], num, rtol=DERIV_REL,
                                       atol=DERIV_REL * np.abs(num).max())
    # γ = 1 is the fixed dipole's rule bit for bit (the layout's three rows)
    fixed = np.empty((3, 6))
    basis_bank_weights(0.7, 1.3, 1.0, P, fixed)
    w = np.empty((4, 6))
    basis_bank_weights(0.7, 1.3, 1.0, P, w)
    assert np.array_equal(fixed, w[:3])


def test_cone_gamma_is_the_cone_average_of_the_moment_tensor():
    # Monte Carlo: μ uniform in solid angle within a cone of half-angle α about z
    rng = np.random.default_rng(1)
    for alpha in (0.2, 0.6, 1.0):
        cos_b = rng.uniform(math.cos(alpha), 1.0, 400_000)
        az = rng.uniform(0, 2 * math.pi, cos_b.size)
        sin_b = np.sqrt(1 - cos_b ** 2)
        mu = np.stack([sin_b * np.cos(az), sin_b * np.sin(az), cos_b], axis=1)
        m = mu.T @ mu / mu.shape[0]
        ref = mobile_moments(np.array([0.0, 0.0, 1.0]), cone_gamma(alpha))
        # standard error of a mean of values in [0, 1] over 4e5 draws: < 1e-3
        np.testing.assert_allclose(m, ref, atol=3e-3)


def test_eigensolver_matches_numpy():
    rng = np.random.default_rng(2)
    for _ in range(200):
        a = rng.normal(size=(3, 3))
        a = a + a.T
        vals, vecs = np.empty(3), np.empty((3, 3))
        mle._sym3_eig(a.copy(), vals, vecs)
        ref_vals, ref_vecs = np.linalg.eigh(a)
        np.testing.assert_allclose(vals, ref_vals[::-1], atol=1e-10)
        assert abs(abs(vecs[:, 0] @ ref_vecs[:, 2]) - 1) < 1e-10


def test_gamma_crb_matches_central_differences_of_the_direct_model(table, model):
    # the table's γ derivative against the direct model's basis images, mixed by hand
    theta, phi, gamma, d, n, bg = 0.6, 1.1, 0.8, -250.0, 3e4, 20.0
    crb = crb_table(table, theta, phi, 0.0, 0.0, d, n, bg, params="xydNb+thetaphi+gamma",
                    gamma=gamma)
    mu = dipole_vector(theta, phi)[0]
    P = model.pupil_power()

    def image(g, x=0.0, y=0.0, dd=d, t=theta, p=phi):
        basis = model.basis_roi(x, y, dd, roi=17, oversampling=9)
        m = mobile_moments(dipole_vector(t, p)[0], g)
        return np.tensordot(moment_weights(m) / np.trace(P @ m), basis, axes=1)

    psf = image(gamma)
    h = {"x": 0.05, "y": 0.05, "d": 0.1, "theta": 1e-4, "phi": 1e-4, "gamma": 1e-4}
    cols = []
    for k in ("x", "y", "d"):
        kw = {"x": 0.0, "y": 0.0, "dd": d}
        kk = "dd" if k == "d" else k
        up, dn = dict(kw), dict(kw)
        up[kk] += h[k]
        dn[kk] -= h[k]
        cols.append(n * (image(gamma, **up) - image(gamma, **dn)) / (2 * h[k]))
    cols.append(psf)
    cols.append(np.ones_like(psf))
    cols.append(n * (image(gamma, t=theta + h["theta"]) - image(gamma, t=theta - h["theta"]))
                / (2 * h["theta"]))
    cols.append(n * (image(gamma, p=phi + h["phi"]) - image(gamma, p=phi - h["phi"]))
                / (2 * h["phi"]))
    cols.append(n * (image(gamma + h["gamma"]) - image(gamma - h["gamma"])) / (2 * h["gamma"]))
    jac = np.stack(cols).reshape(8, -1)
    fisher = jac @ (jac / (n * psf.ravel() + bg)).T
    ref = np.sqrt(np.diag(np.linalg.inv(fisher)))
    assert mu.shape == (3,)
    for k, r in zip(("x", "y", "d", "photons", "background", "theta", "phi", "gamma"), ref):
        # the validated table against the direct model: 1 % for CRBs (TABLE_CRB_REL)
        assert abs(crb[k] / r - 1) < 0.01, (k, crb[k], r)


def test_moment_start_fit_reaches_the_crb_at_the_four_start_optimum(table, model):
    rng = np.random.default_rng(3)
    n = 400
    theta = np.arccos(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * math.pi, n)
    rois, truth = simulate_rois(table.optics, n, theta, phi, -250.0, 1e5, background=20,
                                rng=4, model=model)
    res, amb = fit_orientation(table, rois)
    old, _ = fit_orientation(table, rois, starts=ORIENTATION_STARTS)
    ok = res.status == 0
    assert ok.mean() >= 0.99
    assert np.array_equal(amb, res.ambiguous)
    crb = crb_table(table, theta, phi, truth.x_nm, truth.y_nm, truth.d_nm, 1e5, 20.0,
                    params="xydNb+thetaphi")
    for k, err in (("x", res.x_nm - truth.x_nm), ("y", res.y_nm - truth.y_nm),
                   ("d", res.d_nm - truth.d_nm)):
        u = err[ok] / crb[k][ok]
        assert abs(u.mean()) < BIAS_SIGMAS * u.std() / math.sqrt(ok.sum()), k
        assert SIGMA_OVER_CRB[0] <= u.std() <= SIGMA_OVER_CRB[1], (k, u.std())
    # the same optimum as the four-start fit: the data decide, not the start
    same = ok & (old.status == 0)
    assert np.median(np.abs(res.x_nm - old.x_nm)[same]) < 1e-3
    # the fitted axis: within 5 axis CRBs for all but a few
    ax = np.abs(np.sum(dipole_vector(res.theta, res.phi)[0]
                       * dipole_vector(theta, phi)[0], axis=1))
    ax_crb = np.hypot(crb["theta"], np.sin(theta) * crb["phi"])
    assert np.mean(np.arccos(np.clip(ax, 0, 1)) > 5 * ax_crb) <= 0.005


@pytest.mark.parametrize("cone_deg", [0.0, 30.0])
def test_mobility_fit_recovers_gamma_and_removes_the_wobble_bias(table, model, cone_deg):
    gamma = float(cone_gamma(math.radians(cone_deg)))
    theta, phi, d, n_ph = 0.5, 1.0, -300.0, 1e5
    rois, truth = simulate_rois(table.optics, 300, theta, phi, d, n_ph, background=20,
                                rng=5, model=model, gamma=gamma)
    res, _ = fit_orientation(table, rois, params="xydNb+thetaphi+gamma")
    ok = res.status == 0
    assert ok.mean() >= 0.99
    crb = crb_table(table, theta, phi, 0.0, 0.0, d, n_ph, 20.0, params="xydNb+thetaphi+gamma",
                    gamma=gamma)
    along = (res.x_nm - truth.x_nm) * math.cos(phi) + (res.y_nm - truth.y_nm) * math.sin(phi)
    se = along[ok].std() / math.sqrt(ok.sum())
    assert abs(along[ok].mean()) < BIAS_SIGMAS * se + 0.1 * crb["x"]
    assert abs(np.mean(res.d_nm[ok] - d)) < BIAS_SIGMAS * res.d_nm[ok].std() / math.sqrt(
        ok.sum()) + 0.1 * crb["d"]
    if cone_deg > 0:  # inside (0, 1): unbiased, at the CRB
        assert abs(res.gamma[ok].mean() - gamma) < 0.15 * crb["gamma"] + BIAS_SIGMAS * (
            res.gamma[ok].std() / math.sqrt(ok.sum()))
        assert SIGMA_OVER_CRB[0] <= res.gamma[ok].std() / crb["gamma"] <= SIGMA_OVER_CRB[1]
        # the fixed-dipole fit of the same ROIs is biased along the azimuth
        fixed, _ = fit_orientation(table, rois)
        along_f = ((fixed.x_nm - truth.x_nm) * math.cos(phi)
                   + (fixed.y_nm - truth.y_nm) * math.sin(phi))
        assert abs(along_f.mean()) > 5 * se
    else:  # on the bound γ = 1: never above it, close to it
        assert res.gamma.max() <= 1.0 and res.gamma[ok].mean() > 1 - 2 * crb["gamma"]
    assert np.all(np.isfinite(res.crb["gamma"])) and "gamma" in res.crb


def test_known_moments_fit_like_the_orientation_and_unbiased_for_wobbling_dipoles(table,
                                                                                  model):
    theta, phi, d = 1.0, 0.4, 200.0
    mu = dipole_vector(theta, phi)[0]
    rois, truth = simulate_rois(table.optics, 100, theta, phi, d, 5e4, background=16.0, rng=6,
                                model=model)
    a = fit_rois(table, rois, theta, phi)
    b = fit_rois(table, rois, None, None, moments=2.5 * np.outer(mu, mu))  # any scale
    np.testing.assert_allclose(b.x_nm, a.x_nm, atol=1e-3)
    np.testing.assert_allclose(b.theta, theta, atol=1e-9)
    gamma = float(cone_gamma(math.radians(35)))
    m = mobile_moments(mu, gamma)
    rois, truth = simulate_rois(table.optics, 300, theta, phi, d, 1e5, background=16.0, rng=7,
                                model=model, gamma=gamma)
    res = fit_rois(table, rois, None, None, moments=np.broadcast_to(m, (300, 3, 3)))
    ok = res.status == 0
    err = res.x_nm[ok] - truth.x_nm[ok]
    assert abs(err.mean()) < BIAS_SIGMAS * err.std() / math.sqrt(ok.sum())
    np.testing.assert_allclose(res.gamma, gamma, atol=1e-9)
    with pytest.raises(InputError, match="semidefinite"):
        fit_rois(table, rois, None, None, moments=np.diag([1.0, -1.0, 0.5]))
    with pytest.raises(InputError, match="either"):
        fit_rois(table, rois, 1.0, 0.0, moments=m)
    with pytest.raises(InputError, match="fixes"):
        fit_rois(table, rois, None, None, moments=m, params="xydNb+thetaphi")


def test_p_value_degrees_of_freedom_follow_the_parameter_set(table, model):
    # data from the fixed-dipole model: the 8-parameter fit's deviance is at most the
    # 7-parameter one's, and both p-values stay calibrated (not piled up near 0)
    rois, _ = simulate_rois(table.optics, 200, 0.9, 0.3, 100.0, 5e4, background=16.0, rng=8,
                            model=model)
    r7, _ = fit_orientation(table, rois)
    r8, _ = fit_orientation(table, rois, params="xydNb+thetaphi+gamma")
    both = (r7.status == 0) & (r8.status == 0)
    # (each fit stops within LOGLIK_TOL of its optimum: 2·LOGLIK_TOL in deviance each)
    assert np.all(r8.deviance[both] <= r7.deviance[both] + 4 * mle.LOGLIK_TOL)
    assert np.mean(r8.p_value[both] < 0.01) < 0.05 and np.mean(r7.p_value[both] < 0.01) < 0.05
