"""Poisson maximum-likelihood fit of one ROI with a spline table (Levenberg-Marquardt).

Model ``μ_k = N · PSF_k(x, y, d; θ, φ) + bg + v_k`` (``v`` the camera term var/gain²,
zero without a camera), Fisher-scoring Hessian with Marquardt damping, box bounds by
projection. The parameter layout is that of ``psflut.params`` (a test checks that the
constants below agree); a boolean mask selects the free parameters, so one kernel serves
every parameter set.
"""

import math

import numpy as np
from numba import njit, prange

from ._flags import JIT, PARALLEL_JIT
from .spline import CHUNK, OK, roi_eval
from .weights import basis_bank_weights

X, Y, D, PHOTONS, BACKGROUND, THETA, PHI = range(7)
N_PARAMS = 7

#: Status codes, equal to ``psflut.status.FitStatus``.
CONVERGED, MAX_ITERATIONS, HIT_BOUND, BAD_INPUT, FAILED = range(5)

# geometry vector layout (float64): nodes per pixel, index of the u = 0 node, pixel size,
# first defocus node, defocus step
G_S, G_HALF, G_PIXEL, G_D0, G_DD = range(5)

#: Convergence: every free parameter's last step below these (nm, nm, nm, relative N,
#: relative bg, rad, rad); far below any CRB, so stopping never costs precision.
STEP_TOL = np.array([1e-4, 1e-4, 1e-3, 1e-7, 1e-7, 1e-6, 1e-6])
#: ... or the Newton decrement ½ gᵀF⁻¹g (the log-likelihood a full Newton step would
#: still gain) below this: the remaining distance to the optimum is then below 0.002 CRB.
LOGLIK_TOL = 2e-6


@njit(**JIT)
def _evaluate(p, coef, banks, wts, P, orient_free, geom, offs, loc, deriv, roi_norm, pw,
              planes, lines, kout, psf, dpsf, wbuf, wgt):
    """PSF (R, R) and, if ``deriv``, its parameter derivatives dpsf (7, R, R)."""
    roi = loc.shape[0]
    c = 0.5 * (roi - 1)
    s = geom[G_S]
    tu = (-c - p[X] / geom[G_PIXEL]) * s + geom[G_HALF]
    tv = (-c - p[Y] / geom[G_PIXEL]) * s + geom[G_HALF]
    td = (p[D] - geom[G_D0]) / geom[G_DD]
    if orient_free:
        basis_bank_weights(p[THETA], p[PHI], P, wbuf)
        w = wbuf if deriv else wbuf[:1]
    else:
        w = wts
    st = roi_eval(coef, banks, w, tu, tv, td, offs, loc, deriv, pw, planes, lines, kout, wgt)
    if st != OK:
        return st
    for i in range(roi):  # kout may be larger than this ROI (the scan's sub-ROI)
        for j in range(roi):
            psf[i, j] = kout[0, i, j]
    if deriv:
        fx = -s / geom[G_PIXEL]
        for i in range(roi):
            for j in range(roi):
                dpsf[X, i, j] = kout[1, i, j] * fx
                dpsf[Y, i, j] = kout[2, i, j] * fx
                dpsf[D, i, j] = kout[3, i, j] / geom[G_DD]
                if orient_free:
                    dpsf[THETA, i, j] = kout[4, i, j]
                    dpsf[PHI, i, j] = kout[5, i, j]
    if roi_norm:  # the paper's convention: PSF renormalised over the ROI (quotient rule)
        total = psf.sum()
        psf /= total
        if deriv:
            for k in (X, Y, D, THETA, PHI):
                if k >= THETA and not orient_free:
                    continue
                dsum = dpsf[k].sum()
                for i in range(roi):
                    for j in range(roi):
                        dpsf[k, i, j] = dpsf[k, i, j] / total - psf[i, j] * dsum / total
    return OK


@njit(**JIT)
def _loglik(z, mu):
    """Σ z ln μ − μ (without the ln z! constant); −inf if some μ <= 0."""
    acc = 0.0
    for i in range(z.shape[0]):
        for j in range(z.shape[1]):
            m = mu[i, j]
            if m <= 0.0:
                return -math.inf
            acc += z[i, j] * math.log(m) - m
    return acc


@njit(**JIT)
def _expected(p, psf, v, mu):
    for i in range(psf.shape[0]):
        for j in range(psf.shape[1]):
            mu[i, j] = p[PHOTONS] * psf[i, j] + p[BACKGROUND] + v[i, j]


@njit(**JIT)
def _grad_fisher(z, mu, psf, dpsf, p, idx, g, fisher, jac, w, r):
    """Score g (k,) and Fisher information (k, k) of the free parameters ``idx``.

    ``jac`` (7, R·R), ``w`` and ``r`` (R·R,) are scratch; the pixel loops are innermost
    so that they vectorise.
    """
    k = idx.shape[0]
    n = z.size
    zf = z.reshape(n)
    mf = mu.reshape(n)
    pf = psf.reshape(n)
    for t in range(n):
        w[t] = 1.0 / mf[t]
        r[t] = zf[t] * w[t] - 1.0
    for a in range(k):
        q = idx[a]
        row = jac[a]
        if q == PHOTONS:
            row[:] = pf
        elif q == BACKGROUND:
            row[:] = 1.0
        else:
            dq = dpsf[q].reshape(n)
            for t in range(n):
                row[t] = p[PHOTONS] * dq[t]
    for a in range(k):
        ra = jac[a]
        acc = 0.0
        for t in range(n):
            acc += r[t] * ra[t]
        g[a] = acc
        for b in range(a + 1):
            rb = jac[b]
            acc = 0.0
            for t in range(n):
                acc += ra[t] * rb[t] * w[t]
            fisher[a, b] = acc
            fisher[b, a] = acc


@njit(**JIT)
def _damped(fisher, held, lam, a):
    """Marquardt matrix: F with held parameters decoupled, diagonal F·(1 + λ)."""
    k = fisher.shape[0]
    for r in range(k):
        for c in range(k):
            a[r, c] = 0.0 if (held[r] or held[c]) else fisher[r, c]
        a[r, r] = 1.0 if held[r] else fisher[r, r] * (1.0 + lam)


@njit(**JIT)
def _cholesky_solve(a, rhs, out, work):
    """Solve a x = rhs for symmetric positive definite a (k, k); False if not SPD."""
    k = a.shape[0]
    work[:, :] = 0.0
    for i in range(k):
        for j in range(i + 1):
            acc = a[i, j]
            for m in range(j):
                acc -= work[i, m] * work[j, m]
            if i == j:
                if not (acc > 0.0):
                    return False
                work[i, i] = math.sqrt(acc)
            else:
                work[i, j] = acc / work[j, j]
    for i in range(k):
        acc = rhs[i]
        for m in range(i):
            acc -= work[i, m] * out[m]
        out[i] = acc / work[i, i]
    for i in range(k - 1, -1, -1):
        acc = out[i]
        for m in range(i + 1, k):
            acc -= work[m, i] * out[m]
        out[i] = acc / work[i, i]
    return True


@njit(**JIT)
def _crb(fisher, out, work, e, col):
    """sqrt(diag(fisher⁻¹)) into out (k,); False if the Fisher matrix is singular."""
    k = fisher.shape[0]
    for a in range(k):
        e[:] = 0.0
        e[a] = 1.0
        if not _cholesky_solve(fisher, e, col, work):
            return False
        if not (col[a] > 0.0):
            return False
        out[a] = math.sqrt(col[a])
    return True



@njit(**JIT)
def _lm(p, trial, lcur, idx, max_iter, z, v, coef, banks, wts, P, orient_free, lo, hi, geom,
        offs, loc, roi_norm, pw, planes, lines, kout, psf, dpsf, wbuf, wgt, mu, g, fisher,
        a, work, step, rhs, held, jac2, wpx, rpx, info):
    """Levenberg-Marquardt over the parameters ``idx``, updating ``p`` in place.

    On entry psf, dpsf and mu hold the model at p and ``lcur`` its log-likelihood
    (without ln z!). Writes the log-likelihood, iterations and status into ``info`` (3,)
    and returns whether the buffers still hold the model at p.

    λ follows the gain ratio of each accepted step (Marquardt-Nielsen); convergence is a
    Newton decrement ½ gᵀF⁻¹g below LOGLIK_TOL or every step below STEP_TOL.
    """
    k = idx.shape[0]
    lam = 1e-3
    status = MAX_ITERATIONS
    it = 0
    lnew = lcur
    at_p = True  # psf, dpsf and mu hold the model at p
    while True:
        _grad_fisher(z, mu, psf, dpsf, p, idx, g, fisher, jac2, wpx, rpx)
        # Active set: a parameter on its bound whose gradient points outwards stays put
        # (otherwise the projected step stalls, e.g. bg = 0 when there is no background).
        # A direction without information (φ at θ = 0, where dPSF/dφ = 0) is held too;
        # the Fisher diagonals carry their own units, so "without" is relative to the
        # parameter's own scale: |g| and F both vanish there.
        for r in range(k):
            q = idx[r]
            out_lo = p[q] <= lo[q] and g[r] < 0.0
            out_hi = p[q] >= hi[q] and g[r] > 0.0
            held[r] = out_lo or out_hi or not (fisher[r, r] > 1e-300)
            rhs[r] = 0.0 if held[r] else g[r]
        # Converged when the full Newton step would gain less than LOGLIK_TOL:
        # ½ gᵀF⁻¹g is the log-likelihood still to be had (the Newton decrement).
        _damped(fisher, held, 0.0, a)
        if _cholesky_solve(a, rhs, step, work):
            dec = 0.0
            for r in range(k):
                dec += rhs[r] * step[r]
            if 0.5 * dec < LOGLIK_TOL:
                status = CONVERGED
                break
        if it >= max_iter:
            break
        it += 1
        accepted = False
        small = False
        for _attempt in range(12):
            _damped(fisher, held, lam, a)
            if not _cholesky_solve(a, rhs, step, work):
                lam *= 10.0
                continue
            small = True
            for r in range(k):
                q = idx[r]
                t = min(hi[q], max(lo[q], p[q] + step[r]))
                step[r] = t - p[q]
                trial[q] = t
                tol = STEP_TOL[q]
                if q == PHOTONS or q == BACKGROUND:
                    tol *= max(abs(p[q]), 1.0)
                if abs(step[r]) > tol:
                    small = False
            if small:
                break
            # Gain a quadratic model predicts for this (projected) step.
            pred = 0.0
            for r in range(k):
                pred += step[r] * g[r]
                for c in range(k):
                    pred -= 0.5 * step[r] * fisher[r, c] * step[c]
            at_p = False
            if _evaluate(trial, coef, banks, wts, P, orient_free, geom, offs, loc, True,
                         roi_norm, pw, planes, lines, kout, psf, dpsf, wbuf, wgt) == OK:
                _expected(trial, psf, v, mu)
                lnew = _loglik(z, mu)
                if lnew >= lcur - 1e-12 * abs(lcur):
                    accepted = True
                    # Marquardt-Nielsen: damp more when the quadratic model overshot
                    # (that is what stops zig-zagging across a curved ridge).
                    rho = (lnew - lcur) / pred if pred > 0.0 else 1.0
                    if rho > 0.75:
                        lam = max(lam / 3.0, 1e-9)
                    elif rho < 0.25:
                        lam *= 2.0
                    break
            lam *= 10.0
        if small:
            status = CONVERGED
            break
        if not accepted:
            status = FAILED
            break
        for r in range(k):
            p[idx[r]] = trial[idx[r]]
        at_p = True
        lcur = lnew
    info[0] = lcur
    info[1] = it
    info[2] = status
    return at_p


@njit(**JIT)
def work_size(roi, n_scan):
    """Length of the float64 scratch ``fw`` of :func:`fit_one`."""
    k, npx = N_PARAMS, roi * roi
    return 3 * k * k + 6 * k + (k + 2) * npx + 2 * n_scan + 3 + 2 * k + 24


@njit(**JIT)
def fit_one(z, v, coef, banks, wts, P, orient_free, free, p0, lo, hi, geom, offs, loc,
            roi_norm, fit_n_in_scan, estimate_bg, n_fixed, scan_d, scan_offs, scan_loc,
            max_iter, pw, planes, lines, kout, psf, dpsf, wbuf, mu, fw, iw, hw, p_out,
            crb_out, info):
    """Fit one ROI; results in ``p_out`` (7,), ``crb_out`` (7,) and ``info`` (3,).

    Parameters
    ----------
    z : (R, R) float64
        Data plus the camera term v, photons (all >= 0).
    v : (R, R) float64
        Camera term var/gain² (zeros without a camera).
    coef, banks, wts : the spline table and fixed bank weights (see ``spline.roi_eval``)
    P : (3, 3) float64, pupil-power matrix (used when the orientation is free)
    orient_free : bool
        θ (and φ, as ``free`` says) are fitted; bank weights follow each iteration.
    free : (7,) bool
    p0 : (7,) float64
        Start values of d (replaced by the scan's best value when ``scan_d`` is not
        empty), of bg (unless ``estimate_bg``), of N (if ``n_fixed``) and the
        orientation; x, y start at the background-corrected centroid, N at the
        background-corrected sum.
    lo, hi : (7,) float64, box bounds
    geom : (5,) float64, see G_* constants
    offs, loc : node map of the ROI size
    roi_norm : bool, the paper's ROI normalisation
    fit_n_in_scan : bool
        During the scan, set N for each defocus from the background-corrected sum.
    estimate_bg : bool
        Start bg at the mean of the ROI's one-pixel rim (minus v).
    n_fixed : bool
        N stays at p0's value (``photons=`` given); otherwise it starts at the sum.
    scan_d : (m,) float64, defocus values of the start scan (nm); empty: no scan
    scan_offs, scan_loc : node map of the (smaller, centred) ROI the scan evaluates
    max_iter : int
    fw, iw, hw : float64 (:func:`work_size`), int64 (7,) and bool (7,) scratch; nothing
        is allocated per fit (the allocator's shared counters would serialise threads)
    info : (3,) float64 output: log-likelihood (with ln z!), iterations, status
    """
    idx_all = iw
    k = 0
    for q in range(N_PARAMS):
        if free[q]:
            idx_all[k] = q
            k += 1
    idx = idx_all[:k]
    npx = z.size
    ns = scan_d.shape[0]
    o = 0
    g = fw[o:o + k]
    o += k
    fisher = fw[o:o + k * k].reshape((k, k))
    o += k * k
    a = fw[o:o + k * k].reshape((k, k))
    o += k * k
    work = fw[o:o + k * k].reshape((k, k))
    o += k * k
    step = fw[o:o + k]
    o += k
    rhs = fw[o:o + k]
    o += k
    e = fw[o:o + k]
    o += k
    col = fw[o:o + k]
    o += k
    sd = fw[o:o + k]
    o += k
    jac2 = fw[o:o + k * npx].reshape((k, npx))
    o += k * npx
    wpx = fw[o:o + npx]
    o += npx
    rpx = fw[o:o + npx]
    o += npx
    lscan = fw[o:o + ns]
    o += ns
    nscan = fw[o:o + ns]
    o += ns
    info2 = fw[o:o + 3]
    o += 3
    p = fw[o:o + N_PARAMS]
    o += N_PARAMS
    trial = fw[o:o + N_PARAMS]
    o += N_PARAMS
    wgt = fw[o:o + 24].reshape((6, 4))
    held = hw[:k]
    held[:] = False
    p[:] = p0
    roi = z.shape[0]
    # Start values: rim background, background-corrected sum and centroid. No signal
    # above the background: nothing to fit.
    if estimate_bg:
        acc = 0.0
        for j in range(roi):
            acc += z[0, j] - v[0, j] + z[roi - 1, j] - v[roi - 1, j]
        for i in range(1, roi - 1):
            acc += z[i, 0] - v[i, 0] + z[i, roi - 1] - v[i, roi - 1]
        p[BACKGROUND] = max(acc / (4 * roi - 4), 0.0)
    c = 0.5 * (roi - 1)
    signal = 0.0
    sw = 0.0
    sx = 0.0
    sy = 0.0
    for i in range(roi):
        for j in range(roi):
            w = z[i, j] - v[i, j] - p[BACKGROUND]
            signal += w
            if w > 0.0:
                sw += w
                sx += w * (j - c)
                sy += w * (i - c)
    if not (signal > 0.0):
        p_out[:] = 0.0
        crb_out[:] = 0.0
        info[0] = 0.0
        info[1] = 0.0
        info[2] = BAD_INPUT
        return
    if sw > 0.0:
        p[X] = max(-0.9 * hi[X], min(0.9 * hi[X], sx / sw * geom[G_PIXEL]))
        p[Y] = max(-0.9 * hi[Y], min(0.9 * hi[Y], sy / sw * geom[G_PIXEL]))
    if not n_fixed:
        p[PHOTONS] = max(signal, lo[PHOTONS])
    trial[:] = p

    # Defocus scan on the central sub-ROI (scan_loc's size): the best likelihood over
    # scan_d, refined by a parabola. N follows the sub-ROI's background-corrected sum.
    if ns > 0:
        rs = scan_loc.shape[0]
        c0 = (roi - rs) // 2
        zs = z[c0:c0 + rs, c0:c0 + rs]
        vs = v[c0:c0 + rs, c0:c0 + rs]
        psf_s = psf[:rs, :rs]
        mu_s = mu[:rs, :rs]
        sub = 0.0
        for i in range(rs):
            for j in range(rs):
                sub += zs[i, j] - vs[i, j] - p[BACKGROUND]
        best = -1
        lbest = -math.inf
        lscan[:] = -math.inf
        for si in range(ns):
            trial[D] = scan_d[si]
            if _evaluate(trial, coef, banks, wts, P, orient_free, geom, scan_offs, scan_loc,
                         False, roi_norm, pw, planes, lines, kout, psf_s, dpsf, wbuf,
                         wgt) != OK:
                continue
            if roi_norm:
                trial[PHOTONS] = max(sub, 1.0)
            elif fit_n_in_scan:
                trial[PHOTONS] = max(sub, 1.0) / max(psf_s.sum(), 1e-12)
            nscan[si] = trial[PHOTONS]
            _expected(trial, psf_s, vs, mu_s)
            lscan[si] = _loglik(zs, mu_s)
            if lscan[si] > lbest:
                lbest = lscan[si]
                best = si
        if best >= 0:
            p[D] = scan_d[best]
            if fit_n_in_scan:
                p[PHOTONS] = nscan[best]
            if (0 < best < ns - 1 and math.isfinite(lscan[best - 1])
                    and math.isfinite(lscan[best + 1])):
                den = lscan[best - 1] - 2.0 * lscan[best] + lscan[best + 1]
                if den < 0.0:
                    h = 0.5 * (scan_d[best + 1] - scan_d[best - 1])
                    shift = 0.5 * h * (lscan[best - 1] - lscan[best + 1]) / den
                    p[D] = scan_d[best] + max(-h, min(h, shift))
        p[D] = max(lo[D], min(hi[D], p[D]))
        trial[:] = p  # the scan changed N and d of the trial vector

    # A fit from the scan's start can fail on a stationary point without information
    # (d = 0 of a PSF symmetric in defocus: no astigmatism). It is retried once, half a
    # scan step away; p_out keeps the start meanwhile.
    p_out[:] = p
    it = 0
    for attempt in range(2):
        if attempt == 1:
            p[:] = p_out
            h = 0.5 * (scan_d[1] - scan_d[0])
            p[D] = p[D] + h if p[D] + h <= hi[D] else p[D] - h
        if _evaluate(p, coef, banks, wts, P, orient_free, geom, offs, loc, True, roi_norm,
                     pw, planes, lines, kout, psf, dpsf, wbuf, wgt) != OK:
            info[2] = HIT_BOUND
            p_out[:] = p
            return
        _expected(p, psf, v, mu)
        lcur = _loglik(z, mu)
        if not math.isfinite(lcur):
            info[2] = FAILED
            p_out[:] = p
            return
        done = 0
        if orient_free:
            # Position, defocus, N and bg first, with the orientation held at its start:
            # from a rough start, a joint step in θ, φ can be wild (the PSF's orientation
            # and position derivatives are strongly correlated off the optimum).
            kpos = 0
            for r in range(k):
                if idx[r] < THETA:
                    kpos += 1
            at_p = _lm(p, trial, lcur, idx[:kpos], max_iter, z, v, coef, banks, wts, P,
                       orient_free, lo, hi, geom, offs, loc, roi_norm, pw, planes, lines,
                       kout, psf, dpsf, wbuf, wgt, mu, g[:kpos], fisher[:kpos, :kpos],
                       a[:kpos, :kpos], work[:kpos, :kpos], step[:kpos], rhs[:kpos],
                       held[:kpos], jac2, wpx, rpx, info2)
            done = int(info2[1])
            if not at_p:
                _evaluate(p, coef, banks, wts, P, orient_free, geom, offs, loc, True,
                          roi_norm, pw, planes, lines, kout, psf, dpsf, wbuf, wgt)
                _expected(p, psf, v, mu)
            lcur = _loglik(z, mu)
        at_p = _lm(p, trial, lcur, idx, max(max_iter - done, 1), z, v, coef, banks, wts,
                   P, orient_free, lo, hi, geom, offs, loc, roi_norm, pw, planes, lines, kout,
                   psf, dpsf, wbuf, wgt, mu, g, fisher, a, work, step, rhs, held, jac2, wpx,
                   rpx, info2)
        status = int(info2[2])
        it += done + int(info2[1])
        # Model, Fisher and CRB at the final estimate (re-evaluated only if the buffers
        # hold a rejected trial).
        if not at_p:
            _evaluate(p, coef, banks, wts, P, orient_free, geom, offs, loc, True, roi_norm,
                      pw, planes, lines, kout, psf, dpsf, wbuf, wgt)
            _expected(p, psf, v, mu)
        _grad_fisher(z, mu, psf, dpsf, p, idx, g, fisher, jac2, wpx, rpx)
        crb_out[:] = 0.0
        if _crb(fisher, sd, work, e, col):
            for r in range(k):
                crb_out[idx[r]] = sd[r]
        else:  # no CRB at the estimate: the fit is not usable, whatever the loop said
            status = FAILED
        if status != FAILED or ns < 2:
            break
    ll = 0.0
    for i in range(roi):
        for j in range(roi):
            ll += z[i, j] * math.log(mu[i, j]) - mu[i, j] - math.lgamma(z[i, j] + 1.0)
    if status != FAILED:
        for q in (X, Y, D):
            if free[q] and (p[q] <= lo[q] + 1e-9 * (1.0 + abs(lo[q]))
                            or p[q] >= hi[q] - 1e-9 * (1.0 + abs(hi[q]))):
                status = HIT_BOUND
        if free[PHOTONS] and p[PHOTONS] <= lo[PHOTONS] * (1.0 + 1e-9):
            status = HIT_BOUND
    p_out[:] = p
    info[0] = ll
    info[1] = it
    info[2] = status


@njit(**PARALLEL_JIT)
def fit_batch(z, v, coef, banks, wts, P, orient_free, free, p0, lo, hi, geom, offs, loc,
              roi_norm, fit_n_in_scan, estimate_bg, n_fixed, scan_d, scan_offs, scan_loc,
              max_iter, bad, p_out, crb_out, info):
    """:func:`fit_one` for (n,) ROIs in parallel; ROI ``i`` writes only row ``i``.

    Parameters
    ----------
    z : (n, R, R) float64
    v : (n, R, R) or (1, R, R) float64 (one map shared by all ROIs)
    banks : (n, k) int64; wts : (n, 1, k) float64
    p0, lo, hi : (n, 7) float64
    bad : (n,) bool, ROIs not to fit (status BAD_INPUT)
    p_out, crb_out : (n, 7) float64; info : (n, 3) float64
    """
    n = z.shape[0]
    roi = z.shape[1]
    m = offs.shape[0]
    k = banks.shape[1]
    n_comb = 3 if orient_free else wts.shape[1]
    n_items = (n + CHUNK - 1) // CHUNK
    for item in prange(n_items):
        pw = np.empty((1 + n_comb, k, 4))
        planes = np.empty((1 + n_comb, m, m))
        lines = np.empty((2 + n_comb, m, roi))
        kout = np.empty((3 + n_comb, roi, roi))
        psf = np.empty((roi, roi))
        dpsf = np.zeros((N_PARAMS, roi, roi))
        wbuf = np.empty((3, 6))
        mu = np.empty((roi, roi))
        fw = np.empty(work_size(roi, scan_d.shape[0]))
        iw = np.empty(N_PARAMS, np.int64)
        hw = np.zeros(N_PARAMS, np.bool_)
        for i in range(item * CHUNK, min(n, (item + 1) * CHUNK)):
            if bad[i]:
                p_out[i] = p0[i]
                crb_out[i] = 0.0
                info[i, 0] = 0.0
                info[i, 1] = 0.0
                info[i, 2] = BAD_INPUT
                continue
            iv = 0
            if v.shape[0] > 1:
                iv = i
            fit_one(z[i], v[iv], coef, banks[i], wts[i], P,
                    orient_free, free, p0[i], lo[i], hi[i], geom, offs, loc, roi_norm,
                    fit_n_in_scan, estimate_bg, n_fixed, scan_d, scan_offs, scan_loc,
                    max_iter, pw, planes, lines, kout, psf, dpsf, wbuf, mu, fw, iw, hw,
                    p_out[i], crb_out[i], info[i])
