#!/usr/bin/env python
"""Paper Fig. 6: precision against the fitted ROI size, 3…41 px.

θ = π/6, φ = π/4, astigmatism, N = 5·10⁵ inside each ROI, b = 0 and b = 300, three
defocus values (−500, 0, 500 nm, one panel each). Fits (xyd) use the 41 px table
(``paper-na07-astig75-roi41``); the CRB is that of each ROI size.
"""

import math
import time

import numpy as np
from _common import (axis, error_stats, model_for, paper_optics, paper_table, parse,
                     parser, pyplot, rms_crb, save_figure)
from tqdm import tqdm

from psflut.fit import fit_rois
from psflut.simulate import simulate_rois

THETA, PHI = math.pi / 6, math.pi / 4
ROI_SIZES = tuple(range(3, 42, 2))
DEFOCUS_NM = (-500.0, 0.0, 500.0)
BS = (0.0, 300.0)


def main(argv=None):
    args = parse(parser(__doc__, 1000), argv)
    t0 = time.perf_counter()
    optics = paper_optics()
    table = paper_table(args, optics, "astig75-roi41", roi_max_px=41)
    model = model_for(args, optics)
    rng = np.random.default_rng(args.seed)
    rows = []
    jobs = [(d, b, r) for d in DEFOCUS_NM for b in BS for r in axis(args, ROI_SIZES)]
    for d, b, roi in tqdm(jobs, desc="fig6", unit="point"):
        rois, truth = simulate_rois(None, args.n, THETA, PHI, d, 5e5, b, roi=roi, model=model,
                                    rng=rng, photons_in_roi=True)
        res = fit_rois(table, rois, THETA, PHI, params="xyd", background=b * b)
        row = {"fig": "fig6", "roi_px": roi, "d_nm": d, "b": b}
        row.update(error_stats(res, truth))
        row.update({f"crb_{k}": v for k, v in rms_crb(table, THETA, PHI, d, 5e5, b * b,
                                                      roi=roi).items()})
        rows.append(row)
    save_figure(args, "fig6", rows, lambda p: plot(rows, p, args.axial_term), t0)
    return rows


def plot(rows, path, axial_term):
    plt = pyplot()
    fig, axes = plt.subplots(1, len(DEFOCUS_NM), figsize=(3.6 * len(DEFOCUS_NM), 3.0),
                             squeeze=False)
    for j, d in enumerate(DEFOCUS_NM):
        ax = axes[0, j]
        for b, colour in zip(BS, ("deeppink", "k")):
            sel = [r for r in rows if r["d_nm"] == d and r["b"] == b]
            rs = [r["roi_px"] for r in sel]
            ax.plot(rs, [r["sigma_x"] for r in sel], "-", color=colour, label=f"σx, b = {b:g}")
            ax.plot(rs, [r["crb_x"] for r in sel], "--", color=colour, lw=0.9,
                    label=f"CRB x, b = {b:g}")
        ax.set_yscale("log")
        ax.set_title(f"θ = π/6, d = {d:g} nm", fontsize=8)
        ax.set_xlabel("ROI size (px)")
        if j == 0:
            ax.set_ylabel("σx (nm)")
    axes[0, -1].legend(fontsize=6)
    fig.suptitle(f"Fig. 6: precision against ROI size — σ solid, CRB dashed "
                 f"({axial_term} axial term)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
