"""The numba detection kernels against their slow twin (scipy.ndimage and numpy,
tests/reference/detect_scipy.py): the same candidates, bit for bit in position, on frames
that exercise every rule (edges, ties, close pairs, non-square and small frames)."""

import numpy as np
import pytest

from psflut.localize import LocalizeSettings, detect_frames
from psflut.localize.detection import separation_px
from psflut.simulate import simulate_movie

from reference import detect_scipy as ref


def _twin(frames, read_var, st, roi):
    out = [ref.detect(f, read_var, st.threshold, st.sigma_px, st.nms_radius_px, roi,
                      separation_px(st, roi), detector=st.detector, box_px=st.box_px,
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
    LocalizeSettings(multi_emitter=False),
    LocalizeSettings(threshold=3.0, nms_radius_px=2, min_separation_px=4.0),
    LocalizeSettings(detector="gradient", min_net_gradient=400.0, box_px=5),
], ids=["dog", "dog-single-emitter", "dog-low-threshold", "gradient"])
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
    buf = np.empty(1024)
    for values in cases:
        for q in (0.0, 30.0, 50.0, 99.0, 100.0):
            cols = 4 if values.size % 4 == 0 else 5
            for shape in ((1, -1), (-1, 1), (-1, cols)):  # blocks of any layout
                block = np.pad(values.reshape(shape), 1)[1:-1, 1:-1]  # a strided view
                want = np.percentile(values, q)
                got, width = kernels._percentile(block, q, work, hist, buf)
                assert got == want, (values.size, q, shape)
                for guess in (want, want + 10 * width, want - 1e-9, np.nan):  # remembered
                    for w in (width, 1e-12, 0.0, 1e6):
                        value, _ = kernels._percentile(block, q, work, hist, buf, guess, w)
                        assert value == want, (values.size, q, shape, guess, w)
            assert np.array_equal(block, values.reshape(shape))  # read only
    img = rng.poisson(50, (70, 100)).astype(float)  # blocks of 35 x 33 and 35 x 34 px
    want = [[np.percentile(img[r:r + 35, c0:c1], 30.0)
             for c0, c1 in ((0, 33), (33, 66), (66, 100))] for r in (0, 35)]
    assert kernels.background_grid(img, 32, 30.0).tolist() == want
    memory = np.full((2, 3, 2), np.nan)
    for frame in (img, img + 0.5, img[::-1].copy(), img):  # guesses right, off, wrong
        assert kernels.background_grid(frame, 32, 30.0, memory).tolist() == [
            [np.percentile(frame[r:r + 35, c0:c1], 30.0)
             for c0, c1 in ((0, 33), (33, 66), (66, 100))] for r in (0, 35)]


def _float64_candidates(img, read_var, st):
    """The float64 path of the DoG detection, kernel by kernel: maxima, re-centred."""
    from psflut.localize import detection as L
    from psflut._kernels import detect as kernels

    h, w = img.shape
    w1, w2 = L._gaussian_weights(st.sigma_px[0]), L._gaussian_weights(st.sigma_px[1])
    score = np.empty((h, w))
    kernels.dog(img, w1, w2, np.empty((2, h, w)), np.empty((3, w + w2.size - 1)), score)
    grid = kernels.background_grid(img, L.BACKGROUND_BLOCK_PX, L.BACKGROUND_PERCENTILE)
    rows, cols = np.empty(h * w, np.int64), np.empty(h * w, np.int64)
    n = kernels.dog_maxima(score, grid, read_var, st.threshold * np.sqrt(
        L._dog_energy(*st.sigma_px)), L.NOISE_FLOOR_PHOTONS, st.nms_radius_px, rows, cols)
    rows, cols = rows[:n].copy(), cols[:n].copy()
    kernels.recentre(score, rows, cols, st.nms_radius_px)
    return rows, cols


def test_float32_dog_decides_as_float64_or_is_redone():
    """The float32 difference of Gaussians (DOG32_ERROR bounds its rounding) gives the
    float64 path's candidates on every frame: bright and dim emitters, negative pixels,
    and frames built to sit on a decision (an exact tie of two maxima, a score on the
    threshold), which must be redone in float64. The bound itself holds with margin."""
    from psflut.localize import detection as L
    from psflut._kernels import detect as kernels

    movie, _ = simulate_movie(None, 8, (64, 72), per_frame=5, rng=11, angle_noise_deg=0.0)
    rng = np.random.default_rng(12)
    frames = [np.asarray(f, float) + rng.normal(0, 3, f.shape) for f in movie]  # < 0 too
    tie = rng.poisson(20.0, (64, 72)).astype(float)
    tie[30, 30] += 3000.0
    tie[:, 31:62] = tie[:, 30::-1][:, :31]  # mirrored about x = 30.5: two equal maxima
    frames.append(tie)
    st = LocalizeSettings()
    read_var = np.full((64, 72), 2.0)
    # A dim spot scaled until its float64 score sits on the threshold (bisection).
    base = rng.poisson(20.0, (64, 72)).astype(float)
    spot = np.zeros((64, 72))
    spot[40, 20] = 1.0
    spot = ndimage_blur(spot)
    lo, hi = 0.0, 2000.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if _float64_candidates(base + mid * spot, read_var, st)[0].size \
            > _float64_candidates(base, read_var, st)[0].size else (mid, hi)
    frames.append(base + hi * spot)
    cand = [L.detect_frames(f, read_var, st, 13) for f in frames]
    for f, c in zip(frames, cand):
        rows, cols = _float64_candidates(f, read_var, st)
        keep = (rows >= 6) & (rows < 58) & (cols >= 6) & (cols < 66)
        assert set(zip(c.rows, c.cols)) <= set(zip(rows[keep], cols[keep]))
        assert c.rows.size + c.dropped_close == keep.sum()
    redone = [c.float64_frames for c in cand]
    assert sum(redone[:8]) < 8 and redone[8] == 1 and redone[9] == 1, redone
    w1, w2 = (L._gaussian_weights(s) for s in st.sigma_px)
    worst = 0.0
    for f in frames:
        s64, s32, mag = np.empty(f.shape), *np.empty((2,) + f.shape, np.float32)
        kernels.dog(f, w1, w2, np.empty((2,) + f.shape), np.empty((3, 72 + 32)), s64)
        kernels.dog(f.astype(np.float32), w1.astype(np.float32), w2.astype(np.float32),
                    np.empty((2,) + f.shape, np.float32), np.empty((3, 72 + 32), np.float32),
                    s32, mag)
        bound = kernels.DOG32_ERROR * 2.0 ** -24 * (np.maximum(mag, 0) + 4 * max(-f.min(), 0))
        worst = max(worst, float(np.max(np.abs(s32 - s64) / bound)))
    assert worst < 0.25, worst  # a rigorous bound (42 u) doubled: typical errors far below


def ndimage_blur(img):
    from scipy import ndimage
    return ndimage.gaussian_filter(img, 1.5)
