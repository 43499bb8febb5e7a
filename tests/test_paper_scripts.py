"""Every paper-figure script runs end to end (tiny --n, every 5th x-axis point) and writes
its CSV and PNG; the CRBs it reports match docs/physics.md's reference figures."""

import csv
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts" / "paper"


@pytest.fixture(scope="module")
def tables(tmp_path_factory, default_table_file):
    tables = tmp_path_factory.mktemp("tables")
    shutil.copy(default_table_file, tables / "paper-na07-astig75.h5")  # reused, not rebuilt
    return tables


@pytest.fixture(scope="module")
def figures(tmp_path_factory, tables):
    out = tmp_path_factory.mktemp("figures")
    res = subprocess.run([sys.executable, str(SCRIPTS / "run_all.py"), "--n", "3", "--coarse",
                          "--validate-n", "0", "--tables-dir", str(tables), "--out-dir",
                          str(out)], capture_output=True, text=True, timeout=1200)
    assert res.returncode == 0, res.stderr[-3000:]
    return out


def _rows(out, name):
    with (out / f"{name}.csv").open() as fh:
        return list(csv.DictReader(fh))


def test_every_figure_writes_csv_and_png(figures):
    sys.path.insert(0, str(SCRIPTS))
    from run_all import FIGURES
    # coarse: θ x {−500, 0, 500} nm; Fig. 2/S2 with both starts; special axes below
    expected = {name: 12 for name in FIGURES}
    # Fig. 6: 3 defocus x 2 backgrounds x 4 ROI sizes, each with N summed and N known
    expected.update(fig2=24, figS2=24, fig3=6, fig6=3 * 2 * 4 * 2, figS1=4 * 3 * 2)
    for name in (*FIGURES, "compare_axial"):
        assert (figures / f"{name}.png").stat().st_size > 10_000, name
        rows = _rows(figures, name)
        assert len(rows) == expected.get(name, 44), name
        for r in rows:
            for k, v in r.items():
                try:
                    x = float(v)
                except ValueError:
                    continue
                # the one exception: d has no information at the focus of a PSF
                # symmetric in defocus (θ = 0 without astigmatism), its CRB is infinite
                # (crb_from_fisher); any other value is finite
                assert math.isfinite(x) or (k == "crb_d" and float(r["d_nm"]) == 0.0
                                            and float(r["theta_rad"]) == 0.0), (name, k)


def test_reported_crbs_match_the_reference_figures(figures):
    # docs/physics.md §8: at θ = π/2, d in [−500, 500] the CRB of x is 0.3–0.6 nm at b = 0,
    # 0.65–1.3 nm at b = 100 (N inside the ROI, xyd); the 3 x 3-position RMS stays close.
    for name, (lo, hi) in (("fig4", (0.27, 0.66)), ("fig5", (0.6, 1.4))):
        crb = [float(r["crb_x"]) for r in _rows(figures, name) if r["theta"] == "π/2"]
        assert lo <= min(crb) and max(crb) <= hi, (name, crb)
    # reduced excitation: N = N_max sin²θ
    rows = _rows(figures, "figS10")
    n = {r["theta"]: float(r["photons"]) for r in rows}
    assert n["π/6"] == pytest.approx(5e5 * 0.25) and n["π/16"] == pytest.approx(
        5e5 * math.sin(math.pi / 16) ** 2)
    # the published axial term changes nothing for in-plane and axial dipoles
    for r in _rows(figures, "compare_axial"):
        if r["theta"] in ("π/2", "0"):
            assert float(r["crb_x_exact"]) == pytest.approx(float(r["crb_x_hinterer2022"]),
                                                            rel=1e-9)


def test_paper_protocol_runs(figures, tables, tmp_path):
    # --protocol paper (exact axial term: the tables the fixture built are reused) writes
    # its own file names beside the psflut-protocol ones and fits by the paper's procedure
    out = tmp_path / "paper"
    res = subprocess.run([sys.executable, str(SCRIPTS / "run_all.py"), "--protocol", "paper",
                          "--axial-term", "exact", "--only", "fig5,fig3,fig6", "--n", "20",
                          "--coarse", "--validate-n", "0", "--tables-dir", str(tables),
                          "--out-dir", str(out)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert sorted(p.name for p in out.glob("*.csv")) == [
        "fig3-paper-exact.csv", "fig5-paper-exact.csv", "fig6-paper-exact.csv"]
    rows = _rows(out, "fig5-paper-exact")
    assert {r["start"] for r in rows} == {"paper"}
    # b = 100 with astigmatism and the orientation known: the paper's start reaches the
    # CRB as psflut's does (20 fits: σ within a factor 1.7 of the CRB, the 99.9 % range
    # of a sample σ from 20 normal draws being 0.55-1.5)
    for r in rows:
        for k in "xy":
            assert 0.4 < float(r[f"sigma_{k}"]) / float(r[f"crb_{k}"]) < 1.7, (r, k)
    fig3 = {r["panel"]: r for r in _rows(out, "fig3-paper-exact")}
    assert {r["params"] for r in fig3.values()} == {"xyd+thetaphi", "xyd+theta"}
    assert "paper" in (out / "summary-paper-exact.md").read_text()
