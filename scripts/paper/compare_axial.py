#!/usr/bin/env python
"""The exact axial dipole term against the published code's (docs/physics.md §3).

The published MATLAB code weights the axial dipole component by an extra factor n1 (the
sample's refractive index, 1.33). This script shows what that changes, with the direct
model only (no fits): PSFs of both models and their difference for θ = 0, π/6, π/3, π/2
at d = −500, 0, 500 nm (φ = π/4); the collected power μᵀPμ of each model against θ; and
the CRB of x, y and d (the paper's xyd, N = 5·10⁵ inside the ROI, b = 100) against
defocus. Writes ``compare_axial.csv`` (the CRBs and powers) and ``compare_axial.png``.
Whether the paper's conclusions hold is read from the figure scripts run with
``--axial-term hinterer2022`` next to the default runs (docs/paper-reproduction.md).
"""

import argparse
import math
import time

import numpy as np
from _common import DEFOCUS_NM, THETAS, paper_optics, pyplot, save_figure
from tqdm import tqdm

from psflut import DirectPSF
from psflut.crb import crb_direct

PHI, B, N = math.pi / 4, 100.0, 5e5
PSF_DEFOCUS = (-500.0, 0.0, 500.0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out-dir", default="paper-figures", help="where CSV and PNG go")
    args = ap.parse_args(argv)
    # names the outputs without a suffix: they hold both models
    args.axial_term, args.protocol = "exact", "psflut"
    t0 = time.perf_counter()
    optics = paper_optics()
    models = {a: DirectPSF(optics, axial_term=a) for a in ("exact", "hinterer2022")}
    rows = []
    for (tl, theta), d in tqdm([(t, d) for t in THETAS for d in DEFOCUS_NM],
                               desc="compare_axial", unit="point"):
        row = {"theta": tl, "theta_rad": theta, "d_nm": float(d)}
        for name, m in models.items():
            crb = crb_direct(m, theta, PHI, 0.0, 0.0, float(d), N, B * B, params="xyd",
                             photons_in_roi=True)
            mu = np.array([math.sin(theta) * math.cos(PHI), math.sin(theta) * math.sin(PHI),
                           math.cos(theta)])
            row[f"power_{name}"] = float(mu @ m.pupil_power() @ mu)
            row.update({f"crb_{k}_{name}": v for k, v in crb.items()})
        rows.append(row)
    save_figure(args, "compare_axial", rows, lambda p: plot(models, rows, p), t0)
    return rows


def plot(models, rows, path):
    plt = pyplot()
    fig = plt.figure(figsize=(12.5, 9.0))
    grid = fig.add_gridspec(len(THETAS) + 1, 3 * len(PSF_DEFOCUS))
    for i, (tl, theta) in enumerate(THETAS):
        for j, d in enumerate(PSF_DEFOCUS):
            ex = models["exact"].roi(theta, PHI, 0.0, 0.0, d)
            hi = models["hinterer2022"].roi(theta, PHI, 0.0, 0.0, d)
            peak = ex.max()
            for k, (img, label, cmap, lim) in enumerate((
                    (ex, "exact", "magma", (0, peak)), (hi, "hinterer2022", "magma", (0, peak)),
                    ((hi - ex) / peak, "diff / peak", "RdBu_r", None))):
                ax = fig.add_subplot(grid[i, 3 * j + k])
                if lim is None:
                    m = max(np.abs(img).max(), 1e-12)
                    lim = (-m, m)
                ax.imshow(img, cmap=cmap, vmin=lim[0], vmax=lim[1])
                ax.set_xticks([])
                ax.set_yticks([])
                if k == 2:
                    label += f" ±{lim[1]:.2f}"
                ax.set_title(f"θ={tl} d={d:g}\n{label}", fontsize=6)
    for j, key in enumerate(("x", "y", "d")):
        ax = fig.add_subplot(grid[len(THETAS), 3 * j:3 * j + 3])
        for c, (tl, _) in enumerate(THETAS):
            sel = [r for r in rows if r["theta"] == tl]
            ds = [r["d_nm"] for r in sel]
            ax.plot(ds, [r[f"crb_{key}_exact"] for r in sel], "-", color=f"C{c}",
                    label=f"θ={tl} exact")
            ax.plot(ds, [r[f"crb_{key}_hinterer2022"] for r in sel], "--", color=f"C{c}",
                    label=f"θ={tl} hinterer2022")
        ax.set_title(f"CRB {key} (b = 100, xyd): exact solid, published dashed", fontsize=8)
        ax.set_xlabel("defocus d (nm)")
        ax.set_ylabel("nm")
        if j == 2:
            ax.legend(fontsize=5, ncol=2)
    fig.suptitle("exact axial term vs the published code's (n1 · μz)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
