#!/usr/bin/env python
"""Summarise the paper-figure CSVs: one Markdown row per figure (and start/panel).

For each: the largest lateral precision σ (x, y), the largest lateral |bias|, σ/CRB
range over x, y and d, the largest |bias| of d, and the smallest converged fraction.
Prints the table and writes ``summary.md`` beside the CSVs. run_all.py calls it last.
"""

import argparse
import csv
from pathlib import Path


def summarize(out_dir, suffix=""):
    out = Path(out_dir)
    lines = ["| figure | σx,y max (nm) | \\|μx,y\\| max (nm) | σ/CRB x,y,d | \\|μd\\| max (nm) "
             "| converged min |", "|---|---|---|---|---|---|"]
    for path in sorted(out.glob(f"fig*{suffix}.csv")):
        if "-" in path.stem[:len(path.stem) - len(suffix)]:
            continue  # another run's (axial term, protocol) file
        with path.open() as fh:
            rows = list(csv.DictReader(fh))
        if not rows or "sigma_x" not in rows[0]:
            continue
        group = next((g for g in ("start", "panel", "n_mode") if g in rows[0]), None)
        for g in sorted({r[group] for r in rows}) if group else [None]:
            sel = [r for r in rows if group is None or r[group] == g]
            f = lambda k, sel=sel: [float(r[k]) for r in sel]  # noqa: E731
            ratios = [float(r[f"sigma_{k}"]) / float(r[f"crb_{k}"]) for r in sel
                      for k in "xyd" if f"crb_{k}" in r and float(r[f"crb_{k}"]) < 1e4]
            name = path.stem + (f" ({g})" if g else "")
            rng = f"{min(ratios):.2f}–{max(ratios):.2f}" if ratios else "—"
            lines.append(f"| {name} | {max(f('sigma_x') + f('sigma_y')):.2f} | "
                         f"{max(abs(v) for v in f('bias_x') + f('bias_y')):.2f} | {rng} | "
                         f"{max(abs(v) for v in f('bias_d')):.1f} | "
                         f"{min(f('converged')):.3f} |")
    text = "\n".join(lines) + "\n"
    (out / f"summary{suffix}.md").write_text(text)
    return text


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out-dir", default="paper-figures")
    ap.add_argument("--suffix", default="",
                    help="e.g. --suffix=-hinterer2022 or --suffix=-paper")
    args = ap.parse_args(argv)
    print(summarize(args.out_dir, args.suffix))


if __name__ == "__main__":
    main()
