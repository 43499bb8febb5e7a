"""Candidate detection over a chunk of frames, one serial pass per frame.

Difference of Gaussians (two separable correlations with scipy's ``reflect`` edges), a
smooth background (the 30th percentile of blocks, interpolated bilinearly as
``scipy.ndimage.zoom(order=1, grid_mode=True, mode="nearest")`` does, at the pixels
where the threshold needs it), the noise-unit
threshold, local maxima (a pixel no other in its (2r+1)² window exceeds), centroid
re-centring, and Picasso's net gradient at each candidate. The slow twin is
``tests/reference/detect_scipy.py``.

Serial and ``nogil``: the pipeline runs chunks in parallel threads.
"""

import math

import numpy as np
from numba import njit

from ._flags import JIT, NO_REFCOUNT_JIT

#: Sample size of :func:`_percentile`'s pivots.
SAMPLE = 64


@njit(**JIT)
def to_photons(raw, offset, adu_per_photon, out):
    """out = (raw − offset) / adu_per_photon for a (k, h, w) stack of camera counts of
    any numeric type and (h, w) maps; returns how many results are not finite."""
    k, h, w = raw.shape
    bad = 0
    for f in range(k):
        for i in range(h):
            for j in range(w):
                v = (raw[f, i, j] - offset[i, j]) / adu_per_photon[i, j]
                out[f, i, j] = v
                if not math.isfinite(v):
                    bad += 1
    return bad


@njit(**JIT)
def rois_to_photons(adu, offset, adu_per_photon, read_var, out, bad):
    """The fitter's data of (n, R, R) ROIs of camera counts: z = (adu − offset) /
    adu_per_photon, bad[k] when some z of ROI k is not finite (its z taken as 0), and
    out = max(z + read_var, 0). The maps are (n, R, R) of any layout (broadcasts too)."""
    n, r, _ = adu.shape
    for k in range(n):
        ok = True
        for i in range(r):
            for j in range(r):
                z = (adu[k, i, j] - offset[k, i, j]) / adu_per_photon[k, i, j]
                out[k, i, j] = z
                ok = ok and math.isfinite(z)
        bad[k] = not ok
        for i in range(r):
            for j in range(r):
                z = out[k, i, j] if ok else 0.0
                out[k, i, j] = max(z + read_var[k, i, j], 0.0)


@njit(**NO_REFCOUNT_JIT)
def _reflect(i, n):
    """scipy's ``reflect`` edge (d c b a | a b c d | d c b a) for any index."""
    period = 2 * n
    i = i % period
    return i if i < n else period - 1 - i


@njit(**NO_REFCOUNT_JIT)
def _columns2(img, w1, w2, o1, o2):
    """o1 = w1 ∗ img and o2 = w2 ∗ img along axis 0 (scipy ``reflect`` edges; symmetric
    weights): one sweep, each pair of mirrored rows added once for both. Whole rows in
    the inner loop (contiguous row views, without reference counting: vectorised)."""
    h, w = img.shape
    r1 = w1.size // 2
    r2 = w2.size // 2
    for i in range(h):
        c = img[i]
        d1 = o1[i]
        d2 = o2[i]
        c1 = w1[r1]
        c2 = w2[r2]
        for j in range(w):
            d1[j] = c1 * c[j]
            d2[j] = c2 * c[j]
        for t in range(1, max(r1, r2) + 1):
            a = img[_reflect(i - t, h)]
            b = img[_reflect(i + t, h)]
            if t <= r1 and t <= r2:
                k1 = w1[r1 + t]
                k2 = w2[r2 + t]
                for j in range(w):
                    v = a[j] + b[j]
                    d1[j] += k1 * v
                    d2[j] += k2 * v
            elif t <= r2:
                k2 = w2[r2 + t]
                for j in range(w):
                    d2[j] += k2 * (a[j] + b[j])
            else:
                k1 = w1[r1 + t]
                for j in range(w):
                    d1[j] += k1 * (a[j] + b[j])


@njit(**NO_REFCOUNT_JIT)
def _rows(src, i, wt, pad, out):
    """out (w,) = wt ∗ src[i] along the row (scipy ``reflect`` edges), through ``pad``
    (w + 2 r): the row with its mirrored edges, so that every tap is a contiguous slice
    (views without reference counting: they live only in this call)."""
    w = src.shape[1]
    r = wt.size // 2
    row = src[i]
    for j in range(w):
        pad[j + r] = row[j]
    for j in range(-r, 0):  # the mirrored edges only (_reflect divides)
        pad[j + r] = row[_reflect(j, w)]
    for j in range(w, w + r):
        pad[j + r] = row[_reflect(j, w)]
    c = wt[r]
    mid = pad[r:r + w]
    for j in range(w):
        out[j] = c * mid[j]
    for t in range(1, r + 1):
        k = wt[r + t]
        left = pad[r - t:r - t + w]
        right = pad[r + t:r + t + w]
        for j in range(w):
            out[j] += k * (left[j] + right[j])


@njit(**JIT)
def dog(img, w1, w2, tmp, line, out, mag=None):
    """out = G(σ1) ∗ img − G(σ2) ∗ img, separable: columns first, then rows (scipy's
    order), both widths in one sweep per axis; float32 or float64 throughout. ``mag``
    (optional, like out): G(σ1) ∗ img + G(σ2) ∗ img, the scale of the rounding errors.

    img, out : (h, w); w1, w2 : symmetric weights; tmp : (2, h, w); line : (3, w + 2 r)
    work rows, r the larger radius
    """
    h, w = img.shape
    _columns2(img, w1, w2, tmp[0], tmp[1])
    a = line[0]
    b = line[1]
    pad = line[2]
    uw = np.uint64(w)
    for i in range(h):
        _rows(tmp[0], i, w1, pad, a)
        _rows(tmp[1], i, w2, pad, b)
        ui = np.uint64(i)
        for j in range(uw):
            out[ui, j] = a[j] - b[j]
        if mag is not None:
            for j in range(uw):
                mag[ui, j] = a[j] + b[j]


@njit(**NO_REFCOUNT_JIT)
def _select(a, k):
    """Reorder ``a`` in place so that a[k] is its k-th smallest value, a[:k] ≤ a[k] ≤
    a[k + 1:] (quickselect, median-of-three pivots); returns a[k]."""
    lo = 0
    hi = a.size - 1
    while hi > lo:
        mid = (lo + hi) // 2
        if a[mid] < a[lo]:
            a[mid], a[lo] = a[lo], a[mid]
        if a[hi] < a[lo]:
            a[hi], a[lo] = a[lo], a[hi]
        if a[hi] < a[mid]:
            a[hi], a[mid] = a[mid], a[hi]
        pivot = a[mid]
        i = lo
        j = hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                a[i], a[j] = a[j], a[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return a[k]


@njit(**NO_REFCOUNT_JIT)
def _two_ranks(part, r0, r1, v_lo, v_hi, hist, small):
    """The r0-th and r1-th smallest of ``part`` (r0 <= r1 <= r0 + 1), whose values all
    lie in [v_lo, v_hi]; ``hist`` (nb,) int64 and ``small`` (part.size,) are scratch.

    A histogram of nb equal bins over [v_lo, v_hi] (the bin index is monotone in the
    value, so lower bins hold only smaller or equal values) finds the bins of both
    ranks in one pass; the quickselect runs on those bins' few values only."""
    n = part.size
    nb = hist.size
    if n > 2 * nb and v_hi > v_lo:
        scale = nb / (v_hi - v_lo)
        for i in range(nb):
            hist[i] = 0
        for k in range(n):
            hist[min(int((part[k] - v_lo) * scale), nb - 1)] += 1
        cum = 0
        b0 = -1
        b1 = nb - 1
        base = 0
        for i in range(nb):
            if b0 < 0 and cum + hist[i] > r0:
                b0 = i
                base = cum
            if cum + hist[i] > r1:
                b1 = i
                break
            cum += hist[i]
        m = 0
        for k in range(n):
            i = min(int((part[k] - v_lo) * scale), nb - 1)
            small[m] = part[k]
            m += 1 if (i >= b0 and i <= b1) else 0
        part = small[:m]
        r0 -= base
        r1 -= base
    a = _select(part, r0)
    if r1 == r0:
        return a, a
    b = part[r0 + 1]
    for k in range(r0 + 2, part.size):
        if part[k] < b:
            b = part[k]
    return a, b


@njit(**NO_REFCOUNT_JIT)
def _bracketed(block, p_lo, p_hi, lo, need, frac, mid, hist, buf):
    """The percentile (ranks lo, need, fraction frac) of ``block`` if every wanted rank
    lies in [p_lo, p_hi]: (True, value), else (False, 0): one branch-free pass counts the
    values below and gathers those between into ``mid``; :func:`_two_ranks` does the
    rest."""
    bh, bw = block.shape
    below = 0
    k_mid = 0
    for i in range(bh):
        for j in range(bw):
            v = block[i, j]
            below += 1 if v < p_lo else 0
            mid[k_mid] = v
            k_mid += 1 if (v >= p_lo and v <= p_hi) else 0
    if below <= lo and need < below + k_mid:
        a, b = _two_ranks(mid[:k_mid], lo - below, need - below, p_lo, p_hi, hist, buf)
        return True, (a if need == lo else a + (b - a) * frac)
    return False, 0.0


@njit(**NO_REFCOUNT_JIT)
def _percentile(block, q, work, hist, buf, guess=math.nan, width=math.nan):
    """numpy's default (linear) ``percentile`` of a 2-D ``block`` (any layout, read
    only), and the half-width of the bracket that found it: (value, width). ``work``
    (block.size + SAMPLE,), ``hist`` (int64, a few dozen) and ``buf`` (block.size,) are
    scratch.

    Exact, and mostly without a quickselect over all values (whose data-dependent
    branches cost ~10 ns a value) or a copy of the block: a bracket of the wanted ranks,
    one branch-free pass that counts the values below and gathers those between, and
    :func:`_two_ranks` in that bracket. The bracket is ``guess`` ± ``width`` when given
    (the same block's value and width in the previous frame: 87 % of the blocks of a
    simulated movie), else, or when it misses, two order statistics of a strided sample
    (±10 of 64 sample ranks); when that misses too (1 %), the full quickselect on a
    copy. The value never depends on the guess.
    """
    bh, bw = block.shape
    n = bh * bw
    pos = q / 100.0 * (n - 1)
    lo = int(math.floor(pos))
    frac = pos - lo
    need = lo + 1 if (frac != 0.0 and lo + 1 < n) else lo  # the highest rank needed
    mid = work[SAMPLE:SAMPLE + n]
    if n >= 4 * SAMPLE:
        if width > 0.0 and math.isfinite(guess + width):
            ok, value = _bracketed(block, guess - width, guess + width, lo, need, frac, mid,
                                   hist, buf)
            if ok:
                return value, width
        step = n // SAMPLE
        smp = work[:SAMPLE]
        for k in range(SAMPLE):
            f = k * step
            smp[k] = block[f // bw, f % bw]
        c = int(SAMPLE * (lo + 0.5) / n)
        k_lo = max(c - SAMPLE // 6, 0)
        k_hi = min(c + SAMPLE // 6, SAMPLE - 1)
        p_lo = _select(smp, k_lo)
        p_hi = _select(smp[k_lo + 1:], k_hi - k_lo - 1) if k_hi > k_lo else p_lo
        width = 0.5 * (p_hi - p_lo)
        ok, value = _bracketed(block, p_lo, p_hi, lo, need, frac, mid, hist, buf)
        if ok:
            return value, width
    values = buf[:n]
    for i in range(bh):
        for j in range(bw):
            values[i * bw + j] = block[i, j]
    a = _select(values, lo)
    if need == lo:
        return a, width
    b = values[lo + 1]
    for k in range(lo + 2, n):
        if values[k] < b:
            b = values[k]
    return a + (b - a) * frac, width


@njit(**JIT)
def _edges(n, nb):
    """``np.linspace(0, n, nb + 1).astype(int)``."""
    e = np.empty(nb + 1, np.int64)
    step = n / nb
    for k in range(nb):
        e[k] = int(k * step)
    e[nb] = n
    return e


@njit(**JIT)
def background_grid(img, block, q, memory=None):
    """The ``q``-th percentile of ``block``-sized blocks of img (h, w): (nbr, nbc), with
    max(1, h // block) x max(1, w // block) blocks, edges as ``np.linspace``; the
    detection's background, interpolated to the pixels as ``ndimage.zoom(..., order=1,
    mode="nearest", grid_mode=True)`` (:func:`_zoom_axis`). ``memory`` (nbr, nbc, 2),
    optional: each block's value and bracket width, read as the guess of
    :func:`_percentile` (NaN: none) and updated (the previous frame's, in a movie)."""
    h, w = img.shape
    nbr = max(1, h // block)
    nbc = max(1, w // block)
    er = _edges(h, nbr)
    ec = _edges(w, nbc)
    grid = np.empty((nbr, nbc))
    buf = np.empty((er[1:] - er[:-1]).max() * (ec[1:] - ec[:-1]).max())
    work = np.empty(buf.size + SAMPLE)
    hist = np.empty(SAMPLE, np.int64)
    for a in range(nbr):
        for b in range(nbc):
            blk = img[er[a]:er[a + 1], ec[b]:ec[b + 1]]
            if memory is None:
                grid[a, b], _ = _percentile(blk, q, work, hist, buf)
            else:
                grid[a, b], memory[a, b, 1] = _percentile(blk, q, work, hist, buf,
                                                          memory[a, b, 0], memory[a, b, 1])
                memory[a, b, 0] = grid[a, b]
    return grid


@njit(**JIT)
def _zoom_axis(n, nb):
    """Bilinear interpolation of ``nb`` block values to ``n`` pixels along one axis, as
    ``ndimage.zoom(..., order=1, mode="nearest", grid_mode=True)``: block centres at
    (k + 0.5) n / nb − 0.5, constant beyond them. Returns (lower block, upper block,
    fraction), each (n,)."""
    k0 = np.empty(n, np.int64)
    k1 = np.empty(n, np.int64)
    f = np.empty(n)
    for j in range(n):
        x = min(max((j + 0.5) * nb / n - 0.5, 0.0), nb - 1.0)
        k0[j] = min(int(x), nb - 1)
        k1[j] = min(k0[j] + 1, nb - 1)
        f[j] = x - k0[j]
    return k0, k1, f


@njit(**NO_REFCOUNT_JIT)
def _grid_row(grid, r0, r1, fr, i, line):
    """line (nbc,) = the grid interpolated to pixel row i (see :func:`_zoom_axis`)."""
    fy = fr[i]
    for b in range(grid.shape[1]):
        line[b] = grid[r0[i], b] * (1.0 - fy) + grid[r1[i], b] * fy


@njit(**JIT)
def local_maxima(score, limit, r, rows, cols):
    """Pixels with ``score > limit`` that no pixel of their (2r+1)² window (clipped at
    the edges) exceeds, in row-major order, written to ``rows``/``cols``; returns how
    many (at most ``rows.size``; more are not written but counted)."""
    h, w = score.shape
    n = 0
    for i in range(h):
        for j in range(w):
            if score[i, j] > limit[i, j] and _is_peak(score, i, j, r):
                if n < rows.size:
                    rows[n] = i
                    cols[n] = j
                n += 1
    return n


@njit(**NO_REFCOUNT_JIT)
def _window_moments(score, a, b, r):
    """(Σ v, Σ i v, Σ j v) of v = max(score, 0) over the (2r+1)² window around (a, b),
    clipped at the edges, summed in float64 whatever the score's type."""
    h, w = score.shape
    s = 0.0
    sy = 0.0
    sx = 0.0
    for i in range(max(a - r, 0), min(a + r + 1, h)):
        for j in range(max(b - r, 0), min(b + r + 1, w)):
            v = float(score[i, j])
            if v > 0.0:
                s += v
                sy += i * v
                sx += j * v
    return s, sy, sx


@njit(**JIT)
def recentre(score, rows, cols, r):
    """Move each maximum to the rounded (half to even) centroid of max(score, 0) in its
    (2r+1)² window clipped at the edges; in place."""
    for k in range(rows.size):
        s, sy, sx = _window_moments(score, rows[k], cols[k], r)
        if s > 0.0:
            rows[k] = int(np.rint(sy / s))
            cols[k] = int(np.rint(sx / s))


@njit(**JIT)
def close_pairs(rows, cols, sep, close):
    """close[k] = True for every candidate closer than ``sep`` to another."""
    n = rows.size
    order = np.argsort(rows, kind="mergesort")
    s2 = sep * sep
    for a in range(n):
        i = order[a]
        for b in range(a + 1, n):
            j = order[b]
            dr = rows[j] - rows[i]
            if dr >= sep:
                break
            dc = cols[j] - cols[i]
            if dr * dr + dc * dc < s2:
                close[i] = True
                close[j] = True


@njit(**NO_REFCOUNT_JIT)
def _gradient(img, i, j, h, w):
    """np.gradient of img at (i, j): central differences, one-sided at the edges."""
    if i == 0:
        gy = img[1, j] - img[0, j]
    elif i == h - 1:
        gy = img[h - 1, j] - img[h - 2, j]
    else:
        gy = (img[i + 1, j] - img[i - 1, j]) * 0.5
    if j == 0:
        gx = img[i, 1] - img[i, 0]
    elif j == w - 1:
        gx = img[i, w - 1] - img[i, w - 2]
    else:
        gx = (img[i, j + 1] - img[i, j - 1]) * 0.5
    return gy, gx


@njit(**JIT)
def net_gradient_at(img, rows, cols, box, out):
    """Picasso's net gradient at each candidate: Σ over the ``box`` x ``box``
    neighbourhood (centre excluded; positions beyond the edge take the nearest pixel) of
    the gradient projected on the unit vector towards the centre. Frames of at least 2
    pixels per side."""
    h, w = img.shape
    half = box // 2
    for k in range(rows.size):
        acc = 0.0
        for di in range(-half, half + 1):
            for dj in range(-half, half + 1):
                if di == 0 and dj == 0:
                    continue
                i = min(max(rows[k] + di, 0), h - 1)
                j = min(max(cols[k] + dj, 0), w - 1)
                gy, gx = _gradient(img, i, j, h, w)
                norm = math.sqrt(di * di + dj * dj)
                acc -= (gx * dj + gy * di) / norm
        out[k] = acc


@njit(**NO_REFCOUNT_JIT)
def _is_peak(score, i, j, r):
    """No pixel of the (2r+1)² window around (i, j), clipped at the edges, exceeds it."""
    h, w = score.shape
    s = score[i, j]
    for a in range(max(i - r, 0), min(i + r + 1, h)):
        for b in range(max(j - r, 0), min(j + r + 1, w)):
            if score[a, b] > s:
                return False
    return True


@njit(**JIT)
def dog_maxima(score, grid, read_var, noise_scale, noise_floor, r, rows, cols):
    """:func:`local_maxima` of the DoG ``score`` above the limit noise_scale ·
    √(max(bg, 0) + read_var + noise_floor), bg the background ``grid`` interpolated to
    the pixel (bilinear, :func:`_zoom_axis`), computed only where the score could pass:
    max(bg, 0) >= 0, so a score that does not pass without it cannot pass with it.
    Compared squared (no square root per pixel; the limit is positive, so ``s > limit``
    is ``s > 0 and s² > limit²``)."""
    h, w = score.shape
    ns2 = noise_scale * noise_scale
    r0, r1, fr = _zoom_axis(h, grid.shape[0])
    c0, c1, fc = _zoom_axis(w, grid.shape[1])
    line = np.empty(grid.shape[1])
    n = 0
    for i in range(h):
        _grid_row(grid, r0, r1, fr, i, line)
        for j in range(w):
            s = score[i, j]
            if not s > 0.0:
                continue
            s2 = s * s
            base = read_var[i, j] + noise_floor
            if not s2 > ns2 * base:
                continue
            bg = line[c0[j]] * (1.0 - fc[j]) + line[c1[j]] * fc[j]
            if not s2 > ns2 * (max(bg, 0.0) + read_var[i, j] + noise_floor):
                continue
            if _is_peak(score, i, j, r):
                if n < rows.size:
                    rows[n] = i
                    cols[n] = j
                n += 1
    return n


#: Rounding of the float32 difference of Gaussians: |float32 − float64 score| is below
#: DOG32_ERROR · 2⁻²⁴ · (G1 ∗ |x| + G2 ∗ |x|) at every pixel. Each Gaussian is two passes
#: of at most R + 1 products summed in turn (R = 16 px at σ = 4): the inputs and weights
#: rounded to float32 (2 u), each pass γ_{R+2} of the sum of |terms|, the second also the
#: first pass's error: ≤ 40 u · G ∗ |x|; the difference u more, the float64 reference's
#: own rounding ~2⁻²⁹ of that: 42 u, doubled for margin (measured on simulated movies:
#: the largest error is ~1/18 of this bound).
DOG32_ERROR = 100.0
_U32 = 2.0 ** -24


@njit(**NO_REFCOUNT_JIT)
def _to_float32(img, out):
    """out = img in float32; returns (max |img|, max(−min img, 0)) of a finite img
    (eight running extremes a row, so the loops vectorise)."""
    h, w = img.shape
    uw = np.uint64(w)
    full = np.uint64(w // 8 * 8)
    hi = -math.inf
    lo = math.inf
    for i in range(h):
        src = img[i]
        dst = out[i]
        for j in range(uw):
            dst[j] = src[j]
        h0 = h1 = h2 = h3 = h4 = h5 = h6 = h7 = -math.inf
        l0 = l1 = l2 = l3 = l4 = l5 = l6 = l7 = math.inf
        for j in range(np.uint64(0), full, np.uint64(8)):
            v0, v1, v2, v3 = src[j], src[j + 1], src[j + 2], src[j + 3]
            v4, v5, v6, v7 = src[j + 4], src[j + 5], src[j + 6], src[j + 7]
            h0 = v0 if v0 > h0 else h0
            h1 = v1 if v1 > h1 else h1
            h2 = v2 if v2 > h2 else h2
            h3 = v3 if v3 > h3 else h3
            h4 = v4 if v4 > h4 else h4
            h5 = v5 if v5 > h5 else h5
            h6 = v6 if v6 > h6 else h6
            h7 = v7 if v7 > h7 else h7
            l0 = v0 if v0 < l0 else l0
            l1 = v1 if v1 < l1 else l1
            l2 = v2 if v2 < l2 else l2
            l3 = v3 if v3 < l3 else l3
            l4 = v4 if v4 < l4 else l4
            l5 = v5 if v5 < l5 else l5
            l6 = v6 if v6 < l6 else l6
            l7 = v7 if v7 < l7 else l7
        for j in range(full, uw):
            h0 = max(h0, src[j])
            l0 = min(l0, src[j])
        hi = max(hi, h0, h1, h2, h3, h4, h5, h6, h7)
        lo = min(lo, l0, l1, l2, l3, l4, l5, l6, l7)
    return max(abs(hi), abs(lo)), max(-lo, 0.0)


@njit(**NO_REFCOUNT_JIT)
def _err32(mag, i, j, neg4, s):
    """The bound on |float32 − float64 score| at (i, j) (:data:`DOG32_ERROR`): G ∗ |x| <=
    G ∗ x + 2 max(−x, 0) per Gaussian; ``s`` the pixel's score (a float64 rounding slack
    for the comparisons the float64 path makes)."""
    return DOG32_ERROR * _U32 * (max(float(mag[i, j]), 0.0) + neg4) + 1e-12 * abs(s)


@njit(**NO_REFCOUNT_JIT)
def _peak_sure(score, mag, neg4, e_frame, i, j, r):
    """:func:`_is_peak` on a float32 score whose float64 twin lies within :func:`_err32`
    (at most ``e_frame`` anywhere): 1 (a peak of the float64 score too), 0 (not one), −1
    (undecided at float32 rounding). The pixels' own bounds only for near ties."""
    h, w = score.shape
    s = float(score[i, j])
    e0 = _err32(mag, i, j, neg4, s)
    far = 2.0 * e_frame
    unsure = False
    for a in range(max(i - r, 0), min(i + r + 1, h)):
        for b in range(max(j - r, 0), min(j + r + 1, w)):
            d = float(score[a, b]) - s
            if d > far:
                return 0
            if d > -far and not (a == i and b == j):
                e = e0 + _err32(mag, a, b, neg4, float(score[a, b]))
                if d > e:
                    return 0
                if d > -e:
                    unsure = True
    return -1 if unsure else 1


@njit(**JIT)
def dog_maxima_sure(score, mag, big, neg4, grid, read_var, noise_scale, noise_floor, r,
                    rows, cols):
    """:func:`dog_maxima` of a float32 ``score`` (``mag`` from :func:`dog`; ``big`` the
    frame's largest |photons|, ``neg4`` four times its largest negative photon count)
    when every decision is the one the
    float64 score makes: (count, True); (0, False) at the first threshold or peak
    decision within float32 rounding of changing."""
    h, w = score.shape
    ns2 = noise_scale * noise_scale
    r0, r1, fr = _zoom_axis(h, grid.shape[0])
    c0, c1, fc = _zoom_axis(w, grid.shape[1])
    line = np.empty(grid.shape[1])
    # A bound for the whole frame first (mag <= 2 max |x| + its rounding), so that most
    # pixels are decided as cheaply as in dog_maxima; the pixel's own bound after.
    e_frame = DOG32_ERROR * _U32 * (2.01 * big + neg4) + 1e-12 * 2.01 * big
    # ... and the row's smallest background (interpolation is a convex combination of
    # the row's grid values), in a pass without branches that vectorises.
    maybe = np.empty(w, np.bool_)
    uw = np.uint64(w)
    n = 0
    for i in range(h):
        _grid_row(grid, r0, r1, fr, i, line)
        floor_i = max(line.min(), 0.0) + noise_floor
        src = score[i]
        rvi = read_var[i]
        for j in range(uw):
            t = float(src[j]) + e_frame
            maybe[j] = (t > 0.0) & (t * t > ns2 * (rvi[j] + floor_i) * (1.0 - 1e-12))
        for j in range(w):
            if not maybe[j]:
                continue
            s = float(score[i, j])
            base = read_var[i, j] + noise_floor
            e = _err32(mag, i, j, neg4, s)
            hi = s + e
            if not (hi > 0.0 and hi * hi > ns2 * base):
                continue
            bg = line[c0[j]] * (1.0 - fc[j]) + line[c1[j]] * fc[j]
            lsq = ns2 * (max(bg, 0.0) + read_var[i, j] + noise_floor)
            if not hi * hi > lsq:
                continue
            lo = s - e
            passes = lo > 0.0 and lo * lo > lsq
            peak = _peak_sure(score, mag, neg4, e_frame, i, j, r)
            if peak == 0:
                continue
            if peak < 0 or not passes:
                return 0, False
            if n < rows.size:
                rows[n] = i
                cols[n] = j
            n += 1
    return n, True


@njit(**JIT)
def centres_sure(score, mag, neg4, rows, cols, r):
    """Whether :func:`recentre` of each maximum on the float32 ``score`` rounds to the
    pixel it would on the float64 score: the centroid moves by at most Σ|i − c| e_k /
    (Σ v − Σ e_k) when every v_k moves by e_k (:func:`_err32`), which must not reach a
    half-pixel boundary."""
    h, w = score.shape
    for k in range(rows.size):
        a, b = rows[k], cols[k]
        s, sy, sx = _window_moments(score, a, b, r)  # what recentre computes
        if not s > 0.0:
            return False
        cy = sy / s
        cx = sx / s
        se = 0.0
        ay = 0.0
        ax = 0.0
        for i in range(max(a - r, 0), min(a + r + 1, h)):
            for j in range(max(b - r, 0), min(b + r + 1, w)):
                e = _err32(mag, i, j, neg4, float(score[i, j]))
                se += e
                ay += abs(i - cy) * e
                ax += abs(j - cx) * e
        if not s > se:
            return False
        slack = 1e-9  # the float64 sums' own rounding, far below
        if abs(cy - math.floor(cy) - 0.5) <= ay / (s - se) + slack:
            return False
        if abs(cx - math.floor(cx) - 0.5) <= ax / (s - se) + slack:
            return False
    return True


@njit(**JIT)
def detect_frame(photons, read_var, w1, w2, noise_scale, noise_floor, r, block, q,
                 scratch, line, scratch32, line32, rows, cols, finish, ng, bg_memory):
    """DoG candidates of one frame, finished (:func:`finish_candidates` with ``finish`` =
    (half, sep, box) and ``ng``): (kept, border, close, float32 used).

    The difference of Gaussians runs in float32 (twice the speed) and every decision on
    it is checked against its rounding bound (:data:`DOG32_ERROR`): when one could differ
    from the float64 score's, the frame is redone in float64. The candidates are those of
    the float64 score either way (and both paths compile together, on first use).

    photons, read_var : (h, w) float64; w1, w2 : float64 weights; scratch : (3, h, w)
    and line : (3, w + 2 r) float64 work arrays (r the larger radius); scratch32 :
    (5, h, w) and line32 : (3, w + 2 r) float32. noise_scale = threshold · √(DoG kernel
    energy); a pixel's limit is noise_scale · √(max(bg, 0) + read_var + noise_floor), bg
    the ``q``-th percentile of ``block``-px blocks (:func:`background_grid`, with
    ``bg_memory`` its memory from frame to frame) interpolated.
    """
    half, sep, box = finish
    grid = background_grid(photons, block, q, bg_memory)
    big, neg = _to_float32(photons, scratch32[0])
    if 1e-30 < big < 1e30:  # float32 range, far from underflow
        w1f = w1.astype(np.float32)
        w2f = w2.astype(np.float32)
        score32 = scratch32[3]
        dog(scratch32[0], w1f, w2f, scratch32[1:3], line32, score32, scratch32[4])
        n, sure = dog_maxima_sure(score32, scratch32[4], big, 4.0 * neg, grid, read_var,
                                  noise_scale, noise_floor, r, rows, cols)
        m = min(n, rows.size)
        if sure and centres_sure(score32, scratch32[4], 4.0 * neg, rows[:m], cols[:m], r):
            kept, n_border, n_close = finish_candidates(score32, photons, rows, cols, m, r,
                                                        half, sep, box, ng)
            return kept, n_border, n_close, True
    score = scratch[0]
    dog(photons, w1, w2, scratch[1:3], line, score)
    n = dog_maxima(score, grid, read_var, noise_scale, noise_floor, r, rows, cols)
    kept, n_border, n_close = finish_candidates(score, photons, rows, cols,
                                                min(n, rows.size), r, half, sep, box, ng)
    return kept, n_border, n_close, False


@njit(**JIT)
def finish_candidates(score, photons, rows, cols, n, r, half, sep, box, ng):
    """Re-centre the ``n`` maxima in ``rows``/``cols``, drop those within ``half`` of the
    edge or closer than ``sep`` to another, compact the kept ones to the front and write
    their net gradient (on ``photons``) to ``ng``. Returns (kept, border, close)."""
    h, w = score.shape
    rr = rows[:n]
    cc = cols[:n]
    recentre(score, rr, cc, r)
    close = np.zeros(n, np.bool_)
    if n > 1:
        close_pairs(rr, cc, sep, close)
    m = 0
    n_border = 0
    n_close = 0
    for k in range(n):
        a, b = rr[k], cc[k]
        if a < half or a >= h - half or b < half or b >= w - half:
            n_border += 1
        elif close[k]:
            n_close += 1
        else:
            rows[m] = a
            cols[m] = b
            m += 1
    net_gradient_at(photons, rows[:m], cols[:m], box, ng[:m])
    return m, n_border, n_close


@njit(**JIT)
def cut_rois(src, frame, rows, cols, half, out):
    """out[k] = src[frame[k], rows[k] − half … + half, cols[k] − half … + half] as
    float64, for a (n, h, w) stack of any numeric type; the windows lie inside (checked
    by the caller)."""
    r = 2 * half + 1
    for k in range(rows.size):
        f = frame[k]
        a = rows[k] - half
        b = cols[k] - half
        for i in range(r):
            for j in range(r):
                out[k, i, j] = src[f, a + i, b + j]
