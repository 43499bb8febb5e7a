#!/usr/bin/env python
"""Benchmark PSF tables; prints JSON.

Builds the default table (the paper's recipe) and times, after a warm-up and as the best
of several repeats: the build; its validation (500 configurations; the same with one
orientation per position, the sampling before it shared positions); batched evaluation
of random 17 x 17 ROIs (value only, with the x, y, d derivatives, and with the θ, φ
derivatives as well) on all cores and on one; one ROI per call through the public
wrapper (latency). The baseline, run in the same process, is the direct model for the same ROIs with the same pixel integration
(q = s·q_node = 12) and with q = 3. A 4-nodes-per-pixel table (16x the coefficients
touched per ROI, ~50x more accurate) is timed too, for the resolution study.
"""

import argparse
import json
import math
import os
import platform
import time

import numba
import numpy as np

from _bench import best_time as _best_time

from psflut import DirectPSF, __version__, build_table

ap = argparse.ArgumentParser(description=__doc__,
                             formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--n", type=int, default=20000, help="ROIs per batch (default 20000)")
ap.add_argument("--repeat", type=int, default=3)
args = ap.parse_args()


def best_time(fn, repeat=args.repeat):
    return _best_time(fn, repeat)


def queries(table, n, seed=0, roi=17):
    rng = np.random.default_rng(seed)
    lim = table.max_offset_nm(roi)
    g = table.grid
    return (np.arccos(rng.uniform(-1, 1, n)), rng.uniform(0, 2 * math.pi, n),
            *rng.uniform(-lim, lim, (2, n)), rng.uniform(g.usable_d_min_nm, g.usable_d_max_nm, n))


def table_timings(table, n):
    q = queries(table, n)
    threads = numba.get_num_threads()
    out = {}
    for label, kw in (("value", {}), ("value+xyd+thetaphi", {"derivatives": True})):
        t = best_time(lambda kw=kw: table.roi(*q, roi=17, **kw))
        out[f"{label}_us_per_roi"] = 1e6 * t / n
        out[f"{label}_rois_per_s"] = n / t
        numba.set_num_threads(1)
        t1 = best_time(lambda kw=kw: table.roi(*q, roi=17, **kw))
        numba.set_num_threads(threads)
        out[f"{label}_us_per_roi_1thread"] = 1e6 * t1 / n
    # x, y, d derivatives only: the kernel call the fitter makes (orientation fixed); the
    # direct model has no such mode, so the baseline compares "value+xyd+thetaphi".
    theta, phi, x, y, d = q
    t = best_time(lambda: _xyd_only(table, theta, phi, x, y, d))
    out["value+xyd_us_per_roi"] = 1e6 * t / n
    out["value+xyd_rois_per_s"] = n / t
    one = tuple(a[:1] for a in q)
    t = best_time(lambda: [table.roi(*one, roi=17, derivatives=True) for _ in range(200)])
    out["single_call_with_derivatives_us"] = 1e6 * t / 200
    return out


def _xyd_only(table, theta, phi, x, y, d):
    from psflut._kernels import spline
    banks, w = table.bank_weights(theta, phi, orientation_derivatives=False)
    g, s, p = table.grid, table.grid.nodes_per_px, table.optics.pixel_size_nm
    t = np.stack([(-8 - x / p) * s + g.half_nodes, (-8 - y / p) * s + g.half_nodes,
                  (d - g.d0_nm) / g.dd_nm], axis=1)
    out = np.empty((x.size, 4, 17, 17))
    st = np.empty(x.size, np.int8)
    spline.roi_eval_batch(table.coefficients, banks, w, t, table.node_map(17), True, out, st)


def main():
    report = {"psflut": __version__, "python": platform.python_version(),
              "machine": platform.machine(), "cpus": os.cpu_count(),
              "numba_threads": numba.get_num_threads(), "n_rois": args.n}
    from psflut import table as table_module
    from psflut._warmup import warm_up_all

    warm_up_all(echo=lambda *a: None)  # the kernels compiled or loaded: not timed below
    report["build_s_default_table"] = best_time(lambda: build_table(progress=False))
    table = build_table(progress=False)
    report["size_mb_default_table"] = table.nbytes / 1e6
    # validation at its defaults (500 configurations, 10 orientations per position), and
    # the same with every configuration at its own position (how it sampled before)
    report["validate_s_default_table"] = best_time(lambda: table.validate(n=500))
    shared = table_module.VALIDATION_ORIENTATIONS_PER_POSITION
    table_module.VALIDATION_ORIENTATIONS_PER_POSITION = 1
    report["validate_s_one_orientation_per_position"] = best_time(
        lambda: table.validate(n=500), repeat=1)
    table_module.VALIDATION_ORIENTATIONS_PER_POSITION = shared
    report["validate_over_build"] = (report["validate_s_default_table"]
                                     / report["build_s_default_table"])
    report["default_table"] = table_timings(table, args.n)

    model = DirectPSF(table.optics)
    q = [a[:20] for a in queries(table, 20)]
    base = {}
    for qq in (12, 3):
        for label, kw in (("value", {}), ("value+xyd+thetaphi", {"derivatives": True})):
            t = best_time(lambda qq=qq, kw=kw: model.roi(*q, roi=17, oversampling=qq, **kw),
                          repeat=2)
            base[f"q{qq}_{label}_us_per_roi"] = 1e6 * t / 20
    report["direct_baseline"] = base
    tab = report["default_table"]
    for qq in (12, 3):
        name = "same_integration" if qq == 12 else "q3"
        report[f"speedup_vs_direct_{name}"] = {
            k: base[f"q{qq}_{k}_us_per_roi"] / tab[f"{k}_us_per_roi"]
            for k in ("value", "value+xyd+thetaphi")}

    t0 = time.perf_counter()
    fine = build_table(progress=False, nodes_per_px=4, subsamples_per_node=3)
    report["build_s_s4_table"] = time.perf_counter() - t0
    report["size_mb_s4_table"] = fine.nbytes / 1e6
    report["s4_table"] = table_timings(fine, args.n)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
