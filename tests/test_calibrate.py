"""psflut calibrate: the bead model against the direct model, recovery of known
aberrations from simulated stacks, the command line and its bad inputs."""

import math
import re

import numpy as np
import pytest

from psflut import DirectPSF, OpticalSystem
from psflut.calibrate import BeadModel, calibrate_stack, parse_noll_range, point_reflected
from psflut.cli import main
from psflut.errors import InputError
from psflut.recipe import Recipe
from psflut.simulate import scmos_camera, simulate_bead_stack

#: Coefficient error allowed by the issue: max(0.01 rad, 3 standard errors). The model
#: integrates pixels with 3 x 3 sub-samples, the simulation with 5 x 5: a systematic
#: error of ~1e-3 rad (measured), well inside 0.01.
COEF_FLOOR_RAD = 0.01


@pytest.mark.parametrize("optics", [
    OpticalSystem(zernike={5: 0.1, 6: 0.5, 7: -0.07, 11: 0.12, 15: 0.05}),
    OpticalSystem(na=1.45, n_immersion=1.518, wavelength_nm=670.0, pixel_size_nm=100.0,
                  pupil_samples=65, zernike={6: 0.4, 8: 0.1, 11: -0.1})],
    ids=["air", "oil"])
def test_bead_model_is_the_isotropic_direct_model_with_exact_derivatives(optics):
    noll = tuple(range(5, 16))
    bm = BeadModel(optics, noll, 11)
    c = [optics.zernike.get(j, 0.0) for j in noll]
    x, y, d = 23.0, -41.0, -250.0
    m = DirectPSF(optics)
    B = m.basis_roi(x, y, d, roi=11, oversampling=3)
    iso = (B[0] + B[1] + B[2]) / np.trace(m.pupil_power())
    img, grads = bm.images(c, [x], [y], [d])
    assert np.max(np.abs(img[0] - iso)) <= 1e-12 * iso.max()
    for i in range(3 + len(noll)):
        h = 1e-2 if i < 3 else 1e-5
        lo, hi = [list(c), x, y, d], [list(c), x, y, d]
        if i < 3:
            lo[1 + i] -= h
            hi[1 + i] += h
        else:
            lo[0][i - 3] -= h
            hi[0][i - 3] += h
        fd = (bm.images(hi[0], [hi[1]], [hi[2]], [hi[3]], False)
              - bm.images(lo[0], [lo[1]], [lo[2]], [lo[3]], False))[0] / (2 * h)
        assert np.max(np.abs(fd - grads[0, i])) <= 1e-6 * np.max(np.abs(grads[0, i])), i


def test_recovers_random_aberrations_within_their_standard_errors():
    rng = np.random.default_rng(3)
    true = {j: float(rng.choice([-1, 1]) * rng.uniform(0.02, 0.3)) for j in range(5, 16)}
    cam = scmos_camera((96, 96), rng=4)
    stack, truth = simulate_bead_stack(OpticalSystem(zernike=true), 4, (96, 96),
                                       z_first_nm=-720.0, z_step_nm=60.0, n_planes=25,
                                       camera=cam, rng=5)
    res = calibrate_stack(cam.photons(stack), cam.read_variance_photons2, OpticalSystem(),
                          truth.defocus_nm)
    assert res.converged and len(res.beads) == 4
    err = res.coefficients - np.array([true[j] for j in res.noll])
    assert np.all(np.abs(err) <= np.maximum(COEF_FLOOR_RAD, 3 * res.standard_errors)), err
    assert math.sqrt(np.mean(err ** 2)) <= 0.01
    assert np.all(res.standard_errors < 0.005) and not res.undetermined
    # bead positions and focus offsets found too
    found = res.beads[np.lexsort(res.beads.T[::-1])]
    given = np.stack([truth.x_px, truth.y_px], 1)[np.lexsort((truth.y_px, truth.x_px))]
    assert np.max(np.abs(found - given)) < 0.02
    assert np.max(np.abs(np.sort(res.focus_offsets_nm) - np.sort(truth.focus_offset_nm))) < 5
    assert res.plane_p_values.min() > 1e-3  # the model fits every plane


@pytest.fixture(scope="module")
def small_stack(tmp_path_factory):
    d = tmp_path_factory.mktemp("beads")
    true = {6: 0.55, 11: 0.12, 5: 0.1}
    cam = scmos_camera((64, 96), rng=1)
    stack, truth = simulate_bead_stack(OpticalSystem(zernike=true), 2, (64, 96),
                                       z_first_nm=-600.0, z_step_nm=100.0, n_planes=13,
                                       camera=cam, rng=2)
    np.save(d / "beads.npy", stack)
    for name, arr in (("offset", cam.offset_adu), ("var", cam.variance_adu2),
                      ("ape", cam.adu_per_photon)):
        np.save(d / f"{name}.npy", arr)
    (d / "cam.toml").write_text('[camera]\noffset = "offset.npy"\nvariance = "var.npy"\n'
                                'adu_per_electron = "ape.npy"\n')
    (d / "base.toml").write_text(Recipe().to_toml_text())
    d.joinpath("truth.txt").write_text(" ".join(f"{x:.0f},{y:.0f}" for x, y in
                                                zip(truth.x_px, truth.y_px)))
    return d, true, stack


def _calibrate(d, *extra, out="cal.toml"):
    return main(["calibrate", str(d / "beads.npy"), "--recipe", str(d / "base.toml"),
                 "--z-first-nm", "-600", "--z-step-nm", "100", "--camera", str(d / "cam.toml"),
                 "--zernike", "5,6,11", "-o", str(d / out), *extra])


def test_command_writes_a_recipe_build_tables_loads(small_stack, capsys):
    d, true, _ = small_stack
    assert _calibrate(d, "--report", str(d / "cal.png")) == 0
    out = capsys.readouterr()
    assert "calibrated 3 coefficients from 2 beads" in out.out
    # the beads' positions as printed, x then y (64 x 96 frames: x up to 95, y up to 63)
    printed = {(int(a), int(b)) for a, b in re.findall(r"x (\d+) y (\d+)", out.err)}
    truth = {tuple(int(v) for v in xy.split(",")) for xy in
             (d / "truth.txt").read_text().split()}
    assert printed == truth, (printed, truth)
    recipe = Recipe.from_toml(d / "cal.toml")
    for j, v in true.items():
        assert recipe.optics.zernike[j] == pytest.approx(v, abs=COEF_FLOOR_RAD)
    assert recipe.table == Recipe().table
    text = (d / "cal.toml").read_text()
    assert "2 beads" in text and "+-" in text and "Goodness of fit per plane" in text
    assert (d / "cal.png").read_bytes()[:4] == b"\x89PNG"
    assert _calibrate(d) == 2  # exists: refused without --overwrite
    assert "exists" in capsys.readouterr().err


def _bad(d, tmp_path, stack, capsys):
    np.save(tmp_path / "beads.npy", stack)
    for name in ("offset.npy", "var.npy", "ape.npy", "cam.toml", "base.toml"):
        (tmp_path / name).write_bytes((d / name).read_bytes())
    code = _calibrate(tmp_path, "--report", str(tmp_path / "r.png"))
    err = capsys.readouterr().err.strip().splitlines()
    assert not (tmp_path / "cal.toml").exists() and not (tmp_path / "r.png").exists()
    return code, err[-1]


@pytest.mark.parametrize("case, message", [
    ("flat", "no isolated beads"),
    ("few planes", "too few for 3 Zernike"),
    ("nan", "NaN or inf pixels (plane 2)"),
    ("saturated", "every bead is saturated"),
    ("saturated, a hot pixel", "every bead is saturated"),
])
def test_bad_stacks_are_one_line_and_write_nothing(small_stack, tmp_path, capsys, case,
                                                    message):
    d, _, stack = small_stack
    stack = stack.copy()
    if case == "flat":
        stack = np.full_like(stack, 110.0)
    elif case == "few planes":
        stack = stack[:5]
    elif case == "nan":
        stack[2, 5, 5] = np.nan
    else:
        stack = np.minimum(stack, np.percentile(stack, 99.9))
        if "hot" in case:  # above the ceiling, away from every bead: judged bead by bead
            stack[3, 0, 0] = 10 * stack.max()
    code, last = _bad(d, tmp_path, stack, capsys)
    assert code == 2 and message in last, last


def test_a_stack_run_backwards_is_refused(small_stack, tmp_path, capsys):
    """Read with the wrong z direction, the stack's astigmatism comes out of the other
    sign (here Z6 −0.10 for a true +0.55: started from the base recipe's +0.70, the fit
    stops short of the exact partner −0.55), which the base recipe's sign refuses: the
    message gives the z options that read it the other way, and the other fix. Read the
    right way with a base recipe of the other sign, the stack is refused the same way."""
    d, true, _ = small_stack
    args = ["calibrate", str(d / "beads.npy"), "--camera", str(d / "cam.toml"),
            "--zernike", "5,6,11", "-o", str(tmp_path / "back.toml")]
    assert main([*args, "--recipe", str(d / "base.toml"), "--z-first-nm", "600",
                 "--z-step-nm", "-100", "--accept-poor-fit"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "Z6 came out -" in err and "--z-first-nm -600 --z-step-nm 100" in err, err
    assert "give a base recipe with Z6 -0.7" in err and not (tmp_path / "back.toml").exists()
    negated = Recipe().optics.replace(zernike={6: -0.55})
    (tmp_path / "neg.toml").write_text(Recipe(negated, Recipe().table).to_toml_text())
    assert main([*args, "--recipe", str(tmp_path / "neg.toml"), "--z-first-nm", "-600",
                 "--z-step-nm", "100"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "Z6 came out +0.5" in err and "base recipe has -0.550" in err, err


def test_bad_recipe_options_and_outputs(small_stack, tmp_path, capsys):
    d, _, stack = small_stack
    (tmp_path / "base.toml").write_text("[optics]\nna = 2.0\n")
    np.save(tmp_path / "beads.npy", stack)
    args = ["calibrate", str(tmp_path / "beads.npy"), "--recipe", str(tmp_path / "base.toml"),
            "--z-first-nm", "-600", "--z-step-nm", "100"]
    assert main([*args, "-o", str(tmp_path / "c.toml")]) == 2
    assert "below n_immersion" in capsys.readouterr().err
    assert main([*args, "-o", str(tmp_path / "beads.npy")]) == 2
    assert "would overwrite the bead stack" in capsys.readouterr().err
    assert main([*args, "--zernike", "2-6", "-o", str(tmp_path / "c.toml")]) == 2
    assert "Noll indices >= 5" in capsys.readouterr().err
    assert not (tmp_path / "c.toml").exists()
    with pytest.raises(InputError):
        parse_noll_range("five")
    assert parse_noll_range("5-7,11") == (5, 6, 7, 11)


def test_coefficients_not_fitted_stay_in_the_model():
    optics = OpticalSystem(zernike={6: 0.5, 11: 0.2})
    m = DirectPSF(optics)
    B = m.basis_roi(10.0, -5.0, 150.0, roi=9, oversampling=3)
    iso = (B[0] + B[1] + B[2]) / np.trace(m.pupil_power())
    img = BeadModel(optics, (6,), 9).images([0.5], [10.0], [-5.0], [150.0], False)
    assert np.max(np.abs(img[0] - iso)) <= 1e-12 * iso.max()


def test_a_coefficient_the_data_cannot_fix_is_flagged(tmp_path, capsys):
    # Dim beads over a short defocus range: spherical terms are not determined.
    cam = scmos_camera((64, 96), rng=7)
    stack, truth = simulate_bead_stack(OpticalSystem(), 2, (64, 96), z_first_nm=-60.0,
                                       z_step_nm=20.0, n_planes=7, photons=1e3,
                                       camera=cam, rng=8)
    res = calibrate_stack(cam.photons(stack), cam.read_variance_photons2, OpticalSystem(),
                          truth.defocus_nm, noll=(6, 11))
    assert 11 in res.undetermined
    assert res.standard_errors[1] > 0.05


def test_lateral_drift_is_fitted():
    """0.25 px per plane of stage drift (x; half of it in y): unmodelled, every plane fits
    badly and Z6 comes out tens of standard errors off; fitted, the coefficients are those
    of a still stack and the drift is recovered."""
    true = {6: 0.55, 11: 0.12, 5: 0.1}
    cam = scmos_camera((64, 96), rng=1)
    k = np.arange(13)
    drift_px = np.stack([0.25 * k, -0.125 * k], axis=1)
    stack, truth = simulate_bead_stack(OpticalSystem(zernike=true), 2, (64, 96),
                                       z_first_nm=-600.0, z_step_nm=100.0, n_planes=13,
                                       camera=cam, rng=2, drift_px=drift_px)
    args = (cam.photons(stack), cam.read_variance_photons2, OpticalSystem(), truth.defocus_nm)
    still = calibrate_stack(*args, noll=(5, 6, 11), drift=False)
    assert np.all(still.plane_p_values < 1e-3)
    assert abs(still.coefficients[1] - true[6]) > 20 * still.standard_errors[1]
    res = calibrate_stack(*args, noll=(5, 6, 11))
    err = res.coefficients - np.array([true[j] for j in res.noll])
    assert np.all(np.abs(err) <= np.maximum(COEF_FLOOR_RAD, 3 * res.standard_errors)), err
    assert res.plane_p_values.min() > 1e-3
    # Bead positions are ~1 nm precise at 1e5 photons per plane; 5 nm is 4 % of a step.
    assert np.max(np.abs(res.drift_nm - drift_px * OpticalSystem().pixel_size_nm)) < 5.0


def test_a_stack_the_model_does_not_fit_is_refused_unless_accepted(small_stack, tmp_path,
                                                                   capsys):
    """Fitting only coma (Z7, Z8) leaves the base recipe's Z6 = 0.70 for a true 0.55 and
    the true Z5, Z11 out of the model: no coefficient set describes the planes, the
    p-values say so, nothing is written and the exit is 2; --accept-poor-fit writes the
    recipe with a warning."""
    d, _, _ = small_stack
    args = ["calibrate", str(d / "beads.npy"), "--recipe", str(d / "base.toml"),
            "--z-first-nm", "-600", "--z-step-nm", "100", "--camera", str(d / "cam.toml"),
            "--zernike", "7,8", "-o", str(tmp_path / "poor.toml")]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "the model does not fit the stack" in err and "--accept-poor-fit" in err, err
    assert not (tmp_path / "poor.toml").exists()
    assert main([*args, "--accept-poor-fit"]) == 0
    assert "WARNING: the model does not fit" in capsys.readouterr().err
    assert (tmp_path / "poor.toml").exists()


def test_even_zernikes_and_defocus_negated_give_the_same_images():
    """The z-direction degeneracy the calibration resolves by the base recipe's sign:
    negating the even-m coefficients and the defocus conjugates the field (docs)."""
    zern = {5: 0.1, 6: 0.55, 7: -0.07, 8: 0.05, 9: 0.04, 11: 0.12, 12: -0.06, 14: 0.03}
    mirror = point_reflected(zern)
    assert mirror == {5: -0.1, 6: -0.55, 7: -0.07, 8: 0.05, 9: 0.04, 11: -0.12, 12: 0.06,
                      14: -0.03}
    noll = tuple(zern)
    bm = BeadModel(OpticalSystem(), noll, 15)
    d = np.array([-400.0, 30.0, 650.0])
    a = bm.images([zern[j] for j in noll], [20.0] * 3, [-35.0] * 3, d, False)
    b = bm.images([mirror[j] for j in noll], [20.0] * 3, [-35.0] * 3, -d, False)
    assert np.max(np.abs(a - b)) <= 1e-12 * a.max()
    # and the degeneracy is not trivial: the odd ones negated as well change the images
    c = bm.images([-zern[j] for j in noll], [20.0] * 3, [-35.0] * 3, -d, False)
    assert np.max(np.abs(a - c)) > 0.05 * a.max()
