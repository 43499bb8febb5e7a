"""Figures (matplotlib, Agg). Kept out of the numerical core."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["plot_example_psfs"]

THETAS = (("π/2", math.pi / 2), ("π/3", math.pi / 3), ("π/6", math.pi / 6), ("0", 0.0))


def plot_example_psfs(path, models, defocus_nm=(-500.0, 0.0, 500.0), phi=math.pi / 4,
                      roi=17, oversampling=9):
    """Grid of PSFs like the paper's Fig. 1: rows θ, columns (model, defocus).

    Parameters
    ----------
    path : str or Path
        PNG to write.
    models : dict of str to DirectPSF
        Column-group label -> model (e.g. without and with astigmatism).
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [(label, m, d) for label, m in models.items() for d in defocus_nm]
    fig, axes = plt.subplots(len(THETAS), len(cols), figsize=(1.6 * len(cols), 1.7 * len(THETAS)),
                             squeeze=False)
    for r, (tlabel, theta) in enumerate(THETAS):
        for c, (label, m, d) in enumerate(cols):
            img = m.roi(theta, phi, d_nm=d, roi=roi, oversampling=oversampling)
            ax = axes[r, c]
            ax.imshow(img, cmap="magma", interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"{label}\nd = {d:+.0f} nm", fontsize=8)
            if c == 0:
                ax.set_ylabel(f"θ = {tlabel}", fontsize=9)
    fig.suptitle(f"Fixed-dipole PSFs, φ = π/4, {roi}×{roi} px", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return np.asarray(path)
