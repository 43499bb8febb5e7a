#!/usr/bin/env python
"""What makes the paper's Fig. 3(b) precision ~20 nm: one change at a time.

Fig. 3(b): astigmatism, N = 5·10⁵, b = 100, a random orientation per ROI (uniform on
the hemisphere), φ known, θ fitted with x, y, d. The same simulated ROIs are fitted by
variants that each change one thing against the paper's protocol ``paper`` (N =
sum(ROI − b²) and b² known, least squares from x, y uniform in the central 2 × 2 pixels,
d uniform in [−500, 500] nm and θ₀ uniform in [0, π/2], then ML; published axial term):

- ``paper, θ0 = pi/4``: θ starts at π/4 instead of at random;
- ``paper, θ0 = truth``: θ starts at the true value;
- ``paper, xyd0 = truth``: x, y, d start at the true values (θ₀ still random);
- ``paper, no pre-fit``: ML straight from the random start;
- ``paper, exact term``: simulation and table with the exact axial term;
- ``paper, quasi-Newton``: the ML stage by a quasi-Newton method (scipy's BFGS) on the
  normalised images and model, as the paper minimised with MATLAB's ``fminunc``, with
  its default stop (gradient ∞-norm below 10⁻⁶ relative to the start's, parameters in
  nm and rad); on the defocus values of ``--bfgs-defocus`` only (a Python loop per ROI);
- ``psflut``: psflut's own protocol (``fit_rois`` with ``xydNb+theta``, θ₀ = π/4).

Each row: bias and σ of x, y, d; a robust σ (1.4826 × the median absolute deviation:
the σ of the bulk of the fits); the fraction of fits more than 10° off the true axis;
the fraction more than 5 CRB off in x or y; the CRB (N and b known, RMS over the ROIs).
Writes ``fig3_cause.csv`` to ``--out-dir``.
"""

import argparse
import csv
import math
import time
from pathlib import Path

import numpy as np
import scipy.optimize
from _common import DEFOCUS_NM, crb_known_nb, paper_optics
from _paper_fit import paper_fit, random_start
from tqdm import tqdm

from psflut import DirectPSF, Recipe, TableConfig
from psflut.errors import InputError
from psflut.fit import fit_rois
from psflut.simulate import simulate_rois
from psflut.table import build_or_open

B = 100.0
N = 5e5


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=1000, help="ROIs per defocus value")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out-dir", default="paper-figures")
    ap.add_argument("--tables-dir", default="tables")
    ap.add_argument("--bfgs-defocus", default="-500,0,500",
                    help="defocus values (nm) of the quasi-Newton variant, comma-separated")
    ap.add_argument("--coarse", action="store_true", help="every 5th defocus value only")
    args = ap.parse_args(argv)
    bfgs_d = {float(v) for v in args.bfgs_defocus.split(",") if v}
    t0 = time.perf_counter()
    optics = paper_optics()
    tables, models = {}, {}
    for term in ("hinterer2022", "exact"):
        suffix = "" if term == "exact" else f"-{term}"
        path = Path(args.tables_dir) / f"paper-na07-astig75{suffix}.h5"
        tables[term], _ = build_or_open(Recipe(optics, TableConfig(axial_term=term)), path,
                                        validate_n=0, progress=True)
        models[term] = DirectPSF(optics, axial_term=term)
    rng = np.random.default_rng(args.seed)
    pixel = optics.pixel_size_nm
    rows = []
    defocus = list(DEFOCUS_NM)[::5] if args.coarse else list(DEFOCUS_NM)
    for d in tqdm(defocus, desc="fig3_cause", unit="point"):
        n = args.n
        theta = np.arccos(rng.uniform(0.0, 1.0, n))
        phi = rng.uniform(0.0, 2 * math.pi, n)
        sims = {}
        for term in ("hinterer2022", "exact"):
            sims[term] = simulate_rois(None, n, theta, phi, float(d), N, background=B ** 2,
                                       model=models[term], rng=rng, photons_in_roi=True)
        start = random_start(rng, n, pixel, phi=phi)
        variants = {
            "paper": ("hinterer2022", start, True),
            "paper, θ0 = pi/4": ("hinterer2022", dict(start, theta=np.full(n, math.pi / 4)),
                                 True),
            "paper, θ0 = truth": ("hinterer2022", dict(start, theta=theta), True),
            "paper, no pre-fit": ("hinterer2022", start, False),
            "paper, exact term": ("exact", start, True),
        }
        for name, (term, st, prefit) in variants.items():
            rois, truth = sims[term]
            res = paper_fit(tables[term], rois, st, B * B, params="xyd+theta", prefit=prefit)
            rows.append(_row(name, d, res, truth, tables[term]))
        rois, truth = sims["hinterer2022"]
        st = dict(start, x=truth.x_nm, y=truth.y_nm, d=truth.d_nm)
        res = paper_fit(tables["hinterer2022"], rois, st, B * B, params="xyd+theta")
        rows.append(_row("paper, xyd0 = truth", d, res, truth, tables["hinterer2022"]))
        if float(d) in bfgs_d:
            pre = paper_fit(tables["hinterer2022"], rois, start, B * B, params="xyd+theta",
                            ml=False, canonicalize=False)
            res = _quasi_newton(tables["hinterer2022"], rois, pre, phi, B * B)
            rows.append(_row("paper, quasi-Newton", d, res, truth, tables["hinterer2022"]))
        res = fit_rois(tables["hinterer2022"], rois, math.pi / 4, phi, params="xydNb+theta")
        rows.append(_row("psflut", d, res, truth, tables["hinterer2022"]))
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "fig3_cause.csv"
    tmp = path.with_suffix(".csv.part")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)
    print(f"fig3_cause: wrote {path} in {time.perf_counter() - t0:.0f} s")
    return rows


def _axis(theta, phi):
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                     np.cos(theta)], axis=1)


def _row(variant, d, res, truth, table, crb_sample=300):
    row = {"variant": variant, "d_nm": float(d), "n": len(res)}
    errs = {k: getattr(res, f"{k}_nm") - getattr(truth, f"{k}_nm") for k in "xyd"}
    k = min(crb_sample, len(res))
    crb = crb_known_nb(table, truth.theta[:k], truth.phi[:k], truth.x_nm[:k],
                       truth.y_nm[:k], truth.d_nm[:k], truth.photons[:k],
                       truth.background[:k], "theta")
    for c in "xyd":
        e = errs[c]
        row[f"bias_{c}"] = float(e.mean())
        row[f"sigma_{c}"] = float(e.std())
        row[f"robust_sigma_{c}"] = float(1.4826 * np.median(np.abs(e - np.median(e))))
        row[f"crb_{c}"] = float(np.sqrt(np.mean(crb[c] ** 2)))
    ang = np.degrees(np.arccos(np.clip(np.abs(np.sum(
        _axis(truth.theta, truth.phi) * _axis(res.theta, res.phi), 1)), 0, 1)))
    row["axis_error_over_10deg"] = float(np.mean(ang > 10.0))
    row["median_axis_error_deg"] = float(np.median(ang))
    far = (np.abs(errs["x"]) > 5 * row["crb_x"]) | (np.abs(errs["y"]) > 5 * row["crb_y"])
    row["xy_over_5crb"] = float(np.mean(far))
    row["not_converged"] = float(np.mean(np.asarray(res.status) != 0))
    return row


class _QNResult:
    def __init__(self, p, phi, status):
        self.x_nm, self.y_nm, self.d_nm, self.theta = p.T
        self.phi = phi
        self.status = status

    def __len__(self):
        return self.x_nm.size


def _quasi_newton(table, rois, pre, phi, bg):
    """BFGS from the least-squares pre-fit, on the normalised image and model (the
    paper's "fitting was performed on normalized images"), stopping where MATLAB's
    fminunc (quasi-Newton) stops by default: ‖g‖∞ < 10⁻⁶ · max(1, ‖g₀‖∞)."""
    z_all = np.asarray(rois, float)
    out = np.empty((len(pre), 4))
    status = np.zeros(len(pre), np.int64)
    g = table.grid
    lim = table.max_offset_nm(z_all.shape[1])
    for i in range(len(pre)):
        z = z_all[i]
        s = z.sum()
        n_roi = s - bg * z.size
        zn = z / s

        def fun(u, phi_i=phi[i]):
            x, y, d, th = u
            if abs(x) > lim or abs(y) > lim or not g.usable_d_min_nm <= d <= g.usable_d_max_nm:
                return 1e30, np.zeros(4)
            try:
                psf, gr = table.roi(th, phi_i, x, y, d, roi=z.shape[0], derivatives=True,
                                    normalize="roi")
            except InputError:
                return 1e30, np.zeros(4)
            nu = (n_roi * psf + bg) / s
            w = 1.0 - zn / nu
            grad = np.array([np.sum(n_roi / s * gr[k] * w) for k in ("x", "y", "d", "theta")])
            return float(np.sum(nu - zn * np.log(nu))), grad

        u0 = np.array([pre.x_nm[i], pre.y_nm[i], pre.d_nm[i], pre.theta[i]])
        g0 = np.max(np.abs(fun(u0)[1]))
        r = scipy.optimize.minimize(fun, u0, jac=True, method="BFGS",
                                    options={"gtol": 1e-6 * max(1.0, g0), "maxiter": 400})
        out[i] = r.x
        status[i] = 0 if r.success else 1
    return _QNResult(out, phi, status)


if __name__ == "__main__":
    main()
