#!/usr/bin/env python
"""End-to-end check and throughput of ``psflut localize``, JSON on stdout.

Simulates a movie with the direct model (9 sub-samples): ``--frames`` frames of 256 x 256
pixels, ~20 isolated fixed dipoles per frame at random positions and orientations
(uniform on the hemisphere), defocus in [−400, 400] nm, N = 5·10⁴ … 5·10⁵ (log-uniform),
100 background photons per pixel, an sCMOS camera with per-pixel offset / gain /
variance maps; the pipeline gets the orientations with 2° noise (``--angle-noise``).
Reports detection recall, precision and Jaccard at 250 nm matching (EPFL 2016 rules),
lateral and axial RMSE against the RMS of the CRBs (and the lateral RMSE against the
value predicted with the orientation error: CRB plus the first-order shift an
orientation error of σ causes), and localizations per second. A
warm-up run on the first chunk compiles the kernels first; the one-time compilation is
timed apart, in a fresh process with the kernel cache off (``compile_s``) and one that
loads it (``cache_load_s``). In-process (2 threads); ``--workers N`` also times a local
Dask cluster of N workers when Dask is installed.

``--fit-orientation`` (``--fit-mobility``) runs the pipeline with the orientation (and γ)
fitted instead of read from the orientation file (``xydNb+thetaphi``, the moment start),
and reports the fitted axes' error against the truth as well.

When Picasso (PyPI ``picassosr``) is importable (``scripts/check_picasso.sh`` makes a venv
with both), its ``identify`` + ``gausslq`` fit with its defaults (box 7, minimum net
gradient 5000, the movie's mean camera baseline and sensitivity) runs on the same movie
in the same process, after psflut, and the ratio is reported.

``--rss-frames N`` also runs ``psflut localize`` in a child process on an N-frame movie
(the simulated frames' central 64 x 64 pixels, repeated) and reports its peak resident
memory: the pipeline's memory is bounded by the chunk, not by the movie.
"""

import argparse
import dataclasses
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from psflut.camera import Camera
from psflut.io import read_localizations, write_movie_scene
from psflut.localize import (LocalizeSettings, dask_executor, localize,
                             match_localizations, process_chunk)
from psflut.simulate import MovieTruth, scmos_camera, simulate_movie
from psflut.table import PSFTable, table_path

ap = argparse.ArgumentParser(description=__doc__,
                             formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--frames", type=int, default=1000)
ap.add_argument("--per-frame", type=int, default=20)
ap.add_argument("--angle-noise", type=float, default=2.0, help="degrees (default 2)")
ap.add_argument("--workers", type=int, default=0, help="also time a local Dask cluster")
ap.add_argument("--table", default="default")
ap.add_argument("--seed", type=int, default=0)
ap.add_argument("--scene-cache", metavar="DIR", help="keep the simulated movie in DIR and "
                "reuse it in later runs with the same arguments (the camera maps are "
                "re-drawn from the seed)")
ap.add_argument("--skip-compile-time", action="store_true",
                help="do not time the compilation (a minute in a fresh process)")
ap.add_argument("--fit-orientation", action="store_true",
                help="fit θ, φ (no orientation file)")
ap.add_argument("--fit-mobility", action="store_true", help="fit θ, φ and γ")
ap.add_argument("--rss-frames", type=int, default=0,
                help="also measure peak memory on a movie of this many frames")
args = ap.parse_args()

WARM_UP = """
import sys, time
t0 = time.perf_counter()
from psflut.camera import Camera
from psflut.localize import LocalizeSettings, process_chunk
process_chunk(sys.argv[1], sys.argv[2], Camera.from_toml(sys.argv[3]), LocalizeSettings(),
              0, 2, sys.argv[4])
print(time.perf_counter() - t0)
"""


def first_call_seconds(files, cache: bool) -> float:
    """Seconds from import to the end of a 2-frame chunk in a fresh process."""
    env = dict(os.environ, PSFLUT_NO_KERNEL_CACHE="0" if cache else "1")
    out = subprocess.run([sys.executable, "-c", WARM_UP, str(files["movie"]), args.table,
                          str(files["camera"]), str(files["orientations"])], env=env,
                         check=True, capture_output=True, text=True)
    return float(out.stdout.split()[-1])


def picasso_throughput(movie_path, maps):
    """Picasso's identify + gausslq fit on the movie (its defaults), or None."""
    try:
        from picasso import localize as plz
    except ImportError:
        return None
    movie = np.load(movie_path, mmap_mode="r")
    camera = {"Baseline": float(np.mean(maps.offset_adu)),
              "Sensitivity": float(1.0 / np.mean(maps.adu_per_photon)), "Gain": 1.0,
              "Qe": 1.0, "Pixelsize": 108}
    box, ng = 7, 5000

    def run(m):
        ids = plz.identify(m, ng, box, return_info=False)
        locs, _ = plz.fit(m, camera_info=camera, identifications=ids, box=box)
        return len(locs)
    run(movie[:20])  # warm-up (a slice of the memory map: Picasso fits only those)
    t0 = time.perf_counter()
    n = run(movie)
    wall = time.perf_counter() - t0
    return {"localizations": n, "wall_s": round(wall, 1),
            "localizations_per_s": round(n / wall)}


def peak_rss(files, n_frames, tmp):
    """Peak resident memory (MB) of ``psflut localize`` on an n_frames movie."""
    src = np.load(files["movie"], mmap_mode="r")
    h, w = src.shape[1:]
    crop = np.ascontiguousarray(src[:, h // 2 - 32:h // 2 + 32, w // 2 - 32:w // 2 + 32])
    path = Path(tmp) / "long.npy"
    out = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32,
                                    shape=(n_frames, 64, 64))
    for a in range(0, n_frames, crop.shape[0]):
        b = min(n_frames, a + crop.shape[0])
        out[a:b] = crop[:b - a]
    out.flush()
    del out
    for k in ("offset", "variance", "adu_per_electron"):  # the maps' central 64 x 64
        m = np.load(Path(files["camera"]).parent / f"{k}.npy")
        np.save(Path(tmp) / f"long_{k}.npy",
                m[h // 2 - 32:h // 2 + 32, w // 2 - 32:w // 2 + 32])
    cam = Path(tmp) / "long.toml"
    cam.write_text('[camera]\noffset = "long_offset.npy"\nvariance = "long_variance.npy"\n'
                   'adu_per_electron = "long_adu_per_electron.npy"\n')
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "psflut.cli", "localize", str(path),
                             "--table", args.table, "--camera", str(cam), "--theta", "1.0",
                             "--phi", "0.5", "-o", str(Path(tmp) / "long.h5")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    # The child's own high-water mark (VmHWM), read while it runs: getrusage would
    # report this process's size at the fork when that is larger.
    hwm_kb = 0
    while proc.poll() is None:
        try:
            with open(f"/proc/{proc.pid}/status") as fh:
                for line in fh:
                    if line.startswith("VmHWM:"):
                        hwm_kb = max(hwm_kb, int(line.split()[1]))
        except OSError:
            pass
        time.sleep(0.1)
    if proc.returncode:
        raise SystemExit(f"psflut localize on the long movie failed ({proc.returncode})")
    return {"frames": n_frames, "frame_shape": [64, 64],
            "movie_mb": round(path.stat().st_size / 2 ** 20),
            "wall_s": round(time.perf_counter() - t0, 1),
            "peak_rss_mb": round(hwm_kb / 1024)}


def predicted_lateral_rmse(table, truth, idx, background, sigma_deg):
    """RMS over emitters of the lateral error a bias-free ML fit is expected to have when
    the orientation it is given is off by Normal(0, σ) in θ and φ: the CRB plus the
    first-order shift of the estimate, δξ = F⁻¹ Jᵀ W (∂μ/∂θ δθ + ∂μ/∂φ δφ), for the
    ``xydNb`` parameters at the true values (the camera's read noise is ignored here)."""
    sig = np.radians(sigma_deg)
    pix = table.optics.pixel_size_nm
    cx, cy = np.rint(truth.x_px[idx]), np.rint(truth.y_px[idx])
    img, g = table.roi(truth.theta[idx], truth.phi[idx], (truth.x_px[idx] - cx) * pix,
                       (truth.y_px[idx] - cy) * pix, truth.d_nm[idx], derivatives=True)
    n = truth.photons[idx][:, None, None]
    mu = n * img + background
    jac = np.stack([n * g["x"], n * g["y"], n * g["d"], img, np.ones_like(img)], axis=1)
    jac = jac.reshape(len(idx), 5, -1)
    w = 1.0 / mu.reshape(len(idx), -1)
    fisher = np.einsum("nip,np,njp->nij", jac, w, jac)
    cov = np.linalg.inv(fisher)
    var = cov[:, 0, 0] + cov[:, 1, 1]
    for key in ("theta", "phi"):
        dmu = (n * g[key]).reshape(len(idx), -1)
        shift = np.einsum("nij,njp,np,np->ni", cov, jac, w, dmu)
        var = var + (shift[:, 0] ** 2 + shift[:, 1] ** 2) * sig ** 2
    return float(np.sqrt(np.mean(var / 2)))


def main():
    args.table = str(table_path(args.table, progress=False))
    table = PSFTable.open(args.table)
    pix = table.optics.pixel_size_nm
    rng = np.random.default_rng(args.seed)
    shape = (256, 256)
    maps = scmos_camera(shape, rng)
    t0 = time.perf_counter()
    key = f"f{args.frames}-p{args.per_frame}-a{args.angle_noise}-s{args.seed}"
    cached = Path(args.scene_cache) / f"scene-{key}.npz" if args.scene_cache else None
    if cached is not None and cached.exists():
        with np.load(cached) as z:
            movie = z["movie"]
            truth = MovieTruth(**{f.name: z[f.name] for f in dataclasses.fields(MovieTruth)})
    else:
        movie, truth = simulate_movie(table.optics, args.frames, shape,
                                      per_frame=args.per_frame, camera=maps,
                                      angle_noise_deg=args.angle_noise, rng=rng)
        if cached is not None:
            cached.parent.mkdir(parents=True, exist_ok=True)
            np.savez(cached, movie=np.asarray(movie, np.float32),
                     **dataclasses.asdict(truth))
    t_sim = time.perf_counter() - t0
    out = {"frames": args.frames, "emitters": int(truth.frame.size),
           "simulate_s": round(t_sim, 1)}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        files = write_movie_scene(d, movie, truth, maps)
        del movie
        cam = Camera.from_toml(files["camera"])
        fitted = args.fit_orientation or args.fit_mobility
        params = ("xydNb+thetaphi+gamma" if args.fit_mobility
                  else "xydNb+thetaphi" if fitted else "xydNb")
        settings = LocalizeSettings(chunk_frames=100, params=params)
        orientations = None if fitted else files["orientations"]
        out["params"] = params
        single = dataclasses.replace(settings, multi_emitter=False)
        runs = {"in_process": (None, settings), "in_process_single_emitter": (None, single)}
        if args.workers:
            runs[f"dask_{args.workers}_workers"] = (args.workers, settings)
        walls = {}
        for name, (workers, settings) in runs.items():
            ex, close = dask_executor(workers) if workers else (None, None)
            try:
                # warm-up: compile the kernels on two frames
                process_chunk(str(files["movie"]), args.table, cam, settings, 0, 2,
                              None if orientations is None else str(orientations))
                t0 = time.perf_counter()
                summary = localize(files["movie"], args.table, d / f"{name}.h5", cam,
                                   settings, orientation_path=orientations, executor=ex,
                                   progress=True, echo=lambda *_: None)
                wall = time.perf_counter() - t0
                walls[name] = wall
                if name == "in_process":
                    summary_multi = summary
            finally:
                if close:
                    close()
            cols, _ = read_localizations(d / f"{name}.h5")
            pairs = match_localizations(truth.frame, truth.x_px * pix, truth.y_px * pix,
                                        cols["frame"], cols["x_nm"], cols["y_nm"], 250.0)
            tp = len(pairs)
            t, c = pairs[:, 0], pairs[:, 1]
            lat = np.concatenate([(cols["x_px"][c] - truth.x_px[t]) * pix,
                                  (cols["y_px"][c] - truth.y_px[t]) * pix])
            crb = np.concatenate([cols["crb_x_nm"][c], cols["crb_y_nm"][c]])
            out[name] = {
                "recall": tp / truth.frame.size, "precision": tp / max(cols["frame"].size, 1),
                "jaccard": tp / (truth.frame.size + cols["frame"].size - tp),
                "rmse_lateral_nm": float(np.sqrt(np.mean(lat ** 2))),
                "rms_crb_lateral_nm": float(np.sqrt(np.mean(crb ** 2))),
                "rmse_axial_nm": float(np.sqrt(np.mean((cols["z_nm"][c] - truth.d_nm[t])
                                                       ** 2))),
                "rms_crb_axial_nm": float(np.sqrt(np.mean(cols["crb_z_nm"][c] ** 2))),
                "fits": summary["fits"], "wall_s": round(wall, 1),
                "counts": {k: summary[k] for k in ("candidates", "dropped_border",
                                                   "dropped_close", "no_orientation",
                                                   "refitted")},
                "localizations_per_s": round(cols["frame"].size / wall)}
            out[name]["rmse_over_crb_lateral"] = (out[name]["rmse_lateral_nm"]
                                                  / out[name]["rms_crb_lateral_nm"])
            if fitted:  # the CRBs are the fitted orientation's own; the axes against the truth
                mu = [np.stack([np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), np.cos(a)], 1)
                      for a, b in ((cols["theta"][c], cols["phi"][c]),
                                   (truth.theta[t], truth.phi[t]))]
                ang = np.degrees(np.arccos(np.clip(np.abs(np.sum(mu[0] * mu[1], 1)), 0, 1)))
                out[name]["axis_error_deg_median"] = float(np.median(ang))
                out[name]["axis_error_deg_p99"] = float(np.percentile(ang, 99))
                out[name]["ambiguous"] = int(cols["ambiguous"].sum())
                continue
            pred = predicted_lateral_rmse(table, truth, t, 100.0, args.angle_noise)
            out[name]["predicted_lateral_rmse_nm"] = pred
            out[name]["rmse_over_predicted_lateral"] = out[name]["rmse_lateral_nm"] / pred
        one, other = (read_localizations(d / f"{k}.h5")[0]
                      for k in ("in_process", "in_process_single_emitter"))
        # the localizations both pipelines give bit for bit (every column but group_size)
        rows = [set(zip(*(c[k].tolist() for k in sorted(other) if k != "group_size")))
                for c in (one, other)]
        out["single_emitter"] = {"identical": len(rows[0] & rows[1]),
                                 "only_multi_emitter": len(rows[0] - rows[1]),
                                 "only_single_emitter": len(rows[1] - rows[0]),
                                 "added": summary_multi.get("added", 0),
                                 "grouped": summary_multi.get("grouped", 0)}
        out["multi_over_single_emitter_time"] = round(
            walls["in_process"] / walls["in_process_single_emitter"], 3)
        if not args.skip_compile_time:
            out["compile_s"] = round(first_call_seconds(files, cache=False), 1)
            out["cache_load_s"] = round(first_call_seconds(files, cache=True), 1)
        pic = picasso_throughput(files["movie"], maps)
        if pic is not None:
            out["picasso_identify_gausslq"] = pic
            out["ratio_to_picasso"] = round(out["in_process"]["localizations_per_s"]
                                            / pic["localizations_per_s"], 2)
        out["peak_rss_mb_this_process"] = round(
            resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
        if args.rss_frames:
            out["long_movie"] = peak_rss(files, args.rss_frames, d)
    json.dump(out, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
