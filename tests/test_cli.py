import math
import subprocess
import sys

import h5py
import numpy as np
import pytest

from psflut import InputError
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
    assert main(["simulate", "-o", str(path), "--n", "7", "--theta", "pi/3", "--b", "10",
                 "--defocus-nm", "-200", "--roi", "11", "--seed", "3"]) == 0
    rois, truth, attrs = read_rois(path)
    assert rois.shape == (7, 11, 11)
    assert np.allclose(truth["theta"], math.pi / 3) and np.allclose(truth["d_nm"], -200)
    assert np.allclose(truth["background"], 100.0)
    assert attrs["axial_term"] == "exact" and len(attrs["optics_sha256"]) == 64
    assert not (tmp_path / "sim.h5.part").exists()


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


def test_demo_runs_and_writes_the_figure(tmp_path, capsys):
    status = main(["demo", "--n", "2", "--out-dir", str(tmp_path / "demo")])
    out = capsys.readouterr().out
    assert status in (0, 1)  # 1 only if a fit did not converge; the table is printed anyway
    assert "fits/s" in out and "CRBx" in out
    assert (tmp_path / "demo" / "example_psfs.png").stat().st_size > 10_000


def test_angle_parser():
    assert angle("pi/4") == pytest.approx(math.pi / 4)
    assert angle("2pi/3") == pytest.approx(2 * math.pi / 3)
    assert angle("-pi") == pytest.approx(-math.pi)
    assert angle("0.5") == 0.5


def test_read_rois_rejects_other_files(tmp_path):
    p = tmp_path / "other.h5"
    with h5py.File(p, "w") as f:
        f["data"] = np.zeros(3)
    with pytest.raises(InputError, match="not a psflut ROI file"):
        read_rois(p)
    (tmp_path / "text.h5").write_text("hello")
    with pytest.raises(InputError, match="not an HDF5 file"):
        read_rois(tmp_path / "text.h5")
