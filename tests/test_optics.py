from pathlib import Path

import numpy as np
import pytest

from psflut import ConfigError, OpticalSystem
from psflut.pupil import noll_to_nm, zernike_noll

RECIPE = Path(__file__).parent.parent / "psflut" / "recipes" / "paper-na07-astig75.toml"


def test_defaults_are_the_papers_system():
    o = OpticalSystem()
    assert (o.wavelength_nm, o.na, o.n_sample, o.n_immersion, o.pixel_size_nm) == \
        (680.0, 0.7, 1.33, 1.0, 108.0)
    assert dict(o.zernike) == {6: 0.7}
    assert o.pupil_samples == 129


def test_recipe_file_is_the_default():
    assert OpticalSystem.from_toml(RECIPE) == OpticalSystem()


def test_toml_round_trip(tmp_path):
    o = OpticalSystem(na=0.65, zernike={5: -0.2, 11: 0.05}, d_intermediate_nm=120.5)
    o.to_toml(tmp_path / "o.toml")
    back = OpticalSystem.from_toml(tmp_path / "o.toml")
    assert back == o and back.sha256() == o.sha256()


def test_hash_changes_with_any_field():
    a = OpticalSystem()
    assert a.sha256() != OpticalSystem(zernike={6: 0.7000001}).sha256()
    assert a.sha256() != OpticalSystem(pupil_samples=131).sha256()
    assert hash(a) == hash(OpticalSystem())


@pytest.mark.parametrize("kwargs, match", [
    ({"na": 1.0}, "below n_immersion"),
    ({"na": 1.49, "n_immersion": 1.52, "d_intermediate_nm": 10.0}, "n_intermediate"),
    ({"pupil_samples": 128}, "odd"),
    ({"wavelength_nm": -680}, "> 0"),
    ({"z_dipole_nm": -5.0}, ">= 0"),
    ({"zernike": {4: 0.1}}, "defocus"),
    ({"zernike": {0: 0.1}}, "Noll"),
    ({"pixel_size_nm": float("nan")}, "finite"),
])
def test_impossible_values_are_rejected(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        OpticalSystem(**kwargs)


def test_unknown_key_is_rejected_with_file_name(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[optics]\nna = 0.7\nnumerical_aperture = 0.7\n")
    with pytest.raises(ConfigError, match=r"bad\.toml.*numerical_aperture"):
        OpticalSystem.from_toml(p)
    p.write_text("[optics]\nna = 0.7\n[fitting]\nx = 1\n")
    with pytest.raises(ConfigError, match="unknown section"):
        OpticalSystem.from_toml(p)
    p.write_text("[optics\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        OpticalSystem.from_toml(p)
    with pytest.raises(ConfigError, match="no such file"):
        OpticalSystem.from_toml(tmp_path / "missing.toml")


def test_noll_indices():
    table = {1: (0, 0), 2: (1, 1), 3: (1, -1), 4: (2, 0), 5: (2, -2), 6: (2, 2), 7: (3, -1),
             8: (3, 1), 9: (3, -3), 10: (3, 3), 11: (4, 0), 12: (4, 2), 13: (4, -2)}
    for j, nm in table.items():
        assert noll_to_nm(j) == nm, j


def test_zernike_orthonormal_on_the_disk():
    # Midpoint quadrature on a fine polar grid: exact for polynomials in rho to ~1e-6.
    rho = (np.arange(400) + 0.5) / 400
    az = (np.arange(256) + 0.5) * 2 * np.pi / 256
    r, a = np.meshgrid(rho, az, indexing="ij")
    w = r / r.sum()
    z = np.array([zernike_noll(j, r, a) for j in range(1, 16)])
    gram = np.einsum("iab,jab,ab->ij", z, z, w)
    assert np.allclose(gram, np.eye(15), atol=1e-4)
    assert np.allclose(zernike_noll(6, r, a), np.sqrt(6) * r**2 * np.cos(2 * a))


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=50, deadline=None, derandomize=True)
@given(na=st.floats(0.1, 0.99), wl=st.floats(300, 1200), pix=st.floats(20, 400),
       zern=st.dictionaries(st.integers(5, 40), st.floats(-3, 3, allow_subnormal=False),
                            max_size=4))
def test_toml_round_trip_property(tmp_path_factory, na, wl, pix, zern):
    o = OpticalSystem(na=na, wavelength_nm=wl, pixel_size_nm=pix, zernike=zern)
    path = tmp_path_factory.mktemp("toml") / "o.toml"
    o.to_toml(path)
    back = OpticalSystem.from_toml(path)
    assert back == o
    assert back.to_dict() == o.to_dict()
