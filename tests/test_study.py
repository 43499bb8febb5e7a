"""The table-resolution study: its measurements against the direct model, the
recommendation rule and the command."""

import csv
import math

import numpy as np
import pytest
from scipy import stats

from psflut import InputError, Recipe
from psflut.cli import main
from psflut.study import (AXES, INDISTINGUISHABLE, StudySettings, bootstrap_indices,
                          off_node_defocus, p95_interval, passing_values, recommend,
                          recommendation_text, run_table_resolution, undecided, variant)

TINY = StudySettings(n_configs=20, n_crb=4, n_fits=20, n_paired=4, n_boot=200)


def test_variants_change_one_axis():
    base = Recipe()
    s4 = variant(base, "nodes_per_px", 4).table
    # s·q stays >= the base's 12 sub-samples per pixel
    assert (s4.nodes_per_px, s4.subsamples_per_node) == (4, 3)
    assert variant(base, "nodes_per_px", 8).table.subsamples_per_node == 2
    assert variant(base, "defocus_step_nm", 25).table.defocus_step_nm == 25.0
    assert variant(base, "subsamples_per_px", 24).table.subsamples_per_node == 12
    g = variant(base, "theta_step_deg", 15).table
    assert (g.layout, g.theta_step_deg, g.phi_step_deg) == ("orientation-grid", 15.0, 30.0)
    with pytest.raises(InputError, match="multiple"):
        variant(base, "subsamples_per_px", 5)
    with pytest.raises(InputError, match="unknown axis"):
        run_table_resolution(axes=("pixels",), settings=TINY)
    with pytest.raises(InputError, match="n_fits"):
        StudySettings(n_fits=1)
    with pytest.raises(InputError, match="n_paired"):
        StudySettings(n_paired=3)


def test_fit_defocus_is_uniform_and_off_every_node():
    steps = (5.0, 10.0, 25.0, 50.0, 100.0, 200.0)
    d = off_node_defocus(np.random.default_rng(1), 20_000, -550.0, 550.0, -600.0, steps)
    assert d.shape == (20_000,) and d.min() >= -550.0 and d.max() <= 550.0
    for step in steps:
        frac = np.mod((d + 600.0) / step, 1.0)
        assert np.min(np.minimum(frac, 1 - frac)) >= 0.05  # the 5 % clearance, exactly
    # uniform apart from the cut-outs: each 100 nm bin holds 1/11 of the draws (binomial
    # sd of a bin ~ 0.3 %; 1 % allows > 3 sd)
    counts = np.histogram(d, bins=11, range=(-550, 550))[0] / d.size
    assert np.max(np.abs(counts - 1 / 11)) < 0.01
    # in the 200 nm grid's cells the positions spread over the whole cell but the ends,
    # symmetrically (sd of the mean of 20 000 uniform positions 0.002; 0.01 is 5 sd)
    frac = np.mod((d + 600.0) / 200.0, 1.0)
    assert frac.min() < 0.06 and frac.max() > 0.94 and abs(np.mean(frac) - 0.5) < 0.01
    # seeded: the same draws again
    again = off_node_defocus(np.random.default_rng(1), 20_000, -550.0, 550.0, -600.0, steps)
    assert np.array_equal(d, again)


def test_p95_interval_matches_the_order_statistic_interval():
    """For independent values (one per ROI) the distribution-free interval of the 95th
    percentile is [x_(l), x_(u)] with l, u from Binomial(n, 0.95); the bootstrap percentile
    interval should agree with it and cover the true p95 of the distribution."""
    rng = np.random.default_rng(3)
    n = 2000
    v = rng.exponential(1.0, (n, 1))
    strata = np.arange(n) % 4
    boot = bootstrap_indices(np.random.default_rng(4), strata, 2000)
    # stratified: every resample keeps 500 rows of each stratum
    assert all(np.sum(strata[boot[b]] == 0) == 500 for b in range(5))
    p95, lo, hi = p95_interval(v, boot)
    assert p95 == pytest.approx(np.percentile(v, 95))
    x = np.sort(v[:, 0])
    lo_rank = int(stats.binom.ppf(0.025, n, 0.95))
    hi_rank = int(stats.binom.ppf(0.975, n, 0.95)) + 1
    # the two intervals' ends agree to ~a few order statistics near p95 (spacing there
    # ~ 1/(n f(q95)) = 0.01): 0.03 absolute, with the interval ~0.26 wide
    assert lo == pytest.approx(x[lo_rank - 1], abs=0.03)
    assert hi == pytest.approx(x[hi_rank - 1], abs=0.03)
    assert lo < -math.log(0.05) < hi  # the true p95 of Exp(1): 3.0


def test_recommendation_rule():
    def row(layout, size, p95, err, base=False, hi=None):
        return {"layout": layout, "file_bytes": size, "paired_p95_over_crb": p95,
                "paired_p95_lo_over_crb": 0.8 * p95,
                "paired_p95_hi_over_crb": 1.2 * p95 if hi is None else hi,
                "max_error_rel": err, "is_base": base, "fits_per_s_per_roi_orientation": 1.0,
                "nodes_per_px": 2, "defocus_step_nm": 50.0, "subsamples_per_px": 12,
                "theta_step_deg": 5.0, "phi_step_deg": 10.0}
    rows = [row("dipole-basis", 6e6, 0.01, 1e-4, base=True),
            row("dipole-basis", 2e6, 0.02, 2e-4),
            # point estimate below 0.1 but the interval reaching past it: undecided
            row("dipole-basis", 1.5e6, 0.09, 2e-4, hi=0.12),
            row("dipole-basis", 1e6, 0.5, 2e-3), row("orientation-grid", 7e8, 0.02, 9e-4),
            row("orientation-grid", 3e7, 0.3, 5e-2)]
    rec = recommend(rows)
    assert rec["basis"]["file_bytes"] == 2e6  # smallest that meets both criteria
    assert rec["grid"]["file_bytes"] == 7e8
    assert rec["size_ratio"] == pytest.approx(7e8 / 6e6)
    assert INDISTINGUISHABLE["paired_p95_over_crb"] == 0.1
    assert [undecided(r) for r in rows] == [False, False, True, False, False, False]
    for i, r in enumerate(rows):
        r.update(axis="defocus_step_nm" if r["layout"] == "dipole-basis"
                 else "theta_step_deg", value=float(i))
    assert passing_values(rows) == {"defocus_step_nm": [0.0, 1.0], "theta_step_deg": [4.0]}
    rec["values"] = {"defocus_step_nm": [0.0, 1.0, 2.0, 3.0], "theta_step_deg": [4.0, 5.0]}
    assert "undecided (p95 below, interval reaching past the limit) at 2." in \
        recommendation_text(rec)


def test_study_measures_resolution_against_the_direct_model():
    """s = 1 is known to miss the 1e-3 target and s = 2 to meet it by ~10x; a 30° orientation
    grid is far coarser than the exact basis. The study must see all of that."""
    rows = run_table_resolution(axes=("nodes_per_px", "theta_step_deg"), settings=TINY,
                                values={"nodes_per_px": (1, 2), "theta_step_deg": (30.0,)},
                                progress=False, echo=lambda *_: None)
    by = {(r["axis"], r["value"]): r for r in rows}
    s1, s2 = by[("nodes_per_px", 1)], by[("nodes_per_px", 2)]
    grid = by[("theta_step_deg", 30.0)]
    assert s1["max_error_rel"] > 1e-3 > 10 * s2["max_error_rel"]
    assert s1["rms_error_rel"] > s2["rms_error_rel"] and s1["kl_mean"] > s2["kl_mean"] > 0
    assert grid["max_error_rel"] > 30 * s2["max_error_rel"]
    # the base table fits like the direct model on the same data (N, b = 0 known)
    assert s2["paired_p95_over_crb"] < 0.05 and s2["converged"] == 1.0
    assert (s2["paired_p95_lo_over_crb"] <= s2["paired_p95_over_crb"]
            <= s2["paired_p95_hi_over_crb"]) and s2["paired_rois"] == TINY.n_paired
    # s = 1 misses the model-error target and differs from the direct fits more
    assert s1["paired_p95_over_crb"] > s2["paired_p95_over_crb"]
    assert s2["crb_ratio_max_dev"] < 1e-2
    # a finer table is bigger; the 5° default grid row exists (the base value is added)
    assert s2["file_bytes"] > s1["file_bytes"]
    assert ("theta_step_deg", 5.0) in by and by[("theta_step_deg", 5.0)]["is_base"]
    assert all(math.isfinite(v) for r in rows for v in r.values() if isinstance(v, float))


def test_study_command_writes_csv_plot_and_report(tmp_path, capsys):
    report = tmp_path / "docs" / "table-resolution.md"
    rc = main(["study", "table-resolution", "--quick", "--axes", "defocus_step_nm",
               "--out-dir", str(tmp_path / "out"), "--report", str(report)])
    assert rc == 0
    rows = list(csv.DictReader((tmp_path / "out" / "table_resolution.csv").read_text()
                               .splitlines()))
    assert [float(r["value"]) for r in rows] == [10.0, 50.0]
    # --quick keeps two paired ROIs per orientation, so its interval has a width
    assert all(float(r["paired_p95_lo_over_crb"]) < float(r["paired_p95_hi_over_crb"])
               for r in rows)
    assert (tmp_path / "out" / "table_resolution.png").stat().st_size > 20_000
    text = report.read_text()
    assert "## Recommendation" in text and "../out/table_resolution.png" in text
    assert "Smallest dipole-basis table" in capsys.readouterr().out
    assert main(["study", "table-resolution", "--axes", "bogus", "--out-dir",
                 str(tmp_path / "x")]) == 2
    assert set(AXES) == {"nodes_per_px", "defocus_step_nm", "subsamples_per_px",
                         "theta_step_deg"}
