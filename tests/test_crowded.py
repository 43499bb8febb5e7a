"""Crowded fields in the movie pipeline (psflut.localize.crowded): close pairs fitted
together, an emitter the detection missed added at the residual or at its orientation
file entry, a crowded field at the CRB, and sparse movies untouched."""

import math

import numpy as np
import pytest

from psflut import DirectPSF, build_table
from psflut.camera import Camera, CameraMaps
from psflut.groups import model_window
from psflut.io import read_localizations, write_movie_scene
from psflut.localize import LocalizeSettings, localize, match_localizations
from psflut.localize.orientations import OrientationTable
from psflut.simulate import MovieTruth, render_movie, simulate_movie

SHAPE = (64, 64)
ROI = 17
#: Pairs per separation (px): 6.5 px, both detected; 3.6 px, where the detection (a
#: maximum within 4 px) finds one and the residual gives the other; 1.5 px, closer than
#: the residual rule adds (its residual is a misfit), found at its orientation-file entry.
PAIRS = {6.5: 12, 3.6: 6, 1.5: 6}


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    """A movie of one close pair per frame, rendered with the direct model on the wide
    table's model window (so the fit's model covers every emitter's light), its truth,
    and a table 25 px wide."""
    d = tmp_path_factory.mktemp("pairs")
    table = build_table(progress=False, roi_max_px=25, defocus_min_nm=-400.0,
                        defocus_max_nm=400.0, defocus_step_nm=50.0).save(d / "wide.h5")
    from psflut.table import PSFTable
    t = PSFTable.open(table)
    rng = np.random.default_rng(21)
    seps = np.concatenate([np.full(n, s) for s, n in PAIRS.items()])
    k = seps.size
    angle = rng.uniform(0, 2 * math.pi, k)
    centre = rng.uniform(28.0, 36.0, (k, 2))
    x = np.stack([centre[:, 0] - 0.5 * seps * np.cos(angle),
                  centre[:, 0] + 0.5 * seps * np.cos(angle)], 1).ravel()
    y = np.stack([centre[:, 1] - 0.5 * seps * np.sin(angle),
                  centre[:, 1] + 0.5 * seps * np.sin(angle)], 1).ravel()
    n = 2 * k
    truth = MovieTruth(frame=np.repeat(np.arange(k), 2), x_px=x, y_px=y,
                       d_nm=rng.uniform(-250.0, 250.0, n),
                       photons=rng.uniform(6e4, 1e5, n),
                       theta=np.arccos(rng.uniform(0.0, 1.0, n)),
                       phi=rng.uniform(0.0, 2 * math.pi, n), theta_noisy=np.zeros(n),
                       phi_noisy=np.zeros(n))
    camera = CameraMaps.uniform(SHAPE)
    movie = render_movie(DirectPSF(t.optics), k, SHAPE, truth.frame, truth.x_px, truth.y_px,
                         truth.theta, truth.phi, truth.d_nm, truth.photons, 20.0, camera,
                         rng, patch=model_window(t, ROI), oversampling=5)
    files = write_movie_scene(d, movie, truth, camera, noisy_orientations=False)
    return files, truth, table, seps


def _localize(pairs, out, **kw):
    files, _, table, _ = pairs
    summary = localize(files["movie"], table, out, Camera.from_toml(files["camera"]),
                       LocalizeSettings(roi=ROI, **kw), orientation_path=files["orientations"],
                       progress=False, echo=lambda *_: None)
    return read_localizations(out)[0], summary


def test_close_pairs_are_fitted_together_and_a_missed_one_is_added(pairs, tmp_path):
    files, truth, _, seps = pairs
    cols, summary = _localize(pairs, tmp_path / "multi.h5")
    match = match_localizations(truth.frame, truth.x_px * 108, truth.y_px * 108,
                                cols["frame"], cols["x_nm"], cols["y_nm"], 250.0)
    assert len(match) == truth.frame.size == cols["frame"].size, summary
    t, c = match[:, 0], match[:, 1]
    assert np.all(cols["group_size"][c] == 2) and np.all(cols["status"][c] == 0)
    err = np.hypot(cols["x_px"][c] - truth.x_px[t], cols["y_px"][c] - truth.y_px[t]) * 108
    crb = np.hypot(cols["crb_x_nm"][c], cols["crb_y_nm"][c])
    # at the CRB: measured 0.96 without the 1.5 px pairs; 48 emitters give the RMS a
    # standard error of ~7 %
    assert np.sqrt(np.mean(err ** 2)) < 1.3 * np.sqrt(np.mean(crb ** 2))
    # the 3.6 px pairs have one candidate each: their second emitter is added; the
    # candidates of the 6.5 px pairs sit off their emitters and take the neighbour's
    # orientation, matched again after the joint fit
    assert summary["added"] >= PAIRS[3.6] + PAIRS[1.5] and summary["rematched"] > 0
    assert summary["dropped_close"] == 0
    # the single-emitter pipeline drops the pairs it sees as too close
    single, s1 = _localize(pairs, tmp_path / "single.h5", multi_emitter=False)
    assert s1["dropped_close"] > 0 and single["frame"].size < truth.frame.size / 2
    assert np.all(single["group_size"] == 1)


def test_the_command_fits_groups_unless_single_emitter(pairs, tmp_path, capsys):
    from psflut.cli import main
    files, truth, table, _ = pairs
    base = ["localize", str(files["movie"]), "--table", str(table), "--roi", str(ROI),
            "--camera", str(files["camera"]), "--orientation", str(files["orientations"])]
    assert main(base + ["-o", str(tmp_path / "m.h5")]) == 0
    out = capsys.readouterr().out
    assert "fitted in groups" in out and "added where a fit asked for one" in out, out
    assert main(base + ["-o", str(tmp_path / "s.h5"), "--single-emitter"]) == 0
    out = capsys.readouterr().out
    assert "fitted in groups" not in out and " too close to another" in out, out
    single, _ = read_localizations(tmp_path / "s.h5")
    assert single["frame"].size < truth.frame.size / 2


@pytest.fixture(scope="module")
def field(tmp_path_factory):
    """A crowded field: 8 emitters per 64 x 64 px frame (0.17 /µm², uniformly random,
    no minimum distance), N 3·10⁴–1.5·10⁵, d ±350 nm, rendered with the direct model on
    the model window of a table 41 px wide (whose windows then hold every emitter's
    light as the fit models it), orientations from a file."""
    d = tmp_path_factory.mktemp("field")
    table = build_table(progress=False, roi_max_px=41, defocus_min_nm=-400.0,
                        defocus_max_nm=400.0, defocus_step_nm=50.0).save(d / "wide41.h5")
    from psflut.table import PSFTable
    t = PSFTable.open(table)
    camera = CameraMaps.uniform(SHAPE)
    movie, truth = simulate_movie(t.optics, 30, SHAPE, per_frame=8, photons=(3e4, 1.5e5),
                                  d_range_nm=(-350.0, 350.0), background=20.0,
                                  angle_noise_deg=0.0, camera=camera, min_separation_px=1e-6,
                                  patch=model_window(t, ROI), oversampling=5, margin_px=9,
                                  rng=np.random.default_rng(25))
    files = write_movie_scene(d, movie, truth, camera, noisy_orientations=False)
    return files, truth, table


def test_a_crowded_field_is_localized_at_the_crb(field, tmp_path):
    files, truth, table = field
    figures = {}
    for name, kw in (("multi", {}), ("single", {"multi_emitter": False})):
        localize(files["movie"], table, tmp_path / f"{name}.h5", Camera.from_toml(files["camera"]),
                 LocalizeSettings(roi=ROI, **kw), orientation_path=files["orientations"],
                 progress=False, echo=lambda *_: None)
        cols = read_localizations(tmp_path / f"{name}.h5")[0]
        match = match_localizations(truth.frame, truth.x_px * 108, truth.y_px * 108,
                                    cols["frame"], cols["x_nm"], cols["y_nm"], 250.0)
        t, c = match[:, 0], match[:, 1]
        err = np.concatenate([cols["x_px"][c] - truth.x_px[t],
                              cols["y_px"][c] - truth.y_px[t]]) * 108
        crb = np.concatenate([cols["crb_x_nm"][c], cols["crb_y_nm"][c]])
        figures[name] = (len(match) / (truth.frame.size + cols["frame"].size - len(match)),
                         np.sqrt(np.mean(err ** 2)) / np.sqrt(np.mean(crb ** 2)))
    jaccard, ratio = figures["multi"]
    # measured: Jaccard 0.99, RMSE 1.31x the CRB (without the orientation-file entries
    # tried where detection found one of two emitters: 0.93 and 11x; the single-emitter
    # pipeline 0.62 and 36x). 480 errors give the RMS a standard error of ~3 %; the rest
    # of the margin is for the few emitters per field closer than ~1 px to another, whose
    # errors are of the order of the pair's CRB rather than their own
    assert jaccard >= 0.97 and ratio <= 1.5, figures
    assert figures["single"][0] < 0.9 and figures["single"][1] > 3.0, figures


def test_orientation_entries_left_unmatched_and_the_positions_matched(tmp_path):
    path = tmp_path / "o.csv"
    path.write_text("frame,x,y,theta,phi\n0,10,10,0.1,0.2\n0,12,10,0.3,0.4\n0,30,30,0.5,0.6\n"
                    "1,10,10,0.7,0.8\n")
    table = OrientationTable(path, radius_px=5.0)
    # a candidate between the first two entries takes the nearer (one to one)
    free = table.unmatched(0, [11.8, 29.0], [10.0, 31.0])
    assert free["x"].tolist() == [10.0] and free["theta"].tolist() == [0.1]
    assert table.unmatched(0, [], [])["x"].tolist() == [10.0, 12.0, 30.0]
    assert table.unmatched(5, [1.0], [1.0])["x"].size == 0  # a frame the file lacks
    x, y, found = table.matched_positions([0, 0, 1, 1], [11.8, 50.0, 9.0, 40.0],
                                          [10.0, 50.0, 10.5, 40.0])
    assert found.tolist() == [True, False, True, False]
    assert x[found].tolist() == [12.0, 10.0] and y[found].tolist() == [10.0, 10.0]
