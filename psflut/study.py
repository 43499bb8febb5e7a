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
  the direct model: bias and σ against the CRB at three random defocus values per
  orientation, and, on a second set of ROIs each at its own random (x, y, d), the per-ROI
  difference from ``fit_direct`` (same data, same parameters, converged pixel integral)
  in units of that ROI's CRB, with a bootstrap confidence interval of its 95th percentile.
  Every defocus is drawn uniformly and off every node of every swept defocus grid
  (:func:`off_node_defocus`); all tables are measured on the same ROIs (paired);
- cost: file size, build time and fit speed (shared and per-ROI orientations).

The recommendation is the smallest table whose fits are indistinguishable from
direct-model fits (:data:`INDISTINGUISHABLE`, applied to the upper end of the interval).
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
           "recommend", "recommendation_text", "report_markdown", "CSV_FIELDS",
           "off_node_defocus", "p95_interval"]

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
#: y and d), and its model error meets the validation target. The p95 must be below it
#: with confidence: the upper end of its 95 % bootstrap interval is what is compared
#: (:func:`indistinguishable`); a point estimate below with an upper end above is
#: "undecided" and does not pass.
INDISTINGUISHABLE = {"paired_p95_over_crb": 0.1, "max_error_rel": 1e-3}
#: The column each criterion of :data:`INDISTINGUISHABLE` is checked on.
CRITERION_COLUMN = {"paired_p95_over_crb": "paired_p95_hi_over_crb",
                    "max_error_rel": "max_error_rel"}

#: Orientations of the fit cases: near the paper's θ = π/2, π/3, π/6, 0 and φ = π/4, but
#: off every node of the swept orientation grids (which would flatter the grid layout).
THETAS = (1.52, 1.02, 0.50, 0.07)
PHI = 0.9
#: Fit defoci are drawn this far inside the table's usable defocus range, nm (no estimate
#: near the fitter's bound), and at least NODE_CLEARANCE of the step from every node of
#: every swept defocus grid (on a node the d interpolation is exact, which would flatter
#: coarse steps).
DEFOCUS_MARGIN_NM = 50.0
NODE_CLEARANCE = 0.05
#: Defocus strata of the bias/σ cases: one random defocus in each third of the range, per
#: orientation.
DEFOCUS_STRATA = 3
#: Confidence level of the interval of the paired 95th percentile.
CI_LEVEL = 0.95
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
        Simulated ROIs per case (4 θ x 3 random defocus values) for bias and σ.
    n_paired : int
        ROIs, each at its own random (x, y, d), the orientations taking turns, fitted
        with every table and with ``fit_direct`` for the paired comparison.
    n_boot : int
        Bootstrap resamples of the paired ROIs for the interval of the 95th percentile.
    photons : float
        N, photons (all collected), also the KL divergence's.
    ref_subsamples : int
        Sub-samples per pixel and axis of the direct reference images, of the paired
        ROIs and of their direct-model fits.
    seed : int
    """

    n_configs: int = 200
    n_crb: int = 24
    n_fits: int = 500
    n_paired: int = 320
    n_boot: int = 2000
    photons: float = 5e5
    ref_subsamples: int = 24
    seed: int = 0

    def __post_init__(self):
        for f in ("n_configs", "n_crb", "n_fits", "n_paired", "n_boot", "ref_subsamples"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"{f} must be a positive integer, got {v!r}")
        if self.n_fits < 2:
            raise InputError(f"n_fits must be >= 2, got {self.n_fits}")
        if self.n_paired < len(THETAS):
            raise InputError(f"n_paired must be >= {len(THETAS)} (one per orientation), "
                             f"got {self.n_paired}")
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


def off_node_defocus(rng, n: int, lo_nm: float, hi_nm: float, origin_nm: float,
                     steps_nm, clearance: float = NODE_CLEARANCE) -> np.ndarray:
    """Defocus values uniform on [lo, hi], none near a node of any of the given grids.

    A grid of step Δ has nodes at ``origin + k·Δ``; a draw closer than ``clearance·Δ`` to a
    node of any grid is drawn again (rejection sampling, so the accepted values are
    uniform on the rest of the interval).

    Parameters
    ----------
    rng : numpy.random.Generator
    n : int
    lo_nm, hi_nm : float
        Interval, nm.
    origin_nm : float
        Node of every grid (the table's smallest defocus), nm.
    steps_nm : sequence of float
        Defocus steps of the grids, nm.
    clearance : float
        Smallest distance to a node, as a fraction of that grid's step (< 0.5).

    Returns
    -------
    (n,) ndarray
    """
    steps = np.asarray(sorted(set(float(v) for v in steps_nm)), float)
    if not 0 <= clearance < 0.5 or np.any(steps <= 0):
        raise InputError("off_node_defocus: steps must be > 0 and clearance in [0, 0.5)")
    out = np.empty(0)
    while out.size < n:
        d = rng.uniform(lo_nm, hi_nm, 2 * (n - out.size) + 16)
        frac = np.mod((d[:, None] - origin_nm) / steps, 1.0)
        ok = np.all(np.minimum(frac, 1.0 - frac) >= clearance, axis=1)
        out = np.concatenate([out, d[ok]])
    return out[:n]


def p95_interval(values: np.ndarray, boot: np.ndarray, level: float = CI_LEVEL):
    """95th percentile of per-ROI values and its bootstrap percentile interval.

    Parameters
    ----------
    values : (n, k) ndarray
        k values per ROI (here |table − direct| / CRB of x, y, d); the percentile is over
        all n·k, and the bootstrap resamples whole ROIs (the k values of a ROI are not
        independent).
    boot : (B, n) int ndarray
        Row indices of B resamples (:func:`bootstrap_indices`; the same for every table,
        so comparisons stay paired).
    level : float
        Confidence level of the two-sided interval.

    Returns
    -------
    p95, lo, hi : float
    """
    v = np.asarray(values, float)
    point = float(np.percentile(v, 95))
    reps = np.percentile(v[boot].reshape(boot.shape[0], -1), 95, axis=1)
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(reps, [a, 1.0 - a])
    return point, float(lo), float(hi)


def bootstrap_indices(rng, strata: np.ndarray, n_boot: int) -> np.ndarray:
    """Stratified bootstrap resamples: (n_boot, n) row indices, each stratum resampled
    with replacement to its own size (the design's equal numbers per orientation kept).
    A stratum of one row contributes no spread: the interval needs several per stratum."""
    strata = np.asarray(strata)
    out = np.empty((n_boot, strata.size), np.int64)
    for s in np.unique(strata):
        rows = np.flatnonzero(strata == s)
        out[:, rows] = rows[rng.integers(0, rows.size, (n_boot, rows.size))]
    return out


class _References:
    """Everything computed once from the direct model, shared by all tables."""

    def __init__(self, base: Recipe, st: StudySettings, progress: bool, steps_nm=()):
        rng = np.random.default_rng(st.seed)
        cfg = base.table
        self.roi = cfg.roi_max_px
        self.model = DirectPSF(base.optics, cfg.axial_term)
        pix = base.optics.pixel_size_nm
        lim = cfg.emitter_max_px * pix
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
        # Fit defoci: uniform inside the usable range, off every node of every swept grid.
        grid_steps = sorted(set(steps_nm) | {cfg.defocus_step_nm})
        lo_d = cfg.defocus_min_nm + DEFOCUS_MARGIN_NM
        hi_d = cfg.defocus_max_nm - DEFOCUS_MARGIN_NM
        self.fit_defocus_range = (lo_d, hi_d)

        def draw(n, lo, hi):
            return off_node_defocus(rng, n, lo, hi, cfg.defocus_min_nm, grid_steps)

        # Bias/σ cases: b = 0, N photons, four orientations (THETAS, PHI), one random
        # defocus in each of DEFOCUS_STRATA equal parts of the range per orientation.
        edges = np.linspace(lo_d, hi_d, DEFOCUS_STRATA + 1)
        rois, truths, case_crb, self.cases = [], [], [], []
        for theta in THETAS:
            for j in range(DEFOCUS_STRATA):
                d = float(draw(1, edges[j], edges[j + 1])[0])
                r, t = simulate_rois(base.optics, st.n_fits, theta, PHI, d, st.photons,
                                     background=0.0,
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
        self.case_of = np.repeat(np.arange(len(self.cases)), st.n_fits)

        # Paired set: every ROI its own uniform (x, y) in the central 2 x 2 pixels and its
        # own off-node defocus; the orientations take turns. Simulated, CRB-normalised and
        # fitted with the direct model at the converged pixel integral.
        n = st.n_paired
        self.p_group = np.arange(n) % len(THETAS)
        self.p_theta = np.asarray(THETAS)[self.p_group]
        px, py = rng.uniform(-pix, pix, (2, n))
        pd = draw(n, lo_d, hi_d)
        self.p_truth = np.stack([px, py, pd], axis=1)
        psf = np.empty((n, self.roi, self.roi))
        for lo in tqdm(range(0, n, 10), desc="paired ROIs", unit="chunk",
                       disable=not progress, leave=False):
            sl = slice(lo, lo + 10)
            psf[sl] = self.model.roi(self.p_theta[sl], PHI, px[sl], py[sl], pd[sl],
                                     roi=self.roi, oversampling=st.ref_subsamples)
        self.p_rois = rng.poisson(st.photons * psf).astype(float)
        c = crb_direct(self.model, self.p_theta, np.full(n, PHI), px, py, pd, st.photons,
                       0.0, roi=self.roi, params="xyd", oversampling=12)
        self.p_crb = np.stack([c["x"], c["y"], c["d"]], axis=1)
        r = fit_direct(self.model, self.p_rois, self.p_theta, PHI, photons=st.photons,
                       oversampling=st.ref_subsamples, progress=progress, **FIT)
        self.p_direct = np.stack([r.x_nm, r.y_nm, r.d_nm], axis=1)
        # A ROI whose direct fit failed has no reference: left out (counted in the row).
        self.p_ok = r.status == 0
        self.boot = bootstrap_indices(rng, self.p_group[self.p_ok], st.n_boot)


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
    # Paired set: the table fit of each ROI against its direct-model fit, in its CRB. A
    # failed table fit keeps its estimate (and counts against the table).
    p_est = np.empty_like(ref.p_direct)
    for g, theta in enumerate(THETAS):
        sel = ref.p_group == g
        res = fit_rois(table, ref.p_rois[sel], theta, PHI, **fit_kw)
        p_est[sel] = np.stack([res.x_nm, res.y_nm, res.d_nm], axis=1)
    paired = (np.abs(p_est - ref.p_direct) / ref.p_crb)[ref.p_ok]
    p95, p95_lo, p95_hi = p95_interval(paired, ref.boot)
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
            "paired_p95_over_crb": p95, "paired_p95_lo_over_crb": p95_lo,
            "paired_p95_hi_over_crb": p95_hi, "paired_max_over_crb": float(paired.max()),
            "paired_rois": int(ref.p_ok.sum()),
            "fits_per_s": float(speed), "fits_per_s_per_roi_orientation": float(speed_per_roi)}


def run_table_resolution(recipe: Recipe | None = None, axes=tuple(AXES), settings=None,
                         values: dict | None = None, progress: bool = True, echo=print,
                         work_dir=None, details: dict | None = None) -> list[dict]:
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
    details : dict, optional
        Filled with what the references drew: ``case_defocus_nm`` ((θ, d) of the bias/σ
        cases), ``fit_defocus_range_nm``, ``defocus_steps_nm`` (the grids the draws keep
        off), ``paired_defocus_nm`` (the paired ROIs' d) and ``paired_failed`` (direct
        fits that failed, left out).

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
    n_cases = len(THETAS) * DEFOCUS_STRATA
    echo(f"references: {st.n_configs} configurations, {n_cases * st.n_fits} simulated ROIs "
         f"for bias and σ, {st.n_paired} paired ROIs fitted with the direct model")
    steps = [r.table.defocus_step_nm for r in recipes]
    ref = _References(base, st, progress, steps)
    if details is not None:
        details.update(case_defocus_nm=list(ref.cases),
                       fit_defocus_range_nm=ref.fit_defocus_range,
                       defocus_steps_nm=sorted(set(steps)),
                       paired_defocus_nm=ref.p_truth[:, 2].copy(),
                       paired_failed=int((~ref.p_ok).sum()))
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
                 f"({row['paired_p95_lo_over_crb']:.3f}–{row['paired_p95_hi_over_crb']:.3f}) "
                 f"CRB, {row['fits_per_s']:.0f} fits/s")
    return rows


def indistinguishable(row: dict) -> bool:
    """Every criterion of :data:`INDISTINGUISHABLE` met, the paired p95 with confidence
    (the upper end of its interval, :data:`CRITERION_COLUMN`)."""
    return all(row[CRITERION_COLUMN[k]] <= v for k, v in INDISTINGUISHABLE.items())


def undecided(row: dict) -> bool:
    """The paired p95's point estimate meets the criterion but its interval reaches past
    it (the model error meeting its own)."""
    lim = INDISTINGUISHABLE["paired_p95_over_crb"]
    return (row["max_error_rel"] <= INDISTINGUISHABLE["max_error_rel"]
            and row["paired_p95_over_crb"] <= lim < row["paired_p95_hi_over_crb"])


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
                f"fits within {r['paired_p95_over_crb']:.3f} CRB of direct-model fits (p95; "
                f"{100 * CI_LEVEL:g} % interval {r['paired_p95_lo_over_crb']:.3f}–"
                f"{r['paired_p95_hi_over_crb']:.3f})")
    lines = []
    crit = (f"upper end of the {100 * CI_LEVEL:g} % interval of the 95th percentile of "
            f"|table fit − direct fit| < {INDISTINGUISHABLE['paired_p95_over_crb']:g} CRB "
            f"and max model error < {INDISTINGUISHABLE['max_error_rel']:g} of the peak")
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
    swept = [r for r in rec["rows"] if "axis" in r]
    open_ = {}
    for r in swept:
        if undecided(r):
            open_.setdefault(r["axis"], []).append(r["value"])
    for axis, ok in passing_values(swept).items():
        line = (f"{AXES[axis][0]}: meets it at {', '.join(f'{v:g}' for v in ok) or 'none'}"
                f" of {', '.join(f'{r:g}' for r in rec['values'][axis])}")
        if open_.get(axis):
            line += (f"; undecided (p95 below, interval reaching past the limit) at "
                     f"{', '.join(f'{v:g}' for v in sorted(open_[axis]))}")
        lines.append(line + ".")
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
                    csv_name: str, command: str, details: dict | None = None,
                    run_s: float | None = None) -> str:
    """The study's report (docs/table-resolution.md): recommendation, figure, table.

    ``details`` is :func:`run_table_resolution`'s (the drawn defocus values), ``run_s`` the
    wall time of the whole run, s.
    """
    det = details or {}
    lim = INDISTINGUISHABLE["paired_p95_over_crb"]
    if det:
        lo, hi = det["fit_defocus_range_nm"]
        cases = ", ".join(f"({t:.2f}, {d:.1f})" for t, d in det["case_defocus_nm"])
        pd = np.asarray(det["paired_defocus_nm"])
        steps = ", ".join(f"{v:g}" for v in det["defocus_steps_nm"])
        draws = (f"Every fit defocus is drawn uniformly on [{lo:g}, {hi:g}] nm (the table's "
                 f"range less {DEFOCUS_MARGIN_NM:g} nm) from the seeded generator (seed "
                 f"{settings.seed}), and drawn again when it lies within "
                 f"{100 * NODE_CLEARANCE:g} % of the step of a node of any swept defocus grid "
                 f"(Δd = {steps} nm, nodes at the range's start plus multiples of Δd): on a "
                 "node the d interpolation is exact. The bias/σ cases (θ rad, d nm) are "
                 f"{cases}: per orientation one d in each third of the range. The "
                 f"{settings.n_paired} paired ROIs span d = {pd.min():.1f} to {pd.max():.1f} nm "
                 f"(median {np.median(pd):.1f} nm); {det['paired_failed']} direct fits "
                 "failed and are left out.")
    else:
        draws = ""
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
           "them for the CRB ratio (x, y, d; N known).", "",
           f"Bias and σ: {settings.n_fits} ROIs per case, 4 orientations (θ = 1.52, 1.02, "
           "0.50, 0.07 rad, φ = 0.9 rad: near the paper's, off every orientation-grid node) "
           f"x {DEFOCUS_STRATA} random defocus values, b = 0, simulated with 15² "
           "sub-samples, fitted for x, y, d with N and b = 0 known (model errors show most: "
           "nothing else absorbs them). The max |bias|/CRB of ~0.09 shared by all good "
           f"tables is the Monte-Carlo floor ({len(THETAS) * DEFOCUS_STRATA} cases x 3 "
           f"coordinates, σ/√{settings.n_fits} each).", "",
           f"Paired difference: {settings.n_paired} further ROIs, each at its own random "
           "position (uniform in the central 2 x 2 pixels) and defocus, the four "
           f"orientations taking turns, simulated with {settings.ref_subsamples}² sub-samples "
           f"and fitted with `fit_direct` at {settings.ref_subsamples}² sub-samples (the "
           "converged integral, so no table shares the reference's pixel integration) and "
           "with every table, same parameters. The metric is the 95th percentile of "
           "|table fit − direct fit| / CRB over the ROIs and x, y, d (each ROI's own CRB). "
           f"Its {100 * CI_LEVEL:g} % interval is the percentile interval of "
           f"{settings.n_boot} bootstrap resamples of whole ROIs (x, y, d of a ROI are "
           "correlated), stratified by orientation; every table is measured on the same "
           "ROIs and the same resamples, so comparisons are paired.", "",
           *([draws, ""] if draws else []),
           f"The rule: a table is indistinguishable from the direct model when the upper "
           f"end of that interval is below {lim:g} CRB (the p95 is below the limit with "
           f"{100 * (1 + CI_LEVEL) / 2:g} % one-sided confidence) and its max model error "
           f"meets the {INDISTINGUISHABLE['max_error_rel']:g} validation target. A table "
           "whose point estimate is below the limit but whose interval reaches past it is "
           "undecided and does not count as meeting it: more ROIs, not the point estimate, "
           "would settle it.", "",
           "Speeds: 2-core machine, after a warm-up, one call per orientation (the table "
           "collapsed to one bank); `per-ROI θ` fits all bias/σ cases in one call, every ROI "
           "with its own orientation weights (orientation noise, per-molecule orientations: "
           "6 basis or 16 grid banks). This VM's timings vary by ±30 % between runs."
           + (f" The whole run took {run_s:.0f} s (wall time, 2 cores, shared machine)."
              if run_s is not None else ""), "",
           "## All tables", "",
           "| axis | value | layout | MB | build s | max err | RMS err | KL | CRB dev | "
           "max \\|bias\\|/CRB | σ/CRB | paired p95/CRB (interval) | fits/s | "
           "per-ROI θ fits/s |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(
            f"| {r['axis']} | {r['value']:g}{' (base)' if r['is_base'] else ''} | "
            f"{r['layout']} | {r['file_bytes'] / 1e6:.1f} | {r['build_s']:.1f} | "
            f"{r['max_error_rel']:.1e} | {r['rms_error_rel']:.1e} | {r['kl_mean']:.1e} | "
            f"{r['crb_ratio_max_dev']:.1e} | {r['max_bias_over_crb']:.3f} | "
            f"{r['sigma_over_crb_min']:.2f}–{r['sigma_over_crb_max']:.2f} | "
            f"{r['paired_p95_over_crb']:.3f} ({r['paired_p95_lo_over_crb']:.3f}–"
            f"{r['paired_p95_hi_over_crb']:.3f}) | {r['fits_per_s']:.0f} | "
            f"{r['fits_per_s_per_roi_orientation']:.0f} |")
    return "\n".join(out) + "\n"


#: Column order of the study's CSV.
CSV_FIELDS = ("axis", "value", "is_base", "layout", "nodes_per_px", "defocus_step_nm",
              "subsamples_per_px", "theta_step_deg", "phi_step_deg", "file_bytes", "build_s",
              "max_error_rel", "rms_error_rel", "kl_mean", "nonpositive_values",
              "crb_ratio_max_dev", "converged", "max_bias_over_crb", "sigma_over_crb_min",
              "sigma_over_crb_max", "paired_p95_over_crb", "paired_p95_lo_over_crb",
              "paired_p95_hi_over_crb", "paired_max_over_crb", "paired_rois",
              "fits_per_s", "fits_per_s_per_roi_orientation")

#: A quick sweep for smoke tests and a first look (``--quick``).
QUICK_VALUES = {"nodes_per_px": (1, 2), "defocus_step_nm": (10.0, 50.0),
                "subsamples_per_px": (6, 12), "theta_step_deg": (30.0,)}
#: (Two paired ROIs per orientation: with one, every stratified resample is the same set
#: and the interval has no width.)
QUICK_SETTINGS = dict(n_configs=20, n_crb=4, n_fits=20, n_paired=8, n_boot=200)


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
    details = {}
    t0 = time.perf_counter()
    rows = run_table_resolution(recipe, axes, settings, QUICK_VALUES if quick else None,
                                echo=echo, details=details)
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
    text = report_markdown(rows, rec, settings, rel(png_path), rel(csv_path), command,
                           details, time.perf_counter() - t0)
    with atomic_path(report) as tmp:
        tmp.write_text(text)
    echo(recommendation_text(rec))
    echo(f"wrote {csv_path}, {png_path} and {report}")
    return rows
