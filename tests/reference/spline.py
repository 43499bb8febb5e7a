"""Slow, obviously-correct twin of the table's spline evaluation.

Evaluates ``Σ_k c[k] β³(t − k)`` by summing over every coefficient within the cubic
B-spline's support, pixel by pixel, with the textbook centred cubic B-spline; no shared
weights, no node maps, no separable contractions.
"""

import numpy as np


def bspline3(x):
    """Centred cubic B-spline β³(x) and its derivative."""
    a = np.abs(x)
    val = np.where(a < 1, 2 / 3 - a ** 2 + a ** 3 / 2,
                   np.where(a < 2, (2 - a) ** 3 / 6, 0.0))
    der = np.where(a < 1, -2 * x + 1.5 * x * a,
                   np.where(a < 2, -0.5 * np.sign(x) * (2 - a) ** 2, 0.0))
    return val, der


def spline3d(coef, td, tv, tu):
    """Value and (d/dtd, d/dtv, d/dtu) of a 3-D cubic spline at one continuous index."""
    nd, nv, nu = coef.shape
    out = np.zeros(4)
    for kd in range(int(np.floor(td)) - 1, int(np.floor(td)) + 3):
        bd, dbd = bspline3(td - kd)
        for kv in range(int(np.floor(tv)) - 1, int(np.floor(tv)) + 3):
            bv, dbv = bspline3(tv - kv)
            for ku in range(int(np.floor(tu)) - 1, int(np.floor(tu)) + 3):
                bu, dbu = bspline3(tu - ku)
                c = float(coef[kd, kv, ku])
                out += c * np.array([bd * bv * bu, dbd * bv * bu, bd * dbv * bu, bd * bv * dbu])
    return out


def roi_twin(coef, banks, wts, tu0, tv0, td, s, roi):
    """Twin of ``_kernels.spline.roi_eval``: (3 + n_comb, roi, roi), same layout of outputs.

    Pixel (i, j) sits at continuous indices ``tv0 + s*i``, ``tu0 + s*j``.
    """
    n_comb = wts.shape[0]
    out = np.zeros((3 + n_comb, roi, roi))
    for i in range(roi):
        for j in range(roi):
            for b, bank in enumerate(banks):
                val = spline3d(coef[bank], td, tv0 + s * i, tu0 + s * j)
                out[0, i, j] += wts[0, b] * val[0]
                out[1, i, j] += wts[0, b] * val[3]
                out[2, i, j] += wts[0, b] * val[2]
                out[3, i, j] += wts[0, b] * val[1]
                for c in range(1, n_comb):
                    out[3 + c, i, j] += wts[c, b] * val[0]
    return out
