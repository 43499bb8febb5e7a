import math

import numpy as np
import pytest

from psflut import InputError
from psflut.simulate import MAX_LATTICE_PITCH_NM, lattice_psfs, simulate_rois


@pytest.mark.parametrize("q", [9, 4, 1])
def test_lattice_psfs_equal_the_direct_model(model, q):
    kx, ky, delta, psf = lattice_psfs(model, 40, 1.0, 0.4, -300.0, 17, q,
                                      np.random.default_rng(1))
    assert delta <= MAX_LATTICE_PITCH_NM
    ref = model.roi(1.0, 0.4, kx[:6] * delta, ky[:6] * delta, -300.0, oversampling=q)
    assert np.max(np.abs(psf[:6] - ref)) <= 1e-12 * ref.max()


def test_per_roi_orientations_equal_the_direct_model(model):
    # Random orientations go through the six basis images; each ROI must still be the
    # direct model's ROI at its own orientation and lattice position (rounding only).
    rng = np.random.default_rng(4)
    theta, phi = rng.uniform(0, math.pi, 12), rng.uniform(0, 2 * math.pi, 12)
    kx, ky, delta, psf = lattice_psfs(model, 12, theta, phi, 250.0, 11, 3,
                                      np.random.default_rng(1))
    ref = model.roi(theta, phi, kx * delta, ky * delta, 250.0, roi=11, oversampling=3)
    assert np.max(np.abs(psf - ref)) <= 1e-12 * ref.max()


def test_per_roi_orientations_in_simulate_rois(model):
    theta = np.array([0.2, 1.4] * 100)
    rois, truth = simulate_rois(None, 200, theta, 0.3, 0.0, 5e5, background=0.0, rng=3, model=model,
                                roi=9, reduced_excitation=True)
    assert np.array_equal(truth.theta, theta) and np.array_equal(truth.theta_fit, theta)
    assert np.allclose(truth.photons, 5e5 * np.sin(theta) ** 2)
    expected = truth.photons[:, None, None] * model.roi(theta, 0.3, truth.x_nm, truth.y_nm,
                                                         0.0, roi=9)
    for sel in (theta == 0.2, theta == 1.4):  # the 25x dimmer near-axial dipoles too
        z = (rois[sel] - expected[sel]) / np.sqrt(expected[sel])
        # 100 * 81 standardised Poisson residuals: mean 0, variance 1 within 5 std errors
        assert abs(z.mean()) < 5 / math.sqrt(z.size)
        assert z.var() == pytest.approx(1.0, abs=5 * math.sqrt(2 / z.size))


def test_positions_uniform_in_central_two_by_two_pixels(model):
    _, truth = simulate_rois(None, 4000, 1.2, 0.1, 0.0, 1e4, background=0.0, rng=3, model=model,
                             roi=9)
    for v in (truth.x_nm, truth.y_nm):
        assert v.min() >= -108 and v.max() <= 108
        # uniform on [-108, 108]: sd = 108/sqrt(3) = 62.4; 4000 draws: ~1.1 % standard error
        assert v.std() == pytest.approx(108 / math.sqrt(3), rel=0.04)
        assert abs(v.mean()) < 4 * 62.4 / math.sqrt(4000)


def test_poisson_statistics(model):
    n, b, photons = 300, 30.0, 2e5
    rois, truth = simulate_rois(None, n, 0.8, 2.0, 150.0, photons, background=b ** 2, rng=5,
                                model=model)
    expected = photons * model.roi(0.8, 2.0, truth.x_nm, truth.y_nm, 150.0) + b * b
    z = (rois - expected) / np.sqrt(expected)
    # 300 * 289 standardised Poisson residuals: mean 0 and variance 1 within ~5 standard errors
    assert abs(z.mean()) < 5 / math.sqrt(z.size)
    assert z.var() == pytest.approx(1.0, abs=5 * math.sqrt(2 / z.size))
    assert np.all(rois == np.round(rois)) and rois.min() >= 0
    assert np.all(truth.background == b * b)


def test_photons_in_roi_convention(model):
    rois, truth = simulate_rois(None, 400, 1.5, 0.0, 0.0, 1e5, background=0.0, rng=2, model=model,
                                photons_in_roi=True)
    # Sum of the ROI is Poisson(1e5): mean within 5 standard errors of sqrt(1e5)/sqrt(400)
    assert rois.sum(axis=(1, 2)).mean() == pytest.approx(1e5, abs=5 * math.sqrt(1e5 / 400))
    rois, _ = simulate_rois(None, 400, 1.5, 0.0, 0.0, 1e5, background=0.0, rng=2, model=model)
    assert rois.sum(axis=(1, 2)).mean() < 0.95e5  # all collected photons: ~86 % in the ROI


def test_reduced_excitation_and_angle_noise(model):
    _, truth = simulate_rois(None, 4000, math.pi / 6, 0.5, 0.0, 5e5, background=0.0, rng=9, roi=5,
                             model=model, reduced_excitation=True, angle_noise_deg=(4.0, 2.0))
    assert np.allclose(truth.photons, 5e5 * 0.25)
    assert np.all(truth.theta == math.pi / 6)
    # 4000 draws: standard deviation known to ~1.1 %
    assert np.std(truth.theta_fit - truth.theta) == pytest.approx(math.radians(4), rel=0.05)
    assert np.std(truth.phi_fit - truth.phi) == pytest.approx(math.radians(2), rel=0.05)


def test_seeded_runs_are_reproducible(model):
    a, ta = simulate_rois(None, 5, 1.0, 1.0, 0.0, 1e4, background=9.0, rng=42, model=model, roi=7)
    b, tb = simulate_rois(None, 5, 1.0, 1.0, 0.0, 1e4, background=9.0, rng=42, model=model, roi=7)
    assert np.array_equal(a, b) and np.array_equal(ta.x_nm, tb.x_nm)


@pytest.mark.parametrize("kwargs, match", [
    ({"n": 0}, "n must be"), ({"roi": 4}, "roi"), ({"photons": -1.0}, "photons"),
    ({"background": -2.0}, "background must be"), ({"oversampling": 0}, "oversampling"),
    ({"background": float("nan")}, "background must be"),
    ({"angle_noise_deg": (1.0,)}, "angle_noise_deg"), ({"d_nm": float("inf")}, "d_nm"),
    ({"theta": [1.0, 2.0]}, "theta"), ({"phi": float("nan")}, "phi"),
])
def test_bad_input(model, kwargs, match):
    args = dict(n=3, theta=1.0, phi=0.0, d_nm=0.0, photons=1e4, background=0.0)
    args.update(kwargs)
    with pytest.raises(InputError, match=match):
        simulate_rois(None, model=model, **args)


def test_deprecated_b_is_the_square_root_of_the_background(model):
    """The old spelling warns, and b = 3 is background = 9 (the same draws)."""
    with pytest.warns(DeprecationWarning, match="background=b"):
        old, _ = simulate_rois(None, 4, 1.0, 0.0, 0.0, 1e4, 3.0, rng=1, model=model, roi=7)
    new, _ = simulate_rois(None, 4, 1.0, 0.0, 0.0, 1e4, background=9.0, rng=1, model=model,
                           roi=7)
    np.testing.assert_array_equal(old, new)
    with pytest.raises(InputError, match="not also b"):
        simulate_rois(None, 4, 1.0, 0.0, 0.0, 1e4, 3.0, background=9.0, model=model)
