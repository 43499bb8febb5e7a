"""Objectives with NA above the sample's index: evanescent (supercritical) collection.

Checked against the closed-form interface radiation of Lukosz & Kunz by 1-D quadrature
(tests/reference/interface_power.py), against the spec formula written out pupil point by
pupil point (tests/reference/naive.py), and for continuity across NA = n_sample.
"""

import math

import numpy as np
import pytest

from psflut import DirectPSF, OpticalSystem
from psflut.errors import ConfigError
from psflut.pupil import dipole_pupil_fields, fresnel_stack, pupil_grid
from reference import naive
from reference.interface_power import power
from tolerances import SUPERCRITICAL_SPLIT_REL, SUPERCRITICAL_TOTAL_REL, TWIN_REL

N1, N3, LAM = 1.33, 1.518, 670.0


def oil(na, **kw):
    return OpticalSystem(na=na, n_sample=N1, n_immersion=N3, wavelength_nm=LAM,
                         pixel_size_nm=100.0, **{"zernike": {}, **kw})


def grid_power(optics):
    """Σ|E|² over the pupil × sample area, below and above the critical angle."""
    g = pupil_grid(optics)
    intensity = (np.abs(dipole_pupil_fields(optics, g)) ** 2).sum(axis=1)
    above = g.mask & (g.sin3 * optics.n_immersion > optics.n_sample)
    below = g.mask & ~above
    area = (g.dk_per_nm / (optics.k0_per_nm * optics.n_immersion)) ** 2
    return {name: (intensity[a][below].sum() * area, intensity[a][above].sum() * area)
            for a, name in ((0, "parallel"), (2, "perpendicular"))}


@pytest.mark.parametrize("na", [1.45, 1.49])
@pytest.mark.parametrize("z_nm", [0.0, 100.0])
@pytest.mark.parametrize("samples", [None, 1025])
def test_power_below_and_above_critical_angle_matches_quadrature(na, z_nm, samples):
    optics = oil(na, z_dipole_nm=z_nm, pupil_samples=samples)
    got = grid_power(optics)
    ref = power(na, N1, N3, LAM, z_nm)
    split = SUPERCRITICAL_SPLIT_REL[optics.pupil_samples]
    for name in ref:
        assert ref[name][1] > 0.2 * sum(ref[name])  # a real supercritical share
        for part in (0, 1):
            assert got[name][part] == pytest.approx(ref[name][part], rel=split), (name, part)
        assert sum(got[name]) == pytest.approx(sum(ref[name]), rel=SUPERCRITICAL_TOTAL_REL)


def test_supercritical_light_decays_with_height_as_the_evanescent_wave():
    # Only the light above the critical angle depends on z, and by the quadrature's factor.
    at = {z: grid_power(oil(1.49, z_dipole_nm=z)) for z in (0.0, 50.0, 200.0)}
    for z in (50.0, 200.0):
        ref0, ref = power(1.49, N1, N3, LAM, 0.0), power(1.49, N1, N3, LAM, z)
        for name in ref:
            assert at[z][name][0] == pytest.approx(at[0.0][name][0], rel=1e-12)
            expected = ref[name][1] / ref0[name][1]
            assert expected < (0.75 if z == 50.0 else 0.35)
            # A ratio of two split powers: twice the split tolerance.
            assert at[z][name][1] / at[0.0][name][1] == pytest.approx(
                expected, rel=2 * SUPERCRITICAL_SPLIT_REL[385])


def test_psf_is_continuous_as_na_crosses_n_sample():
    # The pupil's critical circle enters at its rim: nothing jumps.
    th, ph = np.array([0.0, 0.9, math.pi / 2]), np.array([0.3, 1.2, 2.0])
    imgs = [DirectPSF(oil(N1 + e, pupil_samples=193, zernike={6: 0.5})).roi(
        th, ph, d_nm=-150.0, roi=13, oversampling=3) for e in (-1e-7, 1e-7)]
    assert np.max(np.abs(imgs[0] - imgs[1])) <= 1e-5 * imgs[0].max()


def test_amplitude_is_finite_exactly_at_the_critical_angle():
    optics = oil(1.45)
    s_crit = np.array([N1 / N3, N1 / N3 * (1 + 1e-15)])
    t_p, t_s, cos1, _, _ = fresnel_stack(optics, s_crit)
    assert abs(cos1[0]) < 1e-7
    assert np.all(np.isfinite(t_p)) and np.all(np.isfinite(t_s))
    # t/cos θ1 at the critical angle: 2 n1 / (n3 cos θ1 + n1 cos θ3) with cos θ1 = 0.
    c3 = math.sqrt(1 - (N1 / N3) ** 2)
    assert t_s[0] == pytest.approx(2 * N1 / (N3 * c3), rel=1e-6)
    assert t_p[0] == pytest.approx(2 * N1 / (N1 * c3), rel=1e-6)


@pytest.mark.parametrize("axial_term", ["exact", "hinterer2022"])
def test_matches_naive_twin_beyond_the_critical_angle(axial_term):
    optics = oil(1.45, pupil_samples=31, zernike={6: 0.5}, z_dipole_nm=40.0)
    args = (1.1, 0.6, 17.0, -29.0, -180.0)
    fast = DirectPSF(optics, axial_term).roi(*args, roi=5, oversampling=2)
    slow = naive.psf_roi(optics, *args, roi=5, q=2, axial_term=axial_term)
    assert np.max(np.abs(fast - slow)) <= TWIN_REL * slow.max()


@pytest.mark.parametrize("kwargs", [{}, {"d_intermediate_nm": 300.0, "z_dipole_nm": 50.0},
                                    {"n_sample": 1.0, "n_intermediate": 1.0, "na": 0.9}])
def test_subcritical_fields_are_the_spec_formula(kwargs):
    # Where no ray passes the critical angle the field is the spec formula with
    # A = √cos θ3 / cos θ1 · … to round-off (the old, divided form).
    optics = OpticalSystem(pupil_samples=65, **kwargs)
    g = pupil_grid(optics)
    fields = dipole_pupil_fields(optics, g)
    rows, cols = np.nonzero(g.mask)
    pick = np.linspace(0, rows.size - 1, 40).astype(int)
    for r, c in zip(rows[pick], cols[pick]):
        for axis in range(3):
            mu = np.eye(3)[axis]
            ex, ey = naive.pupil_field(optics, mu, g.rho[r, c], g.azimuth[r, c])
            assert fields[axis, 0, r, c] == pytest.approx(ex, rel=1e-12, abs=1e-13)
            assert fields[axis, 1, r, c] == pytest.approx(ey, rel=1e-12, abs=1e-13)


def test_na_rules():
    assert oil(1.49).na == 1.49  # above n_sample: allowed
    with pytest.raises(ConfigError, match="below n_immersion"):
        oil(1.518)
    with pytest.raises(ConfigError, match="n_intermediate.*d_intermediate_nm > 0"):
        oil(1.49, n_intermediate=1.46, d_intermediate_nm=100.0)
    assert oil(1.45, n_intermediate=1.46, d_intermediate_nm=100.0).na == 1.45


def test_pupil_sampling_follows_the_aperture_and_replace():
    assert OpticalSystem().pupil_samples == 129
    assert oil(1.2).pupil_samples == 193
    assert oil(1.45).pupil_samples == 385
    assert OpticalSystem().replace(na=1.45, n_immersion=N3).pupil_samples == 385
    assert OpticalSystem(pupil_samples=129).replace(na=0.9).pupil_samples == 129
