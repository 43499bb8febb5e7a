"""The movie pipeline: camera, movie readers, output conventions, an end-to-end run on a
direct-model movie with an sCMOS camera, executors, and kill-and-resume."""

import csv
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from concurrent.futures import ThreadPoolExecutor

import h5py
import numpy as np
import pytest
import tifffile

from psflut import InputError
from psflut.camera import Camera, CameraMaps
from psflut.cli import main
from psflut.io import read_localizations, write_formats, write_movie_scene
from psflut.localize import LocalizeSettings, localize, match_localizations
from psflut.movie import open_movie
from psflut.simulate import simulate_movie

SHAPE = (96, 96)


@pytest.fixture(scope="module")
def scene(tmp_path_factory, default_table_file):
    """A 40-frame sCMOS movie of 4 isolated dipoles per frame, its camera and truth."""
    d = tmp_path_factory.mktemp("scene")
    rng = np.random.default_rng(11)
    camera = CameraMaps(100 + rng.normal(0, 2, SHAPE), 2.0 * (1 + 0.05 * rng.normal(size=SHAPE)),
                        rng.uniform(2, 8, SHAPE))
    movie, truth = simulate_movie(None, 40, SHAPE, per_frame=4, camera=camera, rng=12,
                                  angle_noise_deg=0.0)
    write_movie_scene(d, movie, truth, camera)
    return d, truth, default_table_file


def _run(scene, out, **kw):
    d, _, table = scene
    return localize(d / "movie.npy", table, out, Camera.from_toml(d / "camera.toml"),
                    LocalizeSettings(chunk_frames=kw.pop("chunk_frames", 8)),
                    orientation_path=d / "orientations.csv", progress=False, echo=lambda *_: None,
                    **kw)


def _assert_same_localizations(a, b):
    """Same localizations, bit for bit: a ROI's fit does not depend on its chunk, its
    thread or its process."""
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]), k


def _match(truth, cols, pix=108.0):
    return match_localizations(truth.frame, truth.x_px * pix, truth.y_px * pix,
                               cols["frame"], cols["x_px"] * pix, cols["y_px"] * pix, 250.0)


def test_end_to_end_recall_jaccard_and_rmse_at_the_crb(scene, tmp_path):
    _, truth, _ = scene
    summary = _run(scene, tmp_path / "locs.h5")
    cols, meta = read_localizations(tmp_path / "locs.h5")
    pairs = _match(truth, cols)
    tp = len(pairs)
    recall = tp / truth.frame.size
    jaccard = tp / (truth.frame.size + cols["frame"].size - tp)
    assert recall >= 0.99 and jaccard >= 0.98, (recall, jaccard, summary)
    t, c = pairs[:, 0], pairs[:, 1]
    err = np.hypot((cols["x_px"][c] - truth.x_px[t]) * 108, (cols["y_px"][c] - truth.y_px[t])
                   * 108) / math.sqrt(2)
    rmse = math.sqrt(np.mean(err ** 2))
    rms_crb = math.sqrt(np.mean((cols["crb_x_nm"][c] ** 2 + cols["crb_y_nm"][c] ** 2) / 2))
    # the 15 % target, plus ~2 standard errors of an RMS over 2 x 160 errors (8 %)
    assert 0.8 < rmse / rms_crb < 1.25, (rmse, rms_crb)
    assert np.all(cols["status"] == 0)
    for v in cols.values():
        assert np.all(np.isfinite(v))
    assert meta["table_sha256"] and meta["frame_shape"] == list(SHAPE)
    assert np.all(np.diff(cols["frame"]) >= 0)  # sorted by frame


def test_sparse_movies_localize_as_the_single_emitter_pipeline_does(scene, tmp_path):
    """Nothing overlaps and no fit asks for another emitter (none is added): the
    crowded-field stage changes nothing, bit for bit; every group_size is 1, in the
    Picasso and ThunderSTORM files too."""
    d, _, table = scene
    summary = _run(scene, tmp_path / "multi.h5", formats=("native", "picasso", "thunderstorm"))
    single = localize(d / "movie.npy", table, tmp_path / "single.h5",
                      Camera.from_toml(d / "camera.toml"),
                      LocalizeSettings(chunk_frames=8, multi_emitter=False),
                      orientation_path=d / "orientations.csv", progress=False,
                      echo=lambda *_: None)
    a, _ = read_localizations(tmp_path / "multi.h5")
    b, _ = read_localizations(tmp_path / "single.h5")
    assert summary["added"] == summary["grouped"] == 0 and "added" not in single
    assert np.all(a.pop("group_size") == 1) and np.all(b.pop("group_size") == 1)
    _assert_same_localizations(a, b)
    with h5py.File(tmp_path / "multi_locs.hdf5") as f:
        assert np.all(f["locs"]["group_size"] == 1)
    with open(tmp_path / "multi.csv") as fh:
        header = fh.readline().strip().split(",")
        assert header[-1] == '"group_size"'


def test_net_gradient_detector_finds_the_same_emitters(scene, tmp_path):
    d, truth, table = scene
    localize(d / "movie.npy", table, tmp_path / "g.h5", Camera.from_toml(d / "camera.toml"),
             LocalizeSettings(chunk_frames=8, detector="gradient", min_net_gradient=5000.0),
             orientation_path=d / "orientations.csv", progress=False, echo=lambda *_: None)
    cols, _ = read_localizations(tmp_path / "g.h5")
    pairs = _match(truth, cols)
    # Picasso's rule at its usual 5000 misses a few (157 of 160
    # measured); every detection is a real emitter
    assert len(pairs) / truth.frame.size >= 0.97 and len(pairs) == cols["frame"].size


def test_net_gradient_peaks_at_a_spot_centre():
    from psflut.localize import net_gradient
    y, x = np.mgrid[:31, :31]
    ng = net_gradient(np.exp(-((x - 12) ** 2 + (y - 17) ** 2) / 8.0), 7)
    assert np.unravel_index(ng.argmax(), ng.shape) == (17, 12) and ng[17, 12] > 0


def test_polarization_channels_give_the_orientation(tmp_path, default_table_file):
    """Two excitation polarisations (x, y) give θ and φ up to the four axes they cannot
    tell apart; the fit must pick the right one for almost every emitter."""
    from psflut import DirectPSF
    from psflut.simulate import render_movie
    model = DirectPSF()
    unit = CameraMaps.uniform(SHAPE)
    _, truth = simulate_movie(None, 30, SHAPE, per_frame=4, photons=(3e5, 3e5), rng=21,
                              oversampling=1)  # positions and orientations only
    st2 = np.sin(truth.theta) ** 2
    args = (model, 30, SHAPE, truth.frame, truth.x_px, truth.y_px, truth.theta, truth.phi,
            truth.d_nm)
    channels = {"a": truth.photons * st2 * np.cos(truth.phi) ** 2,
                "b": truth.photons * st2 * np.sin(truth.phi) ** 2,
                "movie": truth.photons * st2}
    for seed, (name, n) in enumerate(channels.items()):
        np.save(tmp_path / f"{name}.npy", render_movie(*args, n, 20.0, unit, seed))
    dim = st2 < 0.1  # barely excited by either polarisation: not detectable, not expected
    summary = localize(tmp_path / "movie.npy", default_table_file, tmp_path / "p.h5",
                       settings=LocalizeSettings(chunk_frames=30),
                       polarization=(tmp_path / "a.npy", tmp_path / "b.npy"),
                       progress=False, echo=lambda *_: None)
    cols, _ = read_localizations(tmp_path / "p.h5")
    pairs = _match(truth, cols)
    assert len(pairs) >= 0.97 * np.sum(~dim), summary
    t, c = pairs[:, 0], pairs[:, 1]

    def axis(th, ph):
        return np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], 1)
    cosang = np.abs(np.sum(axis(truth.theta[t], truth.phi[t]) * axis(cols["theta"][c],
                                                                        cols["phi"][c]), 1))
    err_deg = np.degrees(np.arccos(np.clip(cosang, 0, 1)))
    # the intensity estimate carries photon noise (~1-3°); a wrong axis is ≥ 10° off
    # except near θ = 0 or 90° or φ on an axis, where the four coincide
    assert np.median(err_deg) < 5.0 and np.mean(err_deg < 10.0) >= 0.9, np.sort(err_deg)[-10:]
    with pytest.raises(InputError, match="frames"):
        np.save(tmp_path / "short.npy", np.zeros((3,) + SHAPE))
        localize(tmp_path / "movie.npy", default_table_file, tmp_path / "q.h5",
                 polarization=(tmp_path / "a.npy", tmp_path / "short.npy"), progress=False)


def test_fitted_orientation_runs_from_an_uninformed_start(scene, tmp_path):
    d, truth, table = scene
    localize(d / "movie.npy", table, tmp_path / "f.h5", Camera.from_toml(d / "camera.toml"),
             LocalizeSettings(chunk_frames=40, params="xydNb+thetaphi"), progress=False,
             echo=lambda *_: None, formats=("native", "picasso", "thunderstorm"))
    cols, _ = read_localizations(tmp_path / "f.h5")
    pairs = _match(truth, cols)
    assert len(pairs) >= 0.95 * truth.frame.size
    # θ is fitted (reported in [0, π/2]) and mostly right; Fig. 3 shows its cost
    err = np.abs(np.cos(cols["theta"][pairs[:, 1]]) - np.cos(truth.theta[pairs[:, 0]]))
    assert np.median(err) < 0.1 and cols["theta"].max() <= math.pi / 2 + 1e-9
    # the orientation's precision in every file: the native file read with h5py ...
    with h5py.File(tmp_path / "f.h5", "r") as f:
        g = f["localizations"]
        native = {k: g[k][()] for k in ("crb_theta", "crb_phi", "ambiguous", "gamma",
                                        "crb_gamma", "status", "theta", "phi")}
        assert g["crb_theta"].attrs["unit"].startswith("rad")
    ok = native["status"] == 0
    assert np.all(native["crb_theta"][ok] > 0) and np.all(native["crb_phi"][ok] > 0)
    assert set(np.unique(native["ambiguous"])) <= {0, 1}
    assert np.all(native["gamma"] == 1.0) and np.all(native["crb_gamma"] == 0.0)
    # the orientation CRB is the fit's: within a factor of the true axis error's scale
    ax_err = np.arccos(np.clip(np.abs(np.sum(
        _axis(cols["theta"][pairs[:, 1]], cols["phi"][pairs[:, 1]])
        * _axis(truth.theta[pairs[:, 0]], truth.phi[pairs[:, 0]]), axis=1)), 0, 1))
    ax_crb = np.hypot(cols["crb_theta"], np.sin(cols["theta"]) * cols["crb_phi"])[pairs[:, 1]]
    assert 0.5 < np.sqrt(np.mean((ax_err / ax_crb) ** 2) / 2) < 2.0
    # ... Picasso's /locs (CONVERGED rows) ...
    with h5py.File(tmp_path / "f_locs.hdf5", "r") as f:
        locs = f["locs"][()]
    for k in ("crb_theta", "crb_phi", "ambiguous", "gamma", "crb_gamma"):
        np.testing.assert_allclose(locs[k], native[k][ok], rtol=1e-6)
    # ... and the ThunderSTORM CSV through the csv module
    with open(tmp_path / "f.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == ok.size
    for name, key, tol in (("theta [rad]", "theta", 1e-6), ("phi [rad]", "phi", 1e-6),
                           ("uncertainty_theta [rad]", "crb_theta", 1e-6),
                           ("uncertainty_phi [rad]", "crb_phi", 1e-6),
                           ("gamma", "gamma", 1e-6), ("uncertainty_gamma", "crb_gamma", 1e-6)):
        np.testing.assert_allclose([float(r[name]) for r in rows], native[key], atol=tol)


def test_fitted_mobility_fills_gamma_in_every_file(scene, tmp_path):
    d, truth, table = scene  # fixed dipoles: γ near 1, never above, with a CRB
    localize(d / "movie.npy", table, tmp_path / "m.h5", Camera.from_toml(d / "camera.toml"),
             LocalizeSettings(chunk_frames=40, params="xydNb+thetaphi+gamma"),
             progress=False, echo=lambda *_: None, formats=("thunderstorm",))
    with h5py.File(tmp_path / "m.h5", "r") as f:
        gamma = f["localizations/gamma"][()]
        crb_gamma = f["localizations/crb_gamma"][()]
        status = f["localizations/status"][()]
    ok = status == 0
    assert ok.mean() > 0.9
    assert np.all((gamma >= 0) & (gamma <= 1)) and np.median(gamma[ok]) > 0.95
    assert np.all(crb_gamma[ok] > 0) and np.all(np.isfinite(crb_gamma))
    with open(tmp_path / "m.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    np.testing.assert_allclose([float(r["uncertainty_gamma"]) for r in rows], crb_gamma,
                               atol=1e-6)


def _axis(theta, phi):
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                     np.cos(theta)], axis=1)


def test_fixed_molecules_matched_by_id_in_every_frame(tmp_path, default_table_file):
    from psflut import DirectPSF
    from psflut.simulate import render_movie
    unit = CameraMaps.uniform(SHAPE)
    x, y = np.array([20.3, 70.1, 30.6, 65.2]), np.array([25.4, 30.2, 70.7, 68.9])
    theta, phi = np.array([1.4, 1.0, 0.6, 1.2]), np.array([0.3, 2.0, 4.0, 5.5])
    n_frames = 6
    rep = lambda a: np.tile(a, n_frames)  # noqa: E731
    movie = render_movie(DirectPSF(), n_frames, SHAPE, np.repeat(np.arange(n_frames), 4),
                         rep(x), rep(y), rep(theta), rep(phi), np.zeros(4 * n_frames),
                         np.full(4 * n_frames, 2e5), 50.0, unit, 5)
    np.save(tmp_path / "m.npy", movie)
    with open(tmp_path / "mol.csv", "w") as fh:
        fh.write("id,x,y,theta,phi,theta_sd\n")  # an extra column is ignored
        for i in range(4):
            fh.write(f"{10 + i},{x[i]},{y[i]},{theta[i]},{phi[i]},0.01\n")
    localize(tmp_path / "m.npy", default_table_file, tmp_path / "o.h5",
             orientation_path=tmp_path / "mol.csv", progress=False, echo=lambda *_: None)
    cols, _ = read_localizations(tmp_path / "o.h5")
    assert cols["frame"].size == 4 * n_frames
    for i in range(4):
        sel = cols["molecule_id"] == 10 + i
        assert sel.sum() == n_frames
        assert np.allclose(cols["x_px"][sel], x[i], atol=0.05)  # CRB ~1 nm = 0.01 px
        assert np.allclose(cols["theta"][sel], theta[i])


def test_donuts_keep_their_orientation_with_the_default_match_radius(tmp_path,
                                                                     default_table_file):
    # Near-axial dipoles image as donuts whose detected peak may sit on the ring.
    from psflut import DirectPSF
    from psflut.simulate import render_movie
    unit = CameraMaps.uniform(SHAPE)
    rng = np.random.default_rng(12)
    n_frames, per = 10, 4
    x = np.tile([20.0, 70.0, 25.0, 68.0], n_frames) + rng.uniform(-0.5, 0.5, n_frames * per)
    y = np.tile([22.0, 28.0, 70.0, 66.0], n_frames) + rng.uniform(-0.5, 0.5, n_frames * per)
    theta = rng.uniform(0.0, 0.25, n_frames * per)
    phi = rng.uniform(0.0, 2 * np.pi, n_frames * per)
    frame = np.repeat(np.arange(n_frames), per)
    movie = render_movie(DirectPSF(), n_frames, SHAPE, frame, x, y, theta, phi,
                         rng.uniform(-300, 300, n_frames * per), np.full(n_frames * per, 1e5),
                         20.0, unit, 6)
    np.save(tmp_path / "m.npy", movie)
    with open(tmp_path / "o.csv", "w") as fh:
        fh.write("frame,x,y,theta,phi\n")
        for row in zip(frame, x, y, theta, phi):
            fh.write(",".join(map(str, row)) + "\n")
    s = localize(tmp_path / "m.npy", default_table_file, tmp_path / "o.h5",
                 orientation_path=tmp_path / "o.csv", progress=False, echo=lambda *_: None)
    # A donut detected as two peaks (one here): the file has one entry for them, which
    # goes to the nearer; the other gets none and is dropped, so every emitter is
    # localized once.
    assert s["no_orientation"] <= 2 and s["dropped_close"] == 0
    assert s["localizations"] == n_frames * per
    single = localize(tmp_path / "m.npy", default_table_file, tmp_path / "s.h5", None,
                      LocalizeSettings(multi_emitter=False), orientation_path=tmp_path / "o.csv",
                      progress=False, echo=lambda *_: None)
    # one-emitter-per-ROI: the two peaks are dropped as a close pair, and the emitter
    assert single["no_orientation"] == 0 and single["dropped_close"] <= 4
    assert single["localizations"] == n_frames * per - single["dropped_close"] // 2


def test_executors_and_chunking_give_identical_results(scene, tmp_path):
    _run(scene, tmp_path / "a.h5", chunk_frames=5)
    with ThreadPoolExecutor(max_workers=1) as ex:
        _run(scene, tmp_path / "b.h5", chunk_frames=5, executor=ex)
    _run(scene, tmp_path / "c.h5", chunk_frames=13)
    a, _ = read_localizations(tmp_path / "a.h5")
    for other in ("b.h5", "c.h5"):
        _assert_same_localizations(a, read_localizations(tmp_path / other)[0])


def test_temporal_median_background_start_reaches_the_same_fits(scene, tmp_path):
    d, _, table = scene
    a = _run(scene, tmp_path / "rim.h5")
    localize(d / "movie.npy", table, tmp_path / "med.h5", Camera.from_toml(d / "camera.toml"),
             LocalizeSettings(chunk_frames=8, background="median"),
             orientation_path=d / "orientations.csv", progress=False, echo=lambda *_: None)
    ra, _ = read_localizations(tmp_path / "rim.h5")
    rb, _ = read_localizations(tmp_path / "med.h5")
    assert a["localizations"] == rb["frame"].size
    # only the start differs: the optimum is the same to far below the CRB
    assert np.max(np.abs(ra["x_nm"] - rb["x_nm"]) / ra["crb_x_nm"]) < 0.01
    with pytest.raises(InputError, match="background"):
        LocalizeSettings(background="mode")


def test_fingerprint_sees_a_changed_block_not_the_path(tmp_path):
    """--resume's content identity of a large input: sampled blocks (first, last and
    62 between), size and time; a copy with the same time is the same input."""
    from psflut._files import fingerprint
    data = np.random.default_rng(7).integers(0, 256, 6 << 20, np.uint8)
    a, b = tmp_path / "a.bin", tmp_path / "b.bin"
    data.tofile(a)
    data.tofile(b)
    st = a.stat()
    os.utime(b, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert fingerprint(a) == fingerprint(b)
    for pos in (0, data.size - 1, (data.size - (64 << 10)) * 31 // 63 + 5):  # in blocks
        changed = data.copy()
        changed[pos] ^= 1
        changed.tofile(b)
        os.utime(b, ns=(st.st_atime_ns, st.st_mtime_ns))
        assert fingerprint(b)["sha256"] != fingerprint(a)["sha256"], pos
    small = tmp_path / "small.bin"  # below 4 MB: every byte
    data[:1 << 20].tofile(small)
    before = fingerprint(small)["sha256"]
    changed = data[:1 << 20].copy()
    changed[12345] ^= 1
    changed.tofile(small)
    assert fingerprint(small)["sha256"] != before


def test_kill_and_resume_loses_and_duplicates_nothing(scene, tmp_path):
    d, _, table = scene
    args = [sys.executable, "-m", "psflut.cli", "localize", str(d / "movie.npy"), "--table",
            str(table), "--camera", str(d / "camera.toml"), "--orientation",
            str(d / "orientations.csv"), "--chunk-frames", "1"]
    ref = tmp_path / "ref.h5"
    assert subprocess.run(args + ["-o", str(ref)], capture_output=True).returncode == 0
    out = tmp_path / "killed.h5"
    parts = tmp_path / "killed.h5.parts"
    proc = subprocess.Popen(args + ["-o", str(out)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    t0 = time.time()
    while time.time() - t0 < 120 and len(list(parts.glob("chunk_*.h5"))) < 5:
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(list(parts.glob("chunk_*.h5")))
    assert 5 <= done < 40 and not out.exists(), done  # killed mid-way
    res = subprocess.run(args + ["-o", str(out)], capture_output=True, text=True)
    assert res.returncode == 2 and "--resume" in res.stderr  # refuses to start over silently
    res = subprocess.run(args + ["-o", str(out), "--resume", "--threshold", "7"],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "other inputs or settings" in res.stderr  # not mixed
    res = subprocess.run(args + ["-o", str(out), "--resume"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    a, _ = read_localizations(ref)
    b, _ = read_localizations(out)
    _assert_same_localizations(a, b)  # none lost, none duplicated
    assert not parts.exists()


def test_bad_inputs_fail_before_any_work(scene, tmp_path, capsys):
    d, _, table = scene
    base = ["localize", str(d / "movie.npy"), "--table", str(table), "-o",
            str(tmp_path / "o.h5")]
    cases = [
        (["localize", str(tmp_path / "none.tif"), "--table", str(table), "-o",
          str(tmp_path / "o.h5"), "--theta", "1", "--phi", "0"], "movie not found"),
        (base + ["--theta", "1", "--phi", "0", "--camera", str(tmp_path / "c.toml")],
         "shape"),
        (base + ["--orientation", str(tmp_path / "o.csv")], "missing 'phi'"),
        (base, "give --theta and --phi"),
        (base + ["--theta", "1", "--phi", "0", "--format", "xml"], "--format"),
        (base + ["--theta", "1", "--phi", "0", "--workers", "-1"], "--workers must be >= 1"),
        (base + ["--orientation", str(d / "orientations.csv"), "--match-radius", "-3"],
         "--match-radius"),
        (base + ["--theta", "1", "--phi", "0", "--min-net-gradient", "nan"],
         "--min-net-gradient"),
        (base + ["--polarization", str(d / "movie.npy"), str(d / "movie.npy"),
                 "--polarization-max-photons", "-1"], "--polarization-max-photons"),
        (base + ["--theta", "1", "--phi", "0", "--threshold", "0"], "--threshold"),
        (base + ["--theta", "1", "--phi", "0", "--chunk-frames", "0"], "--chunk-frames"),
    ]
    np.save(tmp_path / "offset.npy", np.zeros((5, 5)))
    (tmp_path / "c.toml").write_text('[camera]\noffset = "offset.npy"\n')
    (tmp_path / "o.csv").write_text("frame,x,y,theta\n0,1,2,3\n")
    for args, message in cases:
        assert main(args) == 2, args
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    ome = tmp_path / "px.ome.tif"
    tifffile.imwrite(ome, np.zeros((2, 40, 40), np.uint16), ome=True,
                     metadata={"axes": "TYX", "PhysicalSizeX": 0.216, "PhysicalSizeY": 0.216})
    assert open_movie(ome).pixel_size_nm == pytest.approx(216.0)
    assert main(["localize", str(ome), "--table", str(table), "-o", str(tmp_path / "p.h5"),
                 "--theta", "1", "--phi", "0"]) == 2
    assert "pixel size 216 nm" in capsys.readouterr().err
    small = tmp_path / "small.npy"
    np.save(small, np.zeros((2, 12, 12)))
    assert main(["localize", str(small), "--table", str(table), "-o", str(tmp_path / "s.h5"),
                 "--theta", "1", "--phi", "0"]) == 2
    assert "smaller than" in capsys.readouterr().err
    assert not list(tmp_path.glob("*.parts"))
    adu = tmp_path / "adu.npy"  # raw camera counts without --camera: a warning, a run
    np.save(adu, np.load(d / "movie.npy")[:4])
    assert main(["localize", str(adu), "--table", str(table), "-o", str(tmp_path / "a.h5"),
                 "--orientation", str(d / "orientations.csv")]) == 0
    err = capsys.readouterr().err
    assert "raw camera ADU" in err and "give --camera" in err, err


def test_matching_is_one_to_one_within_the_radius():
    tf, tx, ty = np.array([0, 0, 1]), np.array([0.0, 100.0, 0.0]), np.array([0.0, 0, 0])
    # two localizations near truth 0 (the closer wins), one 300 away, one in frame 1
    f, x, y = np.array([0, 0, 0, 1]), np.array([10.0, 30.0, 400.0, 5.0]), np.zeros(4)
    pairs = match_localizations(tf, tx, ty, f, x, y, 250.0)
    assert sorted(map(tuple, pairs)) == [(0, 0), (1, 1), (2, 3)]


def test_dask_cluster_gives_identical_results(scene, tmp_path):
    pytest.importorskip("distributed")
    from psflut.localize import dask_executor
    _run(scene, tmp_path / "threads.h5", chunk_frames=5)
    ex, close = dask_executor(workers=2)
    try:
        _run(scene, tmp_path / "dask.h5", chunk_frames=5, executor=ex)
    finally:
        close()
    a, _ = read_localizations(tmp_path / "threads.h5")
    b, _ = read_localizations(tmp_path / "dask.h5")
    _assert_same_localizations(a, b)


def test_missing_pixels_affect_only_the_rois_that_hold_them(scene, tmp_path):
    d, truth, table = scene
    movie = np.load(d / "movie.npy")
    movie[7, 40:50, 40:50] = np.nan  # a 10 x 10 patch of missing pixels in one frame
    movie[9] = 0.0  # a dark frame, far below the camera's offset
    np.save(tmp_path / "m.npy", movie)
    summary = localize(tmp_path / "m.npy", table, tmp_path / "o.h5",
                       Camera.from_toml(d / "camera.toml"), LocalizeSettings(chunk_frames=8),
                       orientation_path=d / "orientations.csv", progress=False,
                       echo=lambda *_: None)
    ref = _run(scene, tmp_path / "ref.h5")
    cols, _ = read_localizations(tmp_path / "o.h5")
    good, _ = read_localizations(tmp_path / "ref.h5")
    assert summary["missing_pixels"] == 100
    # the dark frame: no flood of candidates (the offset map's ±1 photon ripple may still
    # pass the 1-photon noise floor here and there), and nothing that fits as an emitter
    assert summary["candidates"] <= ref["candidates"] + 5
    dark = cols["frame"] == 9
    assert np.all((cols["status"][dark] != 0) | (cols["p_value"][dark] < 1e-3))
    # frames other than 7 and 9: the same localizations; in frame 7 only ROIs touching
    # the patch are affected (BAD_INPUT), the others are found and fitted as before
    keep = (good["frame"] != 7) & (good["frame"] != 9)
    mine = (cols["frame"] != 7) & (cols["frame"] != 9)
    for k in ("x_px", "y_px", "status"):
        assert np.array_equal(cols[k][mine], good[k][keep]), k
    near = np.hypot(truth.x_px - 44.5, truth.y_px - 44.5) < 4.5 + 8 * np.sqrt(2)
    expected = np.sum((truth.frame == 7) & ~near)
    found = _match(truth, {k: v[cols["frame"] == 7] for k, v in cols.items()})
    assert len(found) >= expected
    assert summary["rois_with_missing_pixels"] == np.sum(
        (cols["frame"] == 7) & (cols["status"] == 3))


def test_bad_input_inside_a_worker_leaves_nothing_in_the_way(scene, tmp_path):
    d, _, table = scene
    data = np.load(d / "movie.npy").astype(np.float32)
    tifffile.imwrite(tmp_path / "m.tif", data, compression="zlib")
    raw = bytearray((tmp_path / "m.tif").read_bytes())
    with tifffile.TiffFile(tmp_path / "m.tif") as tf:  # garble frame 30's data in place
        page = tf.pages[30]
        off, n = page.dataoffsets[0], page.databytecounts[0]
    raw[off:off + n] = bytes(n)
    (tmp_path / "bad.tif").write_bytes(bytes(raw))
    out = tmp_path / "o.h5"
    args = ["localize", str(tmp_path / "bad.tif"), "--table", str(table), "--camera",
            str(d / "camera.toml"), "--orientation", str(d / "orientations.csv"), "-o",
            str(out), "--chunk-frames", "8"]
    res = subprocess.run([sys.executable, "-m", "psflut.cli", *args], capture_output=True,
                         text=True)
    assert res.returncode == 2 and "frames 24..31" in res.stderr and "bad.tif" in res.stderr
    assert not out.exists() and not (tmp_path / "o.h5.parts").exists()
    args[1] = str(tmp_path / "m.tif")  # the corrected run is not in the way of anything
    res = subprocess.run([sys.executable, "-m", "psflut.cli", *args], capture_output=True,
                         text=True)
    assert res.returncode == 0, res.stderr


def test_every_output_format_end_to_end(scene, tmp_path):
    d, _, table = scene
    summary = localize(d / "movie.npy", table, tmp_path / "o.h5",
                       Camera.from_toml(d / "camera.toml"), LocalizeSettings(chunk_frames=20),
                       orientation_path=d / "orientations.csv", progress=False,
                       echo=lambda *_: None, formats=("native", "picasso", "thunderstorm"),
                       plot=True)
    names = sorted(Path(p).name for p in summary["written"])
    assert names == ["o.csv", "o.h5", "o.png", "o_locs.hdf5", "o_locs.yaml"]
    cols, meta = read_localizations(tmp_path / "o.h5")
    all_cols = cols
    ok = cols["status"] == 0
    assert ok.sum() >= 100  # CONVERGED rows to compare
    cols = {k: v[ok] for k, v in all_cols.items()}   # the Picasso file's default rows
    with h5py.File(tmp_path / "o_locs.hdf5", "r") as f:
        locs = f["locs"][()]
        assert json.loads(f["metadata"][()])[0]["Frames"] == 40  # loads without the YAML
    assert np.allclose(locs["x"], cols["x_px"], atol=1e-4)  # float32
    assert np.allclose(locs["lpz"], cols["crb_z_nm"], rtol=1e-6)
    assert np.allclose(locs["p_value"], cols["p_value"], rtol=1e-6, atol=1e-30)
    assert np.array_equal(locs["status"], cols["status"])
    assert np.array_equal(locs["molecule_id"], cols["molecule_id"])
    assert np.allclose(locs["photons_unc"], cols["crb_photons"], rtol=1e-6)
    assert np.allclose(locs["bg_unc"], cols["crb_background"], rtol=1e-6)
    assert np.allclose(locs["net_gradient"], cols["net_gradient"], rtol=1e-6)
    assert np.all(cols["net_gradient"] > 0)  # a maximum of the spot's net gradient
    # orientation given, not fitted: its CRBs are 0, γ 1, no row ambiguous
    assert np.all(locs["crb_theta"] == 0) and np.all(locs["crb_phi"] == 0)
    assert np.all(locs["gamma"] == 1) and not locs["ambiguous"].any()
    assert np.allclose(locs["theta"], cols["theta"], atol=1e-6)
    shutil.copy(tmp_path / "o.h5", tmp_path / "all.h5")
    write_formats(tmp_path / "all.h5", ("picasso",), picasso_all_rows=True)
    with h5py.File(tmp_path / "all_locs.hdf5", "r") as f:
        assert np.array_equal(f["locs"]["status"], all_cols["status"])
    cols = all_cols
    assert "Frames: 40" in (tmp_path / "o_locs.yaml").read_text()
    ts = np.loadtxt(tmp_path / "o.csv", delimiter=",", skiprows=1)
    pix = meta["pixel_size_nm"]
    assert np.allclose(ts[:, 2], (cols["x_px"] + 0.5) * pix, rtol=1e-5)
    header = (tmp_path / "o.csv").read_text().splitlines()[0].replace('"', "").split(",")
    assert np.allclose(ts[:, header.index("p_value")], cols["p_value"], rtol=1e-5, atol=1e-30)
    assert np.allclose(ts[:, header.index("theta [rad]")], cols["theta"], atol=1e-6)
    assert np.all(ts[:, header.index("uncertainty_theta [rad]")] == 0)
    assert (tmp_path / "o.png").stat().st_size > 10_000
    with pytest.raises(InputError, match="exists"):  # nothing is overwritten silently
        localize(d / "movie.npy", table, tmp_path / "o.h5",
                 settings=LocalizeSettings(theta=1.0, phi=1.0), progress=False,
                 echo=lambda *_: None)
    with pytest.raises(InputError, match="same file"):  # -o x.csv with a CSV output
        localize(d / "movie.npy", table, tmp_path / "x.csv",
                 settings=LocalizeSettings(theta=1.0, phi=1.0), progress=False,
                 echo=lambda *_: None, formats=("thunderstorm",))
    with pytest.raises(InputError, match="would overwrite the movie"):
        localize(d / "movie.npy", table, d / "movie.npy", overwrite=True,
                 settings=LocalizeSettings(theta=1.0, phi=1.0), progress=False,
                 echo=lambda *_: None)


def test_pipeline_threads_keep_every_core_busy():
    """Whole chunks side by side, one per core (at most MAX_PIPELINE_THREADS in memory),
    the cores left over fitting inside each; never zero threads."""
    from psflut.localize import MAX_PIPELINE_THREADS, pipeline_threads

    assert pipeline_threads(10, cores=2) == (2, 1)
    assert pipeline_threads(1, cores=2) == (1, 2)  # one chunk: its fits take both cores
    assert pipeline_threads(3, cores=16) == (3, 5)
    assert pipeline_threads(100, cores=16) == (MAX_PIPELINE_THREADS, 16 // MAX_PIPELINE_THREADS)
    assert pipeline_threads(0, cores=1) == (1, 1)
    # large frames: beyond two chunks only what MAX_PIPELINE_BYTES holds
    from psflut.localize import MAX_PIPELINE_BYTES
    assert pipeline_threads(100, cores=16, chunk_bytes=MAX_PIPELINE_BYTES) == (2, 8)
    assert pipeline_threads(100, cores=16, chunk_bytes=MAX_PIPELINE_BYTES // 5) == (5, 3)
    assert pipeline_threads(100, cores=2, chunk_bytes=10 * MAX_PIPELINE_BYTES) == (2, 1)


def test_an_array_movie_gives_the_columns_of_the_file_run(scene, tmp_path):
    """``psflut.localize(array, table)``: the same localizations as the file pipeline on
    the same frames, returned as columns, with no file left behind."""
    import psflut

    d, _, table = scene
    _run(scene, tmp_path / "file.h5")
    from_file, _ = read_localizations(tmp_path / "file.h5")
    movie = np.load(d / "movie.npy")
    before = set(tmp_path.iterdir())
    cols = psflut.localize(movie, table, camera=Camera.from_toml(d / "camera.toml"),
                           settings=LocalizeSettings(chunk_frames=8),
                           orientation_path=d / "orientations.csv")
    assert set(tmp_path.iterdir()) == before
    _assert_same_localizations(from_file, cols)
    with pytest.raises(InputError, match="frames, height, width"):
        psflut.localize(movie[0], table)
