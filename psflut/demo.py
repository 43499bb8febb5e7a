"""``psflut demo``: the main job as it stands.

Compiles the kernels (or loads them from numba's cache), on a line of its own and outside
every timing; builds (or reuses) the default PSF table in the user cache folder and
reports its accuracy against the direct model and its evaluation speed. Then simulates the paper's
system (NA 0.7, Z6 = 0.7 rad, N = 5·10⁵, φ = π/4) with the direct model for the four
inclinations at three defocus values, localizes every ROI with the table fitter
(``fit_rois``, ``xydNb``, defocus-scan start), and prints bias and precision against the
CRB, the fraction converged and the speed, next to the direct-model fitter on a few of
the same ROIs. Then the case most real data are in, molecules of unknown orientation:
direct-model ROIs at random orientations fitted with ``fit_orientation`` (θ, φ free,
the moment start), precision against the 7-parameter CRB and the speed against the
known-orientation fit of the same ROIs. Writes a figure of example PSFs like the paper's
Fig. 1. Finally runs the movie pipeline (``psflut localize``) on a small simulated sCMOS
movie and prints recall, Jaccard, lateral RMSE against the CRB and the speed. Writes only
into its output folder (and, once, the cached table).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numba
import numpy as np
from tqdm import tqdm

from .camera import Camera
from .crb import crb_table
from .direct import DirectPSF
from .errors import InputError
from ._warmup import warm_up_all
from .fit import fit_direct, fit_orientation, fit_rois
from .io import read_localizations, write_movie_scene
from .localize import LocalizeSettings, localize, match_localizations
from .optics import OpticalSystem
from .plots import THETAS, plot_example_psfs, plot_localizations
from .simulate import scmos_camera, simulate_movie, simulate_rois
from .status import FitStatus
from .table import TOLERANCES, PSFTable, open_table, table_path

DEFOCUS_NM = (-500.0, 0.0, 500.0)
#: ROIs per point that the slow direct-model fitter also fits, for the speed comparison.
N_DIRECT = 5
PHOTONS = 5e5
PHI = math.pi / 4


def run_demo(n_per_point: int = 1000, background: float = 1e4, out_dir="psflut-demo",
             seed: int = 0, table="default", quick: bool = False, echo=print) -> int:
    """Run the demo; returns the exit status (0 when every fit converged).

    Parameters
    ----------
    n_per_point : int
        Fits per (inclination, defocus) point (``quick``: at most 50).
    background : float
        Mean background, photons per pixel.
    out_dir : path
        Folder for the figures and the movie; nothing else is written, but the default
        table's first build into the user cache folder.
    table : str or path
        ``default`` (the built-in recipe's table, built once into the user cache folder)
        or a table file of the default optics.
    quick : bool
        Fewer fits and a shorter movie (a smoke test of an installation).
    """
    if n_per_point < 2:
        raise InputError(f"--n must be >= 2 (fits per point), got {n_per_point}")
    if not (math.isfinite(background) and background >= 0):
        raise InputError(f"--background must be >= 0 photons/px, got {background}")
    if quick:
        n_per_point = min(n_per_point, 50)
    optics = OpticalSystem()
    model = DirectPSF(optics)
    rng = np.random.default_rng(seed)
    echo(f"psflut demo: NA {optics.na}, λ {optics.wavelength_nm:g} nm, pixel "
         f"{optics.pixel_size_nm:g} nm, Z6 = {optics.zernike.get(6, 0):g} rad, "
         f"N = {PHOTONS:.0e}, background {background:g} photons/px, φ = π/4")
    table, table_file = _table_report(table, model, rng, echo)
    echo(f"table fitter (fit_rois, xydNb, defocus-scan start) on {n_per_point} direct-model "
         "ROIs per point; CRB from the table\n")
    rows = []
    fit_time = direct_time = 0.0
    n_fits = n_direct = 0
    points = [(t, d) for t in THETAS for d in DEFOCUS_NM]
    for (tlabel, theta), d in tqdm(points, desc="simulate + fit", unit="point", leave=False):
        rois, truth = simulate_rois(optics, n_per_point, theta, PHI, d, PHOTONS,
                                    background=background, rng=rng, model=model)
        t0 = time.perf_counter()
        res = fit_rois(table, rois, theta, PHI, params="xydNb")
        fit_time += time.perf_counter() - t0
        n_fits += n_per_point
        t0 = time.perf_counter()
        fit_direct(model, rois[:N_DIRECT], theta, PHI, params="xydNb")
        direct_time += time.perf_counter() - t0
        n_direct += min(N_DIRECT, n_per_point)
        crb = crb_table(table, theta, PHI, 0.0, 0.0, d, PHOTONS, background)
        ok = res.status == FitStatus.CONVERGED
        conv = ok.mean()
        if ok.sum() < 2:  # too few converged to summarise: use all, the conv column warns
            ok = np.ones(n_per_point, bool)
        ex = res.x_nm[ok] - truth.x_nm[ok]
        ey = res.y_nm[ok] - truth.y_nm[ok]
        ed = res.d_nm[ok] - truth.d_nm[ok]
        rows.append((tlabel, d, ex.mean(), ex.std(), crb["x"], ey.mean(), ey.std(), crb["y"],
                     ed.mean(), ed.std(), crb["d"], conv))
    head = (f"{'θ':>5} {'d/nm':>6} | {'μx':>6} {'σx':>6} {'CRBx':>6} | {'μy':>6} {'σy':>6} "
            f"{'CRBy':>6} | {'μd':>6} {'σd':>6} {'CRBd':>6} | conv")
    echo(head)
    echo("-" * len(head))
    for r in rows:
        echo(f"{r[0]:>5} {r[1]:>6.0f} | {r[2]:6.2f} {r[3]:6.2f} {r[4]:6.2f} | {r[5]:6.2f} "
             f"{r[6]:6.2f} {r[7]:6.2f} | {r[8]:6.2f} {r[9]:6.2f} {r[10]:6.2f} | {r[11]:4.0%}")
    ratio = np.array([[r[3] / r[4], r[6] / r[7]] for r in rows])
    echo(f"\nall values in nm; μ bias, σ precision over {n_per_point} fits per point.")
    sampling = 1 / math.sqrt(2 * n_per_point)
    echo(f"precision / CRB (x, y): median {np.median(ratio):.2f}, range "
         f"{ratio.min():.2f}–{ratio.max():.2f} (sampling error ±{sampling:.0%})")
    echo(f"speed: {n_fits / fit_time:,.0f} fits/s with the table ({1e6 * fit_time / n_fits:.0f} "
         f"µs per fit, {numba.get_num_threads()} threads); the direct-model fitter "
         f"{n_direct / direct_time:.1f} fits/s on {n_direct} of the same ROIs: "
         f"{(n_direct / direct_time) and (n_fits / fit_time) / (n_direct / direct_time):,.0f}x; "
         "the paper's MATLAB code needs ~500 ms per fit")
    _orientation_report(table, model, rng, max(2 * n_per_point, 20), echo)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    png = out / "example_psfs.png"
    plot_example_psfs(png, {"no astigmatism": DirectPSF(optics.replace(zernike={})),
                            "astigmatism Z6 0.7 rad": model})
    echo(f"figure: {png}")
    _movie_report(table_file, out, rng, model, echo, n_frames=20 if quick else 50)
    return 0 if all(r[11] == 1.0 for r in rows) else 1


def _orientation_report(table, model, rng, n, echo, photons=5e4, bg=20.0, d=-300.0):
    """Unknown orientations: random axes (uniform on the hemisphere), fit_orientation
    against the 7-parameter CRB, and its speed against fit_rois with the true
    orientations on the same ROIs."""
    theta = np.arccos(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * math.pi, n)
    rois, truth = simulate_rois(model.optics, n, theta, phi, d, photons, background=bg,
                                rng=rng, model=model)
    t0 = time.perf_counter()
    fit_rois(table, rois, theta, phi)  # timed: the known-orientation fit
    t_known = time.perf_counter() - t0
    t0 = time.perf_counter()
    res, ambiguous = fit_orientation(table, rois)
    t_free = time.perf_counter() - t0
    crb = crb_table(table, theta, phi, truth.x_nm, truth.y_nm, truth.d_nm, photons, bg,
                    params="xydNb+thetaphi")
    ok = res.status == FitStatus.CONVERGED
    mu_f = np.stack([np.sin(res.theta) * np.cos(res.phi), np.sin(res.theta) * np.sin(res.phi),
                     np.cos(res.theta)], axis=1)
    mu_t = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                     np.cos(theta)], axis=1)
    axis_deg = np.degrees(np.arccos(np.clip(np.abs(np.sum(mu_f * mu_t, axis=1)), 0, 1)))
    rel = [np.std((getattr(res, f"{k}_nm") - getattr(truth, f"{k}_nm"))[ok] / crb[k][ok])
           for k in "xyd"]
    axis_crb = np.degrees(np.median(np.hypot(crb["theta"], np.sin(theta) * crb["phi"])))
    echo(f"\nunknown orientation (fit_orientation, θ and φ free, no orientation given): "
         f"{n} direct-model ROIs at random orientations, N = {photons:.0e}, bg {bg:g} "
         f"photons/px, d = {d:g} nm: precision / 7-parameter CRB x {rel[0]:.2f}, y "
         f"{rel[1]:.2f}, d {rel[2]:.2f}; dipole axis median error {np.median(axis_deg):.1f}° "
         f"(median CRB {axis_crb:.1f}°); "
         f"{ok.mean():.1%} converged, {int(ambiguous.sum())} ambiguous; "
         f"{n / t_free:,.0f} fits/s, {t_known / t_free:.2f}x the known-orientation fit of "
         f"the same ROIs ({n / t_known:,.0f} fits/s)")


def _movie_report(table_path, out, rng, model, echo, n_frames=50, shape=(128, 128),
                  per_frame=8):
    """The movie pipeline on a small direct-model movie with an sCMOS camera."""
    d = out / "movie"
    d.mkdir(exist_ok=True)
    camera = scmos_camera(shape, rng)
    movie, truth = simulate_movie(model.optics, n_frames, shape, per_frame=per_frame,
                                  camera=camera, angle_noise_deg=0.0, rng=rng, model=model)
    files = write_movie_scene(d, movie, truth, camera, noisy_orientations=False)
    locs = d / "movie_locs.h5"
    locs.unlink(missing_ok=True)
    s = localize(files["movie"], table_path, locs, Camera.from_toml(files["camera"]),
                 LocalizeSettings(chunk_frames=10), orientation_path=files["orientations"],
                 progress=False, echo=lambda *_: None)
    cols, meta = read_localizations(locs)
    pix = model.optics.pixel_size_nm
    pairs = match_localizations(truth.frame, truth.x_px * pix, truth.y_px * pix,
                                cols["frame"], cols["x_nm"], cols["y_nm"], 250.0)
    t, c = pairs[:, 0], pairs[:, 1]
    err = np.concatenate([(cols["x_px"][c] - truth.x_px[t]) * pix,
                          (cols["y_px"][c] - truth.y_px[t]) * pix])
    crb = np.concatenate([cols["crb_x_nm"][c], cols["crb_y_nm"][c]])
    tp = len(pairs)
    echo(f"\nmovie pipeline (psflut localize): {n_frames} frames of {shape[0]}x{shape[1]} px, "
         f"{truth.frame.size} dipoles (N 5e4–5e5, d ±400 nm, 100 bg photons/px), sCMOS "
         f"camera maps, orientations from a file: recall {tp / truth.frame.size:.1%}, "
         f"Jaccard {tp / (truth.frame.size + cols['frame'].size - tp):.3f}, lateral RMSE "
         f"{np.sqrt(np.mean(err ** 2)):.2f} nm against an RMS CRB of "
         f"{np.sqrt(np.mean(crb ** 2)):.2f} nm, {s['localizations'] / s['seconds']:,.0f} "
         f"localizations/s")
    png = plot_localizations(cols, meta, d / "movie_locs.png")
    echo(f"files: {locs}, {png}")


def _table_report(spec, model, rng, echo):
    """Compile (or load) the kernels, on a line of their own; build or reuse the default
    table; print its accuracy and speed against the direct model."""
    path = table_path(spec, build=False)
    existed = path.is_file()
    t0 = time.perf_counter()
    table = PSFTable.open(path) if existed else None
    seconds = time.perf_counter() - t0
    # the kernels, on a small table of its own when the default is not built yet
    warm_up_all(table, echo=echo)
    if table is None:
        t0 = time.perf_counter()
        table = open_table(spec, echo=echo)
        seconds = time.perf_counter() - t0
    if table.optics != model.optics:
        raise InputError(f"{path}: a table of other optics than the demo's default")
    v = table.validation
    echo(f"table {path}: {'reused' if existed else 'built'} in {seconds:.1f} s, "
         f"{table.nbytes / 1e6:.1f} MB, {table.layout}")
    if all(k in v for k in (*TOLERANCES, "n", "passed")):
        deriv = max(v[f"deriv_{k}_max_rel"] for k in "xyd")
        crb = max(v[f"crb_{k}_max_dev"] for k in "xyd")
        echo(f"  vs direct model ({v['n']} random configurations): max error "
             f"{v['value_max_rel']:.1e} of the peak, derivatives {deriv:.1e}, CRB {crb:.1e}: "
             f"{'passed' if v['passed'] else 'FAILED'}")
    n = 2000
    lim = table.max_offset_nm(17)
    q = (np.arccos(rng.uniform(-1, 1, n)), rng.uniform(0, 2 * math.pi, n),
         *rng.uniform(-lim, lim, (2, n)), rng.uniform(-500, 500, n))
    t0 = time.perf_counter()
    table.roi(*q, derivatives=True)
    t_table = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    model.roi(*(a[:10] for a in q), oversampling=12, derivatives=True)
    t_direct = (time.perf_counter() - t0) / 10
    echo(f"  17x17 ROI with all derivatives: table {1e6 * t_table:.0f} µs, direct model "
         f"{1e3 * t_direct:.1f} ms (same pixel integration): {t_direct / t_table:.0f}x\n")
    return table, path
