#!/usr/bin/env python
"""Measure the table-resolution rule (docs/tables.md, "Resolution from the optics").

For each optics, builds a dipole-basis table with the resolution chosen by
``psflut.recipe.choose_resolution`` (nothing set in ``[table]`` but a defocus range) and
validates it against the direct model; prints a Markdown table of optics → s, q, Δd →
the validation's max value error (tolerance 1e-3 of the peak) and its x, y, d derivative
errors. ``--quick`` runs three cases.

    python scripts/resolution_rule.py [--quick] [--n 200]
"""

import argparse
import time

from psflut import OpticalSystem
from psflut.recipe import Recipe, TableConfig
from psflut.table import build_table

WATER_ON_GLASS = dict(n_sample=1.33, n_immersion=1.518)
CASES = [
    ("NA 0.7 air, 680 nm, 108 nm (default)", dict(), {6: 0.7}),
    ("NA 0.5 air, 800 nm, 160 nm",
     dict(na=0.5, wavelength_nm=800.0, pixel_size_nm=160.0), {6: 0.7}),
    ("NA 0.5 air, 450 nm, 65 nm",
     dict(na=0.5, wavelength_nm=450.0, pixel_size_nm=65.0), {6: 0.7}),
    ("NA 0.95 air, 450 nm, 160 nm",
     dict(na=0.95, wavelength_nm=450.0, pixel_size_nm=160.0), {6: 0.5}),
    ("NA 1.2 oil, 670 nm, 100 nm", dict(na=1.2, wavelength_nm=670.0, pixel_size_nm=100.0,
                                        **WATER_ON_GLASS), {6: 0.5}),
    ("NA 1.45 oil, 670 nm, 100 nm", dict(na=1.45, wavelength_nm=670.0, pixel_size_nm=100.0,
                                         **WATER_ON_GLASS), {6: 0.5}),
    ("NA 1.49 oil, 450 nm, 65 nm", dict(na=1.49, wavelength_nm=450.0, pixel_size_nm=65.0,
                                        **WATER_ON_GLASS), {6: 0.5}),
    ("NA 1.49 oil, 800 nm, 160 nm", dict(na=1.49, wavelength_nm=800.0, pixel_size_nm=160.0,
                                         **WATER_ON_GLASS), {6: 0.5}),
]
QUICK = (0, 5, 6)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="three cases only")
    ap.add_argument("--n", type=int, default=200, help="validation configurations per case")
    ap.add_argument("--defocus-nm", type=float, default=300.0,
                    help="usable defocus range ± this (default 300 nm)")
    args = ap.parse_args()
    cases = [CASES[i] for i in QUICK] if args.quick else CASES
    print("| optics | pupil | s | q | Δd nm | max value error | x, y, d derivative error "
          "| build + validate s |")
    print("|---|---|---|---|---|---|---|---|")
    for label, kw, zernike in cases:
        optics = OpticalSystem(**kw, zernike=zernike)
        recipe = Recipe(optics, TableConfig(defocus_min_nm=-args.defocus_nm,
                                            defocus_max_nm=args.defocus_nm))
        t0 = time.perf_counter()
        table = build_table(recipe, progress=False)
        v = table.validate(n=args.n, seed=1)
        took = time.perf_counter() - t0
        cfg = recipe.table
        print(f"| {label} | {optics.pupil_samples} | {cfg.nodes_per_px} | "
              f"{cfg.subsamples_per_node} | {cfg.defocus_step_nm:g} | "
              f"{v['value_max_rel']:.1e}{'' if v['passed'] else ' FAIL'} | "
              f"{v['deriv_x_max_rel']:.1e}, {v['deriv_y_max_rel']:.1e}, "
              f"{v['deriv_d_max_rel']:.1e} | {took:.0f} |", flush=True)


if __name__ == "__main__":
    main()
