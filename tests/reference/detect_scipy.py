"""Slow twin of psflut's detection: the same rules with scipy.ndimage and numpy, one frame.

The difference of Gaussians is two ``gaussian_filter`` calls (``reflect`` edges), the
background the 30th percentile of 32-pixel blocks zoomed bilinearly, the maxima a
``maximum_filter`` (``nearest`` edges), the re-centring a centroid loop, the separation
rule a ``cKDTree`` pair query. Shares no code with ``psflut._kernels.detect``.
"""

import math

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree


def dog_energy(s1, s2):
    n = int(6 * s2) | 1
    delta = np.zeros((n, n))
    delta[n // 2, n // 2] = 1.0
    k = ndimage.gaussian_filter(delta, s1) - ndimage.gaussian_filter(delta, s2)
    return float(np.sum(k * k))


def background_map(photons, block=32):
    h, w = photons.shape
    nb_r, nb_c = max(1, h // block), max(1, w // block)
    edges_r = np.linspace(0, h, nb_r + 1).astype(int)
    edges_c = np.linspace(0, w, nb_c + 1).astype(int)
    grid = np.array([[np.percentile(photons[edges_r[i]:edges_r[i + 1],
                                            edges_c[j]:edges_c[j + 1]], 30)
                      for j in range(nb_c)] for i in range(nb_r)])
    if grid.size == 1:
        return np.full((h, w), grid[0, 0])
    return ndimage.zoom(grid, (h / nb_r, w / nb_c), order=1, mode="nearest",
                        grid_mode=True)[:h, :w]


def net_gradient(img, box):
    gy, gx = np.gradient(img)
    h = box // 2
    ky, kx = np.mgrid[-h:h + 1, -h:h + 1].astype(float)
    norm = np.hypot(kx, ky)
    norm[h, h] = np.inf
    return (ndimage.correlate(gx, -kx / norm, mode="nearest")
            + ndimage.correlate(gy, -ky / norm, mode="nearest"))


def recentre(img, rows, cols, r):
    h, w = img.shape
    out_r, out_c = rows.copy(), cols.copy()
    for i, (a, b) in enumerate(zip(rows, cols)):
        r0, r1, c0, c1 = max(a - r, 0), min(a + r + 1, h), max(b - r, 0), min(b + r + 1, w)
        win = img[r0:r1, c0:c1]
        s = win.sum()
        if s > 0:
            yy, xx = np.mgrid[r0:r1, c0:c1]
            out_r[i] = int(round(float((yy * win).sum() / s)))
            out_c[i] = int(round(float((xx * win).sum() / s)))
    return out_r, out_c


def detect(photons, read_var, threshold, sigma_px, nms_radius_px, roi, min_separation_px,
           noise_floor=1.0, detector="dog", box_px=7, min_net_gradient=5000.0):
    """(rows, cols, dropped_border, dropped_close, net gradient at the kept candidates)."""
    r = nms_radius_px
    if detector == "gradient":
        score = net_gradient(photons, box_px)
        size = box_px
        limit = min_net_gradient
    else:
        s1, s2 = sigma_px
        score = ndimage.gaussian_filter(photons, s1) - ndimage.gaussian_filter(photons, s2)
        bg = background_map(photons)
        limit = threshold * np.sqrt(np.maximum(bg, 0.0) + read_var + noise_floor) * math.sqrt(
            dog_energy(s1, s2))
        size = 2 * r + 1
    peak = ndimage.maximum_filter(score, size=size, mode="nearest")
    rows, cols = np.nonzero((score == peak) & (score > limit))
    rows, cols = recentre(np.maximum(score, 0.0), rows, cols, r)
    half = roi // 2
    h, w = photons.shape
    inside = (rows >= half) & (rows < h - half) & (cols >= half) & (cols < w - half)
    sep = (roi + 1) / 2 if min_separation_px is None else min_separation_px
    close = np.zeros(rows.size, bool)
    if rows.size > 1:
        pairs = cKDTree(np.stack([rows, cols], axis=1)).query_pairs(
            np.nextafter(sep, 0.0), output_type="ndarray")
        close[pairs.ravel()] = True
    keep = inside & ~close
    ng = net_gradient(photons, box_px)[rows[keep], cols[keep]]
    return rows[keep], cols[keep], int(np.sum(~inside)), int(np.sum(inside & close)), ng
