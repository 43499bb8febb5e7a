import math
import subprocess
import sys

import h5py
import numpy as np
import pytest

from psflut.cli import angle, main
from psflut.io import read_rois


def run(*args):
    return subprocess.run([sys.executable, "-m", "psflut.cli", *args], capture_output=True,
                          text=True, timeout=300)


def test_help_lists_commands():
    out = run("--help")
    assert out.returncode == 0
    assert "simulate" in out.stdout and "demo" in out.stdout


def test_simulate_writes_rois_and_truth(tmp_path):
    path = tmp_path / "sim.h5"
    assert main(["simulate", "-o", str(path), "--n", "7", "--theta", "pi/3", "--background",
                 "100", "--defocus-nm", "-200", "--roi", "11", "--seed", "3"]) == 0
    rois, truth, attrs = read_rois(path)
    assert rois.shape == (7, 11, 11)
    assert np.allclose(truth["theta"], math.pi / 3) and np.allclose(truth["d_nm"], -200)
    assert np.allclose(truth["background"], 100.0)
    assert attrs["axial_term"] == "exact" and len(attrs["optics_sha256"]) == 64
    assert not list(tmp_path.glob(".*.part"))
    # the deprecated --b (the background's square root) gives the same file's draws
    old = tmp_path / "old.h5"
    assert main(["simulate", "-o", str(old), "--n", "7", "--theta", "pi/3", "--b", "10",
                 "--defocus-nm", "-200", "--roi", "11", "--seed", "3"]) == 0
    np.testing.assert_array_equal(read_rois(old)[0], rois)


@pytest.mark.parametrize("args, message", [
    (["simulate", "-o", "x.h5", "--roi", "16"], "roi must be an odd"),
    (["simulate", "-o", "x.h5", "--theta", "half"], "not an angle"),
    (["simulate", "-o", "x.h5", "--optics", "missing.toml"], "no such file"),
    (["simulate", "--n", "3"], "required"),
    (["demo", "--n", "1"], "--n must be"),
])
def test_bad_arguments_exit_2_with_one_line(tmp_path, args, message):
    out = subprocess.run([sys.executable, "-m", "psflut.cli", *args], capture_output=True,
                         text=True, cwd=tmp_path, timeout=120)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], out.stderr
    assert "Traceback" not in out.stderr


def test_demo_runs_and_writes_the_figure(tmp_path, capsys, default_table_file):
    status = main(["demo", "--n", "2", "--out-dir", str(tmp_path / "demo"),
                   "--table", str(default_table_file)])
    out = capsys.readouterr().out
    assert status in (0, 1)  # 1 only if a fit did not converge; the table is printed anyway
    assert "fits/s" in out and "CRBx" in out
    assert "reused" in out and "passed" in out  # the session table, not rebuilt
    assert (tmp_path / "demo" / "example_psfs.png").stat().st_size > 10_000


def test_angle_parser():
    assert angle("pi/4") == pytest.approx(math.pi / 4)
    assert angle("2pi/3") == pytest.approx(2 * math.pi / 3)
    assert angle("-pi") == pytest.approx(-math.pi)
    assert angle("0.5") == 0.5


SMALL_RECIPE = """[optics]
pixel_size_nm = 108.0
[table]
roi_max_px = 7
emitter_max_px = 1.0
nodes_per_px = {s}
subsamples_per_node = {q}
defocus_min_nm = -200.0
defocus_max_nm = 200.0
defocus_step_nm = 50.0
theta_step_deg = 30.0
phi_step_deg = 60.0
"""


def test_build_tables_and_validate(tmp_path):
    recipe = tmp_path / "small.toml"
    recipe.write_text(SMALL_RECIPE.format(s=2, q=3))
    out = run("build-tables", str(recipe), "--validate-n", "20")
    assert out.returncode == 0, out.stderr
    table = tmp_path / "small.h5"
    assert "PASSED" in out.stdout and "MB" in out.stdout and "built in" in out.stdout
    manifest = (tmp_path / "MANIFEST").read_text().splitlines()
    from psflut import PSFTable
    t = PSFTable.open(table)
    assert manifest[1].split("\t")[:2] == ["small.h5", t.sha256]
    assert t.validation["n"] == 20
    out = run("build-tables", str(recipe), "--layout", "orientation-grid", "--validate-n", "10")
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "small-orientation-grid.h5").exists()
    assert len((tmp_path / "MANIFEST").read_text().splitlines()) == 3
    out = run("validate", str(table), "--n", "15", "--seed", "4")
    assert out.returncode == 0, out.stderr
    assert PSFTable.open(table).validation["n"] == 15  # stored; the checksum still holds


def test_build_tables_reports_a_failing_table(tmp_path):
    """One node per pixel misses 1e-3 of the peak (measured 2.3e-3): exit status 1."""
    recipe = tmp_path / "coarse.toml"
    recipe.write_text(SMALL_RECIPE.format(s=1, q=12))
    out = run("build-tables", str(recipe), "--validate-n", "30")
    assert out.returncode == 1
    assert "FAIL" in out.stdout and (tmp_path / "coarse.h5").exists()


@pytest.mark.parametrize("args, message", [
    (["build-tables", "missing.toml"], "no such file"),
    (["validate", "missing.h5"], "no such table file"),
    (["build-tables", "bad.toml"], "defocus_step_nm must be > 0"),
    (["validate", "bad.toml"], "a recipe, not a table; build its table with psflut "
                               "build-tables bad.toml"),
    (["validate", "notes.txt"], "not a readable HDF5"),
])
def test_table_commands_bad_input(tmp_path, args, message):
    (tmp_path / "bad.toml").write_text("[table]\ndefocus_step_nm = -5.0\n")
    (tmp_path / "notes.txt").write_text("not a table\n")
    out = subprocess.run([sys.executable, "-m", "psflut.cli", *args], capture_output=True,
                         text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 2
    assert message in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_fit_command(tmp_path, default_table_file):
    rois = tmp_path / "sim.h5"
    assert main(["simulate", "-o", str(rois), "--n", "30", "--theta", "pi/3",
                 "--background", "1e4", "--defocus-nm", "-300", "--seed", "2"]) == 0
    out = tmp_path / "fits.h5"
    res = run("fit", str(rois), "--table", str(default_table_file), "-o", str(out))
    assert res.returncode == 0, res.stderr
    assert "fits/s" in res.stdout and "CONVERGED 30" in res.stdout
    with h5py.File(out, "r") as f:
        assert f.attrs["format"] == "psflut-fits" and f.attrs["params"] == "xydNb"
        assert f["x_nm"].shape == (30,) and "crb_x" in f and np.all(f["status"][...] == 0)
        _, truth, _ = read_rois(rois)
        assert np.median(np.abs(f["x_nm"][...] - truth["x_nm"])) < 3.0
    res = run("fit", str(rois), "--table", str(default_table_file), "-o", str(out))
    assert res.returncode == 2 and "exists (the fit file); use --overwrite" in res.stderr
    other = tmp_path / "other.h5"  # ROIs simulated with other optics than the table's
    assert main(["simulate", "-o", str(other), "--n", "5", "--optics", str(
        _recipe_with(tmp_path, "pixel_size_nm = 216.0"))]) == 0
    res = run("fit", str(other), "--table", str(default_table_file), "-o",
              str(tmp_path / "of.h5"))
    assert res.returncode == 0 and "simulated with other optics" in res.stderr, res.stderr
    assert "5 with p < 1e-3" in res.stdout
    orient = tmp_path / "orient.csv"
    orient.write_text("theta,phi\n" + "1.0472,0.7854\n" * 29)
    res = run("fit", str(rois), "--table", str(default_table_file), "-o", str(out),
              "--orientation", str(orient), "--overwrite")
    assert res.returncode == 2 and "29 orientations for 30 ROIs" in res.stderr
    res = run("fit", str(rois), "--table", str(default_table_file), "-o", str(rois),
              "--overwrite")
    assert res.returncode == 2 and "would overwrite the ROI file" in res.stderr
    # the orientation fitted without a start: θ, φ and their CRBs in the fit file
    res = run("fit", str(rois), "--table", str(default_table_file), "-o", str(out),
              "--params", "xydNb+thetaphi", "--overwrite")
    assert res.returncode == 0, res.stderr
    with h5py.File(out, "r") as f:
        assert f.attrs["orientation"] == "fitted (moment start)"
        assert np.median(np.abs(f["theta"][...] - math.pi / 3)) < 0.05
        assert np.all(f["crb_theta"][...] > 0) and f["ambiguous"].shape == (30,)


def _recipe_with(tmp_path, line):
    path = tmp_path / "optics.toml"
    path.write_text(f"[optics]\n{line}\n")
    return path


def test_accuracy_script_runs(tmp_path, default_table_file):
    from pathlib import Path
    script = Path(__file__).resolve().parents[1] / "scripts" / "accuracy_fit.py"
    out = subprocess.run([sys.executable, str(script), "--n", "20", "--defocus-step", "500",
                          "--cases", "b100", "--table", str(default_table_file), "--out-dir",
                          str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    lines = (tmp_path / "accuracy_fit.csv").read_text().splitlines()
    assert len(lines) == 1 + 4 * 3 * 2  # header + θ x d x parameter sets
    assert (tmp_path / "accuracy_fit.png").stat().st_size > 10_000


