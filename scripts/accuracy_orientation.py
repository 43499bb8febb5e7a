#!/usr/bin/env python
"""Monte-Carlo accuracy of the orientation fit (and of the mobility fit); CSV + Markdown.

Fixed dipoles: ROIs of the default table's optics simulated with the direct model (q = 9,
17 x 17 px, true positions uniform in the central 2 x 2 px, φ uniform per ROI, d = −300
and +300 nm), N 5·10³ … 5·10⁵, θ 0.1 … π/2, b² 10 and 100, fitted with
``fit_orientation`` (the moment start) and, in the same run, with the four-start fit
(``starts=ORIENTATION_STARTS``, the previous default). Per point: bias and σ of x, y, d,
θ, φ (the axis error along the truth's θ and φ directions) in units of each ROI's
7-parameter CRB at the truth
(``crb_table(..., params="xydNb+thetaphi")``), the gross outliers (position > 5 CRB, or
dipole axis > 5 axis-CRBs off, μ ≡ −μ; the axis CRB is sqrt(crb_θ² + sin²θ crb_φ²)) and
how many of them are flagged (``ambiguous``, p < 10⁻³ or not CONVERGED).

Wobbling dipoles (``--wobble``): a cone of half-angle 0–45° (γ = cos α (1 + cos α)/2)
about θ₀ = 0.5 and 1.0 (φ₀ = 1 rad), d = ±300 nm, N 2·10⁴ and 10⁵, b² = 20, fitted
with ``params="xydNb+thetaphi+gamma"`` and with the fixed-dipole fit: bias of x, y along
the azimuth, of d and γ in CRB units, σ/CRB of γ.

Writes ``accuracy_orientation.csv`` (and ``accuracy_wobble.csv``) into ``--out-dir`` and
prints Markdown tables.
"""

import argparse
import csv
import math
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from psflut import DirectPSF
from psflut.crb import crb_table
from psflut.fit import ORIENTATION_STARTS, fit_orientation
from psflut.orientation import cone_gamma
from psflut.simulate import simulate_rois
from psflut.table import open_table

ap = argparse.ArgumentParser(description=__doc__,
                             formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--n", type=int, default=500, help="fits per point and defocus (default 500)")
ap.add_argument("--table", default="default")
ap.add_argument("--out-dir", default="accuracy-orientation")
ap.add_argument("--wobble", action="store_true", help="the wobbling-dipole study instead")
ap.add_argument("--no-old", action="store_true", help="skip the four-start comparison")
ap.add_argument("--seed", type=int, default=0)
args = ap.parse_args()

PHOTONS = (5e3, 2e4, 1e5, 5e5)
THETAS = (0.1, math.pi / 6, math.pi / 3, math.pi / 2)
BACKGROUNDS = (10.0, 100.0)
DEFOCUS = (-300.0, 300.0)
KEYS = ("x", "y", "d", "theta", "phi")


def axis(theta, phi):
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                     np.cos(theta)], axis=-1)


def errors(res, truth):
    """Per-ROI errors of x, y, d (nm) and of the dipole axis (rad): its components along
    the truth's θ and φ directions (the fitted axis taken with the sign nearest the truth,
    μ ≡ −μ, so θ near π/2 is not folded at the equator), and the angle between the axes."""
    err = {"x": res.x_nm - truth.x_nm, "y": res.y_nm - truth.y_nm, "d": res.d_nm - truth.d_nm}
    mu_t = axis(truth.theta, truth.phi)
    mu_f = axis(res.theta, res.phi)
    dot = np.sum(mu_f * mu_t, axis=1)
    mu_f = mu_f * np.where(dot < 0, -1.0, 1.0)[:, None]
    st, ct = np.sin(truth.theta), np.cos(truth.theta)
    sp, cp = np.sin(truth.phi), np.cos(truth.phi)
    e_theta = np.stack([ct * cp, ct * sp, -st], axis=1)
    e_phi = np.stack([-sp, cp, np.zeros_like(sp)], axis=1)
    err["theta"] = np.sum(mu_f * e_theta, axis=1)
    err["phi"] = np.sum(mu_f * e_phi, axis=1) / st
    return err, np.arccos(np.clip(np.abs(dot), 0.0, 1.0))


def fixed_study(table, model, rng):
    rows = []
    jobs = [(n, t, b) for n in PHOTONS for t in THETAS for b in BACKGROUNDS]
    timing = {"new": 0.0, "old": 0.0, "fits": 0}
    for photons, theta, b2 in tqdm(jobs, desc="orientation accuracy", unit="point"):
        parts = []
        for d in DEFOCUS:
            phi = rng.uniform(0, 2 * math.pi, args.n)
            parts.append(simulate_rois(table.optics, args.n, np.full(args.n, theta), phi, d,
                                       photons, background=b2, rng=rng, model=model))
        rois = np.concatenate([p[0] for p in parts])
        truth = type(parts[0][1])(**{k: np.concatenate([getattr(p[1], k) for p in parts])
                                     for k in parts[0][1].to_dict()})
        crb = crb_table(table, truth.theta, truth.phi, truth.x_nm, truth.y_nm, truth.d_nm,
                        truth.photons, truth.background, params="xydNb+thetaphi")
        ax_crb = np.hypot(crb["theta"], np.sin(truth.theta) * crb["phi"])
        fits = {}
        t0 = time.perf_counter()
        fits["new"] = fit_orientation(table, rois)[0]
        t1 = time.perf_counter()
        timing["new"] += t1 - t0
        if not args.no_old:
            fits["old"] = fit_orientation(table, rois, starts=ORIENTATION_STARTS)[0]
            timing["old"] += time.perf_counter() - t1
        timing["fits"] += rois.shape[0]
        for label, res in fits.items():
            err, ang = errors(res, truth)
            ok = res.status == 0
            row = {"fit": label, "photons": photons, "theta": theta, "b2": b2,
                   "n": rois.shape[0], "converged": ok.mean()}
            gross = ((np.abs(err["x"]) > 5 * crb["x"]) | (np.abs(err["y"]) > 5 * crb["y"])
                     | (ang > 5 * ax_crb))
            flagged = res.ambiguous | (res.p_value < 1e-3) | ~ok
            row.update(gross=int(gross.sum()), gross_flagged=int((gross & flagged).sum()),
                       ambiguous=int(res.ambiguous.sum()))
            keep = ok & ~gross
            for k in KEYS:
                u = err[k][keep] / crb[k][keep]
                row[f"bias_{k}"] = u.mean()
                row[f"sigma_{k}"] = u.std()
            rows.append(row)
    return rows, timing


def wobble_study(table, model, rng):
    rows = []
    jobs = [(a, t0, n) for a in (0, 10, 20, 30, 45) for t0 in (0.5, 1.0) for n in (2e4, 1e5)]
    phi0 = 1.0
    for alpha, theta0, photons in tqdm(jobs, desc="wobble", unit="point"):
        gamma = float(cone_gamma(math.radians(alpha)))
        for d in DEFOCUS:
            rois, truth = simulate_rois(table.optics, args.n, theta0, phi0, d, photons,
                                        background=20.0, rng=rng, model=model, gamma=gamma)
            crb = crb_table(table, theta0, phi0, 0.0, 0.0, d, photons, 20.0,
                            params="xydNb+thetaphi+gamma", gamma=gamma)
            for label, params in (("+gamma", "xydNb+thetaphi+gamma"),
                                  ("fixed", "xydNb+thetaphi")):
                res = fit_orientation(table, rois, params=params)[0]
                ok = res.status == 0
                along = ((res.x_nm - truth.x_nm) * math.cos(phi0)
                         + (res.y_nm - truth.y_nm) * math.sin(phi0))
                row = {"fit": label, "cone_deg": alpha, "gamma": gamma, "theta0": theta0,
                       "d_nm": d, "photons": photons, "converged": ok.mean(),
                       "bias_along_nm": along[ok].mean(),
                       "bias_along_crb": along[ok].mean() / crb["x"],
                       "bias_d_crb": (res.d_nm - truth.d_nm)[ok].mean() / crb["d"],
                       "poor_fits": float(np.mean(res.p_value < 1e-3))}
                if label == "+gamma":
                    row["bias_gamma_crb"] = (res.gamma[ok].mean() - gamma) / crb["gamma"]
                    row["sigma_gamma_crb"] = res.gamma[ok].std() / crb["gamma"]
                rows.append(row)
    return rows


def write(rows, path):
    fields = list(dict.fromkeys(k for r in rows for k in r))
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)


def main():
    table = open_table(args.table, progress=False)
    model = DirectPSF(table.optics)
    rng = np.random.default_rng(args.seed)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # warm-up: compile the kernels before anything is timed
    warm, _ = simulate_rois(table.optics, 16, 1.0, 0.5, 0.0, 1e5, background=9.0, rng=1,
                            model=model)
    fit_orientation(table, warm)
    fit_orientation(table, warm, starts=ORIENTATION_STARTS)
    if args.wobble:
        rows = wobble_study(table, model, rng)
        write(rows, out / "accuracy_wobble.csv")
        print("| fit | cone | γ | θ₀ | d nm | N | bias along (nm / CRB) | bias d (CRB) "
              "| bias γ (CRB) | σγ/CRB | p<1e-3 |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['fit']} | {r['cone_deg']}° | {r['gamma']:.3f} | {r['theta0']} | "
                  f"{r['d_nm']:+.0f} | {r['photons']:.0e} | {r['bias_along_nm']:+.2f} / "
                  f"{r['bias_along_crb']:+.2f} | {r['bias_d_crb']:+.2f} | "
                  f"{r.get('bias_gamma_crb', float('nan')):+.2f} | "
                  f"{r.get('sigma_gamma_crb', float('nan')):.2f} | {r['poor_fits']:.3f} |")
        return
    rows, timing = fixed_study(table, model, rng)
    write(rows, out / "accuracy_orientation.csv")
    print("| fit | N | θ | b² | bias x y d θ φ (CRB) | σ/CRB x y d θ φ | gross (flagged) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        b = " ".join(f"{r[f'bias_{k}']:+.2f}" for k in KEYS)
        s = " ".join(f"{r[f'sigma_{k}']:.2f}" for k in KEYS)
        print(f"| {r['fit']} | {r['photons']:.0e} | {r['theta']:.2f} | {r['b2']:g} | {b} | {s} "
              f"| {r['gross']} ({r['gross_flagged']}) |")
    for label in ("new", "old"):
        sel = [r for r in rows if r["fit"] == label]
        if not sel:
            continue
        n = sum(r["n"] for r in sel)
        hi = [r for r in sel if r["photons"] >= 2e4]
        n_hi = sum(r["n"] for r in hi)
        g_hi = sum(r["gross"] for r in hi)
        print(f"{label}: {n} fits, {timing[label]:.1f} s ({timing['fits'] / timing[label]:.0f} "
              f"fits/s); gross outliers at N >= 2e4: {g_hi} of {n_hi} "
              f"({100 * g_hi / n_hi:.3f} %), {sum(r['gross_flagged'] for r in hi)} flagged; "
              f"all N: {sum(r['gross'] for r in sel)}, "
              f"{sum(r['gross_flagged'] for r in sel)} flagged")


if __name__ == "__main__":
    main()
