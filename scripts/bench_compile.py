#!/usr/bin/env python
"""How long numba takes to compile psflut's kernels: a fresh process with the kernel cache
off (``PSFLUT_NO_KERNEL_CACHE=1``) runs every job once, each job timed twice (the first
call compiles, the second, the same work, does not), and the difference is its compile
time. The jobs: building and checking a small table, table ROIs and CRBs, known- and
unknown-orientation fits (serial and parallel twins, with and without camera maps), and
a localize run of a small sCMOS movie.

``--tree PATH`` runs another checkout's psflut (say, a ``git worktree`` of an older
commit) with the same jobs, for a before/after comparison.

    python scripts/bench_compile.py
    git worktree add /tmp/base COMMIT && python scripts/bench_compile.py --tree /tmp/base
"""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r'''
import json, math, sys, tempfile, time
from pathlib import Path
import numpy as np
from psflut.recipe import Recipe
from psflut.table import build_table

out = {}
def timed(name, job):
    t0 = time.perf_counter(); job(); first = time.perf_counter() - t0
    t0 = time.perf_counter(); job(); second = time.perf_counter() - t0
    out[name] = (first, second)

state = {}
def table_job():
    t = build_table(Recipe().replace_table(roi_max_px=9, emitter_max_px=1.0,
                    defocus_min_nm=-200.0, defocus_max_nm=200.0, defocus_step_nm=100.0),
                    progress=False)
    t.validate(n=9)
    state["t"] = t
timed("table build + validate", table_job)

def rois(n):
    t = state["t"]; rng = np.random.default_rng(0)
    th, ph = np.arccos(rng.uniform(0, 1, n)), rng.uniform(0, 2 * math.pi, n)
    img = t.roi(th, ph, *rng.uniform(-30, 30, (2, n)), rng.uniform(-100, 100, n), roi=9)
    return rng.poisson(2e4 * img + 20.0).astype(float), th, ph

from psflut.crb import crb_table
timed("table ROIs + CRB", lambda: (state["t"].roi(np.ones(12), np.ones(12), np.zeros(12),
      np.zeros(12), np.zeros(12), roi=9, derivatives=True),
      state["t"].roi(1.0, 1.0, 0.0, 0.0, 0.0, roi=9, derivatives=True),
      crb_table(state["t"], 1.0, 0.5, 0.0, 0.0, 0.0, 1e4, 10.0, roi=9, params="xydNb")))

from psflut.fit import fit_orientation, fit_rois
def fits():
    z, th, ph = rois(12)
    for sl in (slice(0, 1), slice(None)):
        fit_rois(state["t"], z[sl], float(th[0]), float(ph[0]))
        fit_rois(state["t"], z[sl], th[sl], ph[sl])
timed("known-orientation fits", fits)

from psflut.camera import CameraMaps
def camera_fits():
    z, th, ph = rois(12)
    cam = CameraMaps(np.full((9, 9), 100.0), np.full((9, 9), 2.0), np.full((9, 9), 4.0))
    adu = z * 2.0 + 100.0
    for sl in (slice(0, 1), slice(None)):
        fit_rois(state["t"], adu[sl], th[sl], ph[sl], camera=cam)
timed("fits with camera maps", camera_fits)

def orientation_fits():
    z, th, ph = rois(12)
    for sl in (slice(0, 1), slice(None)):
        fit_orientation(state["t"], z[sl])
        fit_orientation(state["t"], z[sl], params="xydNb+thetaphi+gamma")
timed("unknown-orientation and mobility fits", orientation_fits)

from psflut.io import write_movie_scene
from psflut.localize import LocalizeSettings, localize
from psflut.camera import Camera
from psflut.simulate import scmos_camera, simulate_movie
tmp = Path(tempfile.mkdtemp())
rng = np.random.default_rng(1)
cam = scmos_camera((48, 48), rng)
movie, truth = simulate_movie(state["t"].optics, 4, (48, 48), per_frame=2, camera=cam,
                              rng=rng, oversampling=3, patch=15)
files = write_movie_scene(tmp, movie, truth, cam, noisy_orientations=False)
table_file = state["t"].save(tmp / "t.h5")
k = [0]
def localize_job():
    k[0] += 1
    localize(files["movie"], table_file, tmp / f"l{k[0]}.h5", Camera.from_toml(files["camera"]),
             LocalizeSettings(chunk_frames=2), orientation_path=files["orientations"],
             progress=False, echo=lambda *a: None)
timed("localize (detection, ROIs, fits)", localize_job)
print("RESULT " + json.dumps(out))
'''


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tree", default=str(ROOT), help="checkout whose psflut to time")
    args = ap.parse_args(argv)
    env = dict(os.environ, PSFLUT_NO_KERNEL_CACHE="1", PYTHONPATH=args.tree)
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True,
                       text=True, cwd=args.tree)
    wall = time.perf_counter() - t0
    if r.returncode:
        sys.exit(r.stderr[-3000:])
    res = json.loads(r.stdout.split("RESULT ", 1)[1])
    print(f"psflut at {args.tree}, kernel cache off, fresh process ({wall:.0f} s in all):")
    total = 0.0
    for name, (first, second) in res.items():
        total += first - second
        print(f"  {name:40s} first {first:6.1f} s, again {second:6.2f} s: compile "
              f"{first - second:5.1f} s")
    print(f"  compile time in all: {total:.0f} s")


if __name__ == "__main__":
    main()
