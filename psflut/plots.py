"""Figures (matplotlib, Agg). Kept out of the numerical core.

matplotlib is imported on the first plot (it costs about half a second), so the modules
that offer a plot stay quick to import.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

__all__ = ["plot_example_psfs", "plot_table_resolution", "plot_localizations"]


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt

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
    plt = _pyplot()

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


def plot_table_resolution(rows, path, axes_labels):
    """The table-resolution study: accuracy and cost against each recipe axis.

    Columns are the varied axes (log x); rows: model error (max, RMS), KL divergence,
    fits (paired difference from direct-model fits and max |bias|, in CRB units), cost
    (file size and fit speed). The base recipe is marked with a ring.

    Parameters
    ----------
    rows : list of dict
        :func:`psflut.study.run_table_resolution` rows.
    path : str or Path
        PNG to write.
    axes_labels : dict
        Axis name -> x-axis label.
    """
    plt = _pyplot()

    names = [a for a in axes_labels if any(r["axis"] == a for r in rows)]
    fig, ax = plt.subplots(4, len(names), figsize=(3.4 * len(names), 9.0), squeeze=False)
    for j, name in enumerate(names):
        sel = sorted((r for r in rows if r["axis"] == name), key=lambda r: r["value"])
        xs = [r["value"] for r in sel]
        base = [r for r in sel if r["is_base"]]

        def line(a, key, style, label, sel=sel, xs=xs, base=base):
            a.plot(xs, [max(r[key], 1e-12) for r in sel], style, label=label)
            for r in base:
                a.plot(r["value"], max(r[key], 1e-12), "o", mfc="none", mec="k", ms=9)

        line(ax[0, j], "max_error_rel", "o-", "max |T−D|/peak")
        line(ax[0, j], "rms_error_rel", "s--", "RMS |T−D|/peak")
        ax[0, j].axhline(1e-3, color="r", lw=0.7, ls=":", label="target 1e-3")
        line(ax[1, j], "kl_mean", "o-", "mean KL (N = 5e5, b = 0)")
        line(ax[2, j], "paired_p95_over_crb", "o-", "p95 |table − direct fit| / CRB")
        if all("paired_p95_hi_over_crb" in r for r in sel):  # its 95 % interval
            ax[2, j].fill_between(xs, [max(r["paired_p95_lo_over_crb"], 1e-12) for r in sel],
                                  [max(r["paired_p95_hi_over_crb"], 1e-12) for r in sel],
                                  alpha=0.25, lw=0)
        line(ax[2, j], "max_bias_over_crb", "s--", "max |bias| / CRB")
        ax[2, j].axhline(0.1, color="r", lw=0.7, ls=":", label="0.1 CRB")
        line(ax[3, j], "file_bytes", "o-", "file size (bytes)")
        speed = ax[3, j].twinx()
        speed.plot(xs, [r["fits_per_s"] for r in sel], "g^-", label="fits/s")
        speed.plot(xs, [r["fits_per_s_per_roi_orientation"] for r in sel], "gv:",
                   label="fits/s, per-ROI θ")
        speed.set_ylim(bottom=0)
        speed.tick_params(axis="y", colors="g", labelsize=7)
        for i in range(4):
            a = ax[i, j]
            a.set_xscale("log")
            a.set_yscale("log")
            a.set_xticks(xs, [f"{v:g}" for v in xs])
            a.minorticks_off()
            lo, hi = a.get_ylim()
            if hi / lo < 10:  # at least a decade: flat curves must look flat
                mid = math.sqrt(lo * hi)
                a.set_ylim(mid / 3.2, mid * 3.2)
            a.tick_params(labelsize=7)
            if j == 0:
                ax[i, j].legend(fontsize=6)
        speed.legend(fontsize=6, loc="lower right")
        ax[3, j].set_xlabel(axes_labels[name], fontsize=8)
    fig.suptitle("PSF table resolution against the direct model (ring: base recipe)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_localizations(cols, meta, path, render_nm: float = 10.0):
    """Rendered super-resolution image, CRB histogram and z histogram of a localization
    file (converged fits only). Returns ``path``."""
    plt = _pyplot()

    ok = cols["status"] == 0
    pix = float(meta["pixel_size_nm"])
    h, w = meta["frame_shape"]
    fig, ax = plt.subplots(1, 3, figsize=(13, 4.2))
    nx, ny = max(1, int(w * pix / render_nm)), max(1, int(h * pix / render_nm))
    img, _, _ = np.histogram2d(cols["y_nm"][ok], cols["x_nm"][ok], bins=(ny, nx),
                               range=((-0.5 * pix, (h - 0.5) * pix), (-0.5 * pix, (w - 0.5) * pix)))
    # each localization as a Gaussian of 2 render pixels, so sparse data stay visible
    img = ndimage.gaussian_filter(img, 2.0)
    ax[0].imshow(img, cmap="magma", vmax=max(img.max() * 0.5, 1e-12),
                 extent=(-0.5 * pix / 1e3, (w - 0.5) * pix / 1e3, (h - 0.5) * pix / 1e3,
                         -0.5 * pix / 1e3))
    ax[0].set_title(f"{ok.sum()} localizations, {render_nm:g} nm pixels", fontsize=9)
    ax[0].set_xlabel("x (µm)")
    ax[0].set_ylabel("y (µm)")
    for k, c in (("crb_x_nm", "C0"), ("crb_y_nm", "C1")):
        ax[1].hist(cols[k][ok], bins=50, histtype="step", color=c, label=k)
    ax[1].set_xlabel("CRB (nm)")
    ax[1].legend(fontsize=8)
    ax[2].hist(cols["z_nm"][ok], bins=50, color="C2")
    ax[2].set_xlabel("z = fitted defocus (nm)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_calibration(res, path, bead: int = 0, planes: int = 7):
    """Calibration report: data, model and residual of one bead at ``planes`` planes, and
    the fitted coefficients with error bars (docs/calibration.md).

    Parameters
    ----------
    res : psflut.calibrate.CalibrationResult
    path : path of the PNG
    """
    plt = _pyplot()
    K = res.data.shape[1]
    ks = np.unique(np.linspace(0, K - 1, min(planes, K)).round().astype(int))
    fig = plt.figure(figsize=(1.6 * len(ks) + 0.5, 7.2))
    grid = fig.add_gridspec(4, len(ks), height_ratios=(1, 1, 1, 1.3))
    data = res.data[bead]
    model = res.model[bead]
    for col, k in enumerate(ks):
        _data_model_residual(fig, grid, col, data[k], model[k],
                             f"d = {res.defocus_nm[k] + res.focus_offsets_nm[bead]:.0f} nm")
    _coefficients(fig.add_subplot(grid[3, :]), res,
                  f"{res.data.shape[0]} beads; bead {bead} shown")
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)


def plot_in_situ(res, path, molecules: int = 7):
    """In-situ calibration report: data, model and residual of ``molecules`` molecules
    across the defocus range, the fitted coefficients with error bars, and the molecules'
    p-values with the base recipe and calibrated (docs/calibration.md, "In situ").

    Parameters
    ----------
    res : psflut.insitu.InSituResult
    path : path of the PNG
    """
    plt = _pyplot()
    d = res.local["d"]
    order = np.argsort(d, kind="stable")
    show = order[np.unique(np.linspace(0, d.size - 1, min(molecules, d.size)).round()
                           .astype(int))]
    fig = plt.figure(figsize=(1.6 * len(show) + 0.5, 8.4))
    grid = fig.add_gridspec(5, len(show), height_ratios=(1, 1, 1, 1.3, 1.3))
    for col, i in enumerate(show):
        _data_model_residual(fig, grid, col, res.data[i], res.model[i],
                             f"d = {d[i]:.0f} nm\nθ = {res.local['theta'][i]:.2f}")
    _coefficients(fig.add_subplot(grid[3, :]), res, f"{d.size} molecules")
    ax = fig.add_subplot(grid[4, :])
    bins = np.linspace(0, 1, 21)
    for p, label in ((res.p_values_start, "base recipe"), (res.p_values, "calibrated")):
        ax.hist(p, bins=bins, histtype="step", label=label)
    ax.set_xlabel("p-value per molecule (uniform when the model is right)")
    ax.set_ylabel("molecules")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)


def _data_model_residual(fig, grid, col, data, model, title):
    """Column ``col`` of a calibration report: data, model, residual / √model."""
    vmax = max(data.max(), model.max())
    for row, (img, label, kw) in enumerate((
            (data, "data", dict(vmin=0, vmax=vmax, cmap="magma")),
            (model, "model", dict(vmin=0, vmax=vmax, cmap="magma")),
            ((data - model) / np.sqrt(model), "residual / √model",
             dict(vmin=-4, vmax=4, cmap="RdBu_r")))):
        ax = fig.add_subplot(grid[row, col])
        ax.imshow(img, **kw)
        ax.set_xticks([])
        ax.set_yticks([])
        if col == 0:
            ax.set_ylabel(label, fontsize=8)
        if row == 0:
            ax.set_title(title, fontsize=8)


def _coefficients(ax, res, title):
    """The fitted coefficients with their standard errors as error bars."""
    ax.errorbar([f"Z{j}" for j in res.noll], res.coefficients, yerr=res.standard_errors,
                fmt="o", capsize=3)
    ax.axhline(0, color="0.7", lw=0.8)
    ax.set_ylabel("coefficient (rad RMS)")
    ax.set_title(title, fontsize=9)
