#!/usr/bin/env python
"""Paper Fig. 3: fitting the dipole orientation together with the position.

Astigmatism, N = 5·10⁵, b = 100, a random orientation per simulation (uniform on the
hemisphere), 5000 simulations per defocus point. (a) θ and φ free; (b) φ known, θ free.
The paper fits x, y, d and the angles with N and b known; the table fitter fits
``xydNb+thetaphi`` and ``xydNb+theta`` (N and b free as well). Each fit starts from one
uninformed orientation (the paper gives none): θ₀ = π/4 and, in (a), φ₀ uniform in [0, 2π).
The CRB is the RMS over a sample of 300 of the simulated configurations.

``--protocol paper``: N = sum(ROI − b²) and b² known, the model renormalised over the
ROI, fitted (``xyd+thetaphi``, ``xyd+theta``) by least squares from x, y uniform in the
central 2 × 2 pixels, d uniform in [−500, 500] nm and θ₀ uniform in [0, π/2] (φ₀
uniform in [0, 2π) in (a)), then ML; the CRB is that of N and b known.
"""

import math
import time

import numpy as np
from _common import (DEFOCUS_NM, axis, crb_known_nb, draw_lines, error_stats, model_for,
                     paper_optics, paper_table, parse, parser, pyplot, run_label, save_figure)
from _paper_fit import paper_fit, random_start
from tqdm import tqdm

from psflut.crb import crb_table
from psflut.fit import fit_rois
from psflut.simulate import simulate_rois

B = 100.0
PANELS = {"a": "xydNb+thetaphi", "b": "xydNb+theta"}
PAPER_PANELS = {"a": "xyd+thetaphi", "b": "xyd+theta"}
CRB_SAMPLE = 300


def main(argv=None):
    args = parse(parser(__doc__, 5000), argv)
    t0 = time.perf_counter()
    optics = paper_optics()
    table = paper_table(args, optics, "astig75")
    model = model_for(args, optics)
    rng = np.random.default_rng(args.seed)
    rows = []
    for d in tqdm(axis(args, DEFOCUS_NM), desc="fig3", unit="point"):
        theta = np.arccos(rng.uniform(0.0, 1.0, args.n))  # uniform on the hemisphere
        phi = rng.uniform(0.0, 2 * math.pi, args.n)
        rois, truth = simulate_rois(None, args.n, theta, phi, float(d), 5e5, background=B ** 2,
                                    model=model,
                                    rng=rng, photons_in_roi=True)
        k = min(CRB_SAMPLE, args.n)
        paper = args.protocol == "paper"
        for panel, params in (PAPER_PANELS if paper else PANELS).items():
            if paper:
                start = random_start(rng, args.n, optics.pixel_size_nm,
                                     phi=None if panel == "a" else phi)
                res = paper_fit(table, rois, start, B * B, params=params)
            else:
                phi0 = rng.uniform(0.0, 2 * math.pi, args.n) if panel == "a" else phi
                res = fit_rois(table, rois, math.pi / 4, phi0, params=params)
            row = {"fig": "fig3", "panel": panel, "params": params, "d_nm": float(d)}
            row.update(error_stats(res, truth))
            # orientation error up to the μ ≡ −μ symmetry: the angle between the axes
            mu_t = _axis(truth.theta, truth.phi)
            mu_f = _axis(res.theta, res.phi)  # canonical: φ may be the given one + π
            ang = np.degrees(np.arccos(np.clip(np.abs(np.sum(mu_t * mu_f, 1)), 0, 1)))
            row["median_axis_error_deg"] = float(np.median(ang))
            #: fits more than 10° off the true axis (a wrong orientation, mostly θ ↔ π − θ)
            row["axis_error_over_10deg"] = float(np.mean(ang > 10.0))
            sample = (theta[:k], phi[:k], truth.x_nm[:k], truth.y_nm[:k], truth.d_nm[:k],
                      truth.photons[:k], truth.background[:k])
            if paper:
                crb = crb_known_nb(table, *sample, params.split("+")[1])
            else:
                crb = crb_table(table, *sample, params=params, photons_in_roi=True)
            row.update({f"crb_{c}": float(np.sqrt(np.mean(crb[c] ** 2))) for c in "xyd"})
            rows.append(row)
    save_figure(args, "fig3", rows, lambda p: plot(rows, p, run_label(args)), t0)
    return rows


def _axis(theta, phi):
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                     np.cos(theta)], axis=1)


def plot(rows, path, label):
    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(7.5, 5.0), sharex=True, squeeze=False)
    titles = {"a": "(a) θ, φ fitted", "b": "(b) φ known, θ fitted"}
    for i, panel in enumerate(("a", "b")):
        sel = [r for r in rows if r["panel"] == panel]
        for j, keys in enumerate((("x", "y"), ("d",))):
            ax = axes[i, j]
            draw_lines(ax, [r["d_nm"] for r in sel], sel, keys)
            ax.set_title(f"{titles[panel]}: {'lateral' if j == 0 else 'axial'}", fontsize=8)
            ax.set_ylabel("nm")
            if i == 1:
                ax.set_xlabel("defocus d (nm)")
            ax.legend(fontsize=6)
    fig.suptitle(f"Fig. 3: orientation fitted, random orientations, b = 100 — σ solid, "
                 f"bias dotted, CRB dashed ({label})", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
