"""File formats: ROI files, Picasso and ThunderSTORM conversions and their pixel
conventions, the output-format registry."""

import h5py
import numpy as np
import pytest

from psflut import InputError
from psflut.io import (OUTPUT_FORMATS, psf_sigma_nm, read_rois, write_formats,
                       write_picasso, write_thunderstorm)


def test_output_pixel_conventions_round_trip(tmp_path):
    cols = {"frame": np.array([0, 3]), "x_px": np.array([10.25, 0.0]),
            "y_px": np.array([5.5, 7.0]), "photons": np.array([1e4, 2e4]),
            "background": np.array([100.0, 90.0]), "crb_x_nm": np.array([2.0, 3.0]),
            "crb_y_nm": np.array([4.0, 5.0]), "z_nm": np.array([-100.0, 50.0]),
            "crb_z_nm": np.array([8.0, 9.0]), "loglik": np.array([-1.0, -2.0]),
            "iterations": np.array([3, 4]), "theta": np.array([0.1, 0.2]),
            "phi": np.array([0.3, 0.4]), "p_value": np.array([0.5, 1e-5])}
    yaml = write_picasso(tmp_path / "a_locs.hdf5", cols, (64, 80), 10, 108.0)
    with h5py.File(tmp_path / "a_locs.hdf5", "r") as f:
        locs = f["locs"][()]
    assert locs.dtype["frame"] == np.uint32 and list(locs["frame"]) == [0, 3]
    # Picasso: camera pixels, pixel centre = integer (the native convention): unchanged
    assert np.allclose(locs["x"], cols["x_px"]) and np.allclose(locs["y"], cols["y_px"])
    assert np.allclose(locs["lpx"], cols["crb_x_nm"] / 108.0)
    text = yaml.read_text()
    assert "Width: 80" in text and "Height: 64" in text and "Frames: 10" in text
    cols["x_px"] = cols["x_px"] + 1000.0  # beyond 100 µm: still 0.01 nm
    write_thunderstorm(tmp_path / "a.csv", cols, 108.0, psf_sigma_nm(680.0, 0.7))
    lines = (tmp_path / "a.csv").read_text().splitlines()
    assert lines[0].startswith('"id","frame","x [nm]"')
    header = lines[0].replace('"', "").split(",")
    assert {"sigma1 [nm]", "sigma2 [nm]"} <= set(header)  # Picasso's 3-D importer
    assert lines[1].split(",")[header.index("x [nm]")] == f"{(cols['x_px'][0] + 0.5) * 108.0:.2f}"
    assert float(lines[1].split(",")[header.index("sigma1 [nm]")]) == pytest.approx(204.0)
    ts = np.loadtxt(tmp_path / "a.csv", delimiter=",", skiprows=1)
    # ThunderSTORM: 1-based frames, nm from the image corner (+0.5 px): back to pixels
    assert list(ts[:, 1]) == [1, 4]
    assert np.allclose(ts[:, 2] / 108.0 - 0.5, cols["x_px"])
    assert np.allclose(ts[:, 3] / 108.0 - 0.5, cols["y_px"])


def test_picasso_file_carries_its_metadata_and_only_converged_rows(tmp_path):
    import json
    n = 4
    cols = {k: np.arange(n, dtype=float) for k in (
        "x_px", "y_px", "photons", "background", "crb_x_nm", "crb_y_nm", "z_nm", "crb_z_nm",
        "loglik", "theta", "phi", "p_value", "crb_photons", "crb_background",
        "net_gradient")}
    cols.update(frame=np.arange(n), iterations=np.full(n, 5), status=np.array([0, 2, 0, 1]),
                molecule_id=np.full(n, -1))
    meta = {"frame_shape": [64, 80], "frames": 10, "pixel_size_nm": 108.0, "roi_px": 17,
            "movie": "m.tif", "settings": {"detector": "dog", "threshold": 6.0,
                                           "sigma_px": [1.5, 4.0], "box_px": 7},
            "camera": {"baseline": 100.0, "sensitivity": 0.5, "em_gain": 1.0,
                       "quantum_efficiency": 0.9}}
    from psflut.io import picasso_info
    for all_rows, kept in ((False, [0, 2]), (True, [0, 1, 2, 3])):
        path = tmp_path / f"{all_rows}_locs.hdf5"
        yaml = write_picasso(path, cols, (64, 80), 10, 108.0,
                             info=picasso_info(meta, 10, all_rows), all_rows=all_rows)
        with h5py.File(path, "r") as f:
            locs = f["locs"][()]
            info = json.loads(f["metadata"][()])   # Picasso ≥ 0.11 reads this without YAML
        assert list(locs["frame"]) == kept
        assert np.allclose(locs["net_gradient"], cols["net_gradient"][kept])
        assert [d.get("Width") for d in info] == [80, None, None]
        assert info[1]["Box Size"] == 17 and info[2]["Baseline"] == 100.0
        assert info[2]["Sensitivity"] == 0.5 and info[2]["Qe"] == 0.9
        assert info[2]["Pixelsize"] == 108.0
        docs = yaml.read_text().split("---\n")
        assert len(docs) == 3
        # every YAML line is `key: <JSON scalar or list>`, the same values as embedded
        for doc, d in zip(docs, info):
            parsed = dict(line.split(": ", 1) for line in doc.splitlines())
            assert {k: json.loads(v) for k, v in parsed.items()} == d


def test_picasso_name_never_doubles_locs():
    paths = OUTPUT_FORMATS["picasso"].paths
    assert [p.name for p in paths("run_locs.h5")] == ["run_locs.hdf5", "run_locs.yaml"]
    assert [p.name for p in paths("run.h5")] == ["run_locs.hdf5", "run_locs.yaml"]


def test_unknown_output_format_is_refused(tmp_path):
    assert set(OUTPUT_FORMATS) == {"picasso", "thunderstorm"}
    with pytest.raises(InputError, match="unknown csv"):
        write_formats(tmp_path / "x.h5", ("native", "csv"))


def test_read_rois_rejects_other_files(tmp_path):
    p = tmp_path / "other.h5"
    with h5py.File(p, "w") as f:
        f["data"] = np.zeros(3)
    with pytest.raises(InputError, match="not a psflut ROI file"):
        read_rois(p)
    (tmp_path / "text.h5").write_text("hello")
    with pytest.raises(InputError, match="not an HDF5 file"):
        read_rois(tmp_path / "text.h5")
