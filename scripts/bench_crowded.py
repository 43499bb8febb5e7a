#!/usr/bin/env python
"""Crowded fields: detection and precision of ``psflut localize`` against emitter density.

Simulates, per density, a movie of 96 x 96 pixel frames (108 nm pixels, the default
optics) of fixed dipoles at uniformly random positions (no minimum separation: their
PSFs overlap as they would), random orientations (uniform on the hemisphere) given to
the pipeline exactly in an orientation file (or fitted, ``--fit-orientation``), defocus
uniform in ±350 nm, N 3·10⁴ … 1.5·10⁵ photons (log-uniform), 20 background photons per
pixel and an sCMOS camera; about ``--emitters`` emitters per density. Localizations are
matched to the truth within 250 nm (EPFL 2016 rules, as in the SMLM challenge).

Per density and pipeline: Jaccard, recall, precision, lateral RMSE against the RMS of
the reported CRBs, the fraction of fits with p < 10⁻³ and the figures of the fits with
p ≥ 10⁻³ alone, the counts the pipeline dropped (close pairs, border), and
localizations per second (after a warm-up run, which compiles or loads the kernels).

The pipelines are listed in ``PIPELINES``, run on the same movies in the same process:
the single-emitter pipeline (``--single-emitter``: a ROI per candidate; candidates closer
than the minimum separation are dropped as a close pair) and the default multi-emitter
pipeline (overlapping ROIs fitted together, an emitter added where a poor fit's residual
asks for it).

    python scripts/bench_crowded.py [--densities 0.02,0.05,0.15,0.3,0.5] [--emitters 500]
                                    [--fit-orientation] [--seed 0] [--markdown]

Prints JSON (and, with ``--markdown``, the table as in docs/localize.md).
"""

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from psflut.camera import Camera
from psflut.io import read_localizations, write_movie_scene
from psflut.localize import LocalizeSettings, localize, match_localizations, process_chunk
from psflut.simulate import scmos_camera, simulate_movie
from psflut.status import FitStatus
from psflut.table import PSFTable, table_path

SHAPE = (96, 96)
#: Each PSF is rendered on this many pixels square (cut off at the frame's edge): a
#: PSF's light reaches its neighbours' ROIs from ~2 µm away.
PATCH_PX = 49
#: Emitters lie at least this far from the frame's edge, px (inside the ROI margin).
MARGIN_PX = 9
MATCH_NM = 250.0
POOR_P = 1e-3

#: name -> LocalizeSettings keyword arguments (beside chunk_frames and params).
PIPELINES = {"single-emitter": {"multi_emitter": False}, "multi-emitter": {}}


def scene(optics, density_per_um2, n_emitters, rng):
    """A movie with about ``n_emitters`` emitters at ``density_per_um2``, its truth and
    camera maps."""
    area_um2 = SHAPE[0] * SHAPE[1] * (optics.pixel_size_nm / 1e3) ** 2
    per_frame = max(1, round(density_per_um2 * area_um2))
    frames = math.ceil(n_emitters / per_frame)
    maps = scmos_camera(SHAPE, rng)
    movie, truth = simulate_movie(optics, frames, SHAPE, per_frame=per_frame,
                                  photons=(3e4, 1.5e5), d_range_nm=(-350.0, 350.0),
                                  background=20.0, angle_noise_deg=0.0, camera=maps,
                                  min_separation_px=1e-6, patch=PATCH_PX,
                                  margin_px=MARGIN_PX, rng=rng)
    return movie, truth, maps, per_frame


def figures(cols, truth, pix, keep=None):
    """Detection and lateral precision of the localizations ``keep`` (default all)."""
    keep = np.ones(cols["frame"].size, bool) if keep is None else keep
    idx = np.flatnonzero(keep)
    pairs = match_localizations(truth.frame, truth.x_px * pix, truth.y_px * pix,
                                cols["frame"][idx], cols["x_nm"][idx], cols["y_nm"][idx],
                                MATCH_NM)
    tp = len(pairs)
    t, c = pairs[:, 0], idx[pairs[:, 1]]
    lat = np.concatenate([(cols["x_px"][c] - truth.x_px[t]) * pix,
                          (cols["y_px"][c] - truth.y_px[t]) * pix])
    crb = np.concatenate([cols["crb_x_nm"][c], cols["crb_y_nm"][c]])
    n_loc = idx.size
    return {"jaccard": tp / (truth.frame.size + n_loc - tp), "recall": tp / truth.frame.size,
            "precision": tp / max(n_loc, 1),
            "rmse_lateral_nm": float(np.sqrt(np.mean(lat ** 2))) if tp else math.nan,
            "rms_crb_lateral_nm": float(np.sqrt(np.mean(crb ** 2))) if tp else math.nan}


def run_pipeline(files, table, settings, orientations, out):
    cam = Camera.from_toml(files["camera"])
    process_chunk(str(files["movie"]), str(table.path), cam, settings, 0, 2,  # warm-up
                  None if orientations is None else str(orientations))
    t0 = time.perf_counter()
    summary = localize(files["movie"], table.path, out, cam, settings,
                       orientation_path=orientations, progress=False, echo=lambda *_: None)
    wall = time.perf_counter() - t0
    return read_localizations(out)[0], summary, wall


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--table", default="paper-na07-astig75-roi41",
                   help="table file or built-in recipe name (default: the paper's optics in a "
                   "table 41 px wide, whose PSFs cover their neighbours' ROIs)")
    p.add_argument("--roi", type=int, default=17, help="ROI size, px")
    p.add_argument("--densities", default="0.02,0.05,0.15,0.3,0.5",
                   help="emitters per µm², comma-separated")
    p.add_argument("--emitters", type=int, default=500, help="emitters per density")
    p.add_argument("--fit-orientation", action="store_true",
                   help="fit θ, φ instead of reading them from the orientation file")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--markdown", action="store_true", help="also print a Markdown table")
    args = p.parse_args()
    table = PSFTable.open(table_path(args.table, progress=False))
    pix = table.optics.pixel_size_nm
    params = "xydNb+thetaphi" if args.fit_orientation else "xydNb"
    rows = []
    for k, density in enumerate(float(v) for v in args.densities.split(",")):
        rng = np.random.default_rng([args.seed, k])
        movie, truth, maps, per_frame = scene(table.optics, density, args.emitters, rng)
        with tempfile.TemporaryDirectory() as tmp:
            files = write_movie_scene(Path(tmp), movie, truth, maps, noisy_orientations=False)
            orientations = None if args.fit_orientation else files["orientations"]
            for name, extra in PIPELINES.items():
                settings = LocalizeSettings(chunk_frames=50, params=params, roi=args.roi,
                                            **extra)
                cols, summary, wall = run_pipeline(files, table, settings, orientations,
                                                   Path(tmp) / f"{name}.h5")
                good = (cols["p_value"] >= POOR_P) & (cols["status"] == FitStatus.CONVERGED)
                rows.append({
                    "density_per_um2": density, "per_frame": per_frame,
                    "emitters": int(truth.frame.size), "pipeline": name, "params": params,
                    **figures(cols, truth, pix),
                    "poor_fraction": float(np.mean(cols["p_value"] < POOR_P))
                    if cols["frame"].size else 0.0,
                    "p_ge_1e-3": figures(cols, truth, pix, good),
                    "dropped_close": summary["dropped_close"],
                    "dropped_border": summary["dropped_border"],
                    "grouped": summary.get("grouped", 0), "added": summary.get("added", 0),
                    "localizations_per_s": round(cols["frame"].size / wall)})
    json.dump(rows, sys.stdout, indent=1)
    print()
    if args.markdown:
        print("| density | per frame | pipeline | Jaccard | lateral RMSE | RMS CRB | "
              "p < 1e-3 | Jaccard, p ≥ 1e-3 | RMSE, p ≥ 1e-3 | loc/s |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            g = r["p_ge_1e-3"]
            print(f"| {r['density_per_um2']:g} /µm² | {r['per_frame']} | {r['pipeline']} | "
                  f"{r['jaccard']:.2f} | {r['rmse_lateral_nm']:.1f} nm | "
                  f"{r['rms_crb_lateral_nm']:.2f} nm | {r['poor_fraction']:.0%} | "
                  f"{g['jaccard']:.2f} | {g['rmse_lateral_nm']:.2f} nm | "
                  f"{r['localizations_per_s']:,} |")


if __name__ == "__main__":
    main()
