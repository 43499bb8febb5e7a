"""Joint Poisson maximum-likelihood fit of groups of emitters whose ROIs overlap.

A group is a box of pixels and its members: each an R x R ROI placed at a corner in the
box (partly outside it, for a held member), with its own x, y, d, N and orientation,
evaluated from the spline table as in the single-emitter kernel (``mle._model``). The
model over the box is

    μ_k = bg + v_k + Σ_m N_m PSF_m,k

with PSF_m zero outside member m's ROI and one background bg shared by the group. The
likelihood runs over the box's pixels in ``mask`` (the caller's: the union of the fitted
members' ROIs, without missing pixels). Members not ``fitted`` are held at their start
(neighbours outside the group, whose light reaches its pixels). Levenberg-Marquardt with
the Fisher-scoring Hessian, box bounds by projection, as ``mle``; the CRBs come from the
joint Fisher matrix of every free parameter of the group.

The batch: :data:`GroupBatch` (flat pixel arrays, one slice per group), :data:`GroupOptions`,
and :data:`GroupOutput` (per member, and the model μ over each box).
"""

import math
from collections import namedtuple

import numpy as np
from numba import njit, prange

from ._flags import JIT, PARALLEL_JIT
from .mle import (BACKGROUND, CONVERGED, FAILED, HI, HIT_BOUND, INFO_DEV_MEAN,
                  INFO_DEV_VAR, INFO_DEVIANCE, INFO_ITERATIONS, INFO_LOGLIK, INFO_STATUS,
                  LO, LOGLIK_TOL, MAX_ITERATIONS, N_INFO, N_PARAMS, PHOTONS, STEP_TOL,
                  _cholesky_solve, _damped, _deviance_moments, _model, damping_after,
                  newton_decrement, predicted_gain)
from .spline import OK, eval_scratch

#: ``box`` columns: offset of the group's first pixel in the flat arrays, height, width.
B_OFFSET, B_HEIGHT, B_WIDTH = range(3)

GroupBatch = namedtuple("GroupBatch", ["z", "v", "mask", "box", "first", "corner",
                                       "fitted", "banks", "wts", "start", "bounds"])
GroupOptions = namedtuple("GroupOptions", ["free", "orient_free", "gamma_free", "max_iter",
                                           "gof_table", "gof_grid"])
GroupOutput = namedtuple("GroupOutput", ["params", "crb", "info", "mu"])


@njit(**JIT)
def _member_pixels(batch, g, roi, where):
    """Per member of group ``g``, the masked-pixel index of each of its R·R ROI pixels
    (−1 outside the mask or the box): (K, R·R) int64."""
    off, h, w = batch.box[g, B_OFFSET], batch.box[g, B_HEIGHT], batch.box[g, B_WIDTH]
    m0, m1 = batch.first[g], batch.first[g + 1]
    t = 0
    for k in range(h * w):
        if batch.mask[off + k]:
            where[k] = t
            t += 1
        else:
            where[k] = -1
    out = np.full((m1 - m0, roi * roi), -1, np.int64)
    for m in range(m1 - m0):
        r0, c0 = batch.corner[m0 + m, 0], batch.corner[m0 + m, 1]
        for i in range(roi):
            r = r0 + i
            if r < 0 or r >= h:
                continue
            for j in range(roi):
                c = c0 + j
                if 0 <= c < w:
                    out[m, i * roi + j] = where[r * w + c]
    return out


@njit(**JIT)
def _group_model(p, bg, vm, batch, m0, pix, idx, free_bg, tab, nodes, flags, bufs, deriv,
                 mu, jac, held=False):
    """μ over the masked pixels at member parameters ``p`` (K, 8) and background ``bg``,
    and, if ``deriv``, the Jacobian ``jac`` (Q, n) of the free parameters (each fitted
    member's ``idx``, in member order, then bg): of the fitted members, or with
    ``held`` of the held members alone (whose light the fit then takes as part of
    ``vm``). Returns the first failing member's evaluation status, else OK."""
    coef, P, geom = tab
    ev, kout, psf, dpsf, wbuf = bufs
    n = mu.shape[0]
    nq = idx.shape[0]
    for t in range(n):
        mu[t] = bg + vm[t]
    if deriv:
        jac[:, :] = 0.0
    base = 0
    for m in range(p.shape[0]):
        fit_m = batch.fitted[m0 + m]
        if fit_m == held:
            continue
        d_m = deriv and fit_m
        st = _model(p[m], coef, P, geom, batch.banks[m0 + m], batch.wts[m0 + m], flags,
                    nodes, d_m, ev, (kout, psf, dpsf, wbuf))
        if st != OK:
            return st
        nph = p[m, PHOTONS]
        roi = psf.shape[0]
        for i in range(roi):
            for j in range(roi):
                t = pix[m, i * roi + j]
                if t < 0:
                    continue
                mu[t] += nph * psf[i, j]
                if d_m:
                    for a in range(nq):
                        q = idx[a]
                        jac[base + a, t] = psf[i, j] if q == PHOTONS else nph * dpsf[q, i, j]
        if fit_m:
            base += nq
    if deriv and free_bg:
        for t in range(n):
            jac[base, t] = 1.0
    return OK


@njit(**JIT)
def _loglik(zm, mu):
    """Σ z ln μ − μ over the masked pixels (without ln z!); −inf if some μ <= 0."""
    acc = 0.0
    for t in range(mu.shape[0]):
        if not (mu[t] > 0.0):
            return -math.inf
        acc += zm[t] * math.log(mu[t]) - mu[t]
    return acc


@njit(**JIT)
def _score_fisher(zm, mu, jac, span, g, fisher):
    """Score (Q,) and Fisher information (Q, Q) of the Jacobian rows, in pixel order;
    row a is zero outside the masked pixels span[a, 0] … span[a, 1] − 1."""
    nq, n = jac.shape
    for a in range(nq):
        acc = 0.0
        for t in range(span[a, 0], span[a, 1]):
            acc += jac[a, t] * (zm[t] / mu[t] - 1.0)
        g[a] = acc
        for b in range(a + 1):
            acc = 0.0
            for t in range(max(span[a, 0], span[b, 0]), min(span[a, 1], span[b, 1])):
                acc += jac[a, t] * jac[b, t] / mu[t]
            fisher[a, b] = acc
            fisher[b, a] = acc


@njit(**JIT)
def _spans(pix, fitted, m0, nidx, free_bg, n):
    """Per Jacobian row, the range of masked pixels its member's window covers."""
    nq = nidx * 0
    for m in range(pix.shape[0]):
        nq += nidx * fitted[m0 + m]
    span = np.zeros((nq + free_bg, 2), np.int64)
    base = 0
    for m in range(pix.shape[0]):
        if not fitted[m0 + m]:
            continue
        lo, hi = n, 0
        for t in pix[m]:
            if t >= 0:
                lo = min(lo, t)
                hi = max(hi, t + 1)
        for a in range(nidx):
            span[base + a, 0] = lo
            span[base + a, 1] = max(hi, lo)
        base += nidx
    if free_bg:
        span[nq, 1] = n
    return span


@njit(**JIT)
def _to_vector(p, bg, fitted, m0, idx, free_bg, u):
    """The free parameters of members ``p`` and bg into ``u`` (Q,)."""
    base = 0
    for m in range(p.shape[0]):
        if fitted[m0 + m]:
            for a in range(idx.shape[0]):
                u[base + a] = p[m, idx[a]]
            base += idx.shape[0]
    if free_bg:
        u[base] = bg


@njit(**JIT)
def _from_vector(u, p, fitted, m0, idx, free_bg, bounds):
    """Members' parameters ``p`` from ``u``, projected onto their bounds; returns bg."""
    base = 0
    for m in range(p.shape[0]):
        if fitted[m0 + m]:
            for a in range(idx.shape[0]):
                q = idx[a]
                p[m, q] = max(bounds[m0 + m, LO, q], min(bounds[m0 + m, HI, q], u[base + a]))
            base += idx.shape[0]
    return max(u[base], 0.0) if free_bg else -1.0


@njit(**JIT)
def _small_step(u, un, idx, nq, free_bg):
    """Every component of the step u → un at most :data:`mle.STEP_TOL` (N and bg
    relative, as ``mle._lm``)."""
    for a in range(u.shape[0]):
        q = BACKGROUND if (free_bg and a == u.shape[0] - 1) else idx[a % nq]
        tol = STEP_TOL[q]
        if q == PHOTONS or q == BACKGROUND:
            tol *= max(abs(u[a]), 1.0)
        if abs(un[a] - u[a]) > tol:
            return False
    return True


@njit(**JIT)
def _bound_vectors(batch, m0, k, idx, free_bg, lo_u, hi_u):
    """The bounds of the free-parameter vector (:func:`_to_vector`'s layout)."""
    base = 0
    for m in range(k):
        if batch.fitted[m0 + m]:
            for a in range(idx.shape[0]):
                lo_u[base + a] = batch.bounds[m0 + m, LO, idx[a]]
                hi_u[base + a] = batch.bounds[m0 + m, HI, idx[a]]
            base += idx.shape[0]
    if free_bg:
        lo_u[base] = 0.0
        hi_u[base] = math.inf


@njit(**JIT)
def _free_indices(free):
    """The free member parameters (all but bg) of mask ``free`` (8,), in layout order."""
    n = 0
    for q in range(N_PARAMS):
        n += free[q] and q != BACKGROUND
    idx = np.empty(n, np.int64)
    a = 0
    for q in range(N_PARAMS):
        if free[q] and q != BACKGROUND:
            idx[a] = q
            a += 1
    return idx


@njit(**JIT)
def _lm_group(p, bg, zm, vm, batch, m0, pix, idx, free_bg, tab, nodes, flags, bufs, span,
              max_iter, mu, jac):
    """Levenberg-Marquardt over the group's free parameters from members ``p`` (K, 8)
    and background ``bg``, as ``mle._lm``: an active set for the bounds, convergence by
    the Newton decrement (or every step below STEP_TOL), λ by the gain ratio. Returns
    (p, bg, mu, jac, log-likelihood without ln z!, iterations, status), ``mu`` and
    ``jac`` at the returned p."""
    nq = jac.shape[0]
    k = p.shape[0]
    nidx = idx.shape[0]
    mu2, jac2 = np.empty_like(mu), np.zeros_like(jac)
    grad, fisher, amat = np.empty(nq), np.empty((nq, nq)), np.empty((nq, nq))
    work, step, u, un = np.empty((nq, nq)), np.empty(nq), np.empty(nq), np.empty(nq)
    lo_u, hi_u, held, rhs = np.empty(nq), np.empty(nq), np.zeros(nq, np.bool_), np.empty(nq)
    _bound_vectors(batch, m0, k, idx, free_bg, lo_u, hi_u)
    ptrial = p.copy()
    st = _group_model(p, bg, vm, batch, m0, pix, idx, free_bg, tab, nodes, flags, bufs,
                      True, mu, jac)
    lcur = _loglik(zm, mu) if st == OK else -math.inf
    it = 0
    lam = 1e-3
    status = MAX_ITERATIONS if math.isfinite(lcur) else FAILED
    while status != FAILED:
        _score_fisher(zm, mu, jac, span, grad, fisher)
        _to_vector(p, bg, batch.fitted, m0, idx, free_bg, u)
        for r in range(nq):
            held[r] = ((u[r] <= lo_u[r] and grad[r] < 0.0) or (u[r] >= hi_u[r] and grad[r] > 0.0)
                       or not (fisher[r, r] > 1e-300))
            rhs[r] = 0.0 if held[r] else grad[r]
        if newton_decrement(fisher, held, rhs, amat, step, work) < LOGLIK_TOL:
            status = CONVERGED
            break
        if it >= max_iter:
            break
        it += 1
        accepted = small = False
        lnew = lcur
        bgn = bg
        for _attempt in range(12):
            _damped(fisher, held, lam, amat)
            if not _cholesky_solve(amat, rhs, step, work):
                lam *= 10.0
                continue
            for r in range(nq):
                un[r] = min(hi_u[r], max(lo_u[r], u[r] + step[r]))
                step[r] = un[r] - u[r]
            small = _small_step(u, un, idx, nidx, free_bg)
            if small:
                break
            pred = predicted_gain(step, grad, fisher)
            for m in range(k):
                for q in range(N_PARAMS):
                    ptrial[m, q] = p[m, q]
            bgn = _from_vector(un, ptrial, batch.fitted, m0, idx, free_bg, batch.bounds)
            if not free_bg:
                bgn = bg
            st = _group_model(ptrial, bgn, vm, batch, m0, pix, idx, free_bg, tab, nodes,
                              flags, bufs, True, mu2, jac2)
            lnew = _loglik(zm, mu2) if st == OK else -math.inf
            if lnew >= lcur - 1e-12 * abs(lcur):
                accepted = True
                lam = damping_after(lam, lnew - lcur, pred)
                break
            lam *= 10.0
        if small:
            status = CONVERGED
            break
        if not accepted:
            status = FAILED
            break
        p, ptrial = ptrial, p
        bg = bgn
        mu, mu2 = mu2, mu
        jac, jac2 = jac2, jac
        lcur = lnew
    return p, bg, mu, jac, lcur, it, status


@njit(**JIT)
def _crbs(zm, mu, jac, span):
    """sqrt(diag(F⁻¹)) of the joint Fisher matrix at μ (Q,), and whether F is regular."""
    nq = jac.shape[0]
    grad, fisher, work = np.empty(nq), np.empty((nq, nq)), np.empty((nq, nq))
    _score_fisher(zm, mu, jac, span, grad, fisher)
    crb = np.zeros(nq)
    e, col = np.empty(nq), np.empty(nq)
    for a in range(nq):
        e[:] = 0.0
        e[a] = 1.0
        if not _cholesky_solve(fisher, e, col, work) or not (col[a] > 0.0):
            return crb, False
        crb[a] = math.sqrt(col[a])
    return crb, True


@njit(**JIT)
def _goodness(zm, mu, opts, info):
    """Log-likelihood (with ln z!), Poisson deviance and its moments over the masked
    pixels, into ``info``'s columns."""
    ll = dev = dev_mean = dev_var = 0.0
    for t in range(mu.shape[0]):
        m_t = mu[t]
        zt = zm[t]
        lm = math.log(m_t) if m_t > 0.0 else -math.inf
        ll += zt * lm - m_t - math.lgamma(zt + 1.0)
        dev += 2.0 * ((zt * (math.log(zt) - lm) if zt > 0.0 else 0.0) - (zt - m_t))
        mean, var = _deviance_moments(m_t, lm, opts.gof_table, opts.gof_grid)
        dev_mean += mean
        dev_var += var
    info[INFO_LOGLIK] = ll
    info[INFO_DEVIANCE] = dev
    info[INFO_DEV_MEAN] = dev_mean
    info[INFO_DEV_VAR] = dev_var


@njit(**JIT)
def _write_members(batch, m0, p, bg, idx, free_bg, crb, status, it, info, out):
    """The members' rows of ``out``: parameters (bg shared), CRBs of the fitted ones,
    the group's info with each member's status (HIT_BOUND where its x, y, d or N is on a
    bound)."""
    base = 0
    nq = crb.shape[0]
    for m in range(p.shape[0]):
        row = m0 + m
        st_m = status
        for q in range(N_PARAMS):
            out.params[row, q] = p[m, q]
            out.crb[row, q] = 0.0
        out.params[row, BACKGROUND] = bg
        if batch.fitted[row]:
            for a in range(idx.shape[0]):
                q = idx[a]
                out.crb[row, q] = crb[base + a]
                lo, hi = batch.bounds[row, LO, q], batch.bounds[row, HI, q]
                at_bound = (p[m, q] <= lo + 1e-9 * (1.0 + abs(lo))
                            or p[m, q] >= hi - 1e-9 * (1.0 + abs(hi)))
                if q <= PHOTONS and at_bound and st_m != FAILED:  # x, y, d and N
                    st_m = HIT_BOUND
            base += idx.shape[0]
            if free_bg:
                out.crb[row, BACKGROUND] = crb[nq - 1]
        for c in range(info.shape[0]):
            out.info[row, c] = info[c]
        out.info[row, INFO_ITERATIONS] = it
        out.info[row, INFO_STATUS] = st_m


@njit(**JIT)
def _fit_group(batch, g, tab, nodes, opts, roi, out):
    """Fit group ``g``; writes its members' rows of ``out`` and its box of ``out.mu``."""
    off, h, w = batch.box[g, B_OFFSET], batch.box[g, B_HEIGHT], batch.box[g, B_WIDTH]
    m0, m1 = batch.first[g], batch.first[g + 1]
    k = m1 - m0
    where = np.empty(h * w, np.int64)
    pix = _member_pixels(batch, g, roi, where)
    n = 0
    for t in range(h * w):
        n += batch.mask[off + t]
    zm, vm = np.empty(n), np.zeros(n)
    for t in range(h * w):
        if where[t] >= 0:
            zm[where[t]] = batch.z[off + t]
    idx = _free_indices(opts.free)
    free_bg = opts.free[BACKGROUND]
    nfit = 0
    for m in range(m0, m1):
        nfit += batch.fitted[m]
    nq = idx.shape[0] * nfit + free_bg
    p = np.empty((k, N_PARAMS))
    for m in range(k):
        for q in range(N_PARAMS):
            p[m, q] = batch.start[m0 + m, q]
    n_comb = 4 if opts.orient_free else batch.wts.shape[1]
    bufs = (eval_scratch(nodes.offs.shape[0], roi, n_comb, batch.banks.shape[1]),
            np.empty((3 + n_comb, roi, roi)), np.empty((roi, roi)),
            np.zeros((N_PARAMS, roi, roi)), np.empty((4, 6)))
    flags = (opts.orient_free, False, opts.gamma_free)
    mu, jac = np.empty(n), np.zeros((nq, n))
    span = _spans(pix, batch.fitted, m0, idx.shape[0], free_bg, n)
    # the held members' light joins the camera term, evaluated once
    st = _group_model(p, 0.0, vm, batch, m0, pix, idx, free_bg, tab, nodes, flags, bufs,
                      False, mu, jac, True)
    for t in range(h * w):
        if where[t] >= 0:
            vm[where[t]] = batch.v[off + t] + mu[where[t]]
    status = FAILED
    it = 0
    bg = batch.start[m0, BACKGROUND]
    if st == OK:
        p, bg, mu, jac, _, it, status = _lm_group(
            p, bg, zm, vm, batch, m0, pix, idx, free_bg, tab, nodes, flags, bufs, span,
            opts.max_iter, mu, jac)
    crb, regular = _crbs(zm, mu, jac, span)
    if not regular:
        status = FAILED
    info = np.zeros(N_INFO)
    _goodness(zm, mu, opts, info)
    for t in range(h * w):
        out.mu[off + t] = mu[where[t]] if where[t] >= 0 else 0.0
    _write_members(batch, m0, p, bg, idx, free_bg, crb, status, it, info, out)


@njit(**PARALLEL_JIT)
def fit_groups(batch, spline, nodes, opts, out):
    """:func:`_fit_group` for every group in parallel; group ``g`` writes only its
    members' rows and its box of ``out.mu``.

    Parameters
    ----------
    batch : GroupBatch
        ``z``, ``v`` (P,) float64: data plus camera term, and the camera term, of every
        group's box, row-major, box after box; ``mask`` (P,) bool; ``box`` (G, 3) int64
        (:data:`B_OFFSET`, height, width); ``first`` (G + 1,) int64: members of group g
        are rows first[g] … first[g + 1] − 1; ``corner`` (M, 2) int64: row and column of
        each member's ROI corner in its box; ``fitted`` (M,) bool; ``banks`` (M, k)
        int64; ``wts`` (M, 1, k); ``start`` (M, 8) (bg from each group's first member);
        ``bounds`` (M, 2, 8).
    spline : (coef, P, geom) of ``mle.SplineTable``
    nodes : NodeMap of the R px ROI
    opts : GroupOptions
    out : GroupOutput
        ``params``, ``crb`` (M, 8), ``info`` (M, N_INFO) float64; ``mu`` (P,) float64.
    """
    roi = nodes.loc.shape[0]
    for g in prange(batch.box.shape[0]):
        _fit_group(batch, g, spline, nodes, opts, roi, out)


__all__ = ["GroupBatch", "GroupOptions", "GroupOutput", "fit_groups", "N_INFO"]
