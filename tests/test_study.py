"""The table-resolution study: its measurements against the direct model, the
recommendation rule and the command."""

import csv
import math

import pytest

from psflut import InputError, Recipe
from psflut.cli import main
from psflut.study import (AXES, INDISTINGUISHABLE, StudySettings, passing_values, recommend,
                          run_table_resolution, variant)

TINY = StudySettings(n_configs=20, n_crb=4, n_fits=20, n_direct=1)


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


def test_recommendation_rule():
    def row(layout, size, p95, err, base=False):
        return {"layout": layout, "file_bytes": size, "paired_p95_over_crb": p95,
                "max_error_rel": err, "is_base": base, "fits_per_s_per_roi_orientation": 1.0}
    rows = [row("dipole-basis", 6e6, 0.01, 1e-4, base=True),
            row("dipole-basis", 2e6, 0.02, 2e-4),
            row("dipole-basis", 1e6, 0.5, 2e-3), row("orientation-grid", 7e8, 0.02, 9e-4),
            row("orientation-grid", 3e7, 0.3, 5e-2)]
    rec = recommend(rows)
    assert rec["basis"]["file_bytes"] == 2e6  # smallest that meets both criteria
    assert rec["grid"]["file_bytes"] == 7e8
    assert rec["size_ratio"] == pytest.approx(7e8 / 6e6)
    assert INDISTINGUISHABLE["paired_p95_over_crb"] == 0.1
    for i, r in enumerate(rows):
        r.update(axis="a" if r["layout"] == "dipole-basis" else "b", value=float(i))
    assert passing_values(rows) == {"a": [0.0, 1.0], "b": [3.0]}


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
    assert (tmp_path / "out" / "table_resolution.png").stat().st_size > 20_000
    text = report.read_text()
    assert "## Recommendation" in text and "../out/table_resolution.png" in text
    assert "Smallest dipole-basis table" in capsys.readouterr().out
    assert main(["study", "table-resolution", "--axes", "bogus", "--out-dir",
                 str(tmp_path / "x")]) == 2
    assert set(AXES) == {"nodes_per_px", "defocus_step_nm", "subsamples_per_px",
                         "theta_step_deg"}
