import math

import numpy as np
import pytest

from psflut import InputError
from psflut.crb import crb_direct, crb_from_fisher, expected_counts, poisson_fisher
from reference.naive import fisher_finite_difference

D = np.arange(-500.0, 501.0, 100.0)


@pytest.mark.parametrize("b, lo, hi", [(0, 0.3, 0.6), (100, 0.65, 1.3), (316, 1.7, 3.4)])
def test_reference_figures_of_physics_md(model, b, lo, hi):
    # Paper's convention: N = 5e5 inside the ROI, theta = pi/2, phi = pi/4. The spec
    # quotes rounded ranges ("about"), so allow 10 % on each end.
    crb = crb_direct(model, np.full(D.size, math.pi / 2), math.pi / 4, 0, 0, D, 5e5, b * b,
                     params="xyd", photons_in_roi=True)
    for key in ("x", "y"):
        assert crb[key].min() == pytest.approx(lo, rel=0.1)
        assert crb[key].max() == pytest.approx(hi, rel=0.1)
    # Astigmatism along x/y: x is best below focus... mirrored for y.
    assert np.allclose(crb["x"], crb["y"][::-1], rtol=1e-6)


def test_shot_noise_limit_scales_as_inverse_sqrt_photons(model):
    a = crb_direct(model, 1.0, 0.3, 5, -5, -200, 1e4, 0.0, params="xyd", oversampling=3)
    b = crb_direct(model, 1.0, 0.3, 5, -5, -200, 4e6, 0.0, params="xyd", oversampling=3)
    for k in a:
        assert a[k] / b[k] == pytest.approx(20.0, rel=1e-10)


def test_background_never_lowers_the_bound(model):
    prev = None
    for bg in (0.0, 10.0, 1e3, 1e4, 1e5):
        c = crb_direct(model, 0.7, 1.0, 0, 0, 250, 5e5, bg, params="xydNb", oversampling=3)
        if prev is not None:
            assert all(c[k] >= prev[k] for k in c)
        prev = c


def test_more_free_parameters_never_lower_the_bound(model):
    args = (model, 0.9, 0.4, 10, 20, -150, 5e5, 1e4)
    xyd = crb_direct(*args, params="xyd", oversampling=3)
    full = crb_direct(*args, params="xydNb", oversampling=3)
    orient = crb_direct(*args, params="xydNb+thetaphi", oversampling=3)
    for k in xyd:
        assert xyd[k] <= full[k] * (1 + 1e-12) <= orient[k] * (1 + 1e-12)


@pytest.mark.parametrize("params, photons_in_roi", [("xydNb", False), ("xyd", True),
                                                    ("xydNb+thetaphi", False)])
def test_matches_finite_difference_fisher(model, params, photons_in_roi):
    names = ["x", "y", "d", "photons", "background", "theta", "phi"][:{"xyd": 3, "xydNb": 5}.get(
        params, 7)]
    truth = {"x": 12.0, "y": -30.0, "d": 210.0, "photons": 5e5, "background": 1e3,
             "theta": 1.1, "phi": 0.6}

    def mu_of(v):
        p = dict(truth, **dict(zip(names, v)))
        return expected_counts(model, p["theta"], p["phi"], p["x"], p["y"], p["d"],
                               p["photons"], p["background"], 17, 3, photons_in_roi)[0][0]

    steps = {"x": 1e-2, "y": 1e-2, "d": 1e-2, "photons": 1.0, "background": 1e-2,
             "theta": 1e-5, "phi": 1e-5}
    fisher = fisher_finite_difference(mu_of, [truth[k] for k in names], [steps[k] for k in names])
    fd = np.sqrt(np.diag(np.linalg.inv(fisher)))
    crb = crb_direct(model, truth["theta"], truth["phi"], truth["x"], truth["y"], truth["d"],
                     truth["photons"], truth["background"], params=params, oversampling=3,
                     photons_in_roi=photons_in_roi)
    for k, v in zip(names, fd):
        assert crb[k] == pytest.approx(v, rel=1e-4), k


def test_bad_input(model):
    with pytest.raises(InputError, match="params"):
        crb_direct(model, 1, 0, 0, 0, 0, 5e5, 0, params="xy")
    with pytest.raises(InputError, match="background"):
        crb_direct(model, 1, 0, 0, 0, 0, 5e5, -1)
    with pytest.raises(InputError, match="photons"):
        crb_direct(model, 1, 0, 0, 0, 0, 0, 1)


def test_a_parameter_without_information_has_an_infinite_bound():
    # the second parameter's derivative is zero in every pixel: no information
    rng = np.random.default_rng(0)
    jac = rng.normal(size=(1, 3, 50))
    jac[:, 1] = 0.0
    mu = rng.uniform(1.0, 2.0, (1, 50))
    sd = crb_from_fisher(poisson_fisher(jac, mu))
    ref = crb_from_fisher(poisson_fisher(jac[:, [0, 2]], mu))
    assert np.isinf(sd[0, 1]) and np.allclose(sd[0, [0, 2]], ref[0], rtol=1e-12)
