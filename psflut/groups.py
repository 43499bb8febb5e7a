"""Multi-emitter fitting: emitters whose ROIs overlap, fitted together.

:func:`fit_groups` fits groups of emitters in frames of photons with one likelihood over
the union of their ROIs' pixels: each emitter its own x, y, d, N (and orientation, when
the parameter set fits it), one background shared by the group (docs/localize.md,
"Crowded fields"). Emitters outside a group whose light reaches its pixels can be held at
their estimates (``fitted=False``): their model is added, nothing of theirs is fitted. The
CRBs come from the group's joint Fisher matrix, so they include what the neighbours cost.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import gof
from ._checks import check_int, read_only_view
from ._kernels import group as _group
from ._kernels import mle
from ._kernels.weights import canonical_orientation
from .errors import InputError
from .fit import FitResult, _ambiguous, _fit_banks, fit_bounds, geometry
from .params import BACKGROUND, GAMMA, PARAM_NAMES, PHI, PHOTONS, THETA, D, X, Y, param_indices
from .table import PSFTable

__all__ = ["fit_groups", "GroupFit", "model_window"]


@dataclasses.dataclass
class GroupFit:
    """The result of :func:`fit_groups`.

    Attributes
    ----------
    result : FitResult
        Per member (m,), in the order given; x_nm, y_nm relative to the centre of the
        member's ROI's central pixel; loglik, deviance, p_value and iterations are the
        group's; rows of held members repeat their start.
    group_size : (m,) int ndarray
        Fitted members of each member's group.
    n_params : (m,) int ndarray
        Free parameters of the member's group.
    boxes : (g, 5) int ndarray
        Per group (sorted by label): frame, first row, first column, height, width.
    labels : (g,) ndarray
        The group labels, sorted.
    model, data : list of (h, w) ndarray
        Per group: the expected counts μ of the fit (camera term included) and the data
        (plus the camera term) over its box, NaN outside the fitted pixels.
    """

    result: FitResult
    group_size: np.ndarray
    n_params: np.ndarray
    boxes: np.ndarray
    labels: np.ndarray
    model: list
    data: list


#: Widest model window of a member, px: each member's PSF is evaluated over the widest
#: odd window up to this that the table serves with the emitter up to
#: :data:`MODEL_OFFSET_PX` from the window's centre.
MODEL_MAX_PX = 41
MODEL_OFFSET_PX = 3.0


def model_window(table: PSFTable, roi: int) -> int:
    """The model window (px, odd) of :func:`fit_groups` for ``roi`` px ROIs: a PSF's
    light reaches far beyond a ROI (at NA 0.7, 15–25 % of it lies outside 17 px), and in
    a group that light falls on the other members' pixels, so a member's model must
    cover more than its ROI; as wide as the table allows, up to :data:`MODEL_MAX_PX`."""
    offset = min(MODEL_OFFSET_PX, table.max_offset_nm(roi) / table.optics.pixel_size_nm)
    half = int(np.floor(table.grid.usable_px - offset + 1e-9))
    return int(min(max(2 * half + 1, roi), MODEL_MAX_PX))


def fit_groups(table: PSFTable, frames, group, frame, rows, cols, start, *, fitted=None,
               in_mask=None, params: str = "xydNb", read_var=0.0, roi: int | None = None,
               max_iter: int = 50) -> GroupFit:
    """Fit groups of emitters jointly.

    Parameters
    ----------
    table : PSFTable
    frames : (f, h, w) array_like
        Photons; non-finite pixels are left out of the likelihood.
    group : (m,) int array_like
        Members with the same label are fitted together.
    frame : (m,) int array_like
        Frame of each member (one per group).
    rows, cols : (m,) int array_like
        Central pixel of each member's ROI; the ROIs of fitted members must lie inside
        the frame. Each member's model covers the wider :func:`model_window` around it.
    start : (m, 8) array_like
        Start values in :data:`psflut.params.PARAM_NAMES` order: x, y (nm, from the ROI's
        central pixel), d (nm), N (photons), bg (photons per pixel; a group starts at its
        fitted members' mean), θ, φ (rad), γ; a start outside the bounds (x, y within
        the table's reach of the model window, d in its usable range) starts at the
        bound.
    fitted : (m,) bool array_like, optional
        Members whose parameters are fitted (default all); the others are held.
    in_mask : (m,) bool array_like, optional
        Members whose ROIs' pixels enter the likelihood (default: the fitted ones).
    params : str
        A parameter set of :data:`psflut.params.PARAM_SETS` that fits N and bg.
    read_var : float or (h, w) array_like
        The camera term var / (ADU per photon)² added to data and model, photons².
    roi : int, optional
        ROI size R, px (default the table's ``roi_max_px``).
    max_iter : int

    Returns
    -------
    GroupFit
    """
    if not isinstance(table, PSFTable):
        raise InputError(f"table must be a PSFTable, got {type(table).__name__}")
    idx = param_indices(params)
    if PHOTONS not in idx or BACKGROUND not in idx:
        raise InputError(f"fit_groups fits N and bg; params {params!r} do not")
    max_iter = check_int(max_iter, "max_iter", 1)
    roi = table.config.roi_max_px if roi is None else check_int(roi, "roi", 3)
    if roi % 2 == 0 or table.max_offset_nm(roi) < 0:
        raise InputError(f"roi must be odd and served by the table, got {roi}")
    frames = np.asarray(frames, float)
    if frames.ndim == 2:
        frames = frames[None]
    if frames.ndim != 3:
        raise InputError(f"frames must have shape (f, h, w), got {frames.shape}")
    group, frame, rows, cols, start, fitted, in_mask = _members(
        frames, group, frame, rows, cols, start, fitted, in_mask, roi)
    m = group.size
    window = model_window(table, roi)
    h, w = frames.shape[1:]
    # members in a canonical order (by position), so that a group's numbers do not
    # depend on the order it was given in
    order = np.lexsort((np.arange(m), cols, rows, group))
    labels, first = np.unique(group[order], return_index=True)
    first = np.append(first, m).astype(np.int64)
    read_var = np.broadcast_to(np.asarray(read_var, float), (h, w))
    z, v, mask, boxes, corner = _boxes(frames, read_var, order, first, frame, rows, cols,
                                       in_mask, roi, window)
    st = start[order]
    for g in range(labels.size):  # the group's background starts at its members' mean
        sel = slice(first[g], first[g + 1])
        own = fitted[order][sel]
        st[sel, BACKGROUND] = st[sel][own, BACKGROUND].mean() if own.any() else 0.0
    orient_free = THETA in idx
    _, banks, wts = _fit_banks(table, st[:, THETA], st[:, PHI], orient_free, False)
    bounds = fit_bounds(table, min(table.max_offset_nm(roi), table.max_offset_nm(window)), m)
    st = np.clip(st, bounds[:, mle.LO], bounds[:, mle.HI])  # a start outside: its bound
    free = np.zeros(mle.N_PARAMS, bool)
    free[list(idx)] = True
    batch = _group.GroupBatch(z, v, mask, np.ascontiguousarray(boxes[:, 5:]), first, corner,
                              fitted[order].copy(), read_only_view(banks),
                              np.ascontiguousarray(wts), st, bounds)
    opts = _group.GroupOptions(free, orient_free, bool(free[GAMMA]), max_iter,
                               gof.moments_table(), gof.kernel_grid())
    out = _group.GroupOutput(np.zeros((m, mle.N_PARAMS)), np.zeros((m, mle.N_PARAMS)),
                             np.zeros((m, mle.N_INFO)), np.zeros(z.size))
    spline = (table.coefficients, table.P, geometry(table))
    _group.fit_groups(batch, spline, table.node_map(window), opts, out)
    back = np.empty(m, np.int64)
    back[order] = np.arange(m)
    size = np.diff(first)
    n_fit = np.add.reduceat(fitted[order].astype(np.int64), first[:-1])
    n_par = n_fit * (len(idx) - 1) + 1
    res = _result(params, idx, out, back, np.repeat(n_par, size)[back], orient_free)
    model, data = _per_box(boxes, mask, out.mu, z)
    return GroupFit(res, np.repeat(n_fit, size)[back], np.repeat(n_par, size)[back],
                    boxes[:, :5], labels, model, data)


def _members(frames, group, frame, rows, cols, start, fitted, in_mask, roi):
    """The members' arrays, checked: one entry each, the fitted ROIs inside the frames."""
    m = np.size(group)
    group, frame, rows, cols = (np.asarray(a, np.int64).reshape(-1) for a in
                                (group, frame, rows, cols))
    if any(a.size != m for a in (frame, rows, cols)) or np.size(start) != m * mle.N_PARAMS:
        raise InputError("group, frame, rows, cols and start must have one entry per member")
    start = np.array(start, float).reshape(m, mle.N_PARAMS)
    fitted = np.ones(m, bool) if fitted is None else np.asarray(fitted, bool).reshape(m)
    in_mask = fitted.copy() if in_mask is None else np.asarray(in_mask, bool).reshape(m)
    half = roi // 2
    f, h, w = frames.shape
    inside = ((rows - half >= 0) & (rows + half < h) & (cols - half >= 0)
              & (cols + half < w) & (frame >= 0) & (frame < f))
    if not inside[in_mask].all():
        raise InputError(f"the ROIs ({roi} px) of fitted members must lie inside the frames")
    return group, frame, rows, cols, start, fitted, in_mask


def _boxes(frames, read_var, order, first, frame, rows, cols, in_mask, roi, window):
    """The groups' boxes (the bounding box of the in-mask members' ROIs) as flat data,
    camera term and mask; boxes (g, 8): frame, row0, col0, h, w, offset, h, w; and the
    corner of each member's model window in its box (m, 2), members in ``order``."""
    half = roi // 2
    wh = window // 2
    n_g = first.size - 1
    boxes = np.zeros((n_g, 8), np.int64)
    corner = np.zeros((order.size, 2), np.int64)
    zs, vs, ms = [], [], []
    off = 0
    for g in range(n_g):
        mem = order[first[g]:first[g + 1]]
        own = mem[in_mask[mem]]
        if own.size == 0:
            raise InputError("every group needs a member whose pixels are fitted")
        fr = frame[own[0]]
        if np.any(frame[mem] != fr):
            raise InputError("the members of a group must be in one frame")
        r0, c0 = rows[own].min() - half, cols[own].min() - half
        hh, ww = rows[own].max() + half + 1 - r0, cols[own].max() + half + 1 - c0
        msk = np.zeros((hh, ww), bool)
        for k in own:
            msk[rows[k] - half - r0:rows[k] + half + 1 - r0,
                cols[k] - half - c0:cols[k] + half + 1 - c0] = True
        data = frames[fr, r0:r0 + hh, c0:c0 + ww]
        vv = read_var[r0:r0 + hh, c0:c0 + ww]
        msk &= np.isfinite(data)
        zs.append(np.where(msk, np.maximum(np.nan_to_num(data) + vv, 0.0), 0.0).ravel())
        vs.append(np.ascontiguousarray(vv).ravel())
        ms.append(msk.ravel())
        corner[first[g]:first[g + 1]] = np.stack([rows[mem] - wh - r0,
                                                  cols[mem] - wh - c0], axis=1)
        boxes[g] = (fr, r0, c0, hh, ww, off, hh, ww)
        off += hh * ww
    cat = (lambda a, t: np.concatenate(a).astype(t) if a else np.zeros(0, t))
    return cat(zs, float), cat(vs, float), cat(ms, bool), boxes, corner


def _result(params, idx, out, back, n_par, orient_free) -> FitResult:
    """Members' FitResult in the caller's order from the kernel's output."""
    p, crb, info = out.params[back], out.crb[back], out.info[back]
    status = info[:, mle.INFO_STATUS].astype(np.int64)
    amb = np.zeros(p.shape[0], bool)
    if orient_free:
        for i in range(p.shape[0]):
            p[i, THETA], p[i, PHI], _ = canonical_orientation(float(p[i, THETA]),
                                                             float(p[i, PHI]))
        amb = _ambiguous(p[:, THETA], crb[:, THETA], crb[:, PHI], np.inf, 0.0)
    pv = gof.p_value(info[:, mle.INFO_DEVIANCE], info[:, mle.INFO_DEV_MEAN],
                     info[:, mle.INFO_DEV_VAR], n_par)
    return FitResult(params=params, x_nm=p[:, X], y_nm=p[:, Y], d_nm=p[:, D],
                     photons=p[:, PHOTONS], background=p[:, BACKGROUND], theta=p[:, THETA],
                     phi=p[:, PHI], gamma=p[:, GAMMA],
                     crb={PARAM_NAMES[i]: crb[:, i] for i in idx},
                     loglik=info[:, mle.INFO_LOGLIK],
                     iterations=info[:, mle.INFO_ITERATIONS].astype(np.int64), status=status,
                     deviance=info[:, mle.INFO_DEVIANCE], p_value=pv, ambiguous=amb)


def _per_box(boxes, mask, mu, z):
    """μ and data per group box, NaN outside the fitted pixels."""
    model, data = [], []
    for fr, r0, c0, hh, ww, off, _, _ in boxes:
        sl = slice(off, off + hh * ww)
        msk = mask[sl].reshape(hh, ww)
        model.append(np.where(msk, mu[sl].reshape(hh, ww), np.nan))
        data.append(np.where(msk, z[sl].reshape(hh, ww), np.nan))
    return model, data
