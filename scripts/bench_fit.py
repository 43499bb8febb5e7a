#!/usr/bin/env python
"""Benchmark the table fitter; prints JSON.

10⁵ simulated 17 x 17 ROIs of the paper's case (θ = π/3, φ = π/4, N = 5·10⁵, b = 100,
d in −500…500 nm), fitted with ``fit_rois`` (``xydNb``, defocus-scan start) on all cores
after a warm-up; in the same run: the direct-model fitter on a subset of the same ROIs
(the baseline), a single-start fit (d = 0, no scan), one thread, ``xyd``, ROI sizes 11 and
25, and the nominal arithmetic rate. Unknown orientation on every 5th of the same ROIs:
``fit_orientation`` (the moment start), with γ (``xydNb+thetaphi+gamma``) and with the
older four starts, each against the known-orientation fit of the same ROIs (three
alternating runs of each, the best of each). Options shrink the run for a quick look.
"""

import argparse
import json
import math
import os
import platform
import time

import numba
import numpy as np

from psflut import DirectPSF, __version__, build_table
from psflut.fit import ORIENTATION_STARTS, fit_direct, fit_orientation, fit_rois
from psflut.simulate import simulate_rois

ap = argparse.ArgumentParser(description=__doc__,
                             formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--n", type=int, default=100_000, help="ROIs (default 100000)")
ap.add_argument("--n-direct", type=int, default=40, help="ROIs for fit_direct (default 40)")
ap.add_argument("--table", default="default",
                help="the default table (built if missing)")
args = ap.parse_args()

THETA, PHI, N, B = math.pi / 3, math.pi / 4, 5e5, 100.0


def simulate(optics, model, n, roi, seed):
    ds = np.arange(-500.0, 501.0, 100.0)
    per = -(-n // ds.size)
    parts = [simulate_rois(optics, per, THETA, PHI, d, N, background=B ** 2, roi=roi, rng=seed + k,
                           model=model) for k, d in enumerate(ds)]
    rois = np.concatenate([p[0] for p in parts])[:n]
    return np.ascontiguousarray(rois)


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def main():
    from psflut.table import open_table

    table = open_table(args.table, progress=False)
    model = DirectPSF(table.optics)
    report = {"psflut": __version__, "python": platform.python_version(),
              "cpus": os.cpu_count(), "numba_threads": numba.get_num_threads(),
              "numba_threading_layer": None, "n_rois": args.n, "table": args.table,
              "table_nodes_per_px": table.config.nodes_per_px}
    t_sim, rois = timed(lambda: simulate(table.optics, model, args.n, 17, 1))
    report["simulate_s"] = t_sim
    fit_rois(table, rois[:64], THETA, PHI)  # warm-up: JIT, precombined table
    for params in ("xydNb+thetaphi", "xydNb+thetaphi+gamma"):
        fit_orientation(table, rois[:64], params=params)
    report["numba_threading_layer"] = numba.threading_layer()

    def rate(label, fn, n):
        dt, res = timed(fn)
        report[f"{label}_fits_per_s"] = n / dt
        report[f"{label}_mean_iterations"] = float(res.iterations.mean())
        report[f"{label}_converged"] = float(np.mean(res.status == 0))
        return n / dt

    main_rate = rate("xydNb_scan", lambda: fit_rois(table, rois, THETA, PHI), args.n)
    single = rate("xydNb_single_start", lambda: fit_rois(table, rois, THETA, PHI,
                                                         d_start_nm=0.0), args.n)
    report["scan_cost_vs_single_start"] = single / main_rate
    rate("xyd_scan", lambda: fit_rois(table, rois, THETA, PHI, params="xyd",
                                      background=B * B), args.n)
    sub = rois[::5]  # every 5th: the same mix of defocus values as the full set
    # Each unknown-orientation fit alternates three times with the known-orientation fit
    # of the same ROIs; the best of each (the machine's noise only slows a run down).
    for label, kw in (("orientation", {}), ("mobility", {"params": "xydNb+thetaphi+gamma"}),
                      ("orientation_four_starts", {"starts": ORIENTATION_STARTS})):
        known = unknown = 0.0
        for _ in range(3):
            known = max(known, rate(f"known_beside_{label}",
                                    lambda: fit_rois(table, sub, THETA, PHI), sub.shape[0]))
            unknown = max(unknown, rate(label, lambda kw=kw: fit_orientation(table, sub, **kw)[0],
                                        sub.shape[0]))
        report[f"known_beside_{label}_fits_per_s"] = known
        report[f"{label}_fits_per_s"] = unknown
        report[f"{label}_vs_known"] = unknown / known
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    one = rate("xydNb_scan_1thread", lambda: fit_rois(table, sub, THETA, PHI), sub.shape[0])
    numba.set_num_threads(threads)
    report["thread_scaling"] = main_rate / one

    dt, _ = timed(lambda: fit_direct(model, rois[:args.n_direct], THETA, PHI, params="xydNb"))
    report["fit_direct_fits_per_s"] = args.n_direct / dt
    report["speedup_vs_fit_direct"] = main_rate / report["fit_direct_fits_per_s"]

    wide = build_table(table.recipe.replace_table(roi_max_px=25), progress=False)
    for roi, tab in ((11, table), (25, wide)):
        r = simulate(table.optics, model, max(args.n // 10, 64), roi, 7)
        fit_rois(tab, r[:16], THETA, PHI)
        rate(f"roi{roi}_xydNb_scan", lambda tab=tab, r=r: fit_rois(tab, r, THETA, PHI),
             r.shape[0])

    # Nominal arithmetic (multiply-adds counted in the kernels, x2 flops): per derivative
    # evaluation 2·4·m² (two planes) + contractions, per scan point 4·m_s², per iteration
    # also the Fisher matrix 15·R² and the score 5·R².
    s = table.config.nodes_per_px
    m = s * 16 + 4
    ms = s * 8 + 4
    per_eval = 2 * (2 * 4 * m * m + 3 * 4 * m * 17 + 4 * 4 * 17 * 17 + 20 * 17 * 17)
    scan_pts = 7
    flops = (report["xydNb_scan_mean_iterations"] + 2) * per_eval + scan_pts * 2 * 4 * ms * ms
    report["nominal_gflops_per_s"] = flops * main_rate / 1e9
    try:  # a speed reference only, never a dependency
        import picasso  # noqa: F401
        report["picasso"] = "importable, not timed by this script"
    except ImportError:
        report["picasso"] = "not importable here; no Picasso reference timing"
    mhz = _cpu_mhz()
    if mhz:
        # AVX2: 2 FMA units x 4 doubles x 2 flops per cycle per core.
        report["peak_gflops_per_s_avx2_fp64"] = 16 * mhz / 1e3 * (os.cpu_count() or 1)
    print(json.dumps(report, indent=2))


def _cpu_mhz():
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.lower().startswith("cpu mhz"):
                    return float(line.split(":")[1])
    except OSError:
        return None
    return None


if __name__ == "__main__":
    main()
