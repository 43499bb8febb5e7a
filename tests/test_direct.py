"""The direct model against docs/physics.md §2 and §7, and against the naive quadrature twin."""

import math

import numpy as np
import pytest
from scipy.special import j0, j1

from psflut import DirectPSF, InputError, OpticalSystem
from psflut.direct import basis_to_psf
from reference import naive
from tolerances import (AIRY_ABS, BASIS_REL, DERIV_REL, HOMOGENEOUS_PUPIL_SAMPLES,
                        HOMOGENEOUS_REL, SHIFT_REL, TWIN_REL)

PIX = 108.0


def centroid_and_spread(img):
    c = np.arange(img.shape[0]) - (img.shape[0] - 1) / 2
    s = img.sum()
    cx, cy = img.sum(0) @ c / s, img.sum(1) @ c / s
    return cx, cy, img.sum(0) @ (c - cx) ** 2 / s, img.sum(1) @ (c - cy) ** 2 / s


@pytest.mark.parametrize("axial_term", ["exact", "hinterer2022"])
def test_matches_naive_quadrature_twin(axial_term):
    # Small pupil and ROI keep the explicit triple loop fast; layer and dipole height on,
    # so every factor of docs/physics.md §3 is exercised.
    optics = OpticalSystem(pupil_samples=31, d_intermediate_nm=300.0, z_dipole_nm=50.0)
    args = (1.1, 0.6, 17.0, -29.0, -180.0)
    fast = DirectPSF(optics, axial_term).roi(*args, roi=5, oversampling=2)
    slow = naive.psf_roi(optics, *args, roi=5, q=2, axial_term=axial_term)
    assert np.max(np.abs(fast - slow)) <= TWIN_REL * slow.max()


@pytest.mark.parametrize("n", [1.0, 1.33, 1.52])
@pytest.mark.parametrize("na_rel", [None, 0.95])
def test_homogeneous_medium_power_ratio(n, na_rel):
    na = 0.7 if na_rel is None else na_rel * n
    if na >= n:
        pytest.skip("NA 0.7 in n = 1.0 is covered by 0.95 n")
    optics = OpticalSystem(na=na, n_sample=n, n_intermediate=n, n_immersion=n, zernike={},
                           pupil_samples=HOMOGENEOUS_PUPIL_SAMPLES)
    c = math.cos(math.asin(na / n))
    a = 2 / 3 - c + c**3 / 3
    expected = a / ((1 - c) - a / 2)
    P = DirectPSF(optics).pupil_power()
    assert P[2, 2] / P[0, 0] == pytest.approx(expected, rel=HOMOGENEOUS_REL)
    Ph = DirectPSF(optics, "hinterer2022").pupil_power()
    assert Ph[2, 2] / Ph[0, 0] == pytest.approx(n**2 * expected, rel=HOMOGENEOUS_REL)


def test_fresnel_stack_without_layer_is_single_interface():
    # d2 = 0: the three-layer formula must reduce to the direct 1 -> 3 interface
    # (returned divided by cos θ1, which the pupil amplitude's 1/cos θ1 cancels).
    from psflut.pupil import fresnel_stack
    optics = OpticalSystem()
    s3 = np.linspace(0, 0.69, 50)
    tp, ts, c1, s1, c3 = fresnel_stack(optics, s3)
    n1, n3 = optics.n_sample, optics.n_immersion
    assert np.allclose(tp * c1, 2 * n1 * c1 / (n1 * c3 + n3 * c1), rtol=1e-12)
    assert np.allclose(ts * c1, 2 * n1 * c1 / (n1 * c1 + n3 * c3), rtol=1e-12)


@pytest.mark.parametrize("roi, q, expected, tol", [(17, 3, 0.90, 0.01), (101, 1, 0.98, 0.005),
                                                   (301, 1, 0.995, 0.002)])
def test_energy_of_isotropic_emitter(model_noab, roi, q, expected, tol):
    B = model_noab.basis_roi(0, 0, 0, roi=roi, oversampling=q)
    energy = (B[0] + B[1] + B[2]).sum() / np.trace(model_noab.pupil_power())
    v = 2 * math.pi / 680 * 0.7 * roi * PIX / math.sqrt(math.pi)
    assert energy == pytest.approx(expected, abs=tol)
    assert energy == pytest.approx(1 - j0(v) ** 2 - j1(v) ** 2, abs=AIRY_ABS)


def test_z_dipole_is_symmetric_donut(model_noab):
    img = model_noab.roi(0.0, 0.0, d_nm=0.0, roi=17, oversampling=3)
    assert np.allclose(img, np.rot90(img), rtol=0, atol=1e-12 * img.max())
    assert np.allclose(img, img.T, rtol=0, atol=1e-12 * img.max())
    assert img[8, 8] < 0.5 * img.max()  # dark centre


@pytest.mark.parametrize("d", [-400.0, 0.0, 300.0])
def test_dipole_sign_symmetry(model, d):
    a = model.roi(1.0, 0.4, 12.0, -7.0, d, roi=11, oversampling=3)
    b = model.roi(math.pi - 1.0, 0.4 + math.pi, 12.0, -7.0, d, roi=11, oversampling=3)
    assert np.allclose(a, b, rtol=1e-12, atol=0)


@pytest.mark.parametrize("d", [-400.0, 250.0])
def test_mirror_in_x_maps_phi_to_pi_minus_phi(model_noab, d):
    a = model_noab.roi(1.0, 0.4, d_nm=d, roi=11, oversampling=3)
    b = model_noab.roi(1.0, math.pi - 0.4, d_nm=d, roi=11, oversampling=3)
    assert np.allclose(a[:, ::-1], b, rtol=0, atol=1e-12 * a.max())


def test_integer_pixel_translation(model):
    a = model.roi(1.2, 0.3, 5.0, -9.0, -200.0, roi=17, oversampling=3)
    b = model.roi(1.2, 0.3, 5.0 + 2 * PIX, -9.0 - PIX, -200.0, roi=17, oversampling=3)
    # b is a shifted two columns right and one row up.
    assert np.allclose(b[:-1, 2:], a[1:, :-2], rtol=0, atol=SHIFT_REL * a.max())


@pytest.mark.parametrize("axial_term", ["exact", "hinterer2022"])
def test_derivatives_match_central_differences(axial_term):
    m = DirectPSF(OpticalSystem(), axial_term)
    args = [1.0, 0.7, 23.0, -41.0, -250.0]
    _, grads = m.roi(*args, roi=11, oversampling=3, derivatives=True)
    for i, (key, h) in enumerate([("theta", 1e-5), ("phi", 1e-5), ("x", 1e-2), ("y", 1e-2),
                                  ("d", 1e-2)]):
        up, dn = list(args), list(args)
        up[i] += h
        dn[i] -= h
        fd = (m.roi(*up, roi=11, oversampling=3) - m.roi(*dn, roi=11, oversampling=3)) / (2 * h)
        assert np.max(np.abs(fd - grads[key])) <= DERIV_REL * np.max(np.abs(grads[key])), key


def test_roi_normalised_derivatives_match_differences(model):
    args = [0.9, 1.9, -13.0, 31.0, 120.0]
    img, grads = model.roi(*args, roi=9, oversampling=3, derivatives=True, normalize="roi")
    assert img.sum() == pytest.approx(1.0, abs=1e-14)
    h = 1e-2
    up, dn = list(args), list(args)
    up[4] += h
    dn[4] -= h
    fd = (model.roi(*up, roi=9, oversampling=3, normalize="roi")
          - model.roi(*dn, roi=9, oversampling=3, normalize="roi")) / (2 * h)
    assert np.max(np.abs(fd - grads["d"])) <= DERIV_REL * np.max(np.abs(grads["d"]))


def test_basis_reproduces_every_orientation(model):
    rng = np.random.default_rng(11)
    basis = model.basis_roi(14.0, -3.0, -330.0, roi=13, oversampling=3)
    P = model.pupil_power()
    for theta, phi in zip(rng.uniform(0, math.pi, 8), rng.uniform(0, 2 * math.pi, 8)):
        direct = model.roi(theta, phi, 14.0, -3.0, -330.0, roi=13, oversampling=3)
        combined = basis_to_psf(basis, P, theta, phi)
        assert np.max(np.abs(combined - direct)) <= BASIS_REL * direct.max()


def test_pupil_power_is_symmetric_positive_definite(model):
    P = model.pupil_power()
    assert np.allclose(P, P.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(P) > 0)


def test_batched_equals_single(model):
    theta = np.array([0.2, 1.0, 1.5])
    d = np.array([-400.0, 0.0, 350.0])
    batch, grads = model.roi(theta, 0.3, 10.0, d, d, roi=9, oversampling=3, derivatives=True)
    for i in range(3):
        one, g1 = model.roi(theta[i], 0.3, 10.0, d[i], d[i], roi=9, oversampling=3,
                            derivatives=True)
        assert np.allclose(batch[i], one, rtol=1e-13, atol=0)
        assert np.allclose(grads["theta"][i], g1["theta"], rtol=1e-12, atol=1e-20)


def test_orientations_sharing_a_position_equal_one_at_a_time(model):
    """Emitters sharing x, y, d take the per-position path (the three dipole components'
    fields once, combined per orientation): values and all five derivatives equal those
    of each emitter evaluated alone, to rounding (the same sums in another order)."""
    rng = np.random.default_rng(5)
    theta, phi = rng.uniform(0, math.pi, 8), rng.uniform(0, 2 * math.pi, 8)
    x, y, d = (np.repeat(v, 4) for v in (rng.uniform(-80, 80, 2), rng.uniform(-80, 80, 2),
                                         rng.uniform(-500, 500, 2)))
    keys = ("x", "y", "d", "theta", "phi")
    shared, g = model.roi(theta, phi, x, y, d, roi=9, oversampling=3, derivatives=keys)
    for i in range(8):
        one, g1 = model.roi(theta[i], phi[i], x[i], y[i], d[i], roi=9, oversampling=3,
                            derivatives=keys)
        assert np.allclose(shared[i], one, rtol=0, atol=1e-13 * one.max())
        for k in keys:
            assert np.allclose(g[k][i], g1[k], rtol=0, atol=1e-12 * np.abs(g1[k]).max()), k


@pytest.mark.parametrize("axial_term, expected_px", [("exact", 0.37), ("hinterer2022", 0.47)])
def test_sign_check_tilted_dipole_centroid(axial_term, expected_px):
    m = DirectPSF(OpticalSystem(zernike={}), axial_term)
    for d, sign in ((500.0, 1), (-500.0, -1)):
        cx, cy, _, _ = centroid_and_spread(m.roi(math.pi / 3, 0.0, d_nm=d, roi=17,
                                                 oversampling=9))
        assert cx == pytest.approx(sign * expected_px, abs=0.01)  # spec quotes 2 digits
        assert abs(cy) < 1e-12


def test_sign_check_astigmatism_orientation(model):
    _, _, vx, vy = centroid_and_spread(model.roi(math.pi / 3, 0.0, d_nm=-500.0, roi=17))
    assert vx > 1.5 * vy  # elongated along x below focus
    _, _, vx, vy = centroid_and_spread(model.roi(math.pi / 3, 0.0, d_nm=500.0, roi=17))
    assert vy > 1.5 * vx  # and along y above


def test_position_is_a_translation_with_positive_axes(model_noab):
    cx, cy, _, _ = centroid_and_spread(model_noab.roi(math.pi / 2, 0.0, 54.0, -27.0, 0.0))
    # The 17 px ROI truncates the tails, pulling the centroid ~5 % towards the centre.
    assert cx * PIX == pytest.approx(54.0, rel=0.08)
    assert cy * PIX == pytest.approx(-27.0, rel=0.08)


def test_psf_is_non_negative_and_below_one(model):
    img = model.roi(0.5, 2.0, d_nm=450.0, roi=17, oversampling=3)
    assert img.min() >= 0
    assert 0.5 < img.sum() < 1.0


@pytest.mark.parametrize("kwargs, match", [
    ({"roi": 16}, "roi must be an odd"),
    ({"roi": 0}, "roi must be an odd"),
    ({"oversampling": 0}, "oversampling"),
    ({"d_nm": float("nan")}, "d_nm must be finite"),
    ({"normalize": "pixel"}, "normalize"),
])
def test_bad_arguments_raise_input_error(model, kwargs, match):
    with pytest.raises(InputError, match=match):
        model.roi(1.0, 0.0, **kwargs)


def test_unknown_axial_term():
    with pytest.raises(InputError, match="axial_term"):
        DirectPSF(axial_term="axelrod")
