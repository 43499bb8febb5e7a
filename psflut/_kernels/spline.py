"""Tensor-product cubic B-spline evaluation of whole ROIs from spline banks.

The table holds B-spline coefficients ``coef[bank, d, v, u]`` on a regular grid. Every
pixel of a ROI shares the fractional node position of the emitter, so one ROI needs one
set of four weights per axis: pixel ``j`` (column) uses the nodes
``base_u + s*j + (0, 1, 2, 3)`` with ``base_u = floor(tu) - 1``, where ``tu`` is the
continuous node index of pixel 0 and ``s`` the nodes per pixel. The kernels work in node
index units; the wrappers convert derivatives to physical units.

Order of work: one pass over the coefficient rows the ROI
touches on its 4 defocus planes applies the bank weights and the defocus weights together
(the table traffic bounds the speed, so each row is read once), then columns, then rows
are contracted, producing the value and the three first derivatives together.
"""

import math
from collections import namedtuple

import numpy as np
from numba import njit, prange

from ._flags import JIT, NO_REFCOUNT_JIT, PARALLEL_JIT

#: Nodes a ROI touches along one axis (see :func:`node_map`).
NodeMap = namedtuple("NodeMap", ["offs", "loc"])
#: Scratch of :func:`roi_eval` (shapes from :func:`eval_scratch`): ``pw`` the bank ×
#: defocus weights per output plane, ``planes`` the accumulated coefficient planes,
#: ``lines`` the planes contracted along u, ``wgt`` the axis weights and their derivatives.
EvalScratch = namedtuple("EvalScratch", ["pw", "planes", "lines", "wgt"])

#: ROIs per parallel work item; scratch is allocated once per item.
CHUNK = 8
#: Batches of at most this many ROIs run on one thread (``_flags.threads_for``): they are
#: one parallel work item anyway, and launching the parallel loop's threads for it costs
#: more than the work when the cores are busy (measured: 4 fits 0.4–7.9 ms on two
#: threads, 0.3–0.5 ms on one). One thread, not a serial twin of each kernel: a twin
#: compiled the fitter a second time (about a minute on a fresh install).
SERIAL_MAX = CHUNK

#: Status codes of :func:`roi_eval`.
OK = 0
OUTSIDE = 1


@njit(**NO_REFCOUNT_JIT)
def bspline_weights(f, w, dw):
    """Cubic B-spline weights of nodes i-1 … i+2 at fraction ``f`` in [0, 1], and d/df."""
    g = 1.0 - f
    f2 = f * f
    f3 = f2 * f
    w[0] = g * g * g / 6.0
    w[1] = (3.0 * f3 - 6.0 * f2 + 4.0) / 6.0
    w[2] = (-3.0 * f3 + 3.0 * f2 + 3.0 * f + 1.0) / 6.0
    w[3] = f3 / 6.0
    dw[0] = -0.5 * g * g
    dw[1] = 1.5 * f2 - 2.0 * f
    dw[2] = -1.5 * f2 + f + 0.5
    dw[3] = 0.5 * f2


def node_map(s, roi):
    """Nodes a ROI touches along one axis, relative to ``base``, and each pixel's four.

    Returns
    -------
    NodeMap
        ``offs`` (m,) int64: sorted distinct node offsets ``s*j + a`` (j < roi, a < 4);
        ``loc`` (roi, 4) int64: ``offs[loc[j, a]] == s*j + a``.
    """
    raw = s * np.arange(roi)[:, None] + np.arange(4)[None, :]
    offs, inv = np.unique(raw, return_inverse=True)
    return NodeMap(offs.astype(np.int64), inv.reshape(roi, 4).astype(np.int64))


@njit(**JIT)
def eval_scratch(m, roi, n_comb, k):
    """Scratch of :func:`roi_eval` for ``m`` nodes per axis, a ``roi`` px ROI, ``n_comb``
    weight combinations and ``k`` banks: the one place its shapes are spelled."""
    return EvalScratch(np.empty((1 + n_comb, k, 4)), np.empty((1 + n_comb, m, m)),
                       np.empty((2 + n_comb, m, roi)), np.empty((6, 4)))


@njit(**NO_REFCOUNT_JIT)
def _accumulate(planes, n_planes, pw, coef, banks, bd, bv, bu, offs):
    """``planes[p, rv, ru] = Σ_{b,z} pw[p, b, z] · coef[banks[b], bd+z, bv+offs[rv], bu+offs[ru]]``
    (indices checked by the caller).

    Each output element takes its four defocus planes at once (the first bank assigns,
    the others add), so the planes are written once per bank and never cleared.
    Elements are indexed directly with unsigned offsets, never through row views: a
    view's reference count is an atomic operation on the table, which every thread
    shares, and an unsigned index needs no negative-index fix-up, so the inner loop
    vectorises.
    """
    m = offs.shape[0]
    um = np.uint64(m)
    contiguous = offs[m - 1] == m - 1  # s <= 4: every node of the span is used
    ubu = np.uint64(bu)
    ubv = np.uint64(bv)
    z0 = np.uint64(bd)
    z1 = z0 + np.uint64(1)
    z2 = z0 + np.uint64(2)
    z3 = z0 + np.uint64(3)
    first = True
    for b in range(banks.shape[0]):
        used = False  # in-plane dipoles have zero z weights: skip such banks entirely
        for p in range(n_planes):
            for z in range(4):
                used = used or pw[p, b, z] != 0.0
        if not used:
            continue
        bk = np.uint64(banks[b])
        for rv in range(um):
            cv = ubv + (rv if contiguous else np.uint64(offs[rv]))
            for p in range(n_planes):
                w0 = pw[p, b, 0]
                w1 = pw[p, b, 1]
                w2 = pw[p, b, 2]
                w3 = pw[p, b, 3]
                if contiguous:
                    if first:
                        for ru in range(um):
                            cu = ubu + ru
                            planes[p, rv, ru] = (w0 * coef[bk, z0, cv, cu]
                                                 + w1 * coef[bk, z1, cv, cu]
                                                 + w2 * coef[bk, z2, cv, cu]
                                                 + w3 * coef[bk, z3, cv, cu])
                    else:
                        for ru in range(um):
                            cu = ubu + ru
                            planes[p, rv, ru] += (w0 * coef[bk, z0, cv, cu]
                                                  + w1 * coef[bk, z1, cv, cu]
                                                  + w2 * coef[bk, z2, cv, cu]
                                                  + w3 * coef[bk, z3, cv, cu])
                else:
                    for ru in range(um):
                        cu = ubu + np.uint64(offs[ru])
                        v = (w0 * coef[bk, z0, cv, cu] + w1 * coef[bk, z1, cv, cu]
                             + w2 * coef[bk, z2, cv, cu] + w3 * coef[bk, z3, cv, cu])
                        if first:
                            planes[p, rv, ru] = v
                        else:
                            planes[p, rv, ru] += v
        first = False
    if first:  # no bank with a weight: the planes are zero
        for p in range(n_planes):
            for rv in range(um):  # only the m x m corner: scratch may be larger
                for ru in range(um):
                    planes[p, rv, ru] = 0.0


@njit(**NO_REFCOUNT_JIT)
def _accumulate_shared(planes, wts, wd, dwd, coef, banks, bd, bv, bu, offs, rows):
    """:func:`_accumulate` for the value's d-derivative plus several weight combinations
    (an orientation fit's θ, φ, γ derivatives): each bank's defocus spline and its
    derivative are summed once per node and shared by every plane,
    ``planes[0] = Σ_b wts[0, b] V_b``, ``planes[1] = Σ_b wts[0, b] dV_b``,
    ``planes[1 + c] = Σ_b wts[c, b] V_b`` (c >= 1), with ``V_b = Σ_z wd[z] coef[b, bd + z]``
    and ``dV_b`` the same with ``dwd``: 8 + n_comb + 1 multiply-adds a node and bank
    instead of 4 (n_comb + 1). ``rows`` (contiguous, >= 2m elements) is scratch for one
    row of V and dV.
    Same indexing rules as :func:`_accumulate`."""
    m = offs.shape[0]
    um = np.uint64(m)
    n_comb = wts.shape[0]
    contiguous = offs[m - 1] == m - 1
    ubu = np.uint64(bu)
    ubv = np.uint64(bv)
    z0 = np.uint64(bd)
    z1 = z0 + np.uint64(1)
    z2 = z0 + np.uint64(2)
    z3 = z0 + np.uint64(3)
    a0, a1, a2, a3 = wd[0], wd[1], wd[2], wd[3]
    d0, d1, d2, d3 = dwd[0], dwd[1], dwd[2], dwd[3]
    flat = rows.reshape(-1)
    vrow = flat[:m]
    drow = flat[m:2 * m]
    for p in range(1 + n_comb):
        for rv in range(um):
            for ru in range(um):
                planes[p, rv, ru] = 0.0
    for b in range(banks.shape[0]):
        used = False
        for c in range(n_comb):
            used = used or wts[c, b] != 0.0
        if not used:
            continue
        bk = np.uint64(banks[b])
        for rv in range(um):
            cv = ubv + (rv if contiguous else np.uint64(offs[rv]))
            if contiguous:
                for ru in range(um):
                    cu = ubu + ru
                    c0 = coef[bk, z0, cv, cu]
                    c1 = coef[bk, z1, cv, cu]
                    c2 = coef[bk, z2, cv, cu]
                    c3 = coef[bk, z3, cv, cu]
                    vrow[ru] = a0 * c0 + a1 * c1 + a2 * c2 + a3 * c3
                    drow[ru] = d0 * c0 + d1 * c1 + d2 * c2 + d3 * c3
            else:
                for ru in range(um):
                    cu = ubu + np.uint64(offs[ru])
                    c0 = coef[bk, z0, cv, cu]
                    c1 = coef[bk, z1, cv, cu]
                    c2 = coef[bk, z2, cv, cu]
                    c3 = coef[bk, z3, cv, cu]
                    vrow[ru] = a0 * c0 + a1 * c1 + a2 * c2 + a3 * c3
                    drow[ru] = d0 * c0 + d1 * c1 + d2 * c2 + d3 * c3
            w0 = wts[0, b]
            for ru in range(um):
                planes[0, rv, ru] += w0 * vrow[ru]
            for ru in range(um):
                planes[1, rv, ru] += w0 * drow[ru]
            for c in range(1, n_comb):
                wc = wts[c, b]
                for ru in range(um):
                    planes[1 + c, rv, ru] += wc * vrow[ru]


@njit(**NO_REFCOUNT_JIT)
def _contract_cols(src, w, first, m, dst):
    """``dst[r, j] = Σ_a w[a] · src[r, first[j] + a]`` for r < m: (m, m) -> (m, roi) (the
    scratch may be larger). ``first`` is an arithmetic progression (:func:`node_map`):
    its stride is known to the loop, so the strided loads vectorise."""
    w0, w1, w2, w3 = w[0], w[1], w[2], w[3]
    n = first.shape[0]
    f0 = np.uint64(first[0])
    step = np.uint64(first[1] - first[0] if n > 1 else 1)
    for r in range(np.uint64(m)):
        for j in range(np.uint64(n)):
            i = f0 + step * j
            dst[r, j] = (w0 * src[r, i] + w1 * src[r, i + np.uint64(1)]
                         + w2 * src[r, i + np.uint64(2)] + w3 * src[r, i + np.uint64(3)])


@njit(**NO_REFCOUNT_JIT)
def _contract_cols2(src, w, dw, first, m, dst, ddst):
    """:func:`_contract_cols` with two weight sets on one source (the value and its
    derivative): each source element loaded once for both."""
    w0, w1, w2, w3 = w[0], w[1], w[2], w[3]
    d0, d1, d2, d3 = dw[0], dw[1], dw[2], dw[3]
    n = first.shape[0]
    f0 = np.uint64(first[0])
    step = np.uint64(first[1] - first[0] if n > 1 else 1)
    for r in range(np.uint64(m)):
        for j in range(np.uint64(n)):
            i = f0 + step * j
            a = src[r, i]
            b = src[r, i + np.uint64(1)]
            c = src[r, i + np.uint64(2)]
            d = src[r, i + np.uint64(3)]
            dst[r, j] = w0 * a + w1 * b + w2 * c + w3 * d
            ddst[r, j] = d0 * a + d1 * b + d2 * c + d3 * d


@njit(**NO_REFCOUNT_JIT)
def _contract_rows2(src, w, dw, first, dst, ddst):
    """:func:`_contract_rows` with two weight sets on one source."""
    w0, w1, w2, w3 = w[0], w[1], w[2], w[3]
    d0, d1, d2, d3 = dw[0], dw[1], dw[2], dw[3]
    for i in range(first.shape[0]):
        r = np.uint64(first[i])
        for j in range(np.uint64(dst.shape[1])):
            a = src[r, j]
            b = src[r + np.uint64(1), j]
            c = src[r + np.uint64(2), j]
            d = src[r + np.uint64(3), j]
            dst[i, j] = w0 * a + w1 * b + w2 * c + w3 * d
            ddst[i, j] = d0 * a + d1 * b + d2 * c + d3 * d


@njit(**NO_REFCOUNT_JIT)
def _contract_rows(src, w, first, dst):
    """``dst[i, j] = Σ_a w[a] · src[first[i] + a, j]``: (m, roi) -> (roi, roi)."""
    w0, w1, w2, w3 = w[0], w[1], w[2], w[3]
    for i in range(first.shape[0]):
        r = np.uint64(first[i])
        for j in range(np.uint64(dst.shape[1])):
            dst[i, j] = (w0 * src[r, j] + w1 * src[r + np.uint64(1), j]
                         + w2 * src[r + np.uint64(2), j] + w3 * src[r + np.uint64(3), j])


@njit(**NO_REFCOUNT_JIT)
def _lateral_stencil(tu, tv, offs, nv, nu, banks, n_banks):
    """(bu, bv): the first node of a ROI's stencil along u and v (pixel 0 at continuous
    node indices tu, tv; ``offs`` its node offsets), or (−1, −1) when an index is not
    finite, the stencil leaves the (nv, nu) grid or a bank is not one of ``n_banks``."""
    if not (math.isfinite(tu) and math.isfinite(tv)):
        return -1, -1
    bu = math.floor(tu) - 1
    bv = math.floor(tv) - 1
    last = offs[offs.shape[0] - 1]
    if bu < 0 or bv < 0 or bu + last >= nu or bv + last >= nv:
        return -1, -1
    for b in range(banks.shape[0]):
        if banks[b] < 0 or banks[b] >= n_banks:
            return -1, -1
    return bu, bv


@njit(**NO_REFCOUNT_JIT)
def roi_eval(coef, banks, wts, t, nodes, deriv, scratch, out):
    """One ROI: value, derivatives in tu, tv, td, and extra weight combinations.

    Parameters
    ----------
    coef : (n_banks, n_d, n_v, n_u) float32
    banks : (k,) int64, bank of each weight column
    wts : (n_comb, k) float64
        Row 0: the bank weights of the PSF; rows 1…: further combinations (for example
        the θ and φ derivatives of the weights), evaluated as values only.
    t : (tu, tv, td) floats
        Continuous node index of pixel 0 along u (columns), v (rows), and of the defocus.
    nodes : NodeMap of the ROI size (:func:`node_map`)
    deriv : bool
        Compute the tu, tv, td derivatives of combination 0.
    scratch : EvalScratch from :func:`eval_scratch` (no allocation per call: the
        allocator's shared counters would serialise parallel callers)
    out : (3 + n_comb, roi, roi) float64
        ``out[0]`` value, ``out[1:4]`` d/dtu, d/dtv, d/dtd (if ``deriv``), ``out[4:]`` the
        further combinations.

    Returns
    -------
    int
        ``OK``, or ``OUTSIDE`` when the stencil leaves the stored grid or a bank index is
        out of range (``out`` is then zero and must not be used).
    """
    tu, tv, td = t
    offs = nodes.offs
    loc = nodes.loc
    pw = scratch.pw
    planes = scratch.planes
    lines = scratch.lines
    wgt = scratch.wgt
    nd = coef.shape[1]
    nv = coef.shape[2]
    nu = coef.shape[3]
    m = offs.shape[0]
    n_comb = wts.shape[0]
    k = banks.shape[0]
    bu, bv = _lateral_stencil(tu, tv, offs, nv, nu, banks, coef.shape[0])
    idd = math.floor(td) if math.isfinite(td) else -1
    bd = idd - 1
    if bu < 0 or bd < 0 or bd + 3 >= nd:
        out[:] = 0.0
        return OUTSIDE
    iu = bu + 1
    iv = bv + 1
    wu = wgt[0]
    dwu = wgt[1]
    wv = wgt[2]
    dwv = wgt[3]
    wd = wgt[4]
    dwd = wgt[5]
    bspline_weights(tu - iu, wu, dwu)
    bspline_weights(tv - iv, wv, dwv)
    bspline_weights(td - idd, wd, dwd)

    # Banks and defocus in one pass: plane 0 the value, plane 1 its d-derivative,
    # planes 2… the further combinations.
    n_planes = 1 + n_comb if (deriv or n_comb > 1) else 1
    if deriv and 2 <= n_comb <= 4:  # an orientation fit: the defocus sums shared
        _accumulate_shared(planes, wts, wd, dwd, coef, banks, bd, bv, bu, offs, lines[0])
    else:
        for b in range(k):
            for z in range(4):
                pw[0, b, z] = wts[0, b] * wd[z]
                pw[1, b, z] = wts[0, b] * dwd[z] if deriv else 0.0
                for c in range(1, n_comb):
                    pw[1 + c, b, z] = wts[c, b] * wd[z]
        _accumulate(planes, n_planes, pw, coef, banks, bd, bv, bu, offs)
    # Columns, then rows (each pixel's four nodes are consecutive in the compressed map).
    first = loc[:, 0]
    if deriv:
        _contract_cols2(planes[0], wu, dwu, first, m, lines[0], lines[1])
        _contract_cols(planes[1], wu, first, m, lines[2])
    else:
        _contract_cols(planes[0], wu, first, m, lines[0])
    for c in range(1, n_comb):
        _contract_cols(planes[1 + c], wu, first, m, lines[2 + c])
    if deriv:
        _contract_rows2(lines[0], wv, dwv, first, out[0], out[2])
        _contract_rows(lines[1], wv, first, out[1])
        _contract_rows(lines[2], wv, first, out[3])
    else:
        _contract_rows(lines[0], wv, first, out[0])
        roi = first.shape[0]
        for c in range(1, 4):
            for i in range(roi):
                out[c, i, :roi] = 0.0
    for c in range(1, n_comb):
        _contract_rows(lines[2 + c], wv, first, out[3 + c])
    return OK


@njit(**JIT)
def defocus_planes(coef, td, out):
    """out[b, i] = the defocus B-spline of bank b at the continuous defocus node index
    ``td[i]``, a (n_v, n_u) plane: ``Σ_z w_z(td[i]) · coef[b, floor(td[i]) − 1 + z]``
    (float64; the weights and the sum in :func:`_accumulate`'s order).

    coef : (n_banks, n_d, n_v, n_u) float32; td : (n,) float64, each with its four planes
    inside (checked by the caller); out : (n_banks, n, n_v, n_u) float64
    """
    w = np.empty(4)
    dw = np.empty(4)
    nb, _, nv, nu = coef.shape
    for i in range(td.shape[0]):
        idd = math.floor(td[i])
        bd = idd - 1
        bspline_weights(td[i] - idd, w, dw)
        for b in range(nb):
            for v in range(nv):
                for u in range(nu):
                    out[b, i, v, u] = (w[0] * coef[b, bd, v, u] + w[1] * coef[b, bd + 1, v, u]
                                       + w[2] * coef[b, bd + 2, v, u]
                                       + w[3] * coef[b, bd + 3, v, u])


@njit(**NO_REFCOUNT_JIT)
def plane_eval(planes_tab, i, banks, wts, tu, tv, nodes, scratch, out):
    """Value of one ROI at a stored defocus: :func:`roi_eval` (no derivatives, one weight
    combination) on plane ``i`` of a :func:`defocus_planes` table, whose defocus
    B-spline is already summed, so each node is read once per bank instead of four
    times. ``out[0]`` (roi, roi) receives the value; returns ``OK`` or ``OUTSIDE``.

    planes_tab : (n_banks, n, n_v, n_u) float64; banks : (k,) int64; wts : (>= 1, k)
    """
    offs = nodes.offs
    plane = scratch.planes[0]
    wu = scratch.wgt[0]
    wv = scratch.wgt[2]
    nv = planes_tab.shape[2]
    nu = planes_tab.shape[3]
    m = offs.shape[0]
    bu, bv = _lateral_stencil(tu, tv, offs, nv, nu, banks, planes_tab.shape[0])
    if bu < 0 or i < 0 or i >= planes_tab.shape[1]:
        return OUTSIDE
    bspline_weights(tu - (bu + 1), wu, scratch.wgt[1])
    bspline_weights(tv - (bv + 1), wv, scratch.wgt[3])
    um = np.uint64(m)
    ubu = np.uint64(bu)
    ubv = np.uint64(bv)
    ui = np.uint64(i)
    contiguous = offs[m - 1] == m - 1  # s <= 4: every node of the span is used
    first = True
    for b in range(banks.shape[0]):
        wb = wts[0, b]
        if wb == 0.0:
            continue
        bk = np.uint64(banks[b])
        for rv in range(um):
            cv = ubv + (rv if contiguous else np.uint64(offs[rv]))
            if contiguous:
                if first:
                    for ru in range(um):
                        plane[rv, ru] = wb * planes_tab[bk, ui, cv, ubu + ru]
                else:
                    for ru in range(um):
                        plane[rv, ru] += wb * planes_tab[bk, ui, cv, ubu + ru]
            else:
                for ru in range(um):
                    v = wb * planes_tab[bk, ui, cv, ubu + np.uint64(offs[ru])]
                    if first:
                        plane[rv, ru] = v
                    else:
                        plane[rv, ru] += v
        first = False
    if first:
        for rv in range(um):
            for ru in range(um):
                plane[rv, ru] = 0.0
    fst = nodes.loc[:, 0]
    _contract_cols(plane, wu, fst, m, scratch.lines[0])
    _contract_rows(scratch.lines[0], wv, fst, out[0])
    return OK


@njit(**PARALLEL_JIT)
def roi_eval_batch(coef, banks, wts, t, nodes, deriv, out, status):
    """:func:`roi_eval` for many ROIs in parallel; ROI ``i`` writes only ``out[i]``.

    Parameters
    ----------
    banks : (n, k) int64
    wts : (n, n_comb, k) float64
    t : (n, 3) float64, tu, tv, td of each ROI
    out : (n, 3 + n_comb, roi, roi) float64
    status : (n,) int8
    """
    n = t.shape[0]
    n_items = (n + CHUNK - 1) // CHUNK
    for item in prange(n_items):
        scratch = eval_scratch(nodes.offs.shape[0], nodes.loc.shape[0], wts.shape[1],
                               banks.shape[1])
        for i in range(item * CHUNK, min(n, (item + 1) * CHUNK)):
            status[i] = roi_eval(coef, banks[i], wts[i], (t[i, 0], t[i, 1], t[i, 2]), nodes,
                                 deriv, scratch, out[i])
