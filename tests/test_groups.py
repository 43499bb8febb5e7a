"""Multi-emitter fitting (psflut.groups.fit_groups): against the single-emitter fitter,
the direct model's joint fit (tests/reference/joint_direct.py), noise-free truth, and
itself in another order or on one thread."""

import numpy as np
import pytest
from reference.joint_direct import fit_jointly

from psflut import DirectPSF, build_table
from psflut._kernels import _flags
from psflut.errors import InputError
from psflut.fit import fit_rois
from psflut.groups import fit_groups, model_window
from psflut.params import BACKGROUND, PHOTONS, D, X, Y
from psflut.simulate import simulate_rois

ROI = 17
THETA, PHI = (1.1, 0.3), (0.6, 2.0)


@pytest.fixture(scope="module")
def wide():
    """A table 25 px wide: a 17 px ROI's emitter modelled on a 21 px window."""
    return build_table(progress=False, roi_max_px=25, defocus_min_nm=-400.0,
                       defocus_max_nm=400.0, defocus_step_nm=50.0)


def _start(res):
    return np.stack([res.x_nm, res.y_nm, res.d_nm, res.photons, res.background, res.theta,
                     res.phi, res.gamma], axis=1)


def _pair_frame(table, rng, noise=True, shape=(44, 56)):
    """Two emitters 6.4 px apart (their ROIs overlap), each the table's PSF on its model
    window around its pixel, plus 20 photons per pixel: the frame, the ROI centres and
    the truth rows (x, y from the centres)."""
    window = model_window(table, ROI)
    pix = table.optics.pixel_size_nm
    pos = np.array([[21.3, 24.6], [22.1, 31.0]])  # (row, col) px
    centres = np.rint(pos).astype(int)
    truth = np.zeros((2, 8))
    truth[:, X] = (pos[:, 1] - centres[:, 1]) * pix
    truth[:, Y] = (pos[:, 0] - centres[:, 0]) * pix
    truth[:, D] = (-150.0, 120.0)
    truth[:, PHOTONS] = (6e4, 4e4)
    truth[:, BACKGROUND] = 20.0
    truth[:, 5], truth[:, 6], truth[:, 7] = THETA, PHI, 1.0
    mu = np.full(shape, 20.0)
    half = window // 2
    for (r, c), t in zip(centres, truth):
        img = table.roi(np.array([t[5]]), np.array([t[6]]), np.array([t[X]]),
                        np.array([t[Y]]), np.array([t[D]]), roi=window)[0]
        mu[r - half:r + half + 1, c - half:c + half + 1] += t[PHOTONS] * img
    frame = rng.poisson(mu).astype(float) if noise else mu
    return frame, centres, truth


def test_a_group_of_one_is_the_single_emitter_fit(default_table_file):
    """Each ROI its own group: the single-emitter fitter's estimates, CRBs and p-values
    (two optimisers stopping at their own tolerances, 2e-6 of log-likelihood from the
    optimum: 0.01 CRB)."""
    from psflut.table import PSFTable
    table = PSFTable.open(default_table_file)
    n = 12
    rois, _ = simulate_rois(table.optics, n, 1.0, 0.5, -150.0, 5e4, background=20.0, roi=ROI,
                            rng=1)
    single = fit_rois(table, rois, np.full(n, 1.0), np.full(n, 0.5))
    start = _start(single)
    start[:, X] += 30.0
    start[:, D] += 50.0
    c = np.full(n, ROI // 2)
    res = fit_groups(table, rois, np.arange(n), np.arange(n), c, c, start).result
    for k in ("x", "y", "d"):
        crb = single.crb[k]
        assert np.all(np.abs(getattr(res, f"{k}_nm") - getattr(single, f"{k}_nm")) < 0.01 * crb)
        np.testing.assert_allclose(res.crb[k], crb, rtol=1e-3)
    np.testing.assert_allclose(res.photons, single.photons, rtol=1e-4)
    np.testing.assert_allclose(res.p_value, single.p_value, atol=1e-4)
    assert np.all(res.status == 0)


def test_two_overlapping_emitters_agree_with_the_direct_models_joint_fit(wide):
    """The joint estimates and CRBs of two overlapping emitters against the slow twin
    that fits the same likelihood with the direct model: the table's values are within
    1e-3 of the peak (its validation), which moves the optimum by far less than 0.05 CRB
    and the CRBs by less than 1 %."""
    model = DirectPSF(wide.optics)
    frame, centres, truth = _pair_frame(wide, np.random.default_rng(3))
    start = truth.copy()
    start[:, X] += (40.0, -30.0)
    start[:, D] += (60.0, -50.0)
    start[:, PHOTONS] *= (1.1, 0.9)
    gf = fit_groups(wide, frame, [0, 0], [0, 0], centres[:, 0], centres[:, 1], start,
                    roi=ROI)
    res = gf.result
    half = ROI // 2
    origin = centres.min(axis=0) - half
    shape = tuple(centres.max(axis=0) + half + 1 - origin)
    mask = np.zeros(shape, bool)
    for r, c in centres - origin:
        mask[r - half:r + half + 1, c - half:c + half + 1] = True
    box = frame[origin[0]:origin[0] + shape[0], origin[1]:origin[1] + shape[1]]
    ref, bg, crb, crb_bg = fit_jointly(model, box, mask, THETA, PHI, [tuple(c) for c in centres],
                                  start[:, :4], 20.0, model_window(wide, ROI), origin)
    for j, k in enumerate(("x", "y", "d")):
        got = getattr(res, f"{k}_nm")
        assert np.all(np.abs(got - ref[:, j]) < 0.05 * crb[:, j]), (k, got, ref[:, j])
        np.testing.assert_allclose(res.crb[k], crb[:, j], rtol=0.01)
    np.testing.assert_allclose(res.photons, ref[:, 3], rtol=2e-3)
    # the twin integrates pixels with 3 x 3 sub-samples, the table more finely: the light
    # the two put in a pixel differs by ~1e-3 of N (tolerances.Q3_PHOTON_BIAS_REL), and
    # the shared background takes it up: measured 0.07 photons, 0.3 of its CRB
    assert abs(res.background[0] - bg) < 0.5 * crb_bg
    np.testing.assert_allclose(res.crb["background"][0], crb_bg, rtol=0.01)
    assert np.all(gf.group_size == 2) and np.all(res.status == 0)
    # the joint CRB exceeds the one with the neighbour known (held at the joint
    # estimate, where the fit stays): not knowing it costs precision
    est = np.stack([res.x_nm, res.y_nm, res.d_nm, res.photons, res.background,
                    res.theta, res.phi, res.gamma], axis=1)
    for i in range(2):
        held = fit_groups(wide, frame, [0, 0], [0, 0], centres[:, 0], centres[:, 1], est,
                          fitted=np.arange(2) == i, in_mask=[True, True], roi=ROI).result
        assert abs(held.x_nm[i] - res.x_nm[i]) < 0.01 * res.crb["x"][i]
        assert held.crb["x"][i] < res.crb["x"][i]


def test_noise_free_data_give_the_truth_and_a_held_neighbour_is_needed(wide):
    """On the expected counts themselves the likelihood's optimum is the truth: fitted
    jointly, or one emitter with its neighbour held at the truth, to 1e-3 nm. Without the
    neighbour, its light pulls the fit off by nanometres."""
    frame, centres, truth = _pair_frame(wide, None, noise=False)
    start = truth.copy()
    start[:, X] += (25.0, -20.0)
    start[:, D] += (40.0, -40.0)
    r, c = centres[:, 0], centres[:, 1]
    joint = fit_groups(wide, frame, [0, 0], [0, 0], r, c, start, roi=ROI).result
    held_start = np.vstack([start[0], truth[1]])
    held = fit_groups(wide, frame, [0, 0], [0, 0], r, c, held_start, fitted=[True, False],
                      roi=ROI).result
    alone = fit_groups(wide, frame, [0], [0], r[:1], c[:1], start[:1], roi=ROI).result
    for res, rows in ((joint, [0, 1]), (held, [0])):
        for q, k in ((X, "x_nm"), (Y, "y_nm"), (D, "d_nm")):
            np.testing.assert_allclose(getattr(res, k)[rows], truth[rows, q], atol=1e-3)
    assert abs(held.x_nm[0] - truth[0, X]) < 1e-3
    assert np.hypot(alone.x_nm[0] - truth[0, X], alone.y_nm[0] - truth[0, Y]) > 1.0


def test_results_do_not_depend_on_order_or_threads(wide):
    """Groups listed in another order, or fitted on one thread, give the same numbers
    bit for bit (each group writes only its own rows)."""
    rng = np.random.default_rng(5)
    frames, starts, rows, cols = [], [], [], []
    for _ in range(6):
        frame, centres, truth = _pair_frame(wide, rng)
        frames.append(frame)
        starts.append(truth)
        rows.append(centres[:, 0])
        cols.append(centres[:, 1])
    frame_idx = np.repeat(np.arange(6), 2)
    args = (np.stack(frames), frame_idx, frame_idx, np.concatenate(rows), np.concatenate(cols),
            np.concatenate(starts))
    ref = fit_groups(wide, *args, roi=ROI).result
    perm = np.random.default_rng(1).permutation(12)
    shuffled = fit_groups(wide, args[0], *(a[perm] for a in args[1:]), roi=ROI).result
    before = _flags.cores()
    _flags.set_threads(1)
    try:
        serial = fit_groups(wide, *args, roi=ROI).result
    finally:
        _flags.set_threads(before)
    for k, v in ref.columns().items():
        assert np.array_equal(getattr(shuffled, k, None) if k in shuffled.__dict__
                              else shuffled.columns()[k], v[perm]), k
        assert np.array_equal(serial.columns()[k], v), k


def test_bad_groups_are_one_line(wide):
    frame, centres, truth = _pair_frame(wide, None, noise=False)
    r, c = centres[:, 0], centres[:, 1]
    with pytest.raises(InputError, match="fits N and bg"):
        fit_groups(wide, frame, [0, 0], [0, 0], r, c, truth, params="xyd")
    with pytest.raises(InputError, match="inside the frames"):
        fit_groups(wide, frame, [0, 0], [0, 0], r, [2, 30], truth, roi=ROI)
    with pytest.raises(InputError, match="one frame"):
        fit_groups(wide, np.stack([frame, frame]), [0, 0], [0, 1], r, c, truth, roi=ROI)
