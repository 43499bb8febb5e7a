"""The numba detection kernels against their slow twin (scipy.ndimage and numpy,
tests/reference/detect_scipy.py): the same candidates, bit for bit in position, on frames
that exercise every rule (edges, ties, close pairs, non-square and small frames)."""

import numpy as np
import pytest

from psflut.localize import LocalizeSettings, detect_frames
from psflut.simulate import simulate_movie

from reference import detect_scipy as ref


def _twin(frames, read_var, st, roi):
    out = [ref.detect(f, read_var, st.threshold, st.sigma_px, st.nms_radius_px, roi,
                      st.min_separation_px, detector=st.detector, box_px=st.box_px,
                      min_net_gradient=st.min_net_gradient) for f in frames]
    cat = [np.concatenate([o[i] for o in out]) for i in (0, 1, 4)]
    frame = np.concatenate([np.full(o[0].size, k) for k, o in enumerate(out)])
    return frame, cat, sum(o[2] for o in out), sum(o[3] for o in out)


@pytest.fixture(scope="module")
def frames():
    """Simulated photon frames (fixed dipoles on background 20) plus hand-made cases."""
    movie, _ = simulate_movie(None, 6, (70, 90), per_frame=6, rng=3, angle_noise_deg=0.0)
    rng = np.random.default_rng(4)
    extra = rng.poisson(20.0, (3, 70, 90)).astype(float)
    extra[0, 30:33, 40:43] += 400.0           # a plateau: tied maxima
    extra[1, 2, 5] += 900.0                   # at the edge
    extra[1, 35, 44] += 700.0                 # a close pair
    extra[1, 35, 49] += 700.0
    extra[2] = 20.0                           # flat: nothing above the threshold
    return np.concatenate([np.asarray(movie, float), extra])


@pytest.mark.parametrize("settings", [
    LocalizeSettings(),
    LocalizeSettings(threshold=3.0, nms_radius_px=2, min_separation_px=4.0),
    LocalizeSettings(detector="gradient", min_net_gradient=400.0, box_px=5),
], ids=["dog", "dog-low-threshold", "gradient"])
def test_kernels_find_what_the_scipy_twin_finds(frames, settings):
    read_var = np.random.default_rng(5).uniform(0.5, 4.0, frames.shape[1:])
    roi = 13
    cand = detect_frames(frames, read_var, settings, roi)
    frame, (rows, cols, ng), border, close = _twin(frames, read_var, settings, roi)
    assert rows.size > 20  # the case has candidates to compare
    np.testing.assert_array_equal(cand.frame, frame)
    np.testing.assert_array_equal(cand.rows, rows)
    np.testing.assert_array_equal(cand.cols, cols)
    assert (cand.dropped_border, cand.dropped_close) == (border, close)
    # separable sums in another order: float64 rounding of values of ~1e3 photons
    np.testing.assert_allclose(cand.net_gradient, ng, rtol=1e-12, atol=1e-9)


def test_small_frames_reflect_beyond_their_size():
    """A frame smaller than the wide Gaussian (radius 16 px): scipy reflects repeatedly."""
    img = np.random.default_rng(6).poisson(30.0, (1, 9, 12)).astype(float)
    img[0, 4, 6] += 2000.0
    st = LocalizeSettings(nms_radius_px=2)
    cand = detect_frames(img, 1.0, st, 5)
    frame, (rows, cols, _), border, close = _twin(img, np.ones((9, 12)), st, 5)
    assert rows.size == 1
    np.testing.assert_array_equal((cand.rows, cand.cols), (rows, cols))


def test_block_percentile_is_numpys_exactly():
    """The sampled-bracket selection of the background map equals np.percentile bit for
    bit: random, tied (integer) and sorted values, sizes below and above the sampling
    threshold, and a layout whose strided sample misses the wanted ranks (the full
    quickselect fallback)."""
    from psflut._kernels import detect as kernels

    rng = np.random.default_rng(5)
    cases = [rng.normal(100, 10, 1024), rng.poisson(3, 1024).astype(float),
             np.sort(rng.random(700)), np.sort(rng.random(700))[::-1].copy(),
             rng.random(255), np.full(512, 7.0), rng.random(1000)]
    skewed = rng.random(1024)
    skewed[::16] += 10.0  # every sampled value is far above the 30th percentile
    cases.append(skewed)
    work = np.empty(1024 + kernels.SAMPLE)
    hist = np.empty(kernels.SAMPLE, np.int64)
    for values in cases:
        for q in (0.0, 30.0, 50.0, 99.0, 100.0):
            got = kernels._percentile(values.copy(), q, work, hist)
            assert got == np.percentile(values, q), (values.size, q)
