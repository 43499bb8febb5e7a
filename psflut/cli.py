"""Command line: a thin argparse front end, one small function per subcommand.

Heavy imports happen inside the handlers; user errors exit with status 2 and one line.
"""

from __future__ import annotations

import argparse
import gc
import math
import re
import signal
import sys
import threading
from pathlib import Path

from . import _stop
from ._files import MAX_EXPANSION, atomic_path, check_outputs, stderr_closed
from .errors import InputError

__all__ = ["main"]

_ANGLE = re.compile(r"^\s*([+-]?\d*\.?\d*)\s*\*?\s*pi\s*(?:/\s*(\d+\.?\d*))?\s*$")


def angle(text: str) -> float:
    """Parse an angle in radians: a number, or a multiple of pi such as ``pi/4``, ``2pi/3``."""
    try:
        value = float(text)
    except ValueError:
        pass
    else:
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"not a finite angle: {text!r}")
        return value
    m = _ANGLE.match(text)
    if not m:
        raise argparse.ArgumentTypeError(f"not an angle in radians: {text!r} "
                                         "(use a number or a form like pi/4, 2pi/3)")
    k = m.group(1)
    try:
        k = 1.0 if k in ("", "+") else -1.0 if k == "-" else float(k)
        value = k * math.pi / (float(m.group(2)) if m.group(2) else 1.0)
    except (ValueError, ZeroDivisionError):
        raise argparse.ArgumentTypeError(f"not an angle in radians: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"not a finite angle: {text!r}")
    return value


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


_TABLE_HELP = ("PSF table file (psflut build-tables), or a built-in recipe's name: its "
               "table, built once into the user cache folder")


def _table(spec) -> str:
    """The table file a --table argument names (a built-in recipe's: built on first use)."""
    from .table import table_path

    return str(table_path(spec, echo=lambda *a: print(*a, file=sys.stderr)))


def _optics(path):
    from .optics import OpticalSystem
    return OpticalSystem() if path is None else OpticalSystem.from_toml(path)


def _cmd_simulate(args) -> int:
    from .io import write_rois
    from .simulate import simulate_rois

    check_outputs({"ROI file": args.output}, {"optics file": args.optics}, args.overwrite)
    optics = _optics(args.optics)
    args.background = _background(args, 0.0)
    rois, truth = simulate_rois(
        optics, args.n, args.theta, args.phi, args.defocus_nm, args.photons,
        background=args.background, roi=args.roi, oversampling=args.oversampling, rng=args.seed,
        reduced_excitation=args.reduced_excitation, angle_noise_deg=tuple(args.angle_noise_deg),
        axial_term=args.axial_term, photons_in_roi=args.photons_in_roi)
    settings = {k: v for k, v in vars(args).items()
                if k not in ("func", "output", "optics", "overwrite", "b")}
    write_rois(args.output, rois, truth, optics, args.axial_term, settings)
    print(f"wrote {args.n} ROIs of {args.roi}x{args.roi} px to {args.output}")
    return 0


def _cmd_demo(args) -> int:
    from .demo import run_demo
    return run_demo(n_per_point=args.n, background=_background(args, 1e4),
                    out_dir=args.out_dir, seed=args.seed, table=args.table, quick=args.quick)


def _background(args, default: float) -> float:
    """--background (photons/px), or the deprecated --b (its square root), with a note."""
    if args.b is None:
        return default if args.background is None else args.background
    if args.background is not None:
        raise InputError("give --background (photons per pixel), not also --b")
    print(f"note: --b is deprecated: it is the square root of the background; use "
          f"--background {args.b * args.b:g}", file=sys.stderr)
    return args.b * args.b


def _cmd_study_table_resolution(args) -> int:
    from .study import AXES, table_resolution_study

    axes = tuple(a for a in args.axes.split(",") if a) if args.axes else tuple(AXES)
    out = Path(args.out_dir)
    check_outputs({"study CSV": out / "table_resolution.csv",
                   "study plot": out / "table_resolution.png",
                   "study report": Path(args.report) if args.report
                   else out / "table-resolution.md"}, {"recipe": args.recipe}, args.overwrite)
    table_resolution_study(args.recipe, axes=axes, quick=args.quick, out_dir=args.out_dir,
                           report=args.report, command=" ".join(["psflut", *sys.argv[1:]]))
    return 0


def _cmd_localize(args) -> int:
    from .camera import Camera
    from .localize import LocalizeSettings, dask_executor, localize, poor_fit_hint

    formats = tuple(f for f in args.format.split(",") if f)
    fit_orient = args.fit_orientation or args.fit_mobility
    sources = [args.orientation is not None, args.theta is not None, fit_orient,
               args.polarization is not None]
    if sum(sources) > 1:
        raise InputError("give one orientation source: --theta/--phi, --orientation, "
                         "--polarization or --fit-orientation (--fit-mobility)")
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be >= 1, got {args.workers}")
    camera = Camera.from_toml(args.camera) if args.camera else None
    settings = LocalizeSettings(chunk_frames=args.chunk_frames, threshold=args.threshold,
                                roi=args.roi,
                                theta=args.theta, phi=args.phi, background=args.background,
                                detector="dog" if args.min_net_gradient is None else "gradient",
                                min_net_gradient=(5000.0 if args.min_net_gradient is None
                                                  else args.min_net_gradient),
                                box_px=args.box,
                                polarization_max_photons=args.polarization_max_photons,
                                params=("xydNb+thetaphi+gamma" if args.fit_mobility
                                        else "xydNb+thetaphi" if fit_orient else "xydNb"),
                                allow_external_data=args.allow_external_data,
                                max_expansion=args.max_expansion,
                                multi_emitter=not args.single_emitter)
    executor, close = (dask_executor(args.workers, args.scheduler)
                       if (args.workers or args.scheduler) else (None, None))
    try:
        s = localize(args.movie, args.table, args.output, camera, settings,
                     orientation_path=args.orientation, executor=executor,
                     resume=args.resume, radius_px=args.match_radius,
                     polarization=args.polarization, formats=formats, plot=args.plot,
                     overwrite=args.overwrite, picasso_all_rows=args.picasso_all_rows,
                     provenance={"command": " ".join(["psflut", *sys.argv[1:]])},
                     echo=lambda *a: print(*a, file=sys.stderr))
    finally:
        if close:
            close()
    fits = ", ".join(f"{k} {v}" for k, v in s["fits"].items() if v)
    fits += f"; {s['poor_fits']} with p < 1e-3"
    amb = s.get("orientation_ambiguous", 0)
    amb = f", {amb} with an ambiguous orientation" if amb else ""
    missing = (f"; {s['missing_pixels']} NaN/inf pixels, {s['rois_with_missing_pixels']} "
               "ROIs with them (BAD_INPUT)" if s.get("missing_pixels") else "")
    unmatched = (f", {s['no_orientation']} without an orientation dropped"
                 if args.orientation or s["no_orientation"] else "")
    fitted = sum(v for k, v in s["fits"].items() if k != "BAD_INPUT")
    crb = (f"median CRB x {s['median_crb_x_nm']:.2f} nm" if fitted
           else "no ROI could be fitted")
    grouped = (f"; {s['grouped']} fitted in groups, {s['added']} added where a fit asked for one"
               if s.get("grouped") or s.get("added") else "")
    print(f"{s['frames']} frames, {s['candidates']} candidates ({s['dropped_border']} at the "
          f"border, {s['dropped_close']} too close to another{unmatched}{amb}{grouped}); fits: "
          f"{fits or 'none'}{missing}; {crb}; {s['localizations']} localizations in "
          f"{s['seconds']:.1f} s ({s['per_second']:.0f}/s)")
    hint = poor_fit_hint(s)
    if hint:
        print(f"warning: {hint}", file=sys.stderr)
    for p in s["written"]:
        print(f"wrote {p}")
    return 0


def _cmd_build_tables(args) -> int:
    import time

    from . import recipes
    from .recipe import Recipe
    from .table import PSFTable, TableGrid, build_table, cached_table_path, table_nbytes

    if args.validate_n < 0:
        raise InputError(f"--validate-n must be >= 0, got {args.validate_n}")
    src = Path(args.recipe)
    builtin = recipes.builtin(args.recipe)
    recipe = Recipe.from_toml(args.recipe)
    label = f"built-in recipe {builtin}" if builtin else str(src)
    suffix = ""
    if args.layout and args.layout != recipe.table.layout:
        recipe = recipe.replace_table(layout=args.layout)
        suffix = f"-{args.layout}"
    if args.output:
        out = Path(args.output)
    elif builtin:  # the cached table that --table NAME and psflut demo use
        out = cached_table_path(builtin, recipe, suffix)
        out.parent.mkdir(parents=True, exist_ok=True)
    else:
        out = src.with_name(src.stem + suffix + ".h5")
    if out.suffix.lower() == ".toml":
        raise InputError(f"{out}: the output is the table (HDF5, .h5), not a recipe")
    if not out.parent.is_dir():
        raise InputError(f"{out}: folder {out.parent} does not exist")
    check_outputs({"table": out}, {"recipe": None if builtin else src}, overwrite=True)
    if out.exists() and not args.overwrite:
        # rebuilding a table of the same recipe replaces it with the same; anything else
        # there (another recipe's table, another file) is kept unless --overwrite
        try:
            same = PSFTable.open(out).recipe == recipe
        except InputError:
            same = False
        if not same:
            raise InputError(f"{out}: exists and is not a table of this recipe; use "
                             "--overwrite to replace it, or -o for another name")
    grid = TableGrid.from_config(recipe.table)
    size = table_nbytes(recipe.table)
    n_banks = size // (4 * grid.nd * grid.nu ** 2)
    print(f"building {recipe.table.layout} table from {label}: {n_banks} banks x {grid.nd} "
          f"defocus planes x {grid.nu}x{grid.nu} nodes ({size / 1e6:.1f} MB) -> {out}")
    _warm_up(fit=False)
    t0 = time.perf_counter()
    table = build_table(recipe, progress=True)
    t_build = time.perf_counter() - t0
    if args.validate_n > 0:
        t1 = time.perf_counter()
        table.validate(n=args.validate_n, seed=args.seed, progress=True)
        t_val = time.perf_counter() - t1
    table.save(out, listed_as=label)
    print(f"wrote {out}: {out.stat().st_size / 1e6:.1f} MB, built in {t_build:.1f} s; "
          f"listed in {out.parent / 'MANIFEST'}")
    if args.validate_n > 0:
        print(f"validated in {t_val:.1f} s")
        print(table.validation_summary())
        return 0 if table.validation["passed"] else 1
    return 0


def _cmd_recipe(args) -> int:
    from . import recipes

    if args.list:
        if args.name or args.output:
            raise InputError("--list takes no recipe name or -o")
        width = max(map(len, recipes.names()))
        for name in recipes.names():
            alias = [a for a, n in recipes.ALIASES.items() if n == name]
            tag = f" (= {', '.join(alias)})" if alias else ""
            print(f"{name:<{width}}  {recipes.describe(name)}{tag}")
        return 0
    if not args.name:
        raise InputError("give a built-in recipe name (psflut recipe --list) or --list")
    text = recipes.text(args.name)
    if args.output is None:
        sys.stdout.write(text)
        return 0
    out = Path(args.output)
    if out.suffix.lower() != ".toml":
        raise InputError(f"{out}: a recipe file ends in .toml")
    check_outputs({"recipe": out}, {}, args.overwrite)
    with atomic_path(out) as tmp:
        tmp.write_text(text, encoding="utf-8")
    print(f"wrote {out}: the built-in recipe {recipes.canonical(args.name)}; edit it and "
          f"build its table with psflut build-tables {out}")
    return 0


def _reading_options(parser) -> None:
    """The options that let a movie reach beyond its own file (off by default)."""
    parser.add_argument("--allow-external-data", action="store_true",
                        help="read frames stored in other files (HDF5 external links, "
                        "external storage, virtual datasets; multi-file OME-TIFF); default: "
                        "refused")
    parser.add_argument("--max-expansion", type=float, default=MAX_EXPANSION, metavar="RATIO",
                        help="a compressed movie may declare at most RATIO times its file "
                        f"size of frames (default {MAX_EXPANSION:g})")


def _warm_up(**kwargs) -> None:
    """Compile or load the kernels before anything is timed, on a line of its own
    (stderr, as progress is)."""
    from ._warmup import warm_up_all

    warm_up_all(echo=lambda *a: print(*a, file=sys.stderr), **kwargs)


def _cmd_warm_up(args) -> int:
    from ._warmup import warm_up_all

    out = warm_up_all(None)
    if not (out["compiled"] or out["loaded"]):
        print("the kernels were already in memory")
    return 0


def _cmd_calibrate(args) -> int:
    from .calibrate import parse_noll_range
    from .calibrate_job import run_calibration
    from .camera import Camera

    camera = Camera.from_toml(args.camera) if args.camera else None
    if args.roi < 5 or args.roi % 2 == 0:
        raise InputError(f"--roi must be an odd number of pixels >= 5, got {args.roi}")
    stack_only = [f"--{k.replace('_', '-')}" for k in ("z_first_nm", "z_step_nm")
                  if getattr(args, k) is not None]
    common = dict(camera=camera, noll=parse_noll_range(args.zernike), report=args.report,
                  roi=args.roi, overwrite=args.overwrite,
                  echo=lambda *a: print(*a, file=sys.stderr),
                  accept_poor_fit=args.accept_poor_fit,
                  allow_external=args.allow_external_data, max_expansion=args.max_expansion)
    if args.in_situ:
        if stack_only:
            raise InputError(f"{' and '.join(stack_only)}: for bead stacks only; --in-situ "
                             "fits each molecule's defocus")
        return _calibrate_in_situ(args, common)
    if args.max_molecules is not None or args.fit_mobility:
        raise InputError("--max-molecules and --fit-mobility need --in-situ")
    missing = [k for k in ("--z-first-nm", "--z-step-nm") if k not in stack_only]
    if missing:
        raise InputError(f"a bead stack needs {' and '.join(missing)} (or --in-situ for a "
                         "movie of molecules)")
    out = run_calibration(args.beads, args.recipe, args.z_first_nm, args.z_step_nm,
                          args.output, **common)
    res = out["result"]
    print(f"calibrated {len(res.noll)} coefficients from {res.data.shape[0]} beads in "
          f"{out['seconds']:.1f} s ({res.iterations} iterations"
          f"{'' if res.converged else ', NOT converged'}):")
    for j, c, se in zip(res.noll, res.coefficients, res.standard_errors):
        print(f"  Z{j:<3d} {c:+.4f} ± {se:.4f} rad")
    p = res.plane_p_values
    print(f"per-plane goodness of fit: p {p.min():.2g} … {p.max():.2g}; wrote {args.output}"
          + (f" and {args.report}" if args.report else ""))
    return 0


def _calibrate_in_situ(args, common) -> int:
    import numpy as np

    from .insitu_job import DEFAULT_MAX_MOLECULES, run_in_situ_calibration

    out = run_in_situ_calibration(
        args.beads, args.recipe, args.output, fit_mobility=args.fit_mobility,
        max_molecules=DEFAULT_MAX_MOLECULES if args.max_molecules is None
        else args.max_molecules, **common)
    res = out["result"]
    print(f"calibrated {len(res.noll)} coefficients in situ from {res.p_values.size} "
          f"molecules in {out['seconds']:.1f} s ({res.iterations} iterations"
          f"{'' if res.converged else ', NOT converged'}; localizing them with the base "
          f"recipe's table took {out['localize_seconds']:.1f} s):")
    for j, c, se in zip(res.noll, res.coefficients, res.standard_errors):
        print(f"  Z{j:<3d} {c:+.4f} ± {se:.4f} rad")
    for label, p in (("base recipe", res.p_values_start), ("calibrated", res.p_values)):
        print(f"goodness of fit, {label}: median p {np.median(p):.2g}, "
              f"{np.mean(p < 1e-3):.1%} of molecules below 1e-3")
    print(f"wrote {args.output}" + (f" and {args.report}" if args.report else ""))
    return 0


def _cmd_validate(args) -> int:
    from .table import PSFTable

    args.table = _table(args.table)
    table = PSFTable.open(args.table)
    print(f"{args.table}: {table!r}")
    table.validate(n=args.n, seed=args.seed, roi=args.roi, progress=True)
    print(table.validation_summary())
    try:
        table.store_validation()
    except OSError as exc:
        print(f"note: could not store the figures in {args.table} ({exc})")
    return 0 if table.validation["passed"] else 1


def _cmd_fit(args) -> int:
    import time

    import numpy as np

    from ._version import __version__
    from ._warmup import one_time, warm_up_fit
    from .fit import fit_orientation, fit_rois
    from .io import read_orientations, read_rois, write_fits
    from .status import FitStatus
    from .table import PSFTable

    args.table = _table(args.table)
    check_outputs({"fit file": args.output}, {"ROI file": args.rois, "table": args.table,
                                              "orientation file": args.orientation},
                  args.overwrite)
    rois, truth, attrs = read_rois(args.rois, args.max_expansion)
    table = PSFTable.open(args.table)
    made_for = attrs.get("optics_sha256")
    if made_for and made_for != table.optics.sha256():
        print(f"warning: {args.rois} was simulated with other optics than {args.table} was "
              "built for; the fits will be poor (see their p-values)", file=sys.stderr)
    n = rois.shape[0]
    free = "phi" in args.params and args.orientation is None and args.theta is None \
        and args.phi is None
    if free:  # the orientation fitted without a start
        theta = phi = None
        source = "fitted (moment start)"
    elif args.orientation:
        if args.theta is not None or args.phi is not None:
            raise InputError("give either --theta/--phi or --orientation, not both")
        theta, phi = read_orientations(args.orientation, n)
        source = args.orientation
    elif args.theta is not None and args.phi is not None:
        theta, phi = np.full(n, args.theta), np.full(n, args.phi)
        source = "constant"
    elif args.theta is None and args.phi is None and "theta_fit" in truth:
        theta, phi = truth["theta_fit"], truth["phi_fit"]
        source = f"{args.rois} (theta_fit, phi_fit of the simulation)"
    else:
        raise InputError("give the orientation: --theta and --phi (rad) or --orientation FILE")
    kw = dict(params=args.params, background=args.background, max_iter=args.max_iter)
    with one_time(lambda *a: print(*a, file=sys.stderr)):
        warm_up_fit(table, args.params, orientation=free)
    t0 = time.perf_counter()
    res = (fit_orientation(table, rois, **kw)[0] if free
           else fit_rois(table, rois, theta, phi, **kw))
    dt = time.perf_counter() - t0
    write_fits(args.output, res, {"psflut_version": __version__, "table": str(args.table),
                                  "table_sha256": table.sha256, "rois": str(args.rois),
                                  "orientation": source, "command": " ".join(sys.argv)})
    counts = ", ".join(f"{k} {v}" for k, v in res.status_counts().items() if v)
    fitted = res.status != FitStatus.BAD_INPUT
    counts += f"; {int(np.sum(fitted & (res.p_value < 1e-3)))} with p < 1e-3"
    ok = res.status == 0
    med = np.median(res.crb["x"][ok]) if ok.any() else float("nan")
    print(f"fitted {n} ROIs in {dt:.2f} s ({n / dt:,.0f} fits/s): {counts}; median CRB x "
          f"{med:.2f} nm -> {args.output}")
    return 0


def _cmd_export_spline(args) -> int:
    from .export import export_spline, read_picasso_spline
    from .table import PSFTable

    args.table = _table(args.table)
    check_outputs({"spline calibration": args.output}, {"table": args.table}, args.overwrite)
    table = PSFTable.open(args.table)
    path = export_spline(table, args.theta, args.phi, args.output, format=args.format)
    size = f"{path.stat().st_size / 1e6:.1f} MB"
    what = f"one orientation (theta {args.theta:g}, phi {args.phi:g} rad) of {args.table}"
    if args.format == "voxels":
        print(f"wrote {path}: {what} as per-voxel cubic polynomials ({size})")
        return 0
    cal = read_picasso_spline(path)
    lo, hi = cal["psflut_defocus_range_nm"]
    print(f"wrote {path}: {what} as a Picasso spline-3d calibration ({size}): box "
          f"{cal['box']} px (fit with that box), z = defocus {lo:g} … {hi:g} nm every "
          f"{cal['z_step_nm']:g} nm, photons = N; resampled to one knot per pixel, max error "
          f"{cal['resampling_max_error_rel_peak']:.1e} of the PSF peak "
          f"(RMS {cal['resampling_rms_error_rel_peak']:.1e})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from ._version import __version__
    from .io import OUTPUT_FORMATS
    from .layouts import LAYOUTS

    p = _Parser(prog="psflut", description="Fixed-dipole SMLM at the Cramér-Rao bound: "
                "exact vectorial PSF, simulation, CRB and maximum-likelihood fitting.")
    p.add_argument("--version", action="version", version=f"psflut {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    s = sub.add_parser("simulate", help="simulate noisy ROIs with ground truth (HDF5)",
                       description="Simulate noisy ROIs of one dipole configuration with the "
                       "direct model; positions uniform in the central 2x2 pixels.")
    s.add_argument("-o", "--output", required=True, help="output HDF5 file")
    s.add_argument("--overwrite", action="store_true",
                   help="replace an existing output (never an input)")
    s.add_argument("--optics", metavar="TOML", help="recipe or optics TOML "
                   "(default: the built-in paper system)")
    s.add_argument("--n", type=int, default=1000, help="number of ROIs (default 1000)")
    s.add_argument("--theta", type=angle, default=math.pi / 2,
                   help="inclination, rad (e.g. 1.2 or pi/3; default pi/2)")
    s.add_argument("--phi", type=angle, default=math.pi / 4, help="azimuth, rad (default pi/4)")
    s.add_argument("--defocus-nm", type=float, default=0.0, help="defocus, nm (default 0)")
    s.add_argument("--photons", type=float, default=5e5,
                   help="photons N (N_max with --reduced-excitation; default 5e5)")
    s.add_argument("--background", type=float,
                   help="mean Poisson background, photons per pixel (default 0)")
    s.add_argument("--b", type=float, help=argparse.SUPPRESS)  # deprecated: √background
    s.add_argument("--roi", type=int, default=17, help="odd ROI size, px (default 17)")
    s.add_argument("--oversampling", type=int, default=9,
                   help="sub-samples per pixel and axis (default 9)")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--reduced-excitation", action="store_true",
                   help="polarised excitation: N = photons * sin^2(theta)")
    s.add_argument("--angle-noise-deg", type=float, nargs=2, default=(0.0, 0.0),
                   metavar=("SIGMA_THETA", "SIGMA_PHI"),
                   help="std of the orientation error handed to the fitter, degrees "
                   "(default 0 0)")
    s.add_argument("--axial-term", choices=("exact", "hinterer2022"), default="exact",
                   help="dipole axial term: exact (default) or the published code's")
    s.add_argument("--photons-in-roi", action="store_true",
                   help="N counts photons inside the ROI (the paper's code), not all collected")
    s.set_defaults(func=_cmd_simulate)

    b = sub.add_parser("build-tables", help="tabulate the PSF of a recipe into an HDF5 table",
                       description="Build a cubic B-spline PSF table from a recipe (optics + "
                       "[table] grid), validate it against the direct model, write it "
                       "atomically and list it in MANIFEST beside it. Exit 1 if the "
                       "validation is out of tolerance (the table is still written).")
    b.add_argument("recipe", help="recipe TOML ([optics] and [table] sections) or a "
                   "built-in recipe's name (default, tirf-na149-oil, …: psflut recipe --list)")
    b.add_argument("-o", "--output", help="output table (default: the recipe file's name "
                   "with .h5, plus -LAYOUT when --layout differs from the recipe's; for a "
                   "built-in recipe its cached table in the user cache folder, $PSFLUT_CACHE)")
    b.add_argument("--layout", choices=tuple(LAYOUTS),
                   help="override the recipe's layout")
    b.add_argument("--validate-n", type=int, default=500, metavar="N",
                   help="random configurations for the validation (default 500; 0 skips)")
    b.add_argument("--seed", type=int, default=0, help="validation seed (default 0)")
    b.add_argument("--overwrite", action="store_true", help="replace an existing file that "
                   "is not a table of this recipe")
    b.set_defaults(func=_cmd_build_tables)

    c = sub.add_parser("calibrate", help="fit the microscope's aberrations to a bead z-stack "
                       "or, --in-situ, to the molecules of a movie",
                       description="Find isolated beads in a z-stack, fit the vectorial "
                       "model's Zernike coefficients to all of them jointly (Poisson maximum "
                       "likelihood) and write the base recipe with the fitted "
                       "[optics.zernike], ready for build-tables; with --in-situ the same from "
                       "the isolated molecules of a movie (docs/calibration.md).")
    c.add_argument("beads", metavar="STACK_OR_MOVIE", help="bead z-stack (TIFF, OME-TIFF, "
                   ".npy, HDF5), or with --in-situ a movie of fixed-dipole molecules")
    c.add_argument("--recipe", default="default", help="base recipe: a TOML file (optics "
                   "and table) or a built-in recipe's name (default: default, the paper's "
                   "NA 0.7 system)")
    c.add_argument("--z-first-nm", type=float,
                   help="bead stacks: defocus of the first plane, nm (psflut's convention: "
                   "negative moves the focus into the sample)")
    c.add_argument("--z-step-nm", type=float,
                   help="bead stacks: defocus step between planes, nm (may be negative)")
    c.add_argument("--in-situ", action="store_true",
                   help="calibrate from the molecules of a movie instead of a bead stack: "
                   "each molecule's position, defocus, photons, background and orientation "
                   "are fitted with the shared coefficients (docs/calibration.md, In situ)")
    c.add_argument("--max-molecules", type=int, metavar="N",
                   help="--in-situ: use the N brightest isolated molecules (default 1500)")
    c.add_argument("--fit-mobility", action="store_true",
                   help="--in-situ: fit each molecule's rotational constraint γ (wobbling "
                   "dipoles)")
    c.add_argument("--camera", metavar="TOML", help="camera file, as for localize")
    c.add_argument("--zernike", default="5-15",
                   help="Noll indices to fit, e.g. 5-15 (default) or 5,6,11")
    c.add_argument("--roi", type=int, default=15, help="ROI around each bead or molecule, px "
                   "(default 15)")
    c.add_argument("-o", "--output", required=True, help="calibrated recipe TOML")
    c.add_argument("--report", help="PNG: data vs model for one bead, residuals, "
                   "coefficients with error bars")
    _reading_options(c)
    c.add_argument("--accept-poor-fit", action="store_true",
                   help="write the recipe even when the model does not fit the stack's planes "
                   "(default: refused, exit 2, nothing written)")
    c.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    c.set_defaults(func=_cmd_calibrate)

    r = sub.add_parser("recipe", help="list the built-in recipes, or write one to edit",
                       description="The recipes that come with psflut, usable by name "
                       "wherever a recipe file is (build-tables, calibrate --recipe, "
                       "simulate --optics) and as --table NAME (their table built once into "
                       "the user cache folder, $PSFLUT_CACHE). psflut recipe NAME -o "
                       "FILE.toml writes one to edit; without -o it is printed.")
    r.add_argument("name", nargs="?", help="built-in recipe name (default, …)")
    r.add_argument("-o", "--output", help="write the recipe to this .toml file (default: "
                   "print it)")
    r.add_argument("--list", action="store_true", help="list the built-in recipes")
    r.add_argument("--overwrite", action="store_true", help="replace an existing file")
    r.set_defaults(func=_cmd_recipe)

    w = sub.add_parser("warm-up", help="compile the numba kernels now (once per "
                       "installation)", description="Compile every numba kernel psflut "
                       "uses (or load them from numba's cache) and say how long it took; "
                       "other commands do it on first use, reported on a line of its own "
                       "and kept out of every speed they print.")
    w.set_defaults(func=_cmd_warm_up)

    v = sub.add_parser("validate", help="compare a table with the direct model",
                       description="Report the table's error against the direct model "
                       "(values, x/y/d derivatives, CRB), store the figures in the table "
                       "and exit 1 if out of tolerance.")
    v.add_argument("table", help="table HDF5 file")
    v.add_argument("--n", type=int, default=500, help="random configurations (default 500)")
    v.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    v.add_argument("--roi", type=int, help="ROI size, px (default: the table's largest)")
    v.set_defaults(func=_cmd_validate)

    f = sub.add_parser("fit", help="fit ROI stacks with a PSF table",
                       description="Maximum-likelihood fit of every ROI of a psflut ROI file "
                       "with a table (defocus-scan start), writing estimates, CRBs, "
                       "log-likelihoods and status codes to HDF5.")
    f.add_argument("rois", help="ROI file (psflut simulate; photons)")
    f.add_argument("--table", required=True, help=_TABLE_HELP)
    f.add_argument("--theta", type=angle, help="inclination for every ROI, rad")
    f.add_argument("--phi", type=angle, help="azimuth for every ROI, rad")
    f.add_argument("--orientation", metavar="FILE", help="per-ROI theta, phi (rad): CSV with "
                   "a header, or HDF5 datasets (default for simulated files: their theta_fit, "
                   "phi_fit)")
    f.add_argument("--params", default="xydNb",
                   choices=("xyd", "xydNb", "xydNb+theta", "xydNb+thetaphi",
                            "xydNb+thetaphi+gamma"),
                   help="parameter set (default xydNb); xydNb+thetaphi(+gamma) without "
                   "--theta/--phi/--orientation starts each ROI from its moment solve")
    f.add_argument("--background", type=float, help="mean background per pixel, photons "
                   "(default: from each ROI's rim)")
    f.add_argument("--max-iter", type=int, default=50, help="iterations at most (default 50)")
    f.add_argument("--max-expansion", type=float, default=MAX_EXPANSION, metavar="RATIO",
                   help="a compressed ROI file may declare at most RATIO times its size of "
                   f"data (default {MAX_EXPANSION:g})")
    f.add_argument("-o", "--output", required=True, help="output HDF5 file")
    f.add_argument("--overwrite", action="store_true",
                   help="replace an existing output (never an input)")
    f.set_defaults(func=_cmd_fit)

    e = sub.add_parser("export-spline", help="write one orientation as a cubic-spline "
                       "calibration (per-voxel polynomials, or Picasso's spline-3d)",
                       description="Write one orientation of a table as a cubic-spline "
                       "calibration. --format voxels (default): the table's per-voxel "
                       "cubic polynomials, coeff (64, nx-1, ny-1, nz-1), an exact "
                       "conversion of its B-spline, for one's own code. --format picasso: "
                       "a NAME_spline_calib.hdf5 that Picasso loads and fits with its "
                       "spline / spline-MLE methods (one knot per pixel, resampled from "
                       "the table, the error in its metadata; Picasso's z is the defocus "
                       "d in nm, its photons N).")
    e.add_argument("table", help="PSF table")
    e.add_argument("--theta", type=angle, required=True, help="inclination, rad")
    e.add_argument("--phi", type=angle, required=True, help="azimuth, rad")
    e.add_argument("--format", choices=("voxels", "picasso"), default="voxels",
                   help="voxels (default: per-voxel polynomials of the table) or picasso "
                   "(Picasso spline-3d calibration; -o must end in .hdf5 or .h5)")
    e.add_argument("-o", "--output", required=True, help="output HDF5 file")
    e.add_argument("--overwrite", action="store_true",
                   help="replace an existing output (never an input)")
    e.set_defaults(func=_cmd_export_spline)

    lo = sub.add_parser("localize", help="localize a camera movie (TIFF, .npy, HDF5)",
                        description="Detect, fit and write every emitter of a movie: camera "
                        "ADU to photons, difference-of-Gaussians detection with a threshold "
                        "in noise units, ROIs of the table's size, orientation per "
                        "candidate, fit_rois, native HDF5 (+ Picasso / ThunderSTORM). Work "
                        "goes in chunks of frames, each saved as it finishes beside the "
                        "output: --resume continues an interrupted run.")
    lo.add_argument("movie", help="TIFF / OME-TIFF, .npy or HDF5 stack of frames (ADU)")
    lo.add_argument("--table", required=True, help=_TABLE_HELP)
    lo.add_argument("--camera", metavar="TOML", help="[camera]: baseline (ADU), sensitivity "
                    "(electrons/ADU), em_gain, quantum_efficiency; optional sCMOS maps "
                    "offset (ADU), variance (ADU^2), adu_per_electron (ADU per electron) as "
                    ".npy/HDF5 "
                    "(default: ADU = photons)")
    lo.add_argument("--theta", type=angle, help="inclination of every emitter, rad")
    lo.add_argument("--phi", type=angle, help="azimuth of every emitter, rad")
    lo.add_argument("--orientation", metavar="FILE", help="per-molecule orientations: CSV "
                    "or HDF5 with frame (0-based), x, y (camera px), theta, phi (rad)")
    lo.add_argument("--polarization", nargs=2, metavar=("A", "B"), help="two movies under "
                    "excitation polarised along x and along y, frame for frame with MOVIE: "
                    "phi from their ratio, theta from their sum against the brightest; the "
                    "fit picks among the four axes they cannot tell apart")
    lo.add_argument("--polarization-max-photons", type=float, metavar="I_MAX",
                    help="photons of an in-plane dipole along a polarisation, per channel "
                    "(default: the chunk's 99th percentile of the summed brightness)")
    lo.add_argument("--match-radius", type=float, default=None,
                    help="orientation-file match radius, px (default λ/NA in pixels, at "
                    "least 3: 9 px for the default optics)")
    lo.add_argument("--fit-orientation", action="store_true",
                    help="fit theta and phi too (dipole-basis tables), started from each "
                    "ROI's moment solve")
    lo.add_argument("--fit-mobility", action="store_true",
                    help="fit theta, phi and the rotational constraint gamma (1 fixed, 0 "
                    "freely rotating; implies --fit-orientation)")
    lo.add_argument("--single-emitter", action="store_true",
                    help="one emitter per ROI, candidates closer than (roi + 1)/2 px dropped "
                    "(default: overlapping ROIs are fitted together and a poor fit is tried "
                    "with one more emitter at its residual)")
    lo.add_argument("-o", "--output", required=True, help="native localization HDF5")
    lo.add_argument("--format", default="native", help="comma-separated (default native): "
                    "native (always), "
                    + ", ".join(f"{f.name} ({f.description})" for f in OUTPUT_FORMATS.values()))
    lo.add_argument("--picasso-all-rows", action="store_true", help="the Picasso file keeps "
                    "every fit with its status column (default: CONVERGED fits only)")
    lo.add_argument("--chunk-frames", type=int, default=200,
                    help="frames per work unit (default 200)")
    lo.add_argument("--roi", type=int, help="odd ROI size, px (default: the table's "
                    "roi_max_px; a wider table with --roi 17 models the light each PSF sends "
                    "into its neighbours' ROIs: crowded fields)")
    lo.add_argument("--threshold", type=float, default=6.0,
                    help="detection threshold, in units of the filtered image's noise "
                    "(default 6)")
    lo.add_argument("--min-net-gradient", type=float, metavar="G",
                    help="detect with Picasso's box / net-gradient rule instead (photons)")
    lo.add_argument("--box", type=int, default=7,
                    help="box size for --min-net-gradient, px (default 7)")
    lo.add_argument("--background", choices=("rim", "median"), default="rim",
                    help="each ROI's background start: its rim (default) or the chunk's "
                    "temporal median")
    _reading_options(lo)
    lo.add_argument("--resume", action="store_true", help="continue an interrupted run")
    lo.add_argument("--overwrite", action="store_true", help="replace existing outputs "
                    "(never an input)")
    lo.add_argument("--workers", type=int, help="run on a local Dask cluster of N workers")
    lo.add_argument("--scheduler", metavar="ADDRESS", help="run on an existing Dask cluster")
    lo.add_argument("--plot", action="store_true", help="PNG: rendered image, CRB and z "
                    "histograms")
    lo.set_defaults(func=_cmd_localize)

    st = sub.add_parser("study", help="studies: table-resolution",
                        description="Studies that inform the defaults.")
    st_sub = st.add_subparsers(dest="study", metavar="STUDY", parser_class=_Parser,
                               required=True)
    tr = st_sub.add_parser("table-resolution", help="accuracy and cost against table "
                           "resolution (s, defocus step, sub-samples, orientation grid)",
                           description="Build one table per resolution setting (one recipe "
                           "axis varied at a time around the base recipe) and measure it "
                           "against the direct model: model error (max, RMS, Poisson KL "
                           "divergence at N = 5e5), CRB ratio, fit bias and sigma/CRB at "
                           "b = 0 and the per-ROI difference from direct-model fits, file "
                           "size, build time and fit speed. Writes a CSV, a PNG and a "
                           "Markdown report with the recommendation. The full sweep takes "
                           "about 15 minutes on 2 cores and needs ~5 GB of memory for the "
                           "finest orientation grid.")
    tr.add_argument("--recipe", metavar="TOML", help="base recipe (default: built-in)")
    tr.add_argument("--axes", help="comma-separated subset of nodes_per_px, defocus_step_nm, "
                    "subsamples_per_px, theta_step_deg (default all)")
    tr.add_argument("--quick", action="store_true",
                    help="two values per axis and small samples (a minute; smoke test)")
    tr.add_argument("--out-dir", default="table-resolution",
                    help="folder for the CSV and PNG (default ./table-resolution)")
    tr.add_argument("--report", help="Markdown report (default OUT_DIR/table-resolution.md)")
    tr.add_argument("--overwrite", action="store_true", help="replace earlier study files")
    tr.set_defaults(func=_cmd_study_table_resolution)

    d = sub.add_parser("demo", help="the main job on the built-in default optics",
                       description="Build or reuse the default PSF table and report its "
                       "accuracy and speed; simulate the paper's system for four orientations "
                       "and three defocus values, localize with the table fitter, print bias "
                       "and precision against the CRB and the speed (against the direct-model "
                       "fitter), and save a figure of example PSFs.")
    d.add_argument("--n", type=int, default=1000, help="fits per (orientation, defocus) point "
                   "(default 1000; --quick: 50)")
    d.add_argument("--background", type=float,
                   help="mean background, photons per pixel (default 10000)")
    d.add_argument("--b", type=float, help=argparse.SUPPRESS)  # deprecated: √background
    d.add_argument("--quick", action="store_true", help="fewer fits and a shorter movie "
                   "(a minute once the kernels are compiled; checks an installation)")
    d.add_argument("--out-dir", default="psflut-demo", help="folder for the figures and the "
                   "movie, the only place the demo writes to (default ./psflut-demo)")
    d.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    d.add_argument("--table", default="default",
                   help="the table: default (the built-in recipe's, built once into the user "
                   "cache folder, $PSFLUT_CACHE) or a table file of the default optics")
    d.set_defaults(func=_cmd_demo)
    return p


def main(argv=None) -> int:
    """Entry point of the ``psflut`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    # SIGTERM (a batch system's stop, kill) ends the command like Ctrl-C: temporary
    # files are removed and a localize run keeps its finished chunks for --resume.
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _interrupt) if main_thread else None
    hook = sys.unraisablehook
    sys.unraisablehook = _drop_interrupts(hook)
    _stop.clear()
    try:
        return args.func(args)
    except (InputError, OSError) as exc:
        print(f"psflut {args.command}: error: {exc}", file=sys.stderr)
        _release_quietly(exc)
        return 2
    except MemoryError:
        print(f"psflut {args.command}: error: out of memory (choose smaller inputs, chunks "
              "or tables)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        hint = " (--resume continues)" if args.command == "localize" else ""
        print(f"psflut {args.command}: interrupted{hint}", file=sys.stderr)
        return 130
    finally:
        sys.unraisablehook = hook
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


def _interrupt(signum, frame):
    # Raised here (usually enough) and flagged for the next check of the long loops,
    # for when the signal lands where Python swallows exceptions (a destructor).
    _stop.request()
    raise KeyboardInterrupt


def _drop_interrupts(hook):
    """An unraisable-exception hook that drops the KeyboardInterrupt of a stop landing in
    a destructor (the stop stays requested and is raised at the next check)."""
    def quiet(unraisable):
        if not issubclass(unraisable.exc_type, KeyboardInterrupt):
            hook(unraisable)
    return quiet


def _release_quietly(exc) -> None:
    """Free what the failed command still holds (its frames) with stderr closed: after a
    failed write, h5py's objects print their own tracebacks as they are freed, and the
    one-line error has already said it."""
    with stderr_closed():
        while exc is not None:
            exc.__traceback__, exc.__cause__, exc = None, None, exc.__context__
        gc.collect()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
