#!/usr/bin/env python
"""Paper Fig. 6: precision against the fitted ROI size, 3…41 px.

θ = π/6, φ = π/4, astigmatism, N = 5·10⁵ inside each ROI, b = 0 and b = 300, three
defocus values (−500, 0, 500 nm, one column each), σ and CRB of x, y and d (one row
each). Fits (xyd, b² known) use the 41 px table (``paper-na07-astig75-roi41``); the CRB
is that of each ROI size, for N and b known. Every ROI is fitted twice: with N = sum(ROI
− b²) as the paper (``n_mode = sum``) and, as a control, with N known (``n_mode =
known``: the true photon number, whole-plane normalised for psflut's fitter), which is
what the xyd CRB assumes. ``--protocol paper`` fits both by the paper's procedure
(least squares from a random start, then ML).
"""

import math
import time

import numpy as np
from _common import (axis, error_stats, model_for, paper_optics, paper_table, parse,
                     parser, pyplot, rms_crb, run_label, save_figure)
from _paper_fit import paper_fit, random_start
from tqdm import tqdm

from psflut.fit import fit_rois
from psflut.simulate import simulate_rois

THETA, PHI = math.pi / 6, math.pi / 4
ROI_SIZES = tuple(range(3, 42, 2))
DEFOCUS_NM = (-500.0, 0.0, 500.0)
BS = (0.0, 300.0)
N_MODES = ("sum", "known")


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
        rois, truth = simulate_rois(None, args.n, THETA, PHI, d, 5e5, background=b ** 2, roi=roi,
                                    model=model,
                                    rng=rng, photons_in_roi=True)
        crb = rms_crb(table, THETA, PHI, d, 5e5, b * b, roi=roi)
        for n_mode in N_MODES:
            if args.protocol == "paper":
                start = random_start(rng, args.n, optics.pixel_size_nm, THETA, PHI)
                res = paper_fit(table, rois, start, b * b,
                                photons=truth.photons if n_mode == "known" else None)
            else:
                kw = {}
                if n_mode == "known":  # the fitter's N is whole-plane: N_roi / ROI fraction
                    inside = table.roi(THETA, PHI, truth.x_nm, truth.y_nm, truth.d_nm,
                                       roi=roi).sum(axis=(1, 2))
                    kw["photons"] = truth.photons / inside
                res = fit_rois(table, rois, THETA, PHI, params="xyd", background=b * b, **kw)
            row = {"fig": "fig6", "n_mode": n_mode, "roi_px": roi, "d_nm": d, "b": b}
            row.update(error_stats(res, truth))
            row.update({f"crb_{k}": v for k, v in crb.items()})
            rows.append(row)
    save_figure(args, "fig6", rows, lambda p: plot(rows, p, run_label(args)), t0)
    return rows


def plot(rows, path, label):
    plt = pyplot()
    keys = ("x", "y", "d")
    fig, axes = plt.subplots(len(keys), len(DEFOCUS_NM), figsize=(3.6 * len(DEFOCUS_NM),
                             2.4 * len(keys)), squeeze=False, sharex=True)
    for i, k in enumerate(keys):
        for j, d in enumerate(DEFOCUS_NM):
            ax = axes[i, j]
            for b, colour in zip(BS, ("deeppink", "k")):
                sel = [r for r in rows if r["d_nm"] == d and r["b"] == b]
                for n_mode, style in zip(N_MODES, ("-", ":")):
                    s = [r for r in sel if r["n_mode"] == n_mode]
                    ax.plot([r["roi_px"] for r in s], [r[f"sigma_{k}"] for r in s], style,
                            color=colour, label=f"σ{k}, b = {b:g}, N {n_mode}")
                s = [r for r in sel if r["n_mode"] == "sum"]
                ax.plot([r["roi_px"] for r in s], [r[f"crb_{k}"] for r in s], "--",
                        color=colour, lw=0.9, label=f"CRB {k}, b = {b:g}")
            ax.set_yscale("log")
            if i == 0:
                ax.set_title(f"θ = π/6, d = {d:g} nm", fontsize=8)
            if i == len(keys) - 1:
                ax.set_xlabel("ROI size (px)")
            if j == 0:
                ax.set_ylabel(f"σ{k} (nm)")
    axes[0, -1].legend(fontsize=5)
    fig.suptitle("Fig. 6: precision against ROI size — σ solid (N = sum(ROI − b²)), dotted "
                 f"(N known), CRB dashed ({label})", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
