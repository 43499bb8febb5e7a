#!/usr/bin/env python
"""Picasso interoperability check, run by scripts/check_picasso.sh in a venv that has
both Picasso (picassosr) and psflut (not part of the test suite).

1. Simulates a small sCMOS movie (the direct model, as scripts/bench_localize.py does),
   runs ``psflut localize`` on it with every output format and loads each file with
   Picasso's own readers: ``picasso.io.load_locs`` for ``_locs.hdf5`` (with its YAML
   beside it, then alone), ``picasso.io.import_ts`` for the ThunderSTORM CSV; compares
   what Picasso read with the native file.
2. Exports the table as a Picasso spline calibration (``psflut export-spline --format
   picasso``), loads it with ``picasso.io.load_spline_calibration``, fits ROIs simulated
   with psflut's direct model at known x, y, d, N, b with Picasso's spline MLE
   (``picasso.localize.fit_spots_spline`` and ``locs_from_fits_spline``, Picasso's own
   conversion to x, y, z, photons) and prints bias and σ of x, y, z, photons, bg against
   psflut's CRB, beside psflut's own fit of the same ROIs and the mean and RMS difference
   of the two fits. Target: σ/CRB 0.9–1.1 and |bias| <= 0.1 CRB.
"""

import argparse
import math
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

ap = argparse.ArgumentParser(description=__doc__,
                             formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--frames", type=int, default=40, help="movie frames (default 40)")
ap.add_argument("--size", type=int, default=96, help="frame size, px (default 96)")
ap.add_argument("--per-frame", type=int, default=4, help="emitters per frame (default 4)")
ap.add_argument("--n", type=int, default=2000, help="ROIs per spline-fit case (default 2000)")
ap.add_argument("--table", default="default", help="table file or built-in recipe name")
ap.add_argument("--keep", metavar="DIR", help="work in DIR (new or empty) and keep the files")
ap.add_argument("--seed", type=int, default=0)
args = ap.parse_args()

#: Spline-fit cases: theta, phi (rad), d (nm), N (photons), background (photons/px).
CASES = [(math.pi / 3, 0.4, -300.0, 5e5, 1e4),   # the README's example
         (math.pi / 3, 0.4, 200.0, 5e3, 100.0),  # a dim molecule
         (math.pi / 2, 1.0, 450.0, 2e4, 50.0),   # in plane, far from focus
         (0.0, 0.0, 300.0, 2e5, 1e3)]            # axial: the largest resampling error
SIGMA_OVER_CRB = (0.9, 1.1)
#: A bias the CRB cannot see: 0.1 CRB is 4.5 standard errors at 2000 ROIs. (In the axial
#: case psflut's own fit has real biases of ~0.05 CRB in N and bg against the direct model,
#: measured 3.4-3.6 standard errors with 4000 ROIs, which a 3-SE test would flag.)
BIAS_CRB = 0.1


def psflut_cli(*argv):
    """Run the psflut console script of this venv; its stdout (stderr carries the
    progress bars, shown only on failure)."""
    exe = Path(sys.executable).with_name("psflut")
    res = subprocess.run([str(exe), *argv], capture_output=True, text=True)
    if res.returncode != 0:
        sys.exit(f"psflut {argv[0]} failed ({res.returncode}): {res.stdout}{res.stderr}")
    return res.stdout.strip()


def indent(text):
    return "\n".join("    " + line for line in text.splitlines())


def try_load(what, fn):
    """Call a Picasso reader; on failure print what Picasso said and return None."""
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = fn()
        for w in caught:
            print(f"  Picasso warned: {w.message}")
        return result
    except Exception as exc:  # report whatever Picasso raises, one line
        print(f"  {what}: FAILED, Picasso said {type(exc).__name__}: "
              f"{' '.join(str(exc).split())}")
        return None


def movie_files(work, table, ok):
    from picasso import io as pio

    from psflut.io import read_localizations, write_movie_scene
    from psflut.simulate import scmos_camera, simulate_movie

    rng = np.random.default_rng(args.seed)
    shape = (args.size, args.size)
    maps = scmos_camera(shape, rng)
    movie, truth = simulate_movie(table.optics, args.frames, shape, per_frame=args.per_frame,
                                  camera=maps, rng=rng)
    files = write_movie_scene(work, movie, truth, maps)
    out = work / "movie_locs.h5"
    print(f"movie: {args.frames} frames of {args.size} x {args.size} px, "
          f"{truth.frame.size} emitters, sCMOS maps")
    print("$ psflut localize movie.npy --table TABLE --camera camera.toml "
          "--orientation orientations.csv -o movie_locs.h5 --format native,picasso,"
          "thunderstorm")
    print(indent(psflut_cli("localize", str(files["movie"]), "--table", args.table,
                            "--camera", str(files["camera"]), "--orientation",
                            str(files["orientations"]), "-o", str(out),
                            "--format", "native,picasso,thunderstorm")))
    written = sorted(p.name for p in work.iterdir() if p.name.startswith("movie_locs")
                     or p.suffix == ".csv")
    print(f"written: {', '.join(written)}")
    cols, _ = read_localizations(out)
    conv = cols["status"] == 0
    print(f"native movie_locs.h5 (psflut.io.read_localizations): {conv.size} rows, "
          f"{int(conv.sum())} CONVERGED")

    pix = table.optics.pixel_size_nm
    hdf = work / "movie_locs.hdf5"
    print(f"picasso.io.load_locs({hdf.name}) with {hdf.stem}.yaml beside it:")
    loaded = try_load("load_locs", lambda: pio.load_locs(str(hdf)))
    ok["load_locs"] = loaded is not None
    if loaded is not None:
        locs, info = loaded
        print(f"  {len(locs)} localizations, {len(info)} metadata documents, columns: "
              f"{', '.join(locs.columns)}")
        # By default only CONVERGED fits go to Picasso; --picasso-all-rows keeps all.
        sel = (conv if len(locs) == conv.sum() else np.ones(conv.size, bool)
               if len(locs) == conv.size else None)
        if sel is None:
            print(f"  row count differs from the native file ({conv.size} rows, "
                  f"{int(conv.sum())} CONVERGED)")
        else:
            for name, nat in (("x", "x_px"), ("y", "y_px"), ("z", "z_nm"),
                              ("photons", "photons")):
                diff = np.abs(locs[name].to_numpy(float) - cols[nat][sel])
                print(f"  {name}: max |Picasso - native| = {diff.max():.3g}")
        ok["load_locs"] = bool(len(locs) > 0)
    alone = work / "alone"
    alone.mkdir()
    shutil.copy(hdf, alone / hdf.name)
    print(f"picasso.io.load_locs({hdf.name}) alone, without the YAML:")
    loaded = try_load("load_locs", lambda: pio.load_locs(str(alone / hdf.name)))
    ok["load_locs without YAML"] = loaded is not None
    if loaded is not None:
        print(f"  {len(loaded[0])} localizations, {len(loaded[1])} metadata documents")

    csv = work / "movie_locs.csv"
    print(f"picasso.io.import_ts({csv.name}, {pix:g}):")
    loaded = try_load("import_ts", lambda: pio.import_ts(str(csv), pix))
    ok["import_ts"] = loaded is not None
    if loaded is not None:
        ts = loaded[0]
        print(f"  {len(ts)} localizations, columns: {', '.join(ts.columns)}")
        if len(ts) == conv.size:
            # The importer ignores ThunderSTORM's half-pixel origin (docs/localize.md).
            dx = np.abs(ts["x"].to_numpy(float) - 0.5 - cols["x_px"]).max()
            dz = np.abs(ts["z"].to_numpy(float) - cols["z_nm"]).max()
            print(f"  max |x - 0.5 px - native x| = {dx:.3g} px, max |z - native z| = "
                  f"{dz:.3g} nm")


def spline_fits(work, table, ok):
    import pandas as pd
    from picasso import io as pio
    from picasso import localize as ploc

    from psflut.crb import crb_table
    from psflut.fit import fit_rois
    from psflut.simulate import simulate_rois

    pix = table.optics.pixel_size_nm
    rows = []
    for k, (theta, phi, d, n_photons, bg) in enumerate(CASES):
        calib = work / f"case{k}_spline_calib.hdf5"
        line = psflut_cli("export-spline", args.table, "--theta", repr(theta), "--phi",
                          repr(phi), "--format", "picasso", "-o", str(calib))
        if k == 0:
            print("$ psflut export-spline TABLE --theta ... --phi ... --format picasso "
                  "-o NAME_spline_calib.hdf5")
            print(indent(line))
        cal = try_load("load_spline_calibration",
                       lambda: pio.load_spline_calibration(str(calib)))
        ok[f"load_spline_calibration case {k}"] = cal is not None
        if cal is None:
            continue
        if k == 0:
            print(f"picasso.io.load_spline_calibration: model {cal['model']}, coefficients "
                  f"{cal['coefficients'].shape} {cal['coefficients'].dtype}, box {cal['box']}, "
                  f"z_step_nm {cal['z_step_nm']:g}, photon_scale {cal['photon_scale']:.4g}, "
                  f"resampling error {cal['resampling_max_error_rel_peak']:.2e} of the peak")
        box = int(cal["box"])
        rois, truth = simulate_rois(table.optics, args.n, theta, phi, d, n_photons,
                                    background=bg, roi=box, rng=args.seed + k)
        t0 = time.perf_counter()
        fit, loglik, iters, _ = ploc.fit_spots_spline(rois.astype(np.float32), cal, mle=True,
                                                      return_stats=True, use_gpu=False)
        ids = pd.DataFrame({"frame": np.arange(args.n, dtype=np.uint32),
                            "x": np.full(args.n, box // 2), "y": np.full(args.n, box // 2),
                            "net_gradient": np.zeros(args.n, np.float32)})
        locs = ploc.locs_from_fits_spline(ids, fit, box, False, cal, mle=True,
                                          log_likelihood=loglik, iterations=iters)
        t_pic = time.perf_counter() - t0
        locs = locs.sort_values("frame")
        centre = (box - 1) / 2
        est = {"x": (locs["x"].to_numpy(float) - centre) * pix,
               "y": (locs["y"].to_numpy(float) - centre) * pix,
               "z": locs["z"].to_numpy(float), "photons": locs["photons"].to_numpy(float),
               "bg": locs["bg"].to_numpy(float)}
        res = fit_rois(table, rois, theta, phi)
        mine = {"x": res.x_nm, "y": res.y_nm, "z": res.d_nm, "photons": res.photons,
                "bg": res.background}
        true = {"x": truth.x_nm, "y": truth.y_nm, "z": truth.d_nm, "photons": truth.photons,
                "bg": truth.background}
        crb = crb_table(table, theta, phi, truth.x_nm, truth.y_nm, truth.d_nm,
                        truth.photons, truth.background, roi=box, params="xydNb")
        keys = {"x": "x", "y": "y", "z": "d", "photons": "photons", "bg": "background"}
        good = np.all([np.isfinite(v) for v in est.values()], axis=0)
        print(f"\ncase {k}: theta {theta:.4g}, phi {phi:.4g} rad, d {d:g} nm, N {n_photons:g}, "
              f"bg {bg:g} /px, {args.n} ROIs of {box} px; Picasso spline MLE {t_pic:.1f} s "
              f"(median {np.median(iters):.0f} iterations), {int((~good).sum())} non-finite; "
              f"resampling error {cal['resampling_max_error_rel_peak']:.1e} of the peak")
        print(f"  {'':8s} {'CRB':>9s} {'bias':>10s} {'±SE':>8s} {'bias/CRB':>8s} "
              f"{'σ/CRB':>6s} | {'psflut: bias/CRB':>16s} {'σ/CRB':>6s} | "
              f"{'P-p: mean/CRB':>13s} {'RMS/CRB':>7s}")
        for name in est:
            c = float(np.sqrt(np.mean(crb[keys[name]] ** 2)))
            e = est[name][good] - true[name][good]
            m = mine[name] - true[name]
            both = est[name][good] - mine[name][good]
            se = e.std() / math.sqrt(e.size)
            rows.append((k, name, e.std() / c, e.mean() / c))
            print(f"  {name:8s} {c:9.4g} {e.mean():+10.3g} {se:8.3g} {e.mean() / c:+8.3f} "
                  f"{e.std() / c:6.3f} | {m.mean() / c:+16.3f} {m.std() / c:6.3f} | "
                  f"{both.mean() / c:+13.3f} {np.sqrt(np.mean(both ** 2)) / c:7.3f}")
        lp = np.median(locs["lpx"].to_numpy(float)[good]) * pix
        print(f"  Picasso's own CRLB lpx: median {lp:.4g} nm (psflut CRB x "
              f"{float(np.sqrt(np.mean(crb['x'] ** 2))):.4g} nm)")
    inside = [SIGMA_OVER_CRB[0] <= r <= SIGMA_OVER_CRB[1] for _, _, r, _ in rows]
    unbiased = [abs(b) <= BIAS_CRB for _, _, _, b in rows]
    ok["spline fit σ/CRB in 0.9–1.1"] = bool(rows) and all(inside)
    ok[f"spline fit |bias| <= {BIAS_CRB:g} CRB"] = bool(rows) and all(unbiased)
    for (k, name, r, b), i, u in zip(rows, inside, unbiased):
        if not (i and u):
            print(f"  case {k} {name}: σ/CRB {r:.3f}, bias {b:+.3f} CRB")


def main():
    import picasso

    import psflut
    from psflut.table import PSFTable, table_path

    print(f"Picasso {picasso.__version__}, psflut {psflut.__version__}, "
          f"Python {sys.version.split()[0]}")
    args.table = str(table_path(args.table, progress=False))
    table = PSFTable.open(args.table)
    print(f"table: {args.table}")
    ok = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.keep) if args.keep else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        if any(work.iterdir()):
            sys.exit(f"--keep {work}: not empty; give a new or empty folder")
        print("\n== localization files ==")
        movie_files(work, table, ok)
        print("\n== spline calibration and Picasso's spline MLE ==")
        spline_fits(work, table, ok)
    print("\n== summary ==")
    for what, good in ok.items():
        print(f"  {'ok  ' if good else 'FAIL'} {what}")
    return 0 if all(ok.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
