#!/usr/bin/env python
"""Reproduce every figure of Hinterer, Schneider et al. (PLoS One 2022) in one command.

Runs each figure script of this folder in turn, in this process (tables are built once
and reused), then ``compare_axial.py``. Options are passed to every script; ``--n``
overrides each figure's own default (1000 fits per point; 1500 for S1, 5000 for Fig. 3).
``--protocol paper`` fits every figure by the paper's procedure instead (its outputs end
in ``-paper``; ``compare_axial.py``, which fits nothing, runs with the default protocol
only). See docs/paper-reproduction.md.
"""

import argparse
import importlib
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _common import AXIAL_TERMS, PROTOCOLS, run_tag  # noqa: E402
FIGURES = ("fig2", "figS2", "fig3", "fig4", "figS3", "figS4", "figS5", "fig5", "figS6",
           "fig6", "fig7", "figS7", "figS8", "figS9", "figS10", "fig8", "figS1")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, help="fits per point for every figure")
    ap.add_argument("--protocol", choices=PROTOCOLS, default="psflut",
                    help="psflut (default) or paper: the paper's starts, pre-fit, N and b "
                    "known, published axial term")
    ap.add_argument("--axial-term", choices=AXIAL_TERMS, default=None,
                    help="default exact; hinterer2022 with --protocol paper")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out-dir", default="paper-figures")
    ap.add_argument("--tables-dir", default="tables")
    ap.add_argument("--coarse", action="store_true", help="every 5th x-axis point only")
    ap.add_argument("--validate-n", type=int, default=500,
                    help="configurations a newly built table is validated with")
    ap.add_argument("--only", help="comma-separated subset, e.g. fig4,fig5")
    ap.add_argument("--skip-existing", action="store_true",
                    help="skip figures whose CSV and PNG exist (continue an interrupted run)")
    args = ap.parse_args(argv)
    if args.axial_term is None:
        args.axial_term = "hinterer2022" if args.protocol == "paper" else "exact"
    names = FIGURES + (("compare_axial",) if args.protocol == "psflut" else ())
    if args.only:
        names = tuple(n for n in args.only.split(",") if n)
        unknown = set(names) - set(FIGURES) - {"compare_axial"}
        if unknown:
            ap.error(f"unknown figure(s) {', '.join(sorted(unknown))}; "
                     f"choose from {', '.join(FIGURES)}, compare_axial")
    common = ["--protocol", args.protocol, "--axial-term", args.axial_term,
              "--seed", str(args.seed),
              "--out-dir", args.out_dir, "--tables-dir", args.tables_dir,
              "--validate-n", str(args.validate_n)]
    if args.n is not None:
        common += ["--n", str(args.n)]
    if args.coarse:
        common.append("--coarse")
    t0 = time.perf_counter()
    times = {}
    for name in names:
        tag = name if name == "compare_axial" else \
            name + run_tag(args.protocol, args.axial_term)
        done = all((Path(args.out_dir) / f"{tag}.{ext}").exists() for ext in ("csv", "png"))
        if args.skip_existing and done:
            print(f"{name}: done before, skipped")
            continue
        t = time.perf_counter()
        module = importlib.import_module(name)
        module.main(["--out-dir", args.out_dir] if name == "compare_axial" else common)
        times[name] = time.perf_counter() - t
    from summarize import summarize
    print(summarize(args.out_dir, run_tag(args.protocol, args.axial_term)))
    print("\n".join(f"  {k:14s} {v:7.1f} s" for k, v in times.items()))
    print(f"all figures in {time.perf_counter() - t0:.0f} s -> {args.out_dir}/")


if __name__ == "__main__":
    main()
