#!/usr/bin/env python
"""Monte-Carlo accuracy of the table fitter against the CRB; CSV + PNG.

The paper's system (N = 5·10⁵, Z6 = 0.7 rad, φ = π/4, θ ∈ {π/2, π/3, π/6, 0}, d in
−500…500 nm every 100 nm, 17 x 17 ROIs, true positions uniform in the central 2 x 2 px),
simulated with the direct model at q = 9 and fitted with ``fit_rois`` (``xydNb`` and
``xyd``). Cases: b = 0, b = 100, b = 316, N = 5·10⁴ (b = 100), and 2° orientation noise
(b = 100). Writes ``accuracy_fit.csv`` (one row per case, parameter set, θ and d: bias,
σ, CRB, σ/CRB, converged fraction) and ``accuracy_fit.png`` (σ solid, bias dotted, CRB
dashed against defocus), and prints which rows miss the accuracy criteria: x, y bias
within max(0.1 nm, 3 standard errors); σ/CRB within 0.92–1.10 at b = 0 and b = 100
(at most 1.2 otherwise, unbounded with orientation noise); ≥ 99.5 % converged at b = 0
and b = 100.
"""

import argparse
import csv
import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from psflut import DirectPSF
from psflut.crb import crb_table
from psflut.fit import fit_rois
from psflut.simulate import simulate_rois
from psflut.table import open_table

ap = argparse.ArgumentParser(description=__doc__,
                             formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--n", type=int, default=1000, help="fits per point (default 1000)")
ap.add_argument("--defocus-step", type=float, default=100.0, help="nm (default 100)")
ap.add_argument("--cases", default="b0,b100,b316,N5e4,noise2",
                help="comma-separated subset of b0,b100,b316,N5e4,noise2")
ap.add_argument("--table", default="default")
ap.add_argument("--out-dir", default="accuracy-fit")
ap.add_argument("--seed", type=int, default=0)
args = ap.parse_args()

THETAS = {"π/2": math.pi / 2, "π/3": math.pi / 3, "π/6": math.pi / 6, "0": 0.0}
CASES = {"b0": (5e5, 0.0, 0.0), "b100": (5e5, 100.0, 0.0), "b316": (5e5, 316.0, 0.0),
         "N5e4": (5e4, 100.0, 0.0), "noise2": (5e5, 100.0, 2.0)}
PHI = math.pi / 4


def main():
    table = open_table(args.table, progress=False)
    model = DirectPSF(table.optics)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ds = np.arange(-500.0, 500.0 + 1e-9, args.defocus_step)
    cases = [c for c in args.cases.split(",") if c]
    unknown = set(cases) - set(CASES)
    if unknown:
        ap.error(f"unknown case(s) {', '.join(sorted(unknown))}")
    rows = []
    rng = np.random.default_rng(args.seed)
    jobs = [(c, t, d) for c in cases for t in THETAS for d in ds]
    for case, tl, d in tqdm(jobs, desc="accuracy", unit="point"):
        photons, b, noise = CASES[case]
        theta = THETAS[tl]
        rois, truth = simulate_rois(table.optics, args.n, theta, PHI, d, photons, background=b ** 2,
                                    rng=rng, model=model, angle_noise_deg=(noise, noise))
        for params in ("xydNb", "xyd"):
            # xyd: the paper's procedure, background known, N = sum(ROI − bg); its CRB
            # is that of the ROI-normalised model with the photons inside the ROI.
            kw = {"background": b * b} if params == "xyd" else {}
            res = fit_rois(table, rois, truth.theta_fit, truth.phi_fit, params=params, **kw)
            if params == "xyd":
                n_roi = photons * table.roi(theta, PHI, 0.0, 0.0, d).sum()
                crb = crb_table(table, theta, PHI, 0.0, 0.0, d, n_roi, b * b, params="xyd",
                                photons_in_roi=True)
            else:
                crb = crb_table(table, theta, PHI, 0.0, 0.0, d, photons, b * b,
                                params="xydNb")
            ok = res.status == 0
            row = {"case": case, "params": params, "theta": tl, "d_nm": d,
                   "converged": ok.mean()}
            for k, true in (("x", truth.x_nm), ("y", truth.y_nm), ("d", truth.d_nm)):
                err = getattr(res, f"{k}_nm")[ok] - true[ok]
                row.update({f"bias_{k}": err.mean(), f"sigma_{k}": err.std(),
                            f"crb_{k}": crb[k], f"sigma_over_crb_{k}": err.std() / crb[k]})
            rows.append(row)
    path = out / "accuracy_fit.csv"
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    _plot(rows, out / "accuracy_fit.png", cases)
    _report(rows, args.n)
    print(f"wrote {path} and {out / 'accuracy_fit.png'}")


def _report(rows, n):
    bad = 0
    for r in rows:
        limit = (0.92, 1.10) if r["case"] in ("b0", "b100") else (0.0, 1.2)
        if r["case"] == "noise2":
            limit = (0.0, math.inf)  # precision may exceed the CRB with orientation errors
        for k in ("x", "y"):
            bias_ok = abs(r[f"bias_{k}"]) <= max(0.1, 3 * r[f"sigma_{k}"] / math.sqrt(n))
            s_ok = limit[0] <= r[f"sigma_over_crb_{k}"] <= limit[1]
            if not (bias_ok and s_ok):
                bad += 1
                print(f"  miss: {r['case']} {r['params']} θ={r['theta']} d={r['d_nm']:g} {k}: "
                      f"bias {r[f'bias_{k}']:.3f} σ/CRB {r[f'sigma_over_crb_{k}']:.3f}")
        if r["case"] in ("b0", "b100") and r["converged"] < 0.995:
            bad += 1
            print(f"  miss: {r['case']} {r['params']} θ={r['theta']} d={r['d_nm']:g}: "
                  f"converged {r['converged']:.3f}")
    print(f"{len(rows)} rows, {bad} misses of the accuracy criteria")


def _plot(rows, path, cases):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(cases), len(THETAS), figsize=(3.2 * len(THETAS),
                             2.4 * len(cases)), squeeze=False, sharex=True)
    for i, case in enumerate(cases):
        for j, tl in enumerate(THETAS):
            ax = axes[i, j]
            sel = [r for r in rows if r["case"] == case and r["theta"] == tl
                   and r["params"] == "xydNb"]
            d = [r["d_nm"] for r in sel]
            for k, colour in (("x", "C0"), ("y", "C1"), ("d", "C2")):
                scale = 0.1 if k == "d" else 1.0
                ax.plot(d, [r[f"sigma_{k}"] * scale for r in sel], "-", color=colour,
                        label=f"σ{k}" + (" /10" if k == "d" else ""))
                ax.plot(d, [r[f"bias_{k}"] * scale for r in sel], ":", color=colour)
                ax.plot(d, [r[f"crb_{k}"] * scale for r in sel], "--", color=colour, lw=0.8)
            ax.set_title(f"{case}, θ = {tl}", fontsize=9)
            if i == len(cases) - 1:
                ax.set_xlabel("defocus (nm)")
            if j == 0:
                ax.set_ylabel("nm")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("table fitter (xydNb): σ solid, bias dotted, CRB dashed", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
