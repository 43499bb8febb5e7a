#!/usr/bin/env python
"""Benchmark the direct model; prints JSON.

Times (after a warm-up, best of several repeats, one BLAS thread unless --threads):
one 17 x 17 ROI at q = 3 (value only and with all five derivatives), the six basis
images of one defocus plane on a table-like fine grid, and the 1000-ROI simulator.
The baseline, run in the same process, is the textbook evaluation of the same ROI: an
explicit sum over pupil points for every sub-sample (one exp per pupil point and image
point), which the separable matrix DFT replaces.
"""

import argparse
import os
import sys

ap = argparse.ArgumentParser(description=__doc__,
                             formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--threads", type=int, default=1, help="BLAS threads (default 1: one core)")
ap.add_argument("--repeat", type=int, default=5)
args = ap.parse_args()
for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = str(args.threads)

import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402

import numpy as np  # noqa: E402

from _bench import best_time  # noqa: E402

from psflut import DirectPSF, OpticalSystem, __version__  # noqa: E402
from psflut.simulate import simulate_rois  # noqa: E402


def naive_roi(model, theta, phi, x, y, d, roi, q):
    """Textbook evaluation: E(r) = sum_k E_k exp(-i k.r) for every sub-sample r."""
    g = model.grid
    mask = g.mask
    kx = np.broadcast_to(g.k_per_nm[None, :], mask.shape)[mask]
    ky = np.broadcast_to(g.k_per_nm[:, None], mask.shape)[mask]
    mu = np.array([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi),
                   math.cos(theta)])
    pupil = np.einsum("a,acij->cij", mu, model._fields) * np.exp(1j * d * model._kdef)
    e = pupil[:, mask]  # (2, n_pupil)
    c = (np.arange(roi * q) - (roi * q - 1) / 2.0) * (model.optics.pixel_size_nm / q)
    yy, xx = np.meshgrid(c - y, c - x, indexing="ij")
    phase = np.exp(-1j * (np.outer(xx.ravel(), kx) + np.outer(yy.ravel(), ky)))
    img = np.abs(phase @ e[0]) ** 2 + np.abs(phase @ e[1]) ** 2
    return img.reshape(roi, q, roi, q).mean(axis=(1, 3))


def main():
    model = DirectPSF(OpticalSystem())
    args_roi = (1.0, 0.7, 23.0, -41.0, -250.0)
    r = args.repeat
    t_roi = best_time(lambda: model.roi(*args_roi, roi=17, oversampling=3), r)
    t_deriv = best_time(lambda: model.roi(*args_roi, roi=17, oversampling=3, derivatives=True), r)
    t_naive = best_time(lambda: naive_roi(model, *args_roi, 17, 3), max(1, r // 2))
    # A table-like plane: half-width 13 px, s = 4 nodes/px, q = 3 -> step p/12.
    p = model.optics.pixel_size_nm
    fine = np.arange(-13 * 12, 13 * 12 + 1) * (p / 12)
    t_basis = best_time(lambda: model.basis_samples(fine, fine, -250.0), r)
    rng = np.random.default_rng(0)
    t_sim = best_time(lambda: simulate_rois(None, 1000, 1.0, 0.7, -250.0, 5e5, background=1e4,
                                            rng=rng,
                                            model=model), max(1, r // 2))
    out = {
        "psflut_version": __version__, "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(), "blas_threads": args.threads,
        "roi17_q3_value_ms": 1e3 * t_roi,
        "roi17_q3_with_derivatives_ms": 1e3 * t_deriv,
        "roi17_q3_naive_baseline_ms": 1e3 * t_naive,
        "speedup_vs_naive": t_naive / t_roi,
        "basis6_plane_points": int(fine.size) ** 2,
        "basis6_plane_ms": 1e3 * t_basis,
        "simulate_1000_rois_q9_s": t_sim,
    }
    json.dump(out, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
