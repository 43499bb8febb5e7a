"""Command line: a thin argparse front end, one small function per subcommand.

Heavy imports happen inside the handlers; user errors exit with status 2 and one line.
"""

from __future__ import annotations

import argparse
import math
import re
import sys

__all__ = ["main"]

_ANGLE = re.compile(r"^\s*([+-]?\d*\.?\d*)\s*\*?\s*pi\s*(?:/\s*(\d+\.?\d*))?\s*$")


def angle(text: str) -> float:
    """Parse an angle in radians: a number, or a multiple of pi such as ``pi/4``, ``2pi/3``."""
    try:
        return float(text)
    except ValueError:
        pass
    m = _ANGLE.match(text)
    if not m:
        raise argparse.ArgumentTypeError(f"not an angle in radians: {text!r} "
                                         "(use a number or a form like pi/4, 2pi/3)")
    k = m.group(1)
    k = 1.0 if k in ("", "+") else -1.0 if k == "-" else float(k)
    return k * math.pi / (float(m.group(2)) if m.group(2) else 1.0)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _optics(path):
    from .optics import OpticalSystem
    return OpticalSystem() if path is None else OpticalSystem.from_toml(path)


def _cmd_simulate(args) -> int:
    from .io import write_rois
    from .simulate import simulate_rois

    optics = _optics(args.optics)
    rois, truth = simulate_rois(
        optics, args.n, args.theta, args.phi, args.defocus_nm, args.photons, args.b,
        roi=args.roi, oversampling=args.oversampling, rng=args.seed,
        reduced_excitation=args.reduced_excitation, angle_noise_deg=tuple(args.angle_noise_deg),
        axial_term=args.axial_term, photons_in_roi=args.photons_in_roi)
    settings = {k: v for k, v in vars(args).items() if k not in ("func", "output", "optics")}
    write_rois(args.output, rois, truth, optics, args.axial_term, settings)
    print(f"wrote {args.n} ROIs of {args.roi}x{args.roi} px to {args.output}")
    return 0


def _cmd_demo(args) -> int:
    from .demo import run_demo
    return run_demo(n_per_point=args.n, b=args.b, out_dir=args.out_dir, seed=args.seed)


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    p = _Parser(prog="psflut", description="Fixed-dipole SMLM at the Cramér-Rao bound: "
                "exact vectorial PSF, simulation, CRB and maximum-likelihood fitting.")
    p.add_argument("--version", action="version", version=f"psflut {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    s = sub.add_parser("simulate", help="simulate noisy ROIs with ground truth (HDF5)",
                       description="Simulate noisy ROIs of one dipole configuration with the "
                       "direct model; positions uniform in the central 2x2 pixels.")
    s.add_argument("-o", "--output", required=True, help="output HDF5 file")
    s.add_argument("--optics", metavar="TOML", help="recipe or optics TOML "
                   "(default: the built-in paper system)")
    s.add_argument("--n", type=int, default=1000, help="number of ROIs (default 1000)")
    s.add_argument("--theta", type=angle, default=math.pi / 2,
                   help="inclination, rad (e.g. 1.2 or pi/3; default pi/2)")
    s.add_argument("--phi", type=angle, default=math.pi / 4, help="azimuth, rad (default pi/4)")
    s.add_argument("--defocus-nm", type=float, default=0.0, help="defocus, nm (default 0)")
    s.add_argument("--photons", type=float, default=5e5,
                   help="photons N (N_max with --reduced-excitation; default 5e5)")
    s.add_argument("--b", type=float, default=0.0,
                   help="background std b; mean background per pixel is b^2 (default 0)")
    s.add_argument("--roi", type=int, default=17, help="odd ROI size, px (default 17)")
    s.add_argument("--oversampling", type=int, default=9,
                   help="sub-samples per pixel and axis (default 9)")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--reduced-excitation", action="store_true",
                   help="polarised excitation: N = photons * sin^2(theta)")
    s.add_argument("--angle-noise-deg", type=float, nargs=2, default=(0.0, 0.0),
                   metavar=("SIGMA_THETA", "SIGMA_PHI"),
                   help="std of the orientation error handed to the fitter, degrees")
    s.add_argument("--axial-term", choices=("exact", "hinterer2022"), default="exact",
                   help="dipole axial term: exact (default) or the published code's")
    s.add_argument("--photons-in-roi", action="store_true",
                   help="N counts photons inside the ROI (the paper's code), not all collected")
    s.set_defaults(func=_cmd_simulate)

    d = sub.add_parser("demo", help="the main job on the built-in default optics",
                       description="Simulate the paper's system for four orientations, fit "
                       "with the direct-model MLE, print bias and precision against the CRB "
                       "and the speed, and save a figure of example PSFs.")
    d.add_argument("--n", type=int, default=30, help="fits per (orientation, defocus) point "
                   "(default 30)")
    d.add_argument("--b", type=float, default=100.0,
                   help="background std b, mean b^2 photons/pixel (default 100)")
    d.add_argument("--out-dir", default="psflut-demo", help="folder for the figure "
                   "(default ./psflut-demo)")
    d.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    d.set_defaults(func=_cmd_demo)
    return p


def main(argv=None) -> int:
    """Entry point of the ``psflut`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    from .errors import InputError
    try:
        return args.func(args)
    except (InputError, OSError) as exc:
        print(f"psflut {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"psflut {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
