"""Shared machinery of the paper-figure scripts (Hinterer, Schneider et al., PLoS One 2022).

Every figure follows the paper's protocol (its Suppl. Table 1): a fixed dipole at a
random position in the central 2 x 2 pixels, N photons inside the 17 x 17 ROI, Poisson
background of mean b² per pixel, simulated with the direct model at 9 x 9 sub-samples
per pixel, then fitted. Fits use a PSF table and the paper's parameter set ``xyd``
(N = sum(ROI − b²) and b² known, ROI-normalised model), the orientation handed to the
fitter with the figure's angle noise. The CRB is the table's, for the same parameter
set, taken as the root-mean-square over a 3 x 3 set of positions inside the central
pixels (the fits spread over them).

``--protocol paper`` fits instead as the paper did (``_paper_fit``): a least-squares
pre-fit from x, y uniform in the central 2 × 2 pixels and d uniform in [−500, 500] nm,
then ML, with N = sum(ROI − b²) and b² known in every figure (Fig. 3 included), and the
published code's axial term unless ``--axial-term`` says otherwise.

Outputs go to ``--out-dir`` (default ``paper-figures/``): ``<fig>.csv`` with every
plotted number and ``<fig>.png``; the suffix ``-hinterer2022`` marks psflut-protocol runs
with the published code's axial term, ``-paper`` paper-protocol runs (``-paper-exact``
with the exact term). Tables are built on first use into ``tables/`` and reused.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import time
from pathlib import Path

import numpy as np
from _paper_fit import paper_fit, random_start
from tqdm import tqdm

from psflut import DirectPSF, OpticalSystem, Recipe, TableConfig
from psflut.crb import crb_from_fisher, crb_table, expected_counts, poisson_fisher
from psflut.fit import fit_rois
from psflut.simulate import simulate_rois
from psflut.status import FitStatus
from psflut.table import build_or_open

THETAS = (("π/2", math.pi / 2), ("π/3", math.pi / 3), ("π/6", math.pi / 6), ("0", 0.0))
#: Reduced excitation: θ = 0 is never excited, the paper uses π/16 instead.
THETAS_REDUCED = THETAS[:3] + (("π/16", math.pi / 16),)
DEFOCUS_NM = np.arange(-500.0, 500.0 + 1e-9, 100.0)
#: Fits that produced an estimate (all but BAD_INPUT and FAILED) enter bias and σ.
ESTIMATED = (FitStatus.CONVERGED, FitStatus.MAX_ITERATIONS, FitStatus.HIT_BOUND)
AXIAL_TERMS = ("exact", "hinterer2022")
PROTOCOLS = ("psflut", "paper")


def parser(doc: str, n_default: int) -> argparse.ArgumentParser:
    """The options every figure script takes."""
    ap = argparse.ArgumentParser(description=doc,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=n_default,
                    help=f"fits per point (default {n_default}, as in the paper)")
    ap.add_argument("--protocol", choices=PROTOCOLS, default="psflut",
                    help="psflut: psflut's fitter and starts (default); paper: the paper's "
                    "random start, least-squares pre-fit, N and b known, published axial "
                    "term")
    ap.add_argument("--axial-term", choices=AXIAL_TERMS, default=None,
                    help="axial dipole term of simulation and table (default exact; "
                    "hinterer2022 with --protocol paper)")
    ap.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    ap.add_argument("--out-dir", default="paper-figures", help="where CSV and PNG go")
    ap.add_argument("--tables-dir", default="tables", help="where tables are built/reused")
    ap.add_argument("--coarse", action="store_true",
                    help="every 5th point of the x axis only (smoke tests)")
    ap.add_argument("--validate-n", type=int, default=500,
                    help="configurations a newly built table is validated with (default 500)")
    return ap


def parse(ap: argparse.ArgumentParser, argv):
    args = ap.parse_args(argv)
    if args.n < 2:
        ap.error("--n must be at least 2 (a standard deviation needs two fits)")
    if args.axial_term is None:
        args.axial_term = "hinterer2022" if args.protocol == "paper" else "exact"
    return args


def run_tag(protocol: str, axial_term: str) -> str:
    """File-name suffix of a run: "" (psflut, exact), "-hinterer2022", "-paper"
    (paper protocol, published term) or "-paper-exact"."""
    if protocol == "paper":
        return "-paper" + ("" if axial_term == "hinterer2022" else f"-{axial_term}")
    return "" if axial_term == "exact" else f"-{axial_term}"


def run_label(args) -> str:
    """Plot caption of a run's protocol and axial term."""
    return f"{args.protocol} protocol, {args.axial_term} axial term"


def axis(args, values):
    """The x-axis values of a figure: all of them, or every 5th with ``--coarse``."""
    values = list(values)
    return values[::5] if args.coarse else values


def paper_optics(astigmatism: bool = True, pixel_nm: float = 108.0) -> OpticalSystem:
    """The paper's system; without astigmatism the Zernike set is empty."""
    base = OpticalSystem()
    return base.replace(zernike=base.zernike if astigmatism else {}, pixel_size_nm=pixel_nm)


def paper_table(args, optics: OpticalSystem, label: str, **table_changes):
    """Build or reuse the table of ``optics`` for this run's axial term.

    ``label`` names the file: ``<tables-dir>/paper-na07-<label>[-hinterer2022].h5``.
    """
    recipe = Recipe(optics, TableConfig(axial_term=args.axial_term, **table_changes))
    suffix = "" if args.axial_term == "exact" else f"-{args.axial_term}"
    path = Path(args.tables_dir) / f"paper-na07-{label}{suffix}.h5"
    table, built = build_or_open(recipe, path, validate_n=args.validate_n, progress=True)
    print(f"{'built' if built else 'reusing'} {path}")
    return table


def model_for(args, optics: OpticalSystem) -> DirectPSF:
    return DirectPSF(optics, axial_term=args.axial_term)


def output(args, fig: str, ext: str) -> Path:
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return out / f"{fig}{run_tag(args.protocol, args.axial_term)}.{ext}"


def rms_crb(table, theta, phi, d_nm, photons, background, roi=17, params="xyd",
            photons_in_roi=True):
    """CRB as the RMS over a 3 x 3 set of emitter positions in the central pixels."""
    h = table.optics.pixel_size_nm / 2
    xs, ys = (a.ravel() for a in np.meshgrid([-h, 0.0, h], [-h, 0.0, h]))
    crb = crb_table(table, np.full(9, theta), np.full(9, phi), xs, ys, np.full(9, d_nm),
                    np.full(9, photons), np.full(9, background), roi=roi, params=params,
                    photons_in_roi=photons_in_roi)
    return {k: float(np.sqrt(np.mean(v ** 2))) for k, v in crb.items()}


def crb_known_nb(table, theta, phi, x_nm, y_nm, d_nm, photons, background, orientation):
    """CRB of x, y, d and the orientation with N and b known (the paper's Fig. 3 fit).

    ``orientation`` is "theta" or "thetaphi"; N counts the photons inside the ROI. The
    Fisher matrix of ``xydNb+<orientation>`` with the N and b rows and columns removed.
    """
    mu, jac = expected_counts(table, theta, phi, x_nm, y_nm, d_nm, photons, background,
                              oversampling=None, photons_in_roi=True,
                              params=f"xydNb+{orientation}")
    keep = [0, 1, 2] + list(range(5, jac.shape[1]))
    sd = crb_from_fisher(poisson_fisher(jac[:, keep], mu))
    return {k: sd[:, i] for i, k in enumerate("xyd")}


def error_stats(res, truth, keys=("x", "y", "d")) -> dict:
    """Bias, σ and status fractions of one point (bias and σ over estimated fits)."""
    ok = np.isin(res.status, [int(s) for s in ESTIMATED])
    row = {"n": len(res), "converged": float(np.mean(res.status == FitStatus.CONVERGED)),
           "hit_bound": float(np.mean(res.status == FitStatus.HIT_BOUND)),
           "not_estimated": float(np.mean(~ok))}
    for k in keys:
        err = getattr(res, f"{k}_nm")[ok] - getattr(truth, f"{k}_nm")[ok]
        row[f"bias_{k}"] = float(err.mean()) if err.size else 0.0
        row[f"sigma_{k}"] = float(err.std()) if err.size > 1 else 0.0
    return row


@dataclasses.dataclass(frozen=True)
class DefocusFigure:
    """One of the paper's defocus sweeps: a panel per θ, x axis defocus −500…500 nm."""

    fig: str
    title: str
    phi: float = math.pi / 4
    astigmatism: bool = True
    b: float = 0.0
    angle_noise_deg: tuple = (0.0, 0.0)
    photons: float = 5e5
    reduced_excitation: bool = False
    pixel_nm: float = 108.0
    #: "robust": the fitter's defocus scan; "random": one start uniform in [−500, 500] nm
    #: (x, y from the centroid). ``--protocol paper`` replaces both by "paper".
    starts: tuple = ("robust",)


_ASTIG = "Z6 = 0.7 rad"
DEFOCUS_FIGURES = {f.fig: f for f in (
    DefocusFigure("fig2", "Fig. 2: no astigmatism, b = 300", astigmatism=False, b=300.0,
                  starts=("random", "robust")),
    DefocusFigure("figS2", "Fig. S2: no astigmatism, b = 100", astigmatism=False, b=100.0,
                  starts=("random", "robust")),
    DefocusFigure("fig4", f"Fig. 4: {_ASTIG}, b = 0"),
    DefocusFigure("figS3", f"Fig. S3: {_ASTIG}, b = 0, φ = 0", phi=0.0),
    DefocusFigure("figS4", f"Fig. S4: {_ASTIG}, b = 0, N = 5·10⁴", photons=5e4),
    DefocusFigure("figS5", f"Fig. S5: {_ASTIG}, b = 0, pixel 216 nm", pixel_nm=216.0),
    DefocusFigure("fig5", f"Fig. 5: {_ASTIG}, b = 100", b=100.0),
    DefocusFigure("figS6", f"Fig. S6: {_ASTIG}, b = 300", b=300.0),
    DefocusFigure("fig7", f"Fig. 7: {_ASTIG}, b = 100, angle noise 2°/2°", b=100.0,
                  angle_noise_deg=(2.0, 2.0)),
    DefocusFigure("figS7", f"Fig. S7: {_ASTIG}, b = 300, angle noise 2°/2°", b=300.0,
                  angle_noise_deg=(2.0, 2.0)),
    DefocusFigure("figS8", f"Fig. S8: {_ASTIG}, b = 100, angle noise 4°/2°", b=100.0,
                  angle_noise_deg=(4.0, 2.0)),
    DefocusFigure("figS9", f"Fig. S9: {_ASTIG}, b = 300, angle noise 4°/2°", b=300.0,
                  angle_noise_deg=(4.0, 2.0)),
    DefocusFigure("figS10", f"Fig. S10: {_ASTIG}, b = 0, reduced excitation",
                  reduced_excitation=True),
    DefocusFigure("fig8", f"Fig. 8: {_ASTIG}, b = 100, reduced excitation, angle noise "
                  "2°/2°", b=100.0, angle_noise_deg=(2.0, 2.0), reduced_excitation=True),
)}


def table_label(spec: DefocusFigure) -> str:
    label = "astig75" if spec.astigmatism else "noastig"
    return label if spec.pixel_nm == 108.0 else f"{label}-px{spec.pixel_nm:g}"


def run_defocus_figure(fig: str, argv=None) -> list[dict]:
    """Run one defocus-sweep figure end to end: simulate, fit, CSV, PNG."""
    spec = DEFOCUS_FIGURES[fig]
    args = parse(parser(f"{spec.title} (Hinterer, Schneider et al. 2022).\n\n" + __doc__,
                        1000), argv)
    t0 = time.perf_counter()
    optics = paper_optics(spec.astigmatism, spec.pixel_nm)
    table = paper_table(args, optics, table_label(spec))
    model = model_for(args, optics)
    rng = np.random.default_rng(args.seed)
    thetas = THETAS_REDUCED if spec.reduced_excitation else THETAS
    bg = spec.b ** 2
    starts = ("paper",) if args.protocol == "paper" else spec.starts
    rows = []
    jobs = [(tl, t, d) for tl, t in thetas for d in axis(args, DEFOCUS_NM)]
    for tl, theta, d in tqdm(jobs, desc=fig, unit="point"):
        rois, truth = simulate_rois(None, args.n, theta, spec.phi, float(d), spec.photons,
                                    background=spec.b ** 2, model=model, rng=rng,
                                    photons_in_roi=True,
                                    reduced_excitation=spec.reduced_excitation,
                                    angle_noise_deg=spec.angle_noise_deg)
        n_eff = float(truth.photons[0])
        crb = rms_crb(table, theta, spec.phi, float(d), n_eff, bg)
        for start in starts:
            if start == "paper":
                res = paper_fit(table, rois, random_start(rng, args.n, spec.pixel_nm,
                                                          truth.theta_fit, truth.phi_fit), bg)
            else:
                kw = {}
                if start == "random":
                    kw["d_start_nm"] = rng.uniform(-500.0, 500.0, args.n)
                res = fit_rois(table, rois, truth.theta_fit, truth.phi_fit, params="xyd",
                               background=bg, **kw)
            row = {"fig": fig, "start": start, "theta": tl, "theta_rad": theta,
                   "d_nm": float(d), "photons": n_eff, "b": spec.b}
            row.update(error_stats(res, truth))
            row.update({f"crb_{k}": v for k, v in crb.items()})
            rows.append(row)
    save_figure(args, fig, rows, lambda p: plot_defocus(rows, p, spec, starts,
                                                        run_label(args)), t0)
    return rows


def save_figure(args, fig: str, rows: list[dict], draw, t0: float) -> None:
    """Write ``<fig>.csv``, draw ``<fig>.png`` with ``draw(path)`` and report the time.

    Both files appear only complete (written beside and renamed), so ``run_all.py
    --skip-existing`` never takes an interrupted figure for a finished one.
    """
    csv_path, png_path = output(args, fig, "csv"), output(args, fig, "png")
    write_csv(rows, csv_path)
    tmp = png_path.with_name(png_path.stem + ".part.png")
    draw(tmp)
    tmp.replace(png_path)
    print(f"{fig}: wrote {csv_path} and {png_path} in {time.perf_counter() - t0:.0f} s")


def write_csv(rows: list[dict], path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".part")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)


def pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


COLOURS = {"x": "k", "y": "0.55", "d": "darkviolet"}


def draw_lines(ax, xs, rows, keys, crb=True):
    """σ solid, bias dotted, CRB dashed for each key (the paper's line styles)."""
    for k in keys:
        c = COLOURS[k]
        ax.plot(xs, [r[f"sigma_{k}"] for r in rows], "-", color=c, label=f"σ{k}")
        ax.plot(xs, [r[f"bias_{k}"] for r in rows], ":", color=c, label=f"μ{k}")
        if crb:
            ax.plot(xs, [r[f"crb_{k}"] for r in rows], "--", color=c, lw=0.9,
                    label=f"CRB {k}")
    ax.axhline(0.0, color="0.85", lw=0.6, zorder=0)


def plot_defocus(rows, path, spec: DefocusFigure, starts, label: str) -> None:
    plt = pyplot()
    thetas = [tl for tl, _ in (THETAS_REDUCED if spec.reduced_excitation else THETAS)]
    groups = [(s, keys) for s in starts for keys in (("x", "y"), ("d",))]
    fig, axes = plt.subplots(len(groups), len(thetas), figsize=(3.1 * len(thetas),
                             2.3 * len(groups)), squeeze=False, sharex=True)
    for i, (start, keys) in enumerate(groups):
        for j, tl in enumerate(thetas):
            ax = axes[i, j]
            sel = [r for r in rows if r["theta"] == tl and r["start"] == start]
            # without astigmatism the defocus CRB diverges at d = 0: not drawn
            draw_lines(ax, [r["d_nm"] for r in sel], sel, keys,
                       crb=spec.astigmatism or keys != ("d",))
            title = f"θ = {tl}"
            if spec.reduced_excitation:
                title += f", N = {sel[0]['photons']:.2g}"
            if len(starts) > 1:
                title += f" ({start} start)"
            ax.set_title(title, fontsize=8)
            if j == 0:
                ax.set_ylabel(("lateral" if keys != ("d",) else "axial") + " (nm)")
            if i == len(groups) - 1:
                ax.set_xlabel("defocus d (nm)")
            if j == len(thetas) - 1:
                ax.legend(fontsize=6, loc="best")
    fig.suptitle(f"{spec.title} — σ solid, bias dotted, CRB dashed ({label})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
