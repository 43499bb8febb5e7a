"""``psflut calibrate MOVIE --in-situ``: the aberrations from the molecules of a movie.

Localizes the movie with the base recipe's table (orientation free), keeps isolated,
bright, unsaturated molecules, fits the coefficients jointly with every molecule's
parameters (:func:`psflut.insitu.calibrate_molecules`, which drops the molecules the
model cannot describe on the way: two emitters in one ROI, a cosmic ray), then writes
the calibrated recipe (and the report) atomically. Nothing is written when anything
fails. See docs/calibration.md, "In situ".
"""

from __future__ import annotations

import datetime
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ._files import check_outputs
from ._version import __version__
from .calibrate import DEFAULT_NOLL
from .calibrate_job import (POOR_FIT_P, _saturated_patches, coefficient_lines,
                            refuse_poor_fit, warn_undetermined, write_recipe)
from .camera import Camera
from .errors import InputError
from .insitu import (MAX_DROPPED, OUTLIER_P, astigmatism_flipped, calibrate_molecules,
                     select_molecules)
from .movie import open_movie
from .recipe import Recipe

__all__ = ["run_in_situ_calibration", "DEFAULT_MAX_MOLECULES", "MIN_MOLECULES"]

#: A fit is refused when more than this fraction of the molecules it kept have p <
#: POOR_FIT_P (a right model: ~0.1 %, measured), or when it would have dropped more than
#: MAX_DROPPED of them.
POOR_FRACTION = 0.05
#: Molecules used by default (the brightest isolated ones).
DEFAULT_MAX_MOLECULES = 1500
#: Fewer isolated molecules than this are refused: too few to pin 11 coefficients down
#: next to 7 parameters each (docs/calibration.md, "In situ": how many molecules).
MIN_MOLECULES = 30


def run_in_situ_calibration(movie_path, recipe, output, camera: Camera | None = None,
                            noll=None, report=None, roi: int = 15,
                            max_molecules: int = DEFAULT_MAX_MOLECULES,
                            fit_mobility: bool = False, overwrite: bool = False,
                            progress: bool = True, echo=print, accept_poor_fit: bool = False,
                            allow_external: bool = False,
                            max_expansion: float | None = None) -> dict:
    """Calibrate ``recipe``'s Zernike coefficients from the molecules of a movie.

    Parameters
    ----------
    movie_path : path
        Movie of fixed (or wobbling) dipoles at various defocus (TIFF / OME-TIFF / .npy /
        HDF5), ADU (photons without ``camera``).
    recipe : path or str
        Base recipe (a TOML file or a built-in name): everything but the fitted
        coefficients, whose values start the fit; its table starts every molecule.
    output : path
        The calibrated recipe (TOML).
    camera : Camera, optional
    noll : sequence of int, optional
        Fitted Noll indices (default 5–15).
    report : path, optional
        PNG: data, model and residuals of molecules, the coefficients, the p-values.
    roi : int
        ROI size around each molecule, px.
    max_molecules : int
        The brightest this many isolated molecules are used.
    fit_mobility : bool
        Fit each molecule's γ (wobbling dipoles) besides its orientation.
    overwrite, progress, echo, accept_poor_fit, allow_external, max_expansion
        As for :func:`psflut.calibrate_job.run_calibration`.

    Returns
    -------
    dict
        ``result`` (:class:`psflut.insitu.InSituResult`), ``recipe`` (the calibrated
        :class:`Recipe`), ``seconds`` (the joint fit), ``localize_seconds`` (the table
        fits, one-time compilation and table build excluded), ``candidates``
        (localizations), ``saturated``, ``outliers`` (dropped).
    """
    from .io import read_localizations
    from .localize import LocalizeSettings, localize
    from .table import _recipes, build_table, table_path

    noll = DEFAULT_NOLL if noll is None else tuple(noll)
    if not isinstance(max_molecules, int) or max_molecules < MIN_MOLECULES:
        raise InputError(f"--max-molecules must be an integer >= {MIN_MOLECULES}, got "
                         f"{max_molecules!r}")
    outputs = {"calibrated recipe": output}
    if report:
        outputs["report"] = report
    inputs = {"movie": movie_path, "base recipe": recipe,
              "camera file": getattr(camera, "source", None) if camera else None}
    check_outputs(outputs, inputs, overwrite)
    base = Recipe.from_toml(recipe)
    movie = open_movie(movie_path, allow_external, max_expansion)
    maps = (camera or Camera()).maps(movie.shape)  # a camera of another shape: refused now
    # One candidate per molecule: a defocused astigmatic PSF has two maxima more than the
    # pipeline's 4 px apart (480 of 480 molecules found against 413 at 4 px, measured),
    # which would drop both as a close pair; the bead finder's radius.
    settings = LocalizeSettings(params="xydNb+thetaphi" + ("+gamma" if fit_mobility else ""),
                                multi_emitter=False, min_separation_px=float(roi), roi=roi,
                                nms_radius_px=max(2, roi // 2),
                                allow_external_data=allow_external,
                                **({} if max_expansion is None
                                   else {"max_expansion": max_expansion}))
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="psflut-insitu-") as tmp:
        if _recipes.builtin(recipe) is not None:
            table = table_path(recipe, echo=echo, progress=progress)
        else:
            echo("building the base recipe's table (it starts each molecule's fit)")
            table = build_table(base, progress=progress).save(Path(tmp) / "base.h5")
        table_seconds = time.perf_counter() - t0
        summary = localize(movie_path, table, Path(tmp) / "locs.h5", camera, settings,
                           progress=progress, echo=echo)
        cols = read_localizations(Path(tmp) / "locs.h5")[0]
    localize_seconds = summary["seconds"]
    if summary["kernel_warm_up_s"] >= 1.0 or table_seconds >= 1.0:
        echo(f"one-time work: table {table_seconds:.1f} s, kernels "
             f"{summary['kernel_warm_up_s']:.1f} s (not in the times below)")
    pick = select_molecules(cols, movie.shape, roi, max_molecules)
    rois, rv, raw = _rois(movie, maps, cols, pick, roi)
    saturated = _saturated_patches(list(raw))
    pick, rois, rv = pick[~saturated], rois[~saturated], rv[~saturated]
    echo(f"{cols['frame'].size} localizations; {pick.size} isolated molecules used "
         f"(the brightest, up to --max-molecules {max_molecules}), "
         f"{int(saturated.sum())} saturated dropped")
    if pick.size < MIN_MOLECULES:
        raise InputError(f"{movie_path}: {pick.size} isolated, converged, unsaturated "
                         f"molecules; at least {MIN_MOLECULES} are needed (docs/"
                         "calibration.md, \"In situ\")")
    start = _start(cols, pick, base.optics.pixel_size_nm, fit_mobility)
    bar = tqdm(desc="calibrate in situ", unit="iteration", disable=not progress, leave=False)
    t1 = time.perf_counter()
    try:
        res = calibrate_molecules(rois, rv, base.optics, start, noll=noll,
                                  fit_mobility=fit_mobility,
                                  progress=lambda it, dev: (bar.update(1), bar.set_postfix(
                                      deviance=f"{dev:.6g}")))
    finally:
        bar.close()
    outliers = int((~res.used).sum())
    if outliers:
        echo(f"{outliers} molecule(s) the model does not describe (p < {OUTLIER_P:g} near "
             "the optimum) were dropped from the fit")
    seconds = time.perf_counter() - t1
    _report_checks(res, base, movie_path, accept_poor_fit, echo)
    calibrated = Recipe(base.optics.replace(zernike=res.zernike(base.optics.zernike)),
                        base.table)
    text = _recipe_text(calibrated, res, movie_path, recipe, camera, outliers)
    Recipe.from_toml_text(text, source=str(output))  # loadable as written
    from .plots import plot_in_situ
    write_recipe(output, text, report, plot_in_situ, res)
    return {"result": res, "recipe": calibrated, "seconds": seconds,
            "localize_seconds": localize_seconds, "candidates": int(cols["frame"].size),
            "saturated": int(saturated.sum()), "outliers": outliers}


def _rois(movie, maps, cols, pick, roi):
    """Each picked molecule's ROI: photons (n, R, R), read variance (n, R, R), raw counts."""
    half = roi // 2
    frame = np.asarray(cols["frame"])[pick]
    r = np.rint(np.asarray(cols["y_px"])[pick]).astype(int)
    c = np.rint(np.asarray(cols["x_px"])[pick]).astype(int)
    raw, photons, rv = (np.empty((pick.size, roi, roi)) for _ in range(3))
    for f in np.unique(frame):
        img = movie.read(int(f), int(f) + 1)[0]
        converted = maps.photons(img)
        for i in np.nonzero(frame == f)[0]:
            sl = np.s_[r[i] - half:r[i] + half + 1, c[i] - half:c[i] + half + 1]
            raw[i], photons[i] = img[sl], converted[sl]
            rv[i] = maps.read_variance_photons2[sl]
    return photons, rv, raw


def _start(cols, pick, pixel_nm, fit_mobility):
    """The table fit's estimates as the joint fit's start (x, y from the ROI centre)."""
    x = np.asarray(cols["x_px"], float)[pick]
    y = np.asarray(cols["y_px"], float)[pick]
    out = {"x": (x - np.rint(x)) * pixel_nm, "y": (y - np.rint(y)) * pixel_nm,
           "d": np.asarray(cols["z_nm"], float)[pick],
           "N": np.asarray(cols["photons"], float)[pick],
           "b": np.asarray(cols["background"], float)[pick],
           "theta": np.asarray(cols["theta"], float)[pick],
           "phi": np.asarray(cols["phi"], float)[pick]}
    if fit_mobility:
        out["gamma"] = np.asarray(cols["gamma"], float)[pick]  # the fit keeps it in range
    return out


def _report_checks(res, base, movie_path, accept, echo):
    """Say which partner was chosen and which coefficients the data leave open; refuse
    (or, accepted, warn about) a fit most molecules reject."""
    echo("z direction: the even Zernikes and every molecule's defocus can change sign "
         "together without changing any image; the astigmatism was given the base "
         "recipe's sign" + (" (the fit's optimum was its mirror image)" if res.reflected
                            else ""))
    warn_undetermined(res, echo, "more molecules or a wider defocus range help")
    if astigmatism_flipped(res.coefficients, res.noll, base.optics):
        j = 5 if abs(base.optics.zernike.get(5, 0.0)) > abs(base.optics.zernike.get(6, 0.0)) \
            else 6
        raise InputError(f"{movie_path}: Z{j} comes out with the other sign than the base "
                         f"recipe's {base.optics.zernike[j]:+g} even when fitted from its "
                         "mirror partner (at this NA the mirror is not exact; give a base "
                         "recipe with the microscope's sign of astigmatism); nothing written")
    # dropping is capped (MAX_DROPPED): a model most molecules reject cannot hide
    poor = float(np.mean(res.p_values < POOR_FIT_P))
    if poor > POOR_FRACTION or res.drop_limit_reached:
        what = (f"more than {MAX_DROPPED:.0%} of the molecules at p < {OUTLIER_P:g}"
                if res.drop_limit_reached else f"{poor:.0%} of the molecules at p < "
                f"{POOR_FIT_P:g}")
        refuse_poor_fit(movie_path, f"the model does not fit the molecules: {what} (aberrations "
                        "beyond --zernike, a wrong pixel size or NA, wobbling molecules "
                        "without --fit-mobility, or overlapping molecules; "
                        "docs/calibration.md)", accept, echo)


def _recipe_text(recipe, res, movie_path, base_path, camera, outliers) -> str:
    now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    before, after = res.p_values_start, res.p_values
    lines = [f"# Calibrated in situ by psflut {__version__} calibrate --in-situ on {now}",
             f"# from the molecules of {Path(movie_path).name} and the base recipe "
             f"{Path(str(base_path)).name}"
             + (f", camera {Path(camera.source).name}" if camera else ", no camera file"),
             f"# {after.size} molecules ({outliers} more dropped at p < {OUTLIER_P:g}), "
             f"{res.iterations} iterations" + ("" if res.converged else " (not converged)")
             + (", γ fitted per molecule" if "gamma" in res.local else ""),
             *coefficient_lines(res)]
    for label, p in (("base recipe (table fit)", before), ("calibrated", after)):
        q = np.quantile(p, [0.1, 0.5, 0.9])
        lines.append(f"# Goodness of fit per molecule, {label}: p-value 10/50/90 % "
                     f"{q[0]:.2g} / {q[1]:.2g} / {q[2]:.2g}, {np.mean(p < 1e-3):.1%} below 1e-3")
    lines.append("# z direction: the astigmatism has the base recipe's sign; the even "
                 "Zernikes negated with every defocus fit the molecules equally well "
                 "(docs/calibration.md)")
    lines.append("")
    return "\n".join(lines) + "\n" + recipe.to_toml_text()
