"""``psflut calibrate``: read a bead stack, fit the aberrations, write a recipe.

The numerics are :mod:`psflut.calibrate`; this module reads the files, checks them,
and writes the calibrated recipe (and the report figure) atomically. Nothing is written
when anything fails. See docs/calibration.md.
"""

from __future__ import annotations

import datetime
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ._files import atomic_path, check_outputs
from ._version import __version__
from .calibrate import (DEFAULT_NOLL, UNDETERMINED_SE_RAD, calibrate_stack, find_beads,
                        point_reflected)
from .camera import Camera
from .errors import InputError
from .movie import open_movie
from .recipe import Recipe

__all__ = ["run_calibration", "MAX_PLANES", "SATURATION_REPEATS", "POOR_FIT_P"]

#: Largest stack accepted (planes).
MAX_PLANES = 2000
#: A bead whose ROI holds its own largest value this many times, that value as high as the
#: brightest bead's (the camera's ceiling), is saturated.
SATURATION_REPEATS = 3
#: ... "as high": within this fraction of the brightest bead's largest value.
SATURATION_LEVEL = 0.95
#: A stack fits badly when its smallest plane p-value is below this over the number of
#: planes (Bonferroni): a stack the model describes is refused with probability ≤ 1e-3.
POOR_FIT_P = 1e-3
#: Fitted drift reported on the terminal from this size on, px.
DRIFT_REPORT_PX = 0.1


def run_calibration(beads, recipe, z_first_nm: float, z_step_nm: float, output,
                    camera: Camera | None = None, noll=None, report=None, roi: int = 15,
                    overwrite: bool = False, progress: bool = True, echo=print,
                    accept_poor_fit: bool = False, allow_external: bool = False,
                    max_expansion: float | None = None) -> dict:
    """Calibrate ``recipe``'s Zernike coefficients from the bead stack ``beads``.

    Parameters
    ----------
    beads : path
        Z-stack movie (TIFF / OME-TIFF / .npy / HDF5), ADU (photons without ``camera``).
    recipe : path
        Base recipe: everything but the fitted coefficients.
    z_first_nm, z_step_nm : float
        Defocus of plane 0 and the step between planes, nm (psflut's convention).
    output : path
        The calibrated recipe (TOML).
    camera : Camera, optional
    noll : sequence of int, optional
        Fitted Noll indices (default 5–15).
    report : path, optional
        PNG: data against model for one bead, residuals, coefficients with error bars.
    roi : int
        ROI size around each bead, px.
    overwrite : bool
    progress : bool
    echo : callable
    accept_poor_fit : bool
        Write the recipe even when the model does not fit the stack (``POOR_FIT_P``);
        otherwise that is an :class:`InputError` and nothing is written.
    allow_external, max_expansion
        As for :func:`psflut.movie.open_movie`.

    Returns
    -------
    dict
        ``result`` (:class:`psflut.calibrate.CalibrationResult`), ``recipe`` (the
        calibrated :class:`Recipe`), ``seconds``, ``saturated`` (beads dropped).
    """
    noll = DEFAULT_NOLL if noll is None else tuple(noll)
    outputs = {"calibrated recipe": output}
    if report:
        outputs["report"] = report
    inputs = {"bead stack": beads, "base recipe": recipe,
              "camera file": getattr(camera, "source", None) if camera else None}
    check_outputs(outputs, inputs, overwrite)
    for name, value in (("--z-first-nm", z_first_nm), ("--z-step-nm", z_step_nm)):
        if not np.isfinite(value):
            raise InputError(f"{name} must be a finite number, got {value!r}")
    if z_step_nm == 0:
        raise InputError("--z-step-nm must not be 0")
    base = Recipe.from_toml(recipe)
    movie = open_movie(beads, allow_external, max_expansion)
    if movie.n_frames > MAX_PLANES:
        raise InputError(f"{beads}: {movie.n_frames} planes; at most {MAX_PLANES}")
    raw = movie.read(0, movie.n_frames)
    maps = (camera or Camera()).maps(movie.shape)
    stack = maps.photons(raw)
    read_var = maps.read_variance_photons2
    if not np.all(np.isfinite(stack)):
        k = int(np.nonzero(~np.isfinite(stack).all(axis=(1, 2)))[0][0])
        raise InputError(f"{beads}: NaN or inf pixels (plane {k})")
    defocus = z_first_nm + z_step_nm * np.arange(movie.n_frames)
    rows, cols, dropped = find_beads(stack, read_var, roi)
    if rows.size == 0:
        raise InputError(f"{beads}: no isolated beads found (the mean projection has no "
                         f"spot {roi} px from the border and from other spots)")
    saturated = _saturated(raw, rows, cols, roi)
    if saturated.any():
        echo(f"{beads}: {int(saturated.sum())} saturated bead(s) dropped (at "
             + ", ".join(f"x {c} y {r}" for r, c in zip(rows[saturated], cols[saturated]))
             + ")")
        rows, cols = rows[~saturated], cols[~saturated]
        if rows.size == 0:
            raise InputError(f"{beads}: every bead is saturated; lower the exposure or the "
                             "laser power")
    echo(f"{rows.size} beads (" + ", ".join(f"x {c} y {r}" for r, c in zip(rows, cols))
         + f"); {dropped} candidates dropped at the border or too close to another; "
         f"{movie.n_frames} planes, d {defocus[0]:g} … {defocus[-1]:g} nm")
    bar = tqdm(desc="calibrate", unit="iteration", disable=not progress, leave=False)
    t0 = time.perf_counter()

    def fit(start):
        return calibrate_stack(stack, read_var, base.optics, defocus, noll=noll, roi=roi,
                               beads=(rows, cols), start=start,
                               progress=lambda it, dev: (bar.update(1), bar.set_postfix(
                                   deviance=f"{dev:.6g}")))
    try:
        res = fit(None)
        mirror = point_reflected(base.optics.zernike)
        moved = any(mirror.get(j, 0.0) != base.optics.zernike.get(j, 0.0) for j in noll)
        if moved and (_flipped(res, base) or _poor(res)):  # the other sign's optimum
            echo("trying the start with the even Zernikes negated (the z-direction partner, "
                 "docs/calibration.md)")
            other = fit(mirror)
            res = other if other.deviance < res.deviance else res
    finally:
        bar.close()
    seconds = time.perf_counter() - t0
    _check_direction(res, base, beads, z_first_nm, z_step_nm, echo)
    _check_fit(res, beads, accept_poor_fit, echo, base.optics.pixel_size_nm)
    calibrated = Recipe(base.optics.replace(zernike=res.zernike(base.optics.zernike)),
                        base.table)
    text = _recipe_text(calibrated, res, beads, recipe, camera, z_first_nm, z_step_nm)
    Recipe.from_toml_text(text, source=str(output))  # loadable as written
    from .plots import plot_calibration
    write_recipe(output, text, report, plot_calibration, res)
    return {"result": res, "recipe": calibrated, "seconds": seconds,
            "saturated": int(saturated.sum())}


def _check_direction(res, base, beads, z_first_nm, z_step_nm, echo):
    """Refuse astigmatism of the other sign than the base recipe's: negating the even
    Zernikes and the defocus leaves the images unchanged (docs/calibration.md), so either
    the planes run the other way or the base recipe's sign is wrong, and the data cannot
    tell. Then warn about coefficients the data do not fix."""
    z_last = z_first_nm + z_step_nm * (res.defocus_nm.size - 1)
    flipped = _flipped(res, base)
    if flipped:
        j, c, b = flipped
        raise InputError(
            f"{beads}: Z{j} came out {c:+.3f} rad, the base recipe has {b:+.3f}: either the "
            f"planes run the other way (--z-first-nm {z_last:g} --z-step-nm {-z_step_nm:g}) "
            f"or the microscope's astigmatism has the other sign (give a base recipe with "
            f"Z{j} {-b:+g}); the data cannot tell (docs/calibration.md); nothing written")
    warn_undetermined(res, echo, "a longer defocus range or more beads help")


def warn_undetermined(res, echo, hint: str) -> None:
    """A warning per coefficient the data do not fix (``res.undetermined``)."""
    for j in res.undetermined:
        se = res.standard_errors[res.noll.index(j)]
        echo(f"warning: Z{j} is not determined by the data (standard error {se:.3f} rad > "
             f"{UNDETERMINED_SE_RAD}); {hint}")


def _flipped(res, base):
    """(j, fitted, base) for astigmatism (Z5, Z6) fitted with the other sign than the base
    recipe's, more than 3 standard errors from 0; else None."""
    for j in (5, 6):
        b = base.optics.zernike.get(j, 0.0)
        if j in res.noll and b != 0.0:
            c = res.coefficients[res.noll.index(j)]
            if c * b < 0 and abs(c) > 3 * res.standard_errors[res.noll.index(j)]:
                return j, c, b
    return None


def _poor(res) -> bool:
    p = res.plane_p_values
    return bool(p.min() < POOR_FIT_P / p.size)


def _check_fit(res, beads, accept, echo, pixel_nm):
    """Say how far the stack drifted; refuse (or, accepted, warn about) a stack whose
    planes the model does not describe."""
    drift = np.hypot(*res.drift_nm.T)
    if drift.max() >= DRIFT_REPORT_PX * pixel_nm:
        k = int(np.argmax(drift))
        echo(f"lateral drift fitted: up to {drift[k]:.0f} nm ({drift[k] / pixel_nm:.2f} px, "
             f"plane {k} against plane 0), shared by every bead")
    p = res.plane_p_values
    if not _poor(res):
        return
    refuse_poor_fit(beads, f"the model does not fit the stack: {int(np.sum(p < 1e-3))} of "
                    f"{p.size} planes have p < 1e-3 (smallest {p.min():.2g}; beads larger than "
                    "~100 nm, two beads in one ROI, a wrong --z-step-nm, pixel size or NA, or "
                    "aberrations beyond --zernike; docs/calibration.md)", accept, echo)


def refuse_poor_fit(source, what: str, accept: bool, echo) -> None:
    """A fit the data reject: an :class:`InputError` (nothing written), or with
    ``accept`` (``--accept-poor-fit``) a warning."""
    if not accept:
        raise InputError(f"{source}: {what}; nothing written (--accept-poor-fit writes the "
                         "recipe anyway, --report shows the residuals)")
    echo(f"WARNING: {what}; the recipe is written because of --accept-poor-fit")


def write_recipe(output, text: str, report, figure, res) -> None:
    """The recipe ``text`` at ``output`` and, with ``report``, ``figure(res, png)`` there:
    each written to a temporary file and renamed, both or neither."""
    with atomic_path(output) as tmp:
        tmp.write_text(text)
        if report:
            with atomic_path(report) as tmp_png:
                figure(res, tmp_png)


def _saturated(raw, rows, cols, roi):
    """Per bead: its ROI's largest value repeats (a flat top: the camera's ceiling) and is
    as high as the brightest bead's. Judged bead by bead, so a hot pixel brighter than
    the ceiling elsewhere in the stack does not hide saturated beads."""
    half = roi // 2
    return _saturated_patches([raw[:, r - half:r + half + 1, c - half:c + half + 1]
                               for r, c in zip(rows, cols)])


def _saturated_patches(patches):
    """Per patch (raw counts): its largest value repeats and is as high as the brightest
    patch's (see :func:`_saturated`)."""
    tops = np.array([p.max() for p in patches]) if len(patches) else np.zeros(0)
    out = np.zeros(len(patches), bool)
    for i, p in enumerate(patches):
        out[i] = (np.count_nonzero(p == tops[i]) >= SATURATION_REPEATS
                  and tops[i] >= SATURATION_LEVEL * tops.max())
    return out


def _recipe_text(recipe, res, beads, base_path, camera, z_first, z_step) -> str:
    now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    lines = [f"# Calibrated by psflut {__version__} calibrate on {now}",
             f"# from the bead stack {Path(beads).name} ({res.data.shape[1]} planes, d = "
             f"{z_first:g} + k * {z_step:g} nm) and the base recipe {Path(base_path).name}"
             + (f", camera {Path(camera.source).name}" if camera else ", no camera file"),
             f"# {res.data.shape[0]} beads, {res.iterations} iterations"
             + ("" if res.converged else " (not converged)"),
             *coefficient_lines(res)]
    p = res.plane_p_values
    lines.append(f"# Goodness of fit per plane: p-values {p.min():.2g} … {p.max():.2g} "
                 f"({int(np.sum(p < 1e-3))} of {p.size} below 1e-3)")
    lines.append("# Bead focus offsets (nm): " + ", ".join(f"{v:+.0f}" for v in
                                                       res.focus_offsets_nm))
    far = int(np.argmax(np.hypot(*res.drift_nm.T)))
    lines.append(f"# Lateral drift fitted (shared by the beads): plane {far} moved x "
                 f"{res.drift_nm[far, 0]:+.0f} y {res.drift_nm[far, 1]:+.0f} nm against plane 0 "
                 "(the largest)")
    lines.append("# z direction: planes read as d above; read the other way, the even "
                 "Zernikes (Z5, Z6, Z11, ...) come out negated (docs/calibration.md)")
    lines.append("")
    return "\n".join(lines) + "\n" + recipe.to_toml_text()


def coefficient_lines(res) -> list:
    """The recipe's comment lines listing each fitted coefficient ± its standard error."""
    lines = ["# Fitted Zernike coefficients (Noll, rad RMS) +- standard error (CRB):"]
    for j, c, s in zip(res.noll, res.coefficients, res.standard_errors):
        flag = "  NOT DETERMINED" if j in res.undetermined else ""
        lines.append(f"#   Z{j:<3d} {c:+.4f} +- {s:.4f}{flag}")
    return lines
