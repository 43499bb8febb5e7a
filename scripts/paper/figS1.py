#!/usr/bin/env python
"""Paper Fig. S1: localization bias against the simulation's pixel oversampling.

d = −500 nm, φ = π/4, astigmatism, N = 5·10⁵, b = 0, a panel per θ. The x axis is the
number of sub-samples per pixel and axis used to simulate (1…15); the fits (xyd) use
tables whose pixel integration equals the paper's fit oversampling n = 1 (one point
sample per pixel: 1 node per pixel, 1 sub-sample) and n = 3 (3 nodes per pixel,
1 sub-sample each), black and blue as in the paper. 1500 fits per point.
``--protocol paper`` fits by the paper's procedure (least squares from a random start,
then ML).
"""

import time

import numpy as np
from _common import (THETAS, axis, error_stats, model_for, paper_optics, paper_table,
                     parse, parser, pyplot, run_label, save_figure)
from _paper_fit import paper_fit, random_start
from tqdm import tqdm

from psflut.fit import fit_rois
from psflut.simulate import simulate_rois

PHI, D_NM = np.pi / 4, -500.0
SIM_OVERSAMPLING = tuple(range(1, 16))
#: fit oversampling n -> (nodes per pixel, sub-samples per node), n = s·q
FIT_TABLES = {1: (1, 1), 3: (3, 1)}


def main(argv=None):
    args = parse(parser(__doc__, 1500), argv)
    t0 = time.perf_counter()
    optics = paper_optics()
    tables = {n: paper_table(args, optics, f"astig75-s{s}q{q}", nodes_per_px=s,
                             subsamples_per_node=q) for n, (s, q) in FIT_TABLES.items()}
    model = model_for(args, optics)
    rng = np.random.default_rng(args.seed)
    rows = []
    jobs = [(tl, t, q) for tl, t in THETAS for q in axis(args, SIM_OVERSAMPLING)]
    for tl, theta, q in tqdm(jobs, desc="figS1", unit="point"):
        rois, truth = simulate_rois(None, args.n, theta, PHI, D_NM, 5e5, background=0.0,
                                    oversampling=q,
                                    model=model, rng=rng, photons_in_roi=True)
        for n_fit, table in tables.items():
            if args.protocol == "paper":
                res = paper_fit(table, rois, random_start(rng, args.n, optics.pixel_size_nm,
                                                          theta, PHI), 0.0)
            else:
                res = fit_rois(table, rois, theta, PHI, params="xyd", background=0.0)
            row = {"fig": "figS1", "theta": tl, "sim_oversampling": q,
                   "fit_oversampling": n_fit}
            row.update(error_stats(res, truth))
            rows.append(row)
    save_figure(args, "figS1", rows, lambda p: plot(rows, p, run_label(args)), t0)
    return rows


def plot(rows, path, label):
    plt = pyplot()
    fig, axes = plt.subplots(1, len(THETAS), figsize=(3.1 * len(THETAS), 2.8), squeeze=False)
    for j, (tl, _) in enumerate(THETAS):
        ax = axes[0, j]
        for n_fit, colour in zip(FIT_TABLES, ("k", "tab:blue")):
            sel = [r for r in rows if r["theta"] == tl and r["fit_oversampling"] == n_fit]
            qs = [r["sim_oversampling"] for r in sel]
            ax.plot(qs, [r["bias_x"] for r in sel], "-", color=colour, label=f"μx, fit n={n_fit}")
            ax.plot(qs, [r["bias_y"] for r in sel], "--", color=colour, label=f"μy, fit n={n_fit}")
        ax.axhline(0.0, color="0.85", lw=0.6, zorder=0)
        ax.set_title(f"θ = {tl}, d = {D_NM:g} nm", fontsize=8)
        ax.set_xlabel("simulation oversampling")
        if j == 0:
            ax.set_ylabel("bias (nm)")
    axes[0, -1].legend(fontsize=6)
    fig.suptitle(f"Fig. S1: bias against PSF discretisation ({label})",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
