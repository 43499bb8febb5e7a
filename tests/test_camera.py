"""The camera model: Picasso's calibration names, per-pixel maps, ADU <-> photons and the
read-noise term."""

import numpy as np
import pytest

from psflut import ConfigError, InputError
from psflut.camera import Camera, CameraMaps


def test_camera_conversions_and_errors(tmp_path):
    cam = Camera(baseline=100.0, sensitivity=0.5, em_gain=10.0, quantum_efficiency=0.8)
    m = cam.maps((2, 3))
    # photons = (ADU − baseline) · sensitivity / (em_gain · QE)
    adu = 100.0 + 1000.0
    assert m.photons(adu)[0, 0] == pytest.approx(1000 * 0.5 / 8.0)
    assert m.adu(m.photons(adu)) == pytest.approx(np.full((2, 3), adu))  # the inverse
    # an adu_per_electron map is the inverse of sensitivity
    np.save(tmp_path / "g.npy", np.full((2, 3), 2.0))
    (tmp_path / "c.toml").write_text('[camera]\nadu_per_electron = "g.npy"\n')
    mapped = Camera.from_toml(tmp_path / "c.toml").maps((2, 3))
    assert np.allclose(mapped.adu_per_photon, Camera(sensitivity=0.5).maps((2, 3)).adu_per_photon)
    (tmp_path / "old.toml").write_text('[camera]\ngain = "g.npy"\n')
    with pytest.raises(ConfigError, match="ambiguous.*adu_per_electron"):
        Camera.from_toml(tmp_path / "old.toml")
    with pytest.raises(InputError, match="shape"):
        Camera.from_toml(tmp_path / "c.toml").maps((4, 4))
    (tmp_path / "bad.toml").write_text("[camera]\nbaseline_adu = 3\n")
    with pytest.raises(ConfigError, match="unknown camera key.*baseline_adu"):
        Camera.from_toml(tmp_path / "bad.toml")
    with pytest.raises(ConfigError, match="quantum_efficiency"):
        Camera(quantum_efficiency=1.5)
    with pytest.raises(ConfigError, match="sensitivity"):
        Camera(sensitivity=0.0)


def test_read_noise_term_is_variance_over_gain_squared():
    """var / (ADU per photon)²: the sCMOS Poisson approximation's photons² (a mutation
    to var / gain would pass a fit test with gain 2 only by a factor 2 in variance)."""
    cam = CameraMaps.uniform((3, 3), offset_adu=10.0, adu_per_photon=4.0, variance_adu2=32.0)
    assert np.all(cam.read_variance_photons2 == 2.0)
    rng = np.random.default_rng(0)
    photons = rng.uniform(0, 100, (3, 3))
    np.testing.assert_allclose(cam.photons(cam.adu(photons)), photons, rtol=1e-14)


def test_camera_maps_validate_and_cut_out():
    with pytest.raises(InputError, match="adu_per_photon must be > 0"):
        CameraMaps.uniform((2, 2), adu_per_photon=0.0)
    with pytest.raises(InputError, match="unknown key.*offest"):
        CameraMaps.coerce({"offest": 1.0}, (2, 2))
    with pytest.raises(InputError, match="do not fit"):
        CameraMaps.coerce({"offset_adu": np.ones(3)}, (2, 2))
    big = CameraMaps(np.arange(49.0).reshape(7, 7), np.ones((7, 7)), np.zeros((7, 7)))
    cut = big.cutouts(np.array([3, 2]), np.array([3, 4]), 3)
    assert cut.shape == (2, 3, 3)
    assert cut.offset_adu[0, 1, 1] == 24.0 and cut.offset_adu[1, 0, 0] == 10.0
    both = cut.concatenate([cut])
    assert both.shape == (4, 3, 3) and np.array_equal(both.offset_adu[2:], cut.offset_adu)
