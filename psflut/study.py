"""Accuracy against table resolution: the study that sets the default recipe.

One axis of the recipe is varied at a time around a base recipe (the built-in default
unless given): spline nodes per pixel s, defocus step Δd, pixel-integration sub-samples
per pixel (s·q), and, for the orientation-grid layout, the θ/φ node steps. Every table is
measured against the same references, computed once from the direct model:

- model error: max and RMS of |table − direct| / peak over random (θ, φ, x, y, d), and
  the mean Kullback-Leibler divergence of the Poisson pixel distributions at N photons
  and no background, against a converged pixel integral (``ref_subsamples`` per axis);
- CRB ratio table/direct (x, y, d with N known, no background);
- fits in the hardest case (b = 0, N = 5·10⁵ known, where model errors show most) at
  four orientations off every grid node (:data:`THETAS`, :data:`PHI`), simulated with
  the direct model: bias and σ against the CRB, and the per-ROI
  difference from ``fit_direct`` (same data, same parameters) in units of the CRB;
- cost: file size, build time and fit speed (shared and per-ROI orientations).

The recommendation is the smallest table whose fits are indistinguishable from
direct-model fits (:data:`INDISTINGUISHABLE`).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ._files import atomic_path
from .crb import crb_direct, crb_table
from .direct import DirectPSF
from .errors import InputError
from .fit import fit_direct, fit_rois
from .plots import plot_table_resolution
from .recipe import Recipe
from .simulate import simulate_rois
from .table import build_table, table_nbytes

__all__ = ["AXES", "StudySettings", "INDISTINGUISHABLE", "run_table_resolution",
           "recommend", "recommendation_text", "report_markdown", "CSV_FIELDS"]

#: Varied recipe axes: name -> (label, values). The base recipe's value is always included.
AXES = {
    "nodes_per_px": ("spline nodes per pixel s (s·q ≥ 12 sub-samples per pixel)",
                     (1, 2, 4, 8)),
    "defocus_step_nm": ("defocus step Δd (nm)", (5.0, 10.0, 25.0, 50.0, 100.0, 200.0)),
    "subsamples_per_px": ("pixel-integration sub-samples per pixel s·q", (2, 4, 6, 12, 24)),
    "theta_step_deg": ("orientation grid θ step (°), φ step 2θ", (2.5, 5.0, 10.0, 15.0, 30.0)),
}

#: A table's fits are indistinguishable from direct-model fits when, on the same data,
#: the 95th percentile of |table fit − direct fit| is below this fraction of the CRB (x,
#: y and d), and its model error meets the validation target.
INDISTINGUISHABLE = {"paired_p95_over_crb": 0.1, "max_error_rel": 1e-3}

#: Orientations of the fit cases: near the paper's θ = π/2, π/3, π/6, 0 and φ = π/4, but
#: off every node of the swept orientation grids (which would flatter the grid layout).
THETAS = (1.52, 1.02, 0.50, 0.07)
PHI = 0.9
DEFOCUS_NM = (-500.0, 0.0, 500.0)
#: Fits of the study: x, y, d with N and b = 0 known, where model errors show most (no N or
#: bg to absorb them) and no parameter sits on a bound (bg = 0 would, with xydNb).
FIT = {"params": "xyd", "background": 0.0}


@dataclasses.dataclass(frozen=True)
class StudySettings:
    """Sizes of the study's samples.

    Attributes
    ----------
    n_configs : int
        Random configurations for the model error and KL divergence.
    n_crb : int
        Configurations for the CRB ratio.
    n_fits : int
        Simulated ROIs per case (4 θ x 3 defocus values) for bias and σ.
    n_direct : int
        ROIs per case also fitted with ``fit_direct`` for the paired comparison.
    photons : float
        N, photons (all collected), also the KL divergence's.
    ref_subsamples : int
        Sub-samples per pixel and axis of the direct reference images.
    seed : int
    """

    n_configs: int = 200
    n_crb: int = 24
    n_fits: int = 500
    n_direct: int = 8
    photons: float = 5e5
    ref_subsamples: int = 24
    seed: int = 0

    def __post_init__(self):
        for f in ("n_configs", "n_crb", "n_fits", "n_direct", "ref_subsamples"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"{f} must be a positive integer, got {v!r}")
        if self.n_fits < 2 or self.n_direct > self.n_fits:
            raise InputError("n_fits must be >= 2 and >= n_direct")
        if not (math.isfinite(self.photons) and self.photons > 0):
            raise InputError(f"photons must be > 0, got {self.photons!r}")


def variant(base: Recipe, axis: str, value) -> Recipe:
    """The base recipe with one axis set to ``value``."""
    t = base.table
    if axis == "nodes_per_px":
        per_px = t.nodes_per_px * t.subsamples_per_node
        return base.replace_table(nodes_per_px=int(value),
                                  subsamples_per_node=max(1, math.ceil(per_px / value)))
    if axis == "defocus_step_nm":
        return base.replace_table(defocus_step_nm=float(value))
    if axis == "subsamples_per_px":
        if value % t.nodes_per_px:
            raise InputError(f"subsamples_per_px {value} is not a multiple of "
                             f"nodes_per_px {t.nodes_per_px}")
        return base.replace_table(subsamples_per_node=int(value) // t.nodes_per_px)
    if axis == "theta_step_deg":
        return base.replace_table(layout="orientation-grid", theta_step_deg=float(value),
                                  phi_step_deg=2.0 * float(value))
    raise InputError(f"unknown axis {axis!r}; choose from {', '.join(AXES)}")


def base_value(base: Recipe, axis: str):
    t = base.table
    return {"nodes_per_px": t.nodes_per_px, "defocus_step_nm": t.defocus_step_nm,
            "subsamples_per_px": t.nodes_per_px * t.subsamples_per_node,
            "theta_step_deg": t.theta_step_deg}[axis]


class _References:
    """Everything computed once from the direct model, shared by all tables."""

    def __init__(self, base: Recipe, st: StudySettings, progress: bool):
        rng = np.random.default_rng(st.seed)
        cfg = base.table
        self.roi = cfg.roi_max_px
        self.model = DirectPSF(base.optics, cfg.axial_term)
        lim = cfg.emitter_max_px * base.optics.pixel_size_nm
        m = st.n_configs
        # θ uniform (poles as dense as the equator: where an orientation grid is worst)
        self.theta = rng.uniform(0.0, math.pi, m)
        self.phi = rng.uniform(0.0, 2 * math.pi, m)
        self.x, self.y = rng.uniform(-lim, lim, (2, m))
        self.d = rng.uniform(cfg.defocus_min_nm, cfg.defocus_max_nm, m)
        self.images = np.empty((m, self.roi, self.roi))
        steps = range(0, m, 10)
        for lo in tqdm(steps, desc="direct reference", unit="chunk", disable=not progress,
                       leave=False):
            sl = slice(lo, lo + 10)
            self.images[sl] = self.model.roi(self.theta[sl], self.phi[sl], self.x[sl],
                                             self.y[sl], self.d[sl], roi=self.roi,
                                             oversampling=st.ref_subsamples)
        k = min(st.n_crb, m)
        self.crb_direct = crb_direct(self.model, self.theta[:k], self.phi[:k], self.x[:k],
                                     self.y[:k], self.d[:k], st.photons, 0.0, roi=self.roi,
                                     params="xyd", oversampling=st.ref_subsamples)
        self.k_crb = k
        # Fits: b = 0, N photons, four orientations (THETAS, PHI), three defocus values.
        rois, truths, case_crb, self.cases = [], [], [], []
        for theta in THETAS:
            for d in DEFOCUS_NM:
                r, t = simulate_rois(base.optics, st.n_fits, theta, PHI, d, st.photons, 0.0,
                                     roi=self.roi, oversampling=15, rng=rng, model=self.model)
                rois.append(r)
                truths.append(np.stack([t.x_nm, t.y_nm, t.d_nm], axis=1))
                c = crb_direct(self.model, theta, PHI, 0.0, 0.0, d, st.photons, 0.0,
                               roi=self.roi, params="xyd", oversampling=12)
                case_crb.append([c["x"], c["y"], c["d"]])
                self.cases.append((theta, d))
        self.rois = np.concatenate(rois)
        self.truth = np.concatenate(truths)
        self.case_crb = np.array(case_crb)  # (cases, 3)
        self.theta_fit = np.repeat([c[0] for c in self.cases], st.n_fits)
        n_cases = len(self.cases)
        self.case_of = np.repeat(np.arange(n_cases), st.n_fits)
        # Direct-model fits of the first n_direct ROIs of every case.
        self.paired = (np.arange(n_cases)[:, None] * st.n_fits
                       + np.arange(st.n_direct)).ravel()
        est = []
        for i in tqdm(self.paired, desc="direct fits", unit="fit", disable=not progress,
                      leave=False):
            r = fit_direct(self.model, self.rois[i:i + 1], self.theta_fit[i], PHI,
                           photons=st.photons, oversampling=12, **FIT)
            est.append([r.x_nm[0], r.y_nm[0], r.d_nm[0]])
        self.direct_fit = np.array(est)


def _measure(table, ref: _References, st: StudySettings) -> dict:
    """Accuracy and speed figures of one table against the shared references."""
    fit_kw = dict(FIT, photons=st.photons)
    img = table.roi(ref.theta, ref.phi, ref.x, ref.y, ref.d, roi=ref.roi)
    peak = ref.images.max(axis=(1, 2))
    err = np.abs(img - ref.images) / peak[:, None, None]
    mu_d = st.photons * ref.images
    mu_t = np.maximum(st.photons * img, 1e-9)  # a non-positive table value: counted below
    kl = np.sum(mu_d * np.log(np.maximum(mu_d, 1e-300) / mu_t) - mu_d + mu_t, axis=(1, 2))
    k = ref.k_crb
    ct = crb_table(table, ref.theta[:k], ref.phi[:k], ref.x[:k], ref.y[:k], ref.d[:k],
                   st.photons, 0.0, roi=ref.roi, params="xyd")
    ratio = np.concatenate([ct[c] / ref.crb_direct[c] for c in ("x", "y", "d")])

    # Shared orientation (one per call, the common case: one bank after combining).
    fit_rois(table, ref.rois[:64], THETAS[0], PHI, **fit_kw)  # warm-up (compilation)
    n = len(ref.rois)
    est = np.empty((n, 3))
    ok = np.empty(n, bool)
    elapsed = 0.0
    for theta in THETAS:
        sel = ref.theta_fit == theta
        t0 = time.perf_counter()
        res = fit_rois(table, ref.rois[sel], theta, PHI, **fit_kw)
        elapsed += time.perf_counter() - t0
        est[sel] = np.stack([res.x_nm, res.y_nm, res.d_nm], axis=1)
        ok[sel] = res.status == 0
    speed = n / elapsed
    bias, sig = [], []
    for c in range(len(ref.cases)):
        sel = (ref.case_of == c) & ok
        e = est[sel] - ref.truth[sel]
        bias.append(np.abs(e.mean(axis=0)) / ref.case_crb[c])
        sig.append(e.std(axis=0) / ref.case_crb[c])
    paired = np.abs(est[ref.paired] - ref.direct_fit) / ref.case_crb[ref.case_of[ref.paired]]
    # Per-ROI orientations (orientation noise, per-molecule orientations): every ROI its
    # own bank weights (6 basis banks, or 16 grid banks).
    mixed = np.arange(0, n, max(1, n // 64))
    fit_rois(table, ref.rois[mixed], ref.theta_fit[mixed], PHI, **fit_kw)  # warm-up
    t0 = time.perf_counter()
    fit_rois(table, ref.rois, ref.theta_fit, PHI, **fit_kw)
    speed_per_roi = n / (time.perf_counter() - t0)
    return {"max_error_rel": float(err.max()), "rms_error_rel": float(np.sqrt(np.mean(err ** 2))),
            "kl_mean": float(kl.mean()), "nonpositive_values": int(np.sum(img <= 0)),
            "crb_ratio_max_dev": float(np.max(np.abs(ratio - 1.0))),
            "converged": float(ok.mean()),
            "max_bias_over_crb": float(np.max(bias)),
            "sigma_over_crb_min": float(np.min(sig)), "sigma_over_crb_max": float(np.max(sig)),
            "paired_p95_over_crb": float(np.percentile(paired, 95)),
            "paired_max_over_crb": float(paired.max()),
            "fits_per_s": float(speed), "fits_per_s_per_roi_orientation": float(speed_per_roi)}


def run_table_resolution(recipe: Recipe | None = None, axes=tuple(AXES), settings=None,
                         values: dict | None = None, progress: bool = True, echo=print,
                         work_dir=None) -> list[dict]:
    """Build and measure every table of the sweep; one row per table.

    Parameters
    ----------
    recipe : Recipe, optional
        Base recipe (default ``Recipe()``); its value of every axis is included.
    axes : sequence of str
        Subset of :data:`AXES`.
    settings : StudySettings, optional
    values : dict, optional
        Axis -> values, overriding :data:`AXES` (e.g. a quick run).
    progress : bool
    echo : callable
        Receives one line per table.
    work_dir : path, optional
        Where tables are saved to measure their file size (deleted after); default a
        temporary directory.

    Returns
    -------
    list of dict
        Per table: ``axis``, ``value``, ``is_base``, the recipe fields, ``file_bytes``,
        ``build_s`` and the figures of the measurement (see the module docstring).
    """
    base = Recipe() if recipe is None else recipe
    st = StudySettings() if settings is None else settings
    unknown = [a for a in axes if a not in AXES]
    if unknown:
        raise InputError(f"unknown axis {unknown[0]!r}; choose from {', '.join(AXES)}")
    values = dict(values or {})
    plan = []
    for axis in axes:
        vals = sorted(set(values.get(axis, AXES[axis][1])) | {base_value(base, axis)})
        plan += [(axis, v) for v in vals]
    # Check every variant before any work: a bad value fails in a second, not an hour.
    recipes = [variant(base, axis, v) for axis, v in plan]
    too_big = [(a, v) for (a, v), r in zip(plan, recipes)
               if table_nbytes(r.table) > 16e9]
    if too_big:
        raise InputError(f"{too_big[0][0]} = {too_big[0][1]} gives a table over 16 GB")
    echo(f"references: {st.n_configs} configurations, {4 * 3 * st.n_fits} simulated ROIs, "
         f"{12 * st.n_direct} direct-model fits")
    ref = _References(base, st, progress)
    rows, cache = [], {}
    with tempfile.TemporaryDirectory(dir=work_dir) as tmp:
        for (axis, v), rec in zip(plan, recipes):
            key = rec.sha256()
            if key not in cache:
                t0 = time.perf_counter()
                table = build_table(rec, progress=progress)
                build_s = time.perf_counter() - t0
                path = table.save(Path(tmp) / f"{key[:16]}.h5")
                size = os.path.getsize(path)
                path.unlink()
                cache[key] = {"file_bytes": size, "build_s": build_s}
                cache[key].update(_measure(table, ref, st))
                del table
            t = rec.table
            row = {"axis": axis, "value": v, "is_base": v == base_value(base, axis),
                   "layout": t.layout, "nodes_per_px": t.nodes_per_px,
                   "defocus_step_nm": t.defocus_step_nm,
                   "subsamples_per_px": t.nodes_per_px * t.subsamples_per_node,
                   "theta_step_deg": t.theta_step_deg if t.layout != "dipole-basis" else 0.0,
                   "phi_step_deg": t.phi_step_deg if t.layout != "dipole-basis" else 0.0}
            row.update(cache[key])
            rows.append(row)
            echo(f"{axis} = {v:g}: {row['file_bytes'] / 1e6:.1f} MB, max error "
                 f"{row['max_error_rel']:.1e}, paired p95 {row['paired_p95_over_crb']:.3f} "
                 f"CRB, {row['fits_per_s']:.0f} fits/s")
    return rows


def indistinguishable(row: dict) -> bool:
    return all(row[k] <= v for k, v in INDISTINGUISHABLE.items())


def recommend(rows: list[dict]) -> dict:
    """The smallest indistinguishable dipole-basis table, and the grid's cost against it.

    Returns
    -------
    dict
        ``basis``: the row of the smallest indistinguishable basis table (or None);
        ``grid``: the smallest indistinguishable orientation-grid row (or None);
        ``base``: the base recipe's row; ``size_ratio`` grid/basis file size; ``rows``;
        ``values``: axis -> the swept values.
    """
    ok = [r for r in rows if indistinguishable(r)]
    basis = [r for r in ok if r["layout"] == "dipole-basis"]
    grid = [r for r in ok if r["layout"] == "orientation-grid"]
    base = next((r for r in rows if r["is_base"] and r["layout"] == "dipole-basis"), None)
    pick = min(basis, key=lambda r: r["file_bytes"]) if basis else None
    gpick = min(grid, key=lambda r: r["file_bytes"]) if grid else None
    ratio = gpick["file_bytes"] / base["file_bytes"] if (gpick and base) else None
    values = {}
    for r in rows:
        if "axis" in r:
            values.setdefault(r["axis"], []).append(r["value"])
    return {"basis": pick, "grid": gpick, "base": base, "size_ratio": ratio, "rows": rows,
            "values": {k: sorted(v) for k, v in values.items()}}


def recommendation_text(rec: dict) -> str:
    """Plain-text lines of :func:`recommend`'s result."""
    def desc(r):
        s = (f"s = {r['nodes_per_px']}, Δd = {r['defocus_step_nm']:g} nm, "
             f"{r['subsamples_per_px']} sub-samples per pixel")
        if r["layout"] == "orientation-grid":
            s += f", θ/φ steps {r['theta_step_deg']:g}°/{r['phi_step_deg']:g}°"
        return (f"{s}: {r['file_bytes'] / 1e6:.1f} MB, max error {r['max_error_rel']:.1e}, "
                f"fits within {r['paired_p95_over_crb']:.3f} CRB of direct-model fits (p95)")
    lines = []
    crit = (f"95th percentile of |table fit − direct fit| < "
            f"{INDISTINGUISHABLE['paired_p95_over_crb']:g} CRB and max model error < "
            f"{INDISTINGUISHABLE['max_error_rel']:g} of the peak")
    if rec["basis"]:
        lines.append(f"Smallest dipole-basis table indistinguishable from the direct model "
                     f"({crit}): {desc(rec['basis'])}.")
    else:
        lines.append(f"No dipole-basis table in the sweep meets {crit}.")
    if rec["base"]:
        lines.append(f"Base recipe: {desc(rec['base'])}"
                     f"{'' if indistinguishable(rec['base']) else ' (does NOT meet it)'}.")
    if rec["grid"]:
        lines.append(f"Orientation grid at equal accuracy: {desc(rec['grid'])}; "
                     f"{rec['size_ratio']:.0f}x the base basis table's size, and fits with "
                     f"per-ROI orientations run at "
                     f"{rec['grid']['fits_per_s_per_roi_orientation']:.0f} fits/s against "
                     f"{rec['base']['fits_per_s_per_roi_orientation']:.0f} for the basis.")
    else:
        lines.append("No orientation-grid table in the sweep meets it.")
    for axis, ok in passing_values([r for r in rec["rows"] if "axis" in r]).items():
        lines.append(f"{AXES[axis][0]}: meets it at {', '.join(f'{v:g}' for v in ok) or 'none'}"
                     f" of {', '.join(f'{r:g}' for r in rec['values'][axis])}.")
    return "\n".join(lines)


def passing_values(rows: list[dict]) -> dict:
    """Axis -> the swept values whose table is indistinguishable (sorted)."""
    out = {}
    for r in rows:
        out.setdefault(r["axis"], [])
        if indistinguishable(r):
            out[r["axis"]].append(r["value"])
    return {k: sorted(v) for k, v in out.items()}


def report_markdown(rows: list[dict], rec: dict, settings: StudySettings, plot_name: str,
                    csv_name: str, command: str) -> str:
    """The study's report (docs/table-resolution.md): recommendation, figure, table."""
    out = ["# Accuracy against table resolution", "",
           f"Produced by `{command or 'psflut study table-resolution'}`; every number below "
           f"is in [`{csv_name}`]({csv_name}).", "",
           "## Recommendation", "", *[f"- {line}" for line in
                                     recommendation_text(rec).splitlines()], "",
           "A smaller table that also meets the criteria gains file size and memory only: "
           "fit speed is set by s and the ROI size. The built-in default keeps a margin "
           "below the coarsest step that meets them (docs/tables.md, \"Choosing a "
           "resolution\").", "",
           f"![accuracy and cost against each resolution axis]({plot_name})", "",
           "## Method", "",
           "One recipe axis is varied at a time around the base recipe. References from the "
           f"direct model, shared by every table: {settings.n_configs} random (θ, φ, x, y, d) "
           f"with a converged pixel integral ({settings.ref_subsamples}² sub-samples) for "
           "the model error and the Kullback-Leibler divergence of the Poisson pixel "
           f"distributions at N = {settings.photons:.0e} and b = 0; {settings.n_crb} of "
           "them for the CRB ratio (x, y, d; N known); "
           f"{settings.n_fits} ROIs per case (θ = 1.52, 1.02, 0.50, 0.07 rad, φ = 0.9 rad: "
           "near the paper's, off every grid node; d = −500, 0, 500 nm; "
           "b = 0, simulated with 15² sub-samples) fitted for x, y, d with N and b = 0 "
           "known (model errors show most: nothing else absorbs them) for bias and σ/CRB; "
           f"the first {settings.n_direct} ROIs of every case also fitted with `fit_direct` "
           "(12² sub-samples) for the paired difference. Speeds: 2-core machine, after a "
           "warm-up, one call per orientation (the table collapsed to one bank); `per-ROI θ` "
           "fits all cases in one call, every ROI with its own orientation weights "
           "(orientation noise, per-molecule orientations: 6 basis or 16 grid banks). This "
           "VM's timings vary by ±30 % between runs. The max |bias|/CRB of ~0.09 shared by "
           "all good tables is the Monte-Carlo floor (12 cases x 3 coordinates, "
           f"σ/√{settings.n_fits} each).", "",
           "## All tables", "",
           "| axis | value | layout | MB | build s | max err | RMS err | KL | CRB dev | "
           "max \\|bias\\|/CRB | σ/CRB | paired p95/CRB | fits/s | per-ROI θ fits/s |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(
            f"| {r['axis']} | {r['value']:g}{' (base)' if r['is_base'] else ''} | "
            f"{r['layout']} | {r['file_bytes'] / 1e6:.1f} | {r['build_s']:.1f} | "
            f"{r['max_error_rel']:.1e} | {r['rms_error_rel']:.1e} | {r['kl_mean']:.1e} | "
            f"{r['crb_ratio_max_dev']:.1e} | {r['max_bias_over_crb']:.3f} | "
            f"{r['sigma_over_crb_min']:.2f}–{r['sigma_over_crb_max']:.2f} | "
            f"{r['paired_p95_over_crb']:.3f} | {r['fits_per_s']:.0f} | "
            f"{r['fits_per_s_per_roi_orientation']:.0f} |")
    return "\n".join(out) + "\n"


#: Column order of the study's CSV.
CSV_FIELDS = ("axis", "value", "is_base", "layout", "nodes_per_px", "defocus_step_nm",
              "subsamples_per_px", "theta_step_deg", "phi_step_deg", "file_bytes", "build_s",
              "max_error_rel", "rms_error_rel", "kl_mean", "nonpositive_values",
              "crb_ratio_max_dev", "converged", "max_bias_over_crb", "sigma_over_crb_min",
              "sigma_over_crb_max", "paired_p95_over_crb", "paired_max_over_crb",
              "fits_per_s", "fits_per_s_per_roi_orientation")

#: A quick sweep for smoke tests and a first look (``--quick``).
QUICK_VALUES = {"nodes_per_px": (1, 2), "defocus_step_nm": (10.0, 50.0),
                "subsamples_per_px": (6, 12), "theta_step_deg": (30.0,)}
QUICK_SETTINGS = dict(n_configs=20, n_crb=4, n_fits=20, n_direct=1)


def table_resolution_study(recipe=None, axes=tuple(AXES), settings=None, quick=False,
                           out_dir="table-resolution", report=None, command="",
                           echo=print) -> list[dict]:
    """Run the study and write ``table_resolution.csv``, ``.png`` and the report.

    Parameters
    ----------
    recipe : Recipe, str or Path, optional
        Base recipe (TOML path or Recipe); default the built-in one.
    axes : sequence of str
    settings : StudySettings, optional
    quick : bool
        :data:`QUICK_VALUES` and :data:`QUICK_SETTINGS` (settings given win).
    out_dir : path
        Folder of the CSV and the PNG (created).
    report : path, optional
        Markdown report; default ``<out_dir>/table-resolution.md``.
    command : str
        The command line, quoted in the report.
    echo : callable

    Returns
    -------
    list of dict
        The rows of :func:`run_table_resolution`.
    """
    if isinstance(recipe, (str, os.PathLike)):
        recipe = Recipe.from_toml(recipe)
    if settings is None:
        settings = StudySettings(**QUICK_SETTINGS) if quick else StudySettings()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = out / "table-resolution.md" if report is None else Path(report)
    report.parent.mkdir(parents=True, exist_ok=True)
    rows = run_table_resolution(recipe, axes, settings, QUICK_VALUES if quick else None,
                                echo=echo)
    csv_path, png_path = out / "table_resolution.csv", out / "table_resolution.png"
    with atomic_path(csv_path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
        w.writeheader()
        w.writerows(rows)
    with atomic_path(png_path) as tmp:
        plot_table_resolution(rows, tmp.with_suffix(".png"), {a: AXES[a][0] for a in axes})
        tmp.with_suffix(".png").replace(tmp)
    rec = recommend(rows)
    rel = lambda p: os.path.relpath(p, report.parent)  # noqa: E731
    text = report_markdown(rows, rec, settings, rel(png_path), rel(csv_path), command)
    with atomic_path(report) as tmp:
        tmp.write_text(text)
    echo(recommendation_text(rec))
    echo(f"wrote {csv_path}, {png_path} and {report}")
    return rows
