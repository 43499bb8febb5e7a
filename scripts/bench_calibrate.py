#!/usr/bin/env python
"""Calibration accuracy and speed on simulated bead stacks (docs/calibration.md).

For each seed: random aberrations of 0.02–0.3 rad (random signs) on Z5–Z15, a
128 × 128 × 31 stack of beads (direct model, isotropic emitters, 10⁵ photons per bead
and plane, 10 background photons per pixel, an sCMOS camera, planes 50 nm apart), then
``calibrate_stack`` from the nominal recipe. Prints each coefficient's error against
max(0.01 rad, 3 standard errors), the RMS error and the time. ``--end-to-end`` then
fits fixed dipoles simulated with the true aberrations (θ = 1.0, φ = 2.4 rad,
d = −180 nm, N = 2·10⁵) with a table built from the calibrated recipe and with one from
the nominal recipe, and prints x, y, d bias and σ in CRB units.

``--in-situ`` calibrates from molecules instead (docs/calibration.md, "In situ"): the
nominal recipe plus random aberrations of 0.02–0.15 rad (random signs) on Z5–Z15, a movie
of ``--molecules`` isolated fixed dipoles (random orientations, d uniform ±400 nm, N
log-uniform 5·10⁴–2·10⁵, background 20 photons per pixel, 128 × 128 frames), then the
whole ``psflut calibrate --in-situ`` job from the nominal recipe: its localization time,
the joint fit's time, each coefficient's error and the end-to-end fits above.

    python scripts/bench_calibrate.py [--seeds 3] [--optics air|oil] [--end-to-end]
    python scripts/bench_calibrate.py --in-situ [--molecules 1350] [--optics air|oil]
"""

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from psflut import OpticalSystem, build_table
from psflut.calibrate import DEFAULT_NOLL, calibrate_stack
from psflut.fit import fit_rois
from psflut.recipe import Recipe, TableConfig
from psflut.simulate import scmos_camera, simulate_bead_stack, simulate_movie, simulate_rois
from psflut.status import FitStatus

NOMINAL = {"air": OpticalSystem(),
           "oil": OpticalSystem(na=1.45, n_immersion=1.518, wavelength_nm=670.0,
                                pixel_size_nm=100.0, zernike={6: 0.5})}
#: The in-situ job's base recipe per optics: the built-in default (its cached table), or
#: the oil system with a table for ±500 nm (molecules at ±400 nm).
IN_SITU_TABLE = TableConfig(defocus_min_nm=-500.0, defocus_max_nm=500.0)


def random_aberrations(rng):
    return {j: float(rng.choice([-1.0, 1.0]) * rng.uniform(0.02, 0.3)) for j in DEFAULT_NOLL}


def calibrate_once(nominal, seed, beads):
    rng = np.random.default_rng(seed)
    true = random_aberrations(rng)
    cam = scmos_camera((128, 128), rng=seed + 100)
    stack, truth = simulate_bead_stack(nominal.replace(zernike=true), beads, (128, 128),
                                       camera=cam, rng=seed + 200)
    t0 = time.perf_counter()
    res = calibrate_stack(cam.photons(stack), cam.read_variance_photons2, nominal,
                          truth.defocus_nm)
    seconds = time.perf_counter() - t0
    err = res.coefficients - np.array([true[j] for j in res.noll])
    ok = np.abs(err) <= np.maximum(0.01, 3 * res.standard_errors)
    return true, res, err, ok, seconds


def end_to_end(nominal, true, res, n=400):
    truth_optics = nominal.replace(zernike=true)
    calibrated = nominal.replace(zernike=res.zernike(nominal.zernike))
    table_cfg = TableConfig(defocus_min_nm=-400.0, defocus_max_nm=400.0)
    rois, gt = simulate_rois(truth_optics, n, 1.0, 2.4, -180.0, 2e5, background=100.0, rng=9)
    rows = []
    for label, optics in (("calibrated recipe", calibrated), ("nominal recipe", nominal)):
        table = build_table(Recipe(optics, table_cfg), progress=False)
        fit = fit_rois(table, rois, 1.0, 2.4, params="xydNb")
        ok = fit.status == FitStatus.CONVERGED
        row = {"table": label, "converged": float(ok.mean())}
        for key, t in (("x", gt.x_nm), ("y", gt.y_nm), ("d", gt.d_nm)):
            e = getattr(fit, f"{key}_nm")[ok] - t[ok]
            crb = float(np.median(fit.crb[key][ok]))
            row[key] = (float(e.mean()), float(e.mean() / crb), float(e.std() / crb), crb)
        rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="stacks (default 3)")
    ap.add_argument("--beads", type=int, default=6, help="beads per stack (default 6)")
    ap.add_argument("--optics", choices=tuple(NOMINAL), default="air",
                    help="air: the NA 0.7 default; oil: NA 1.45 on water")
    ap.add_argument("--end-to-end", action="store_true",
                    help="fit fixed dipoles with calibrated and nominal tables (first seed)")
    ap.add_argument("--in-situ", action="store_true",
                    help="calibrate from a movie of molecules instead of bead stacks")
    ap.add_argument("--molecules", type=int, default=1350,
                    help="--in-situ: molecules in the movie (default 1350)")
    args = ap.parse_args()
    nominal = NOMINAL[args.optics]
    if args.in_situ:
        in_situ(nominal, args)
        return
    print(f"optics {args.optics}: NA {nominal.na}, pupil {nominal.pupil_samples}; "
          f"{args.beads} beads, 128 x 128 x 31")
    first = None
    for seed in range(args.seeds):
        true, res, err, ok, seconds = calibrate_once(nominal, seed, args.beads)
        first = first or (true, res)
        worst = np.max(np.abs(err) / np.maximum(0.01, 3 * res.standard_errors))
        print(f"seed {seed}: {len(res.beads)} beads, {seconds:.1f} s, {res.iterations} "
              f"iterations, RMS error "
              f"{math.sqrt(np.mean(err ** 2)):.4f} rad, max |error| {np.max(np.abs(err)):.4f} "
              f"rad, max |error| / max(0.01, 3 SE) {worst:.2f}, "
              f"{int(ok.sum())}/{ok.size} within; SE {res.standard_errors.min():.4f}–"
              f"{res.standard_errors.max():.4f} rad", flush=True)
    if args.end_to_end:
        print_end_to_end(nominal, *first)


def in_situ(nominal, args):
    """The in-situ job on simulated movies, one per seed; end-to-end fits for the first."""
    from psflut.insitu_job import run_in_situ_calibration

    print(f"optics {args.optics}: NA {nominal.na}, pupil {nominal.pupil_samples}; "
          f"{args.molecules} molecules, 128 x 128 frames, 8 per frame")
    first = None
    with tempfile.TemporaryDirectory(prefix="bench-insitu-") as tmp:
        tmp = Path(tmp)
        recipe = "default"
        if args.optics != "air":
            recipe = tmp / "base.toml"
            recipe.write_text(Recipe(nominal, IN_SITU_TABLE).to_toml_text())
        for seed in range(args.seeds):
            rng = np.random.default_rng(seed)
            true = dict(nominal.zernike)
            for j in DEFAULT_NOLL:
                true[j] = true.get(j, 0.0) + float(rng.choice([-1.0, 1.0])
                                                   * rng.uniform(0.02, 0.15))
            movie, truth = simulate_movie(nominal.replace(zernike=true),
                                          math.ceil(args.molecules / 8), (128, 128),
                                          per_frame=8, photons=(5e4, 2e5), background=20.0,
                                          patch=25, rng=seed + 300)
            np.save(tmp / f"movie{seed}.npy", movie)
            out = run_in_situ_calibration(tmp / f"movie{seed}.npy", recipe,
                                          tmp / f"cal{seed}.toml", progress=False,
                                          echo=lambda *a: None)
            res = out["result"]
            err = res.coefficients - np.array([true[j] for j in res.noll])
            first = first or (true, res)
            rms_pert = math.sqrt(np.mean([(true[j] - nominal.zernike.get(j, 0.0)) ** 2
                                          for j in res.noll]))
            print(f"seed {seed}: {truth.frame.size} molecules simulated, {res.p_values.size} "
                  f"used ({out['outliers']} dropped at p < 1e-6); localize "
                  f"{out['localize_seconds']:.1f} s, joint fit {out['seconds']:.1f} s "
                  f"({res.iterations} iterations); unmodelled by the nominal recipe "
                  f"{rms_pert:.3f} rad RMS per coefficient; RMS error "
                  f"{math.sqrt(np.mean(err ** 2)):.4f} rad, max |error| "
                  f"{np.max(np.abs(err)):.4f} rad (Z{res.noll[int(np.argmax(np.abs(err)))]}); "
                  f"SE {res.standard_errors.min():.4f}–{res.standard_errors.max():.4f} rad; "
                  f"molecules p < 1e-3: {np.mean(res.p_values_start < 1e-3):.0%} nominal, "
                  f"{np.mean(res.p_values < 1e-3):.1%} calibrated", flush=True)
    if args.end_to_end:
        print_end_to_end(nominal, *first)


def print_end_to_end(nominal, true, res):
    print("| table | x bias (nm, /CRB) | y bias | d bias | σ/CRB x, y, d |")
    print("|---|---|---|---|---|")
    for row in end_to_end(nominal, true, res):
        cells = [f"{row[k][0]:+.2f} ({row[k][1]:+.2f})" for k in "xyd"]
        sig = ", ".join(f"{row[k][2]:.2f}" for k in "xyd")
        print(f"| {row['table']} | " + " | ".join(cells) + f" | {sig} |", flush=True)


if __name__ == "__main__":
    main()
