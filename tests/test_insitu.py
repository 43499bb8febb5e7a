"""In-situ calibration: the molecule model against the direct model, the joint fit's
recovery of known aberrations (fixed and wobbling dipoles, read noise, the mirror
partner), and ``psflut calibrate --in-situ`` on a small movie with its bad inputs."""

import math

import numpy as np
import pytest
from tolerances import DERIV_REL, TWIN_REL

from psflut import DirectPSF, OpticalSystem
from psflut.cli import main
from psflut.insitu import MoleculeModel, calibrate_molecules, reflect
from psflut.io import write_movie_scene
from psflut.recipe import Recipe
from psflut.simulate import scmos_camera, simulate_movie

#: Recovered coefficients within this many standard errors (CRBs) of the truth: seeded
#: noise, so a fixed draw; 4 σ leaves ~1 in 3,000 per coefficient for chance and absorbs
#: the 3 × 3 sub-sampling of the model against the 9 × 9 of the data (measured ≤ 1e-3 rad).
COEF_SIGMAS = 4.0
#: Plus this floor, rad: the q = 3 against q = 9 pixel integration (measured ≤ 1.2e-3 rad
#: on 400 molecules at N 5e4–2e5).
Q3_COEF_RAD = 1.5e-3
#: The issue's target for the command: RMS over the fitted coefficients ≤ 0.02 rad.
TARGET_RMS_RAD = 0.02

OPTICS = {
    "air": OpticalSystem(zernike={5: 0.1, 6: 0.7, 7: -0.05, 8: 0.08, 11: 0.06, 12: -0.04}),
    "oil": OpticalSystem(na=1.45, n_immersion=1.518, wavelength_nm=670.0, pixel_size_nm=100.0,
                         pupil_samples=65, zernike={6: 0.4, 8: 0.1, 11: -0.1})}


@pytest.mark.parametrize("name", list(OPTICS))
def test_molecule_model_is_the_direct_model_with_exact_derivatives(name):
    optics = OPTICS[name]
    noll = (5, 6, 7, 8, 11, 15)
    c = np.array([optics.zernike.get(j, 0.0) for j in noll])
    model = MoleculeModel(optics, noll, 11)
    direct = DirectPSF(optics)
    x, y, d, th, ph = 23.0, -41.0, -170.0, 1.1, 0.6
    ref, grads = direct.roi(th, ph, x, y, d, roi=11, oversampling=3, derivatives=True)
    img, g = model.images(c, [x], [y], [d], [th], [ph])
    assert np.max(np.abs(img[0] - ref)) <= TWIN_REL * ref.max()
    for k, key in enumerate(("x", "y", "d", "theta", "phi")):
        assert np.max(np.abs(g[0, k] - grads[key])) <= TWIN_REL * np.abs(grads[key]).max()
    # ∂/∂c_j against central differences of the direct model (an independent code path)
    for i, j in enumerate(noll):
        h = 1e-5
        hi, lo = (DirectPSF(optics.replace(zernike={**optics.zernike, j: c[i] + s}))
                  .roi(th, ph, x, y, d, roi=11, oversampling=3) for s in (h, -h))
        num = (hi - lo) / (2 * h)
        assert np.max(np.abs(g[0, 5 + i] - num)) <= DERIV_REL * np.abs(num).max(), j
    # a wobbling dipole: γμμᵀ + (1 − γ)I/3, normalised by its power tr(PM)
    gamma = 0.6
    P = direct.pupil_power()
    mu = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
    axes = [direct.roi(t, p, x, y, d, roi=11, oversampling=3)
            for t, p in ((math.pi / 2, 0.0), (math.pi / 2, math.pi / 2), (0.0, 0.0))]
    num = gamma * (mu @ P @ mu) * ref + (1 - gamma) / 3 * sum(P[a, a] * axes[a] for a in range(3))
    want = num / (gamma * (mu @ P @ mu) + (1 - gamma) * np.trace(P) / 3)
    img_m, g_m = model.images(c, [x], [y], [d], [th], [ph], [gamma])
    assert np.max(np.abs(img_m[0] - want)) <= TWIN_REL * want.max()
    # every derivative of it, against central differences of that (checked) image
    args = [x, y, d, th, ph, gamma] + list(c)
    for k, h in enumerate((1e-2, 1e-2, 1e-2) + (1e-6,) * 3 + (1e-5,) * len(noll)):
        hi, lo = list(args), list(args)
        hi[k] += h
        lo[k] -= h
        num = (model.images(hi[6:], *[[v] for v in hi[:5]], [hi[5]], derivatives=False)
               - model.images(lo[6:], *[[v] for v in lo[:5]], [lo[5]], derivatives=False)
               )[0] / (2 * h)
        assert np.max(np.abs(g_m[0, k] - num)) <= DERIV_REL * np.abs(num).max(), k


def test_the_mirror_partner_gives_the_same_images():
    """Even-m coefficients, d and the dipole's z component negated: the image field is
    conjugated (below the critical angle, NA 0.7 in air), every image unchanged."""
    optics = OPTICS["air"]
    noll = tuple(range(5, 16))
    c = np.array([optics.zernike.get(j, 0.0) for j in noll])
    rng = np.random.default_rng(0)
    p = np.stack([rng.uniform(-50, 50, 4), rng.uniform(-50, 50, 4), rng.uniform(-400, 400, 4),
                  np.ones(4), np.zeros(4), rng.uniform(0, math.pi, 4),
                  rng.uniform(-math.pi, math.pi, 4)], axis=1)
    model = MoleculeModel(optics, noll, 13)
    cr, pr = reflect(c, noll, p)
    assert cr[noll.index(6)] == -c[noll.index(6)] and cr[noll.index(7)] == c[noll.index(7)]
    a = model.images(c, *p[:, [0, 1, 2, 5, 6]].T, derivatives=False)
    b = model.images(cr, *pr[:, [0, 1, 2, 5, 6]].T, derivatives=False)
    assert np.max(np.abs(a - b)) <= TWIN_REL * a.max()


def _molecules(optics, n, seed, gamma=1.0, read_var=0.0, roi=13):
    """n molecules of random orientation, position and defocus (direct model, 9 × 9
    sub-samples), photons 5e4–2e5, background 20, Poisson noise plus Normal read noise."""
    rng = np.random.default_rng(seed)
    th = np.arccos(rng.uniform(-1, 1, n))
    ph = rng.uniform(-math.pi, math.pi, n)
    x, y = rng.uniform(-54, 54, (2, n))
    d = rng.uniform(-400, 400, n)
    N = rng.uniform(5e4, 2e5, n)
    direct = DirectPSF(optics)
    img = direct.roi(th, ph, x, y, d, roi=roi, oversampling=9)
    if gamma != 1.0:  # the moment tensor's images: γ × fixed + (1 − γ)/3 × each axis
        P = direct.pupil_power()
        mu = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], 1)
        power = np.einsum("ni,ij,nj->n", mu, P, mu)
        axes = [direct.roi(np.full(n, t), np.full(n, p), x, y, d, roi=roi, oversampling=9)
                for t, p in ((math.pi / 2, 0.0), (math.pi / 2, math.pi / 2), (0.0, 0.0))]
        num = gamma * power[:, None, None] * img + (1 - gamma) / 3 * sum(
            P[a, a] * axes[a] for a in range(3))
        img = num / (gamma * power + (1 - gamma) * np.trace(P) / 3)[:, None, None]
    data = rng.poisson(N[:, None, None] * img + 20.0).astype(float)
    data += rng.normal(0.0, math.sqrt(read_var), data.shape) if read_var else 0.0
    start = {"x": x + rng.normal(0, 20, n), "y": y + rng.normal(0, 20, n),
             "d": d + rng.normal(0, 50, n), "N": 0.9 * N, "b": np.full(n, 15.0),
             "theta": th + rng.normal(0, 0.1, n), "phi": ph + rng.normal(0, 0.1, n)}
    if gamma != 1.0:
        start["gamma"] = np.full(n, 0.9)
    return data, start, {"d": d, "theta": th}


def _within(res, true):
    err = res.coefficients - np.array([true[j] for j in res.noll])
    assert np.all(np.abs(err) <= COEF_SIGMAS * res.standard_errors + Q3_COEF_RAD), \
        (err, res.standard_errors)
    return err


def test_recovers_aberrations_from_molecules_and_picks_the_base_sign():
    noll = (5, 6, 7, 8, 11)
    true = {5: 0.08, 6: 0.62, 7: -0.06, 8: 0.05, 11: 0.09}
    base = OpticalSystem(zernike={6: 0.7})
    data, start, truth = _molecules(base.replace(zernike=true), 120, seed=1, read_var=4.0)
    # molecule 7 gets a neighbour 4 px away in its ROI: the fit must drop it, only it
    second = DirectPSF(base.replace(zernike=true)).roi(0.8, 1.9, 4 * 108.0, 60.0, 150.0,
                                                        roi=13, oversampling=9)
    data[7] += np.random.default_rng(11).poisson(8e4 * second)
    res = calibrate_molecules(data, 4.0, base, start, noll=noll)
    assert res.converged and not res.reflected
    assert np.flatnonzero(~res.used).tolist() == [7] and res.p_values_start[7] < 1e-6
    _within(res, true)
    assert np.median(res.p_values) > 0.2 and np.median(res.p_values_start) < 1e-3
    # each molecule's estimates are its own (d CRB ~ 3-8 nm)
    assert np.sqrt(np.mean((res.local["d"] - truth["d"][res.used]) ** 2)) < 10.0
    # Started at the mirror partner (astigmatism of the other sign, every d and θ mirrored),
    # the fit converges there and is returned as the base recipe's side.
    flipped = dict(start, d=-start["d"], theta=math.pi - start["theta"])
    other = calibrate_molecules(data, 4.0, base, flipped, noll=noll, start_coefficients={6: -0.7})
    assert other.reflected
    assert np.allclose(other.coefficients, res.coefficients, atol=1e-3)
    assert np.allclose(other.local["d"], res.local["d"], atol=0.5)


def test_wobbling_molecules_with_gamma_fitted():
    noll = (5, 6, 11)
    true = {5: -0.06, 6: 0.75, 11: 0.07}
    base = OpticalSystem(zernike={6: 0.7})
    data, start, _ = _molecules(base.replace(zernike=true), 80, seed=2, gamma=0.7)
    res = calibrate_molecules(data, 0.0, base, start, noll=noll, fit_mobility=True,
                              outlier_p=None)
    _within(res, true)
    assert abs(np.median(res.local["gamma"]) - 0.7) < 0.03
    # The same molecules as fixed dipoles: the model is wrong, the fit says so (every
    # molecule kept, to compare the same ones).
    fixed = calibrate_molecules(data, 0.0, base, {k: v for k, v in start.items()
                                                   if k != "gamma"}, noll=noll,
                                outlier_p=None)
    # (measured: 32 % of the fixed-dipole fits at p < 1e-3; a right model gives ~0.1 %)
    assert np.mean(fixed.p_values < 1e-3) > 0.2 and np.mean(res.p_values < 1e-3) < 0.05


@pytest.fixture(scope="module")
def movie(tmp_path_factory):
    """A movie of 260 isolated fixed dipoles of a microscope with aberrations the default
    recipe does not have (25-px patches, 96 × 96 frames), taken with an sCMOS camera
    (per-pixel offset, gain and read noise)."""
    d = tmp_path_factory.mktemp("insitu")
    true = {5: 0.07, 6: 0.63, 7: -0.05, 8: 0.06, 11: 0.08}
    cam = scmos_camera((96, 96), rng=7)
    mov, truth = simulate_movie(OpticalSystem(zernike=true), 65, (96, 96), per_frame=4,
                                photons=(5e4, 2e5), background=20.0, patch=25, camera=cam,
                                rng=5)
    write_movie_scene(d, mov, truth, cam)  # movie.npy, camera.toml and its maps
    return d, true, truth


def test_command_calibrates_in_situ_and_the_recipe_loads(movie, default_cache, capsys):
    d, true, truth = movie
    args = ["calibrate", str(d / "movie.npy"), "--in-situ", "--recipe", "default",
            "--camera", str(d / "camera.toml"), "--zernike", "5-8,11", "-o", str(d / "cal.toml")]
    assert main([*args, "--report", str(d / "cal.png")]) == 0
    out = capsys.readouterr()
    assert "calibrated 5 coefficients in situ" in out.out
    assert "astigmatism was given the base recipe's sign" in out.err
    recipe = Recipe.from_toml(d / "cal.toml")
    got = np.array([recipe.optics.zernike.get(j, 0.0) for j in true])
    err = got - np.array(list(true.values()))
    assert np.sqrt(np.mean(err ** 2)) <= TARGET_RMS_RAD and np.max(np.abs(err)) <= 0.04, err
    text = (d / "cal.toml").read_text()
    assert "Calibrated in situ" in text and "+-" in text and "p-value 10/50/90" in text
    n_used = int(text.split("# ")[3].split(" molecules")[0])
    assert 0.9 * truth.frame.size <= n_used <= truth.frame.size
    assert (d / "cal.png").read_bytes()[:4] == b"\x89PNG"
    assert main(args) == 2  # exists: refused without --overwrite
    assert "exists" in capsys.readouterr().err


def test_command_with_gamma_fitted_per_molecule(movie, default_cache, tmp_path, capsys):
    """--fit-mobility: the table fits start γ, the joint fit fits it (fixed dipoles here:
    γ near 1), the recipe says so. (With only Z5, Z6 fitted the command refuses: 98 % of
    the molecules reject a model without the movie's Z7, Z8, Z11.)"""
    d, true, _ = movie
    assert main(["calibrate", str(d / "movie.npy"), "--in-situ", "--fit-mobility",
                 "--camera", str(d / "camera.toml"), "--zernike", "5-8,11", "--max-molecules",
                 "60", "-o", str(tmp_path / "m.toml")]) == 0
    capsys.readouterr()
    recipe = Recipe.from_toml(tmp_path / "m.toml")
    for j in true:  # 60 molecules, 4 parameters more: the worst-case bound
        assert abs(recipe.optics.zernike[j] - true[j]) <= 0.04, (j, recipe.optics.zernike)
    assert "γ fitted per molecule" in (tmp_path / "m.toml").read_text()


def test_aberrations_beyond_zernike_are_refused(movie, default_cache, tmp_path, capsys):
    """Only Z5, Z6 fitted to a movie with Z7, Z8, Z11 as well: most molecules reject the
    fit (those dropped as outliers counted with them), nothing is written."""
    d, _, _ = movie
    code = main(["calibrate", str(d / "movie.npy"), "--in-situ", "--camera",
                 str(d / "camera.toml"), "--zernike", "5,6", "--max-molecules", "80", "-o",
                 str(tmp_path / "c.toml")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and "the model does not fit the molecules" in err[-1], err
    assert not (tmp_path / "c.toml").exists()


@pytest.mark.parametrize("extra, message", [
    (["--in-situ", "--z-first-nm", "-600"], "--z-first-nm: for bead stacks only"),
    (["--max-molecules", "100"], "need --in-situ"),
    (["--in-situ", "--max-molecules", "3"], "--max-molecules must be an integer >= 30"),
    ([], "a bead stack needs --z-first-nm and --z-step-nm"),
])
def test_bad_in_situ_options_are_one_line(movie, tmp_path, capsys, extra, message):
    d, _, _ = movie
    code = main(["calibrate", str(d / "movie.npy"), *extra, "-o", str(tmp_path / "c.toml")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and message in err[-1], err
    assert not (tmp_path / "c.toml").exists()


def test_a_movie_without_enough_molecules_writes_nothing(default_cache, tmp_path, capsys):
    mov, _ = simulate_movie(OpticalSystem(), 3, (64, 64), per_frame=2, photons=(5e4, 1e5),
                            background=20.0, patch=25, rng=6)
    np.save(tmp_path / "few.npy", mov)
    code = main(["calibrate", str(tmp_path / "few.npy"), "--in-situ", "-o",
                 str(tmp_path / "c.toml"), "--report", str(tmp_path / "c.png")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and "at least 30 are needed" in err[-1], err
    assert not (tmp_path / "c.toml").exists() and not (tmp_path / "c.png").exists()
