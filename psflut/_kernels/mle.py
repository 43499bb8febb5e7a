"""Poisson maximum-likelihood fit of one ROI with a spline table (Levenberg-Marquardt).

Model ``μ_k = N · PSF_k(x, y, d; θ, φ) + bg + v_k`` (``v`` the camera read-noise term
var/(ADU per photon)², zero without a camera), Fisher-scoring Hessian with Marquardt
damping, box bounds by projection. The parameter layout is that of ``psflut.params`` (a
test checks that the constants below agree); a boolean mask selects the free
parameters, so one kernel serves every parameter set.

The batch kernel takes four named structures, built by ``psflut.fit``:

- :data:`SplineTable`: the spline coefficients, the pupil-power matrix P, the
  geometry vector (indices ``G_*``) and the start scan's defocus planes
  (``spline.defocus_planes`` at ``FitOptions.scan_d``), with the node maps of the ROI
  and of the start scan's sub-ROI beside it (numba's parallel loops do not take nested
  tuples; inside, the kernels see all of it as one :data:`TableView`);
- :data:`FitOptions`: the free-parameter mask and the switches of the parameter set;
- :data:`FitBatch`: per-ROI data, camera term, banks and weights, start values and
  bounds (``bounds[i, LO]``, ``bounds[i, HI]``), and the ROIs not to fit;
- :data:`FitOutput`: estimates, CRBs and the info columns (``INFO_*``).

Per thread, :func:`fit_scratch` allocates one :data:`FitScratch`; nothing is allocated
per fit.
"""

import math
from collections import namedtuple

import numpy as np
from numba import njit, prange

from ._flags import JIT, NO_REFCOUNT_JIT, PARALLEL_JIT
from .spline import CHUNK, OK, OUTSIDE, eval_scratch, plane_eval, roi_eval
from .weights import basis_bank_weights

X, Y, D, PHOTONS, BACKGROUND, THETA, PHI, GAMMA = range(8)
N_PARAMS = 8
#: Rows of :func:`_score_fisher`'s scratch: the Jacobian, residual weights, 1/μ, ones.
JAC_ROWS = N_PARAMS + 3

#: Status codes, equal to ``psflut.status.FitStatus``.
CONVERGED, MAX_ITERATIONS, HIT_BOUND, BAD_INPUT, FAILED = range(5)

#: Geometry vector (float64): nodes per pixel, index of the u = 0 node, pixel size (nm),
#: first defocus node (nm), defocus step (nm).
G_S, G_HALF, G_PIXEL, G_D0, G_DD = range(5)
N_GEOM = 5
#: Rows of a ROI's bounds (2, 8): lower and upper bound of each parameter.
LO, HI = 0, 1
#: Info columns: log-likelihood (with ln z!), iterations, status; the Poisson deviance
#: against the saturated model and the sums over pixels of its mean and variance under
#: the fitted model (``psflut.gof``); with the moment start, the log-likelihood margin of
#: the kept orientation over the second start's (inf when there was none) and the angle
#: between their dipole axes (rad, μ ≡ −μ), and the moment tensor's eigenvalue ratio
#: λ2/λ1 at the start.
(INFO_LOGLIK, INFO_ITERATIONS, INFO_STATUS, INFO_DEVIANCE, INFO_DEV_MEAN, INFO_DEV_VAR,
 INFO_ALT_MARGIN, INFO_ALT_ANGLE, INFO_EIG_RATIO) = range(9)
N_INFO = 9
#: γ starts at the moment solve's estimate, at least this (γ = 1: the fixed dipole; a
#: start at the noisy estimate sent 38 % of 20°-cone fits to γ = 0, x 80 nm off).
GAMMA_START_MIN = 1.0
#: A mobility fit converges the fixed dipole first, then releases γ; one that ends below
#: this γ, on the bound γ = 1, or fails is fitted again jointly from the moment start,
#: the better likelihood kept (a higher threshold costs time, never accuracy).
GAMMA_RETRY = 0.9
#: Iterations at most of an orientation fit's first stage, the orientation held: a
#: preconditioning step for the joint fit, not converged (9.0 against 10.2 iterations
#: a fit in all, the same estimates).
HELD_ITER = 3
#: The deviance-moments grid vector: ln μ of the first node, node spacing, node count,
#: and the 1/μ² coefficient of the variance's large-μ series.
GOF_START, GOF_STEP, GOF_N, GOF_C = range(4)

SplineTable = namedtuple("SplineTable", ["coef", "P", "geom", "scan_planes"])
TableView = namedtuple("TableView", ["coef", "P", "geom", "scan_planes", "nodes",
                                     "scan_nodes"])
FitOptions = namedtuple("FitOptions", ["free", "orient_free", "roi_norm", "n_in_scan",
                                       "estimate_bg", "n_fixed", "scan_d", "max_iter",
                                       "gof_table", "gof_grid", "moment_start",
                                       "alt_ratio"])
FitBatch = namedtuple("FitBatch", ["z", "v", "banks", "wts", "start", "bounds", "bad"])
FitOutput = namedtuple("FitOutput", ["params", "crb", "info"])
#: One ROI of a batch (row views of :data:`FitBatch`).
RoiData = namedtuple("RoiData", ["z", "v", "banks", "wts", "start", "bounds"])
FitScratch = namedtuple("FitScratch", [
    "z", "v",                                            # the ROI's own copy (below)
    "ev", "kout", "psf", "dpsf", "wbuf", "mu",           # model evaluation
    "g", "fisher", "a", "work", "step", "rhs", "held",   # optimiser (k <= 7)
    "e", "col", "sd", "idx",                             # CRB, free-parameter indices
    "jac",                                               # per-pixel Jacobian, weights
    "lscan", "nscan", "info2", "p", "trial",             # start scan, state
    "comb", "comb_ok", "bank0", "wt1",                   # the ROI's combined bank
    "lx", "ly", "le",                                    # logarithms (_log_many)
    "bimg", "m3", "v3", "l3", "oscan", "alt", "bank1",   # moment start
    "wheld", "p0", "pstart", "pbest", "cbest"])          # held orientation, starts

#: Convergence: every free parameter's last step below these (nm, nm, nm, relative N,
#: relative bg, rad, rad); far below any CRB, so stopping never costs precision.
STEP_TOL = np.array([1e-4, 1e-4, 1e-3, 1e-7, 1e-7, 1e-6, 1e-6, 1e-6])
#: ... or the Newton decrement ½ gᵀF⁻¹g (the log-likelihood a full Newton step would
#: still gain) below this: the remaining distance to the optimum is then below 0.002 CRB.
LOGLIK_TOL = 2e-6


@njit(**JIT)
def fit_scratch(roi, m, n_banks, n_comb, n_scan, comb_shape):
    """Per-thread scratch of :func:`fit_one` (a ``roi`` px ROI whose node map has ``m``
    nodes per axis, ``n_banks`` banks, ``n_comb`` weight combinations, ``n_scan`` scan
    points; ``comb_shape`` (n_d, n_v, n_u) of the combined-bank cache, or ones when
    unused): the one place its shapes are spelled."""
    k = N_PARAMS
    npx = roi * roi
    nd, nv, nu = comb_shape
    jac = np.empty((JAC_ROWS, npx))
    jac[JAC_ROWS - 1] = 1.0  # the ones row of _score_fisher
    return FitScratch(
        np.empty((roi, roi)), np.empty((roi, roi)),
        eval_scratch(m, roi, n_comb, n_banks), np.empty((3 + n_comb, roi, roi)),
        np.empty((roi, roi)), np.zeros((k, roi, roi)), np.empty((4, 6)),
        np.empty((roi, roi)),
        np.empty(k), np.empty((k, k)), np.empty((k, k)), np.empty((k, k)), np.empty(k),
        np.empty(k), np.zeros(k, np.bool_),
        np.empty(k), np.empty(k), np.empty(k), np.empty(k, np.int64),
        jac,
        np.empty(n_scan), np.empty(n_scan), np.empty(N_INFO), np.empty(k), np.empty(k),
        np.empty((1, nd, nv, nu)), np.zeros(nd, np.bool_), np.zeros(1, np.int64),
        np.ones((1, 1)), np.empty(npx), np.empty(npx), np.empty(npx),
        np.empty((9, npx)), np.empty((3, 3)), np.empty((3, 3)), np.empty(3),
        np.empty((max(n_scan, 1), 8)), np.zeros(3), np.zeros(1, np.int64),
        np.empty((1, 6)), np.empty(k), np.empty(k), np.empty(k), np.empty(k))


@njit(**NO_REFCOUNT_JIT)
def uses_combined_bank(orient_free, n_banks):
    """A fixed orientation over several banks: the fit evaluates one bank combined per
    ROI (:func:`_evaluate`), planes on first use."""
    return (not orient_free) and n_banks > 1


@njit(**NO_REFCOUNT_JIT)
def _combine_planes(coef, banks, wts, bd, comb, comb_ok):
    """comb[0, q] = Σ_b wts[0, b] coef[banks[b], q] (float64) for the four defocus planes
    q = bd … bd + 3 not yet combined for this ROI (those inside); each plane as one flat
    run, six banks a pass (:func:`_add_banks`)."""
    nd = coef.shape[1]
    nb = banks.shape[0]
    for q in range(max(bd, 0), min(bd + 4, nd)):
        if comb_ok[q]:
            continue
        c = comb[0, q].reshape(-1)
        for b in range(0, nb, 6):
            _add_banks(coef, banks, wts, b, q, b > 0, c)
        comb_ok[q] = True


@njit(**NO_REFCOUNT_JIT)
def _add_banks(coef, banks, wts, b, q, add, c):
    """c (+)= Σ wts[0, b + i] · coef[banks[b + i], q] over the (up to) six banks from b,
    flat, summed in bank order in registers (one load of c per six banks, not one per
    bank: the plane is read from cache once). Missing banks repeat bank b with weight 0,
    which adds an exact zero. Indices checked by the caller; views without reference
    counting."""
    nb = banks.shape[0]
    w = (wts[0, b], wts[0, b + 1] if b + 1 < nb else 0.0,
         wts[0, b + 2] if b + 2 < nb else 0.0, wts[0, b + 3] if b + 3 < nb else 0.0,
         wts[0, b + 4] if b + 4 < nb else 0.0, wts[0, b + 5] if b + 5 < nb else 0.0)
    s0 = coef[banks[b], q].reshape(-1)
    s1 = coef[banks[b + 1 if b + 1 < nb else b], q].reshape(-1)
    s2 = coef[banks[b + 2 if b + 2 < nb else b], q].reshape(-1)
    s3 = coef[banks[b + 3 if b + 3 < nb else b], q].reshape(-1)
    s4 = coef[banks[b + 4 if b + 4 < nb else b], q].reshape(-1)
    s5 = coef[banks[b + 5 if b + 5 < nb else b], q].reshape(-1)
    w0, w1, w2, w3, w4, w5 = w
    n = np.uint64(c.size)  # unsigned: no negative-index fix-up, so the loop vectorises
    if add:
        for t in range(n):
            c[t] += ((((((w0 * s0[t]) + w1 * s1[t]) + w2 * s2[t]) + w3 * s3[t])
                      + w4 * s4[t]) + w5 * s5[t])
    else:
        for t in range(n):
            c[t] = (((((w0 * s0[t]) + w1 * s1[t]) + w2 * s2[t]) + w3 * s3[t])
                    + w4 * s4[t]) + w5 * s5[t]


@njit(**NO_REFCOUNT_JIT)
def _evaluate(p, tab, banks, wts, opts, nodes, deriv, s, psf):
    """Model PSF at parameters ``p`` into ``psf`` (R, R; R from ``nodes``) and, if
    ``deriv``, its parameter derivatives into ``s.dpsf`` (8, R, R). Returns the status
    of :func:`spline.roi_eval`. With a fixed orientation over several banks, the ROI's
    combined bank is evaluated (:func:`uses_combined_bank`)."""
    if uses_combined_bank(opts.orient_free, banks.shape[0]):
        # The bank sum of every stencil node is the same at every evaluation of this
        # ROI: combine each defocus plane once (its whole lateral extent) and evaluate
        # one bank, instead of summing k banks at every node of every evaluation.
        for b in range(banks.shape[0]):
            if banks[b] < 0 or banks[b] >= tab.coef.shape[0]:
                return OUTSIDE
        td = (p[D] - tab.geom[G_D0]) / tab.geom[G_DD]
        if math.isfinite(td):
            _combine_planes(tab.coef, banks, wts, math.floor(td) - 1, s.comb, s.comb_ok)
        return _model(p, s.comb, tab.P, tab.geom, s.bank0, s.wt1,
                      (opts.orient_free, opts.roi_norm, False), nodes, deriv, s.ev,
                      (s.kout, psf, s.dpsf, s.wbuf))
    return _model(p, tab.coef, tab.P, tab.geom, banks, wts,
                  (opts.orient_free, opts.roi_norm, opts.free[GAMMA]), nodes, deriv, s.ev,
                  (s.kout, psf, s.dpsf, s.wbuf))


@njit(**NO_REFCOUNT_JIT)
def _model(p, coef, P, geom, banks, wts, flags, nodes, deriv, ev, bufs):
    """:func:`_evaluate` on plain arrays (the hot path: calls that pass whole structures
    cost their every array). ``flags`` = (orientation free, ROI normalisation, γ free);
    ``bufs`` = (kout, psf, dpsf, wbuf)."""
    orient_free, roi_norm, gamma_free = flags
    kout, psf, dpsf, wbuf = bufs
    roi = nodes.loc.shape[0]
    sn = geom[G_S]
    tu, tv = _lateral(p, geom, roi)
    td = (p[D] - geom[G_D0]) / geom[G_DD]
    if orient_free:
        basis_bank_weights(p[THETA], p[PHI], p[GAMMA], P, wbuf)
        w = wbuf[:4 if gamma_free else 3] if deriv else wbuf[:1]
    else:
        w = wts
    st = roi_eval(coef, banks, w, (tu, tv, td), nodes, deriv, ev, kout)
    if st != OK:
        return st
    for i in range(roi):
        for j in range(roi):
            psf[i, j] = kout[0, i, j]
    if deriv:
        fx = -sn / geom[G_PIXEL]
        for i in range(roi):
            for j in range(roi):
                dpsf[X, i, j] = kout[1, i, j] * fx
                dpsf[Y, i, j] = kout[2, i, j] * fx
                dpsf[D, i, j] = kout[3, i, j] / geom[G_DD]
                if orient_free:
                    dpsf[THETA, i, j] = kout[4, i, j]
                    dpsf[PHI, i, j] = kout[5, i, j]
                    if gamma_free:
                        dpsf[GAMMA, i, j] = kout[6, i, j]
    if roi_norm:  # the paper's convention: PSF renormalised over the ROI (quotient rule)
        total = psf.sum()
        psf /= total
        if deriv:
            for k in (X, Y, D, THETA, PHI, GAMMA):
                if (k >= THETA and not orient_free) or (k == GAMMA and not gamma_free):
                    continue
                dsum = dpsf[k].sum()
                for i in range(roi):
                    for j in range(roi):
                        dpsf[k, i, j] = dpsf[k, i, j] / total - psf[i, j] * dsum / total
    return OK


@njit(**NO_REFCOUNT_JIT)
def _lateral(p, geom, roi):
    """Continuous node indices (tu, tv) of pixel 0 of a ``roi`` px ROI at p's x, y."""
    c = 0.5 * (roi - 1)
    sn = geom[G_S]
    return ((-c - p[X] / geom[G_PIXEL]) * sn + geom[G_HALF],
            (-c - p[Y] / geom[G_PIXEL]) * sn + geom[G_HALF])


@njit(**NO_REFCOUNT_JIT)
def _scan_model(p, i, banks, wts, tab, opts, s, psf):
    """The model PSF of the scan's sub-ROI (``tab.scan_nodes``) at p's x, y and
    orientation and the scan's i-th defocus, into ``psf``; values only, from the
    precomputed defocus planes (:func:`spline.plane_eval`). Returns its status."""
    roi = tab.scan_nodes.loc.shape[0]
    tu, tv = _lateral(p, tab.geom, roi)
    if opts.orient_free:
        basis_bank_weights(p[THETA], p[PHI], p[GAMMA], tab.P, s.wbuf)
        w = s.wbuf[:1]
    else:
        w = wts
    st = plane_eval(tab.scan_planes, i, banks, w, tu, tv, tab.scan_nodes, s.ev, s.kout)
    if st != OK:
        return st
    for a in range(roi):
        for b in range(roi):
            psf[a, b] = s.kout[0, a, b]
    if opts.roi_norm:
        total = psf.sum()
        psf /= total
    return OK


# -- logarithms of whole ROIs, vectorised ---------------------------------------------
#: ln 2 to 36 digits, split so that e·ln2_hi is exact for every float64 exponent e.
_LN2_E36 = 693147180559945309417232121458176568
_LN2_HI_2P32 = _LN2_E36 * 2 ** 32 // 10 ** 36
LN2_HI = _LN2_HI_2P32 / 2 ** 32
LN2_LO = (_LN2_E36 * 2 ** 32 - _LN2_HI_2P32 * 10 ** 36) / (10 ** 36 * 2 ** 32)
#: atanh series: ln((1 + s) / (1 − s)) = 2s + 2s Σ_k s^(2k) / (2k + 1), |s| <= 0.1716.
_ATANH = tuple(1.0 / (2 * k + 1) for k in range(1, 12))
_MANTISSA = np.int64(0x000FFFFFFFFFFFFF)
_ONE_BITS = np.int64(0x3FF0000000000000)
_MIN_NORMAL_BITS = np.int64(0x0010000000000000)
_INF_BITS = np.int64(0x7FF0000000000000)


@njit(**NO_REFCOUNT_JIT)
def _log_many(x, out, ebuf):
    """out = ln x for 1-D contiguous x (n,) (out, ebuf: (n,) scratch), in loops that
    vectorise (the library log is one call a value, 9 % of a fit's time). Returns False,
    with out undefined, if some x is not a positive normal finite number.

    x = 2^e · m, m in [1/√2, √2); f = m − 1 (exact), s = f / (2 + f) and
    ln m = f − s (f − 2 T(s²)), T the atanh series to s^22 (truncation < 1e-18 of ln m);
    e ln 2 in two parts. Within 1 ulp of numpy's logarithm over the normal float64
    range, and equal to it for > 95 % of the values (tested).
    """
    n = x.shape[0]
    un = np.uint64(n)
    xi = x.view(np.int64)
    mi = out.view(np.int64)
    ok = True
    for t in range(un):
        b = xi[t]
        ok = ok & (b >= _MIN_NORMAL_BITS) & (b < _INF_BITS)
        ebuf[t] = float((b >> 52) - 1023)
        mi[t] = (b & _MANTISSA) | _ONE_BITS
    if not ok:
        return False
    c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11 = _ATANH
    for t in range(un):
        m = out[t]
        e = ebuf[t]
        big = m > 1.4142135623730951
        m = m * 0.5 if big else m
        e = e + 1.0 if big else e
        f = m - 1.0
        q = f / (2.0 + f)
        z = q * q
        tz = z * (c1 + z * (c2 + z * (c3 + z * (c4 + z * (c5 + z * (c6 + z * (
            c7 + z * (c8 + z * (c9 + z * (c10 + z * c11))))))))))
        out[t] = e * LN2_HI + (f - (q * (f - 2.0 * tz) - e * LN2_LO))
    return True


@njit(**NO_REFCOUNT_JIT)
def _loglik(z, mu, lx, ly, le):
    """Σ z ln μ − μ (without the ln z! constant) over (R, R) arrays of any layout; −inf
    if some μ <= 0. ``lx``, ``ly``, ``le`` (>= R², contiguous) are scratch."""
    r, c = mu.shape
    n = r * c
    for i in range(r):
        for j in range(c):
            lx[i * c + j] = mu[i, j]
    if _log_many(lx[:n], ly[:n], le[:n]):
        acc = 0.0
        for i in range(r):
            for j in range(c):
                acc += z[i, j] * ly[i * c + j] - mu[i, j]
        return acc
    acc = 0.0
    for i in range(r):
        for j in range(c):
            m = mu[i, j]
            if m <= 0.0:
                return -math.inf
            acc += z[i, j] * math.log(m) - m
    return acc


@njit(**NO_REFCOUNT_JIT)
def _expected(p, psf, v, mu):
    for i in range(psf.shape[0]):
        for j in range(psf.shape[1]):
            mu[i, j] = p[PHOTONS] * psf[i, j] + p[BACKGROUND] + v[i, j]


@njit(**NO_REFCOUNT_JIT)
def _score_fisher(z, mu, psf, dpsf, p, idx, g, fisher, jac):
    """Score g (k,) and Fisher information (k, k) of the free parameters ``idx``; ``jac``
    (:data:`JAC_ROWS`, R·R) is scratch: the k Jacobian rows, then the residual weights
    z/μ − 1, 1/μ and a row of ones (set once, by :func:`fit_scratch`)."""
    k = idx.shape[0]
    n = z.size
    zf = z.reshape(n)
    mf = mu.reshape(n)
    pf = psf.reshape(n)
    res, inv, one = N_PARAMS, N_PARAMS + 1, N_PARAMS + 2
    for t in range(n):
        wt = 1.0 / mf[t]
        jac[inv, t] = wt
        jac[res, t] = zf[t] * wt - 1.0
    for a in range(k):
        q = idx[a]
        if q == PHOTONS:
            for t in range(n):
                jac[a, t] = pf[t]
        elif q == BACKGROUND:
            for t in range(n):
                jac[a, t] = 1.0
        else:
            dq = dpsf[q].reshape(n)
            for t in range(n):
                jac[a, t] = p[PHOTONS] * dq[t]
    for a in range(k):
        g[a] = _lane_dot(jac, res, a, one, n)
        b = 0
        while b + 1 <= a:  # two entries a pass: row a and 1/μ read once for both
            fab, fac = _lane_dot2(jac, a, b, b + 1, inv, n)
            fisher[a, b] = fab
            fisher[b, a] = fab
            fisher[a, b + 1] = fac
            fisher[b + 1, a] = fac
            b += 2
        if b <= a:
            acc = _lane_dot(jac, a, b, inv, n)
            fisher[a, b] = acc
            fisher[b, a] = acc


@njit(**NO_REFCOUNT_JIT)
def _lane_dot(m, a, b, c, n):
    """Σ_{t < n} m[a, t] · m[b, t] · m[c, t] as eight partial sums over t ≡ l (mod 8), each
    in pixel order, then added lane by lane: a fixed order (the result does not depend on
    the compiler) whose eight chains fill a vector register, where one running sum
    waits on every addition (2.6x faster)."""
    full = n // 8 * 8
    s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = 0.0
    for t in range(0, full, 8):
        s0 += m[a, t] * m[b, t] * m[c, t]
        s1 += m[a, t + 1] * m[b, t + 1] * m[c, t + 1]
        s2 += m[a, t + 2] * m[b, t + 2] * m[c, t + 2]
        s3 += m[a, t + 3] * m[b, t + 3] * m[c, t + 3]
        s4 += m[a, t + 4] * m[b, t + 4] * m[c, t + 4]
        s5 += m[a, t + 5] * m[b, t + 5] * m[c, t + 5]
        s6 += m[a, t + 6] * m[b, t + 6] * m[c, t + 6]
        s7 += m[a, t + 7] * m[b, t + 7] * m[c, t + 7]
    tail = 0.0
    for t in range(full, n):
        tail += m[a, t] * m[b, t] * m[c, t]
    return ((((((s0 + s1) + s2) + s3) + s4) + s5) + s6) + s7 + tail


@njit(**NO_REFCOUNT_JIT)
def _lane_dot2(m, a, b, b2, c, n):
    """(Σ m[a]·m[c]·m[b], Σ m[a]·m[c]·m[b2]) over t < n, as :func:`_lane_dot` (eight
    partial sums each, fixed order), sharing the loads of rows a and c."""
    full = n // 8 * 8
    s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = 0.0
    u0 = u1 = u2 = u3 = u4 = u5 = u6 = u7 = 0.0
    for t in range(0, full, 8):
        x0 = m[a, t] * m[c, t]
        x1 = m[a, t + 1] * m[c, t + 1]
        x2 = m[a, t + 2] * m[c, t + 2]
        x3 = m[a, t + 3] * m[c, t + 3]
        x4 = m[a, t + 4] * m[c, t + 4]
        x5 = m[a, t + 5] * m[c, t + 5]
        x6 = m[a, t + 6] * m[c, t + 6]
        x7 = m[a, t + 7] * m[c, t + 7]
        s0 += x0 * m[b, t]
        s1 += x1 * m[b, t + 1]
        s2 += x2 * m[b, t + 2]
        s3 += x3 * m[b, t + 3]
        s4 += x4 * m[b, t + 4]
        s5 += x5 * m[b, t + 5]
        s6 += x6 * m[b, t + 6]
        s7 += x7 * m[b, t + 7]
        u0 += x0 * m[b2, t]
        u1 += x1 * m[b2, t + 1]
        u2 += x2 * m[b2, t + 2]
        u3 += x3 * m[b2, t + 3]
        u4 += x4 * m[b2, t + 4]
        u5 += x5 * m[b2, t + 5]
        u6 += x6 * m[b2, t + 6]
        u7 += x7 * m[b2, t + 7]
    ts = 0.0
    tu = 0.0
    for t in range(full, n):
        x = m[a, t] * m[c, t]
        ts += x * m[b, t]
        tu += x * m[b2, t]
    return (((((((s0 + s1) + s2) + s3) + s4) + s5) + s6) + s7 + ts,
            ((((((u0 + u1) + u2) + u3) + u4) + u5) + u6) + u7 + tu)


@njit(**NO_REFCOUNT_JIT)
def _damped(fisher, held, lam, a):
    """Marquardt matrix: F with held parameters decoupled, diagonal F·(1 + λ)."""
    k = fisher.shape[0]
    for r in range(k):
        for c in range(k):
            a[r, c] = 0.0 if (held[r] or held[c]) else fisher[r, c]
        a[r, r] = 1.0 if held[r] else fisher[r, r] * (1.0 + lam)


@njit(**NO_REFCOUNT_JIT)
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


@njit(**NO_REFCOUNT_JIT)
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



@njit(**NO_REFCOUNT_JIT)
def newton_decrement(fisher, held, rhs, a, step, work):
    """½ gᵀF⁻¹g over the parameters not ``held`` (``rhs`` the score with the held ones
    0): the log-likelihood a full Newton step would still gain; a fit is converged when
    it is below LOGLIK_TOL. inf when F is not positive definite. ``a``, ``step`` and
    ``work`` are scratch of F's shape."""
    _damped(fisher, held, 0.0, a)
    if not _cholesky_solve(a, rhs, step, work):
        return math.inf
    dec = 0.0
    for r in range(rhs.shape[0]):
        dec += rhs[r] * step[r]
    return 0.5 * dec


@njit(**NO_REFCOUNT_JIT)
def predicted_gain(step, g, fisher):
    """The log-likelihood gain the quadratic model (score g, Fisher matrix) predicts
    for ``step`` (k,)."""
    k = step.shape[0]
    pred = 0.0
    for r in range(k):
        pred += step[r] * g[r]
        for c in range(k):
            pred -= 0.5 * step[r] * fisher[r, c] * step[c]
    return pred


@njit(**NO_REFCOUNT_JIT)
def damping_after(lam, gain, pred):
    """Marquardt-Nielsen: λ after an accepted step that gained ``gain`` where the
    quadratic model predicted ``pred``; damp more when the model overshot (that is what
    stops zig-zagging across a curved ridge)."""
    rho = gain / pred if pred > 0.0 else 1.0
    if rho > 0.75:
        return max(lam / 3.0, 1e-9)
    if rho < 0.25:
        return lam * 2.0
    return lam


@njit(**NO_REFCOUNT_JIT)
def _refresh(p, roi, tab, opts, s):
    """Model, derivatives and expected counts at ``p`` into the scratch; its status."""
    st = _evaluate(p, tab, roi.banks, roi.wts, opts, tab.nodes, True, s, s.psf)
    if st == OK:
        _expected(p, s.psf, roi.v, s.mu)
    return st


@njit(**NO_REFCOUNT_JIT)
def _lm(p, lcur, idx, max_iter, roi, tab, opts, s):
    """Levenberg-Marquardt over the parameters ``idx``, updating ``p`` in place.

    On entry ``s.psf``, ``s.dpsf`` and ``s.mu`` hold the model at p and ``lcur`` its
    log-likelihood (without ln z!). Writes the log-likelihood, iterations and status into
    ``s.info2`` and returns whether the scratch still holds the model at p.

    λ follows the gain ratio of each accepted step (Marquardt-Nielsen); convergence is a
    Newton decrement ½ gᵀF⁻¹g below LOGLIK_TOL or every step below STEP_TOL.
    """
    k = idx.shape[0]
    g = s.g[:k]
    fisher = s.fisher[:k, :k]
    a = s.a[:k, :k]
    work = s.work[:k, :k]
    step = s.step[:k]
    rhs = s.rhs[:k]
    held = s.held[:k]
    trial = s.trial
    lo = roi.bounds[LO]
    hi = roi.bounds[HI]
    z = roi.z
    mu, psf, dpsf, jac = s.mu, s.psf, s.dpsf, s.jac
    lam = 1e-3
    status = MAX_ITERATIONS
    it = 0
    lnew = lcur
    at_p = True  # the scratch holds the model at p
    while True:
        _score_fisher(z, mu, psf, dpsf, p, idx, g, fisher, jac)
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
        if newton_decrement(fisher, held, rhs, a, step, work) < LOGLIK_TOL:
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
            pred = predicted_gain(step, g, fisher)
            at_p = False
            if _refresh(trial, roi, tab, opts, s) == OK:
                lnew = _loglik(z, mu, s.lx, s.ly, s.le)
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
        for r in range(k):
            p[idx[r]] = trial[idx[r]]
        at_p = True
        lcur = lnew
    s.info2[INFO_LOGLIK] = lcur
    s.info2[INFO_ITERATIONS] = it
    s.info2[INFO_STATUS] = status
    return at_p


@njit(**NO_REFCOUNT_JIT)
def _deviance_moments(mu, log_mu, table, grid):
    """Mean and variance of one pixel's Poisson deviance at expected count ``mu``: the
    table of ``psflut.gof`` (linear in ln μ), its large-μ series above, its first node
    below."""
    n = int(grid[GOF_N])
    t = (log_mu - grid[GOF_START]) / grid[GOF_STEP]
    if t >= n - 1:
        return (1.0 + 1.0 / (6.0 * mu) + 1.0 / (6.0 * mu * mu),
                2.0 + 2.0 / (3.0 * mu) + grid[GOF_C] / (mu * mu))
    if t <= 0.0:
        return table[0, 0], table[0, 1]
    i = int(t)
    f = t - i
    return ((1.0 - f) * table[i, 0] + f * table[i + 1, 0],
            (1.0 - f) * table[i, 1] + f * table[i + 1, 1])


@njit(**NO_REFCOUNT_JIT)
def _start_values(roi, opts, pixel_nm, p):
    """Start values into ``p``: the rim background (unless given), the
    background-corrected sum (N, unless fixed) and centroid (x, y). Returns the
    background-corrected sum; not > 0 means no signal to fit."""
    z, v = roi.z, roi.v
    hi = roi.bounds[HI]
    r = z.shape[0]
    if opts.estimate_bg:
        acc = 0.0
        for j in range(r):
            acc += z[0, j] - v[0, j] + z[r - 1, j] - v[r - 1, j]
        for i in range(1, r - 1):
            acc += z[i, 0] - v[i, 0] + z[i, r - 1] - v[i, r - 1]
        p[BACKGROUND] = max(acc / (4 * r - 4), 0.0)
    c = 0.5 * (r - 1)
    signal = 0.0
    sw = 0.0
    sx = 0.0
    sy = 0.0
    for i in range(r):
        for j in range(r):
            w = z[i, j] - v[i, j] - p[BACKGROUND]
            signal += w
            if w > 0.0:
                sw += w
                sx += w * (j - c)
                sy += w * (i - c)
    if signal > 0.0:
        if sw > 0.0:
            p[X] = max(-0.9 * hi[X], min(0.9 * hi[X], sx / sw * pixel_nm))
            p[Y] = max(-0.9 * hi[Y], min(0.9 * hi[Y], sy / sw * pixel_nm))
        if not opts.n_fixed:
            p[PHOTONS] = max(signal, roi.bounds[LO, PHOTONS])
    return signal


@njit(**NO_REFCOUNT_JIT)
def _scan_defocus(p, roi, tab, opts, s):
    """Defocus start: the best likelihood over ``opts.scan_d`` on the central sub-ROI
    (``tab.scan_nodes``' size), refined by a parabola; N follows the sub-ROI's
    background-corrected sum. Updates ``p[D]`` (and N when it is fitted)."""
    scan_d = opts.scan_d
    ns = scan_d.shape[0]
    lo = roi.bounds[LO]
    hi = roi.bounds[HI]
    trial = s.trial
    lscan = s.lscan
    nscan = s.nscan
    z, v = roi.z, roi.v
    r = z.shape[0]
    rs = tab.scan_nodes.loc.shape[0]
    c0 = (r - rs) // 2
    zs = z[c0:c0 + rs, c0:c0 + rs]
    vs = v[c0:c0 + rs, c0:c0 + rs]
    psf_s = s.psf[:rs, :rs]
    mu_s = s.mu[:rs, :rs]
    sub = 0.0
    for i in range(rs):
        for j in range(rs):
            sub += zs[i, j] - vs[i, j] - p[BACKGROUND]
    best = -1
    lbest = -math.inf
    lscan[:] = -math.inf
    for si in range(ns):
        trial[D] = scan_d[si]
        # (the banks summed per node, on their defocus B-spline stored per scan point:
        # the scan visits every defocus once, on a small sub-ROI, where combining whole
        # planes per ROI would cost more than it saves)
        if _scan_model(trial, si, roi.banks, roi.wts, tab, opts, s, psf_s) != OK:
            continue
        if opts.roi_norm:
            trial[PHOTONS] = max(sub, 1.0)
        elif opts.n_in_scan:
            trial[PHOTONS] = max(sub, 1.0) / max(psf_s.sum(), 1e-12)
        nscan[si] = trial[PHOTONS]
        _expected(trial, psf_s, vs, mu_s)
        lscan[si] = _loglik(zs, mu_s, s.lx, s.ly, s.le)
        if lscan[si] > lbest:
            lbest = lscan[si]
            best = si
    if best >= 0:
        if opts.n_in_scan:
            p[PHOTONS] = nscan[best]
        p[D] = _scan_refine(scan_d, lscan, best, lo[D], hi[D])
    p[D] = max(lo[D], min(hi[D], p[D]))


@njit(**NO_REFCOUNT_JIT)
def _scan_refine(scan_d, lscan, best, lo, hi):
    """The scan's defocus: its best point ``best`` of the log-likelihoods ``lscan`` at
    ``scan_d``, moved to the vertex of the parabola through it and its neighbours (at
    most half a step), within [lo, hi]."""
    ns = scan_d.shape[0]
    d = scan_d[best]
    if (0 < best < ns - 1 and math.isfinite(lscan[best - 1])
            and math.isfinite(lscan[best + 1])):
        den = lscan[best - 1] - 2.0 * lscan[best] + lscan[best + 1]
        if den < 0.0:
            h = 0.5 * (scan_d[best + 1] - scan_d[best - 1])
            shift = 0.5 * h * (lscan[best - 1] - lscan[best + 1]) / den
            d = scan_d[best] + max(-h, min(h, shift))
    return max(lo, min(hi, d))


@njit(**NO_REFCOUNT_JIT)
def _copy(dst, src):
    """dst[:] = src for 1-D arrays of one size (a slice copy would need reference
    counting)."""
    for t in range(dst.shape[0]):
        dst[t] = src[t]


@njit(**NO_REFCOUNT_JIT)
def _sym3_eig(a, vals, vecs):
    """Eigenvalues (descending) into ``vals`` (3,) and unit eigenvectors into the columns
    of ``vecs`` (3, 3) of the symmetric (3, 3) ``a`` (overwritten), by cyclic Jacobi
    rotations (converges quadratically; 3 x 3 needs a handful of sweeps)."""
    for i in range(3):
        for j in range(3):
            vecs[i, j] = 1.0 if i == j else 0.0
    for _sweep in range(30):
        off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
        diag = a[0, 0] * a[0, 0] + a[1, 1] * a[1, 1] + a[2, 2] * a[2, 2]
        if not (off > 1e-32 * diag):
            break
        for pq in range(3):
            ip = 0 if pq < 2 else 1
            iq = 1 if pq == 0 else 2
            apq = a[ip, iq]
            if apq == 0.0:
                continue
            h = (a[iq, iq] - a[ip, ip]) / (2.0 * apq)
            t = 1.0 / (abs(h) + math.sqrt(h * h + 1.0))
            if h < 0.0:
                t = -t
            c = 1.0 / math.sqrt(t * t + 1.0)
            sn = t * c
            a[ip, ip] -= t * apq
            a[iq, iq] += t * apq
            a[ip, iq] = 0.0
            a[iq, ip] = 0.0
            ir = 3 - ip - iq
            arp = a[ir, ip]
            arq = a[ir, iq]
            a[ir, ip] = a[ip, ir] = c * arp - sn * arq
            a[ir, iq] = a[iq, ir] = sn * arp + c * arq
            for r in range(3):
                vrp = vecs[r, ip]
                vrq = vecs[r, iq]
                vecs[r, ip] = c * vrp - sn * vrq
                vecs[r, iq] = sn * vrp + c * vrq
    # sort descending (the columns with them)
    for i in range(3):
        vals[i] = a[i, i]
    for i in range(2):
        for j in range(2 - i):
            if vals[j] < vals[j + 1]:
                vals[j], vals[j + 1] = vals[j + 1], vals[j]
                for r in range(3):
                    vecs[r, j], vecs[r, j + 1] = vecs[r, j + 1], vecs[r, j]


@njit(**NO_REFCOUNT_JIT)
def _axis_angles(vecs, col):
    """(θ, φ) of the unit vector in column ``col`` of ``vecs``, with μz >= 0 (μ ≡ −μ):
    θ in [0, π/2], φ in [0, 2π)."""
    x, y, z = vecs[0, col], vecs[1, col], vecs[2, col]
    if z < 0.0:
        x, y, z = -x, -y, -z
    nrm = math.sqrt(x * x + y * y + z * z)
    theta = math.acos(min(1.0, z / nrm)) if nrm > 0.0 else 0.0
    phi = math.atan2(y, x)
    if phi < 0.0:
        phi += 2.0 * math.pi
    return theta, phi


@njit(**NO_REFCOUNT_JIT)
def _moments_to_start(c, P, gamma_free, s, row):
    """The start orientation from the six bank amplitudes ``c`` (6,) of a linear solve:
    ``c = N (Mxx, Myy, Mzz, 2Mxy, 2Mxz, 2Myz) / tr(PM)``. The principal axis of M gives θ,
    φ; γ (if fitted) = (λ1 − (λ2 + λ3)/2) / tr M in [0, 1]; N follows. Writes (θ, φ, γ, N,
    λ2/λ1, θ2, φ2 of the second axis) into ``row`` (7,); N <= 0 when M has no positive
    axis."""
    m = s.m3
    m[0, 0], m[1, 1], m[2, 2] = c[0], c[1], c[2]
    m[0, 1] = m[1, 0] = 0.5 * c[3]
    m[0, 2] = m[2, 0] = 0.5 * c[4]
    m[1, 2] = m[2, 1] = 0.5 * c[5]
    vals, vecs = s.l3, s.v3
    _sym3_eig(m, vals, vecs)
    theta, phi = _axis_angles(vecs, 0)
    theta2, phi2 = _axis_angles(vecs, 1)
    l1 = vals[0]
    tr = vals[0] + vals[1] + vals[2]
    gamma = 1.0
    if gamma_free:
        gamma = (l1 - 0.5 * (vals[1] + vals[2])) / tr if tr > 0.0 else 1.0
        gamma = max(0.0, min(1.0, gamma))
    # tr(P M) with M = γ μμᵀ + (1 − γ) I/3, μ the principal axis
    q = 0.0
    for i in range(3):
        for j in range(3):
            q += vecs[i, 0] * P[i, j] * vecs[j, 0]
    trp = P[0, 0] + P[1, 1] + P[2, 2]
    if gamma_free:
        n = tr * (gamma * q + (1.0 - gamma) * trp / 3.0)
    else:
        n = l1 * q
    row[0], row[1], row[2], row[3] = theta, phi, gamma, n
    row[4] = max(vals[1], 0.0) / l1 if l1 > 0.0 else 1.0
    row[5], row[6] = theta2, phi2


@njit(**NO_REFCOUNT_JIT)
def _bank_images(p, banks, tab, s, si):
    """Each of the six banks' image of the whole ROI at p's x, y on the scan's defocus
    plane ``si`` (:func:`spline.plane_eval`) into rows 0–5 of ``s.bimg`` (9, R·R), pixels
    flat. Returns OK or OUTSIDE."""
    r = tab.nodes.loc.shape[0]
    tu, tv = _lateral(p, tab.geom, r)
    for b in range(6):
        s.bank1[0] = banks[b]
        if plane_eval(tab.scan_planes, si, s.bank1, s.wt1, tu, tv, tab.nodes, s.ev,
                      s.kout) != OK:
            return OUTSIDE
        for i in range(r):
            for j in range(r):
                s.bimg[b, i * r + j] = s.kout[0, i, j]
    return OK


@njit(**NO_REFCOUNT_JIT)
def _moment_solve(z, v, tab, opts, s, row):
    """The moment solve on the bank images ``s.bimg``: weighted least squares (weights
    1/max(z, 1)) of z − v = Σ_b c_b B_b + bg over the ROI, c the six bank amplitudes
    (:func:`_moments_to_start`) and bg free; ``row`` (8,) receives θ, φ, γ, N, λ2/λ1, θ2,
    φ2 and bg. Returns the log-likelihood (without ln z!) of the model of that
    orientation (γ, N, bg), −inf when the solve has no positive axis; ``s.psf`` holds
    its PSF, ``s.mu`` its expected counts. The normal equations are sums over pixels of
    products of ``s.bimg``'s rows (6 the weights, 7 the data, 8 ones), in
    :func:`_lane_dot`'s fixed order."""
    r = z.shape[0]
    n = r * r
    a = s.a[:7, :7]
    work = s.work[:7, :7]
    rhs = s.rhs[:7]
    sol = s.step[:7]
    m = s.bimg
    for i in range(r):
        for j in range(r):
            t = i * r + j
            m[6, t] = 1.0 / max(z[i, j], 1.0)
            m[7, t] = z[i, j] - v[i, j]
            m[8, t] = 1.0
    for ia in range(7):
        ra = ia if ia < 6 else 8
        rhs[ia] = _lane_dot(m, ra, 7, 6, n)
        for ib in range(ia + 1):
            acc = _lane_dot(m, ra, ib if ib < 6 else 8, 6, n)
            a[ia, ib] = acc
            a[ib, ia] = acc
    if not _cholesky_solve(a, rhs, sol, work):
        return -math.inf
    _moments_to_start(sol, tab.P, opts.free[GAMMA], s, row)
    row[7] = max(sol[6], 0.0)
    if not (row[3] > 0.0):
        return -math.inf
    basis_bank_weights(row[0], row[1], max(row[2], GAMMA_START_MIN) if opts.free[GAMMA]
                       else 1.0, tab.P, s.wbuf)
    psf = s.psf
    w0, w1, w2, w3, w4, w5 = (s.wbuf[0, 0], s.wbuf[0, 1], s.wbuf[0, 2], s.wbuf[0, 3],
                              s.wbuf[0, 4], s.wbuf[0, 5])
    for i in range(r):
        for j in range(r):
            t = i * r + j
            psf[i, j] = (w0 * m[0, t] + w1 * m[1, t] + w2 * m[2, t] + w3 * m[3, t]
                         + w4 * m[4, t] + w5 * m[5, t])
    trial = s.trial
    trial[PHOTONS] = max(row[3], 1.0)
    trial[BACKGROUND] = row[7]
    _expected(trial, psf, v, s.mu)
    return _loglik(z, s.mu, s.lx, s.ly, s.le)


@njit(**NO_REFCOUNT_JIT)
def _take_moments(p, row, opts, s):
    """θ, φ (γ when fitted), N and bg of a moment solve's ``row`` into p; the second
    axis and λ2/λ1 into ``s.alt``."""
    p[THETA], p[PHI] = row[0], row[1]
    if opts.free[GAMMA]:
        p[GAMMA] = max(row[2], GAMMA_START_MIN)
    p[PHOTONS] = max(row[3], 1.0)
    if opts.estimate_bg:
        p[BACKGROUND] = row[7]
    s.alt[0], s.alt[1], s.alt[2] = row[5], row[6], row[4]


@njit(**NO_REFCOUNT_JIT)
def _moment_scan(p, roi, tab, opts, s):
    """Start of an orientation fit without a search over orientations: at each defocus
    of ``opts.scan_d`` the ROI's image is linear in the six second moments of the dipole
    (and the background), so a weighted linear solve gives them (:func:`_moment_solve`),
    the principal axis of the moment tensor the orientation and its eigenvalue the
    photons (:func:`_moments_to_start`). The defocus whose model of that orientation has
    the best likelihood wins (refined by a parabola). Updates d, θ, φ, N, bg (and γ when
    fitted) of ``p``; ``s.alt`` receives the second axis (θ2, φ2) and λ2/λ1 (0 when the
    scan found nothing)."""
    scan_d = opts.scan_d
    ns = scan_d.shape[0]
    lo = roi.bounds[LO]
    hi = roi.bounds[HI]
    lscan = s.lscan
    best = -1
    lbest = -math.inf
    s.alt[2] = 0.0
    for si in range(ns):
        lscan[si] = -math.inf
        if _bank_images(p, roi.banks, tab, s, si) != OK:
            continue
        lscan[si] = _moment_solve(roi.z, roi.v, tab, opts, s, s.oscan[si])
        if lscan[si] > lbest:
            lbest = lscan[si]
            best = si
    if best < 0:
        return
    _take_moments(p, s.oscan[best], opts, s)
    p[D] = _scan_refine(scan_d, lscan, best, lo[D], hi[D])


@njit(**NO_REFCOUNT_JIT)
def _fit_from(p, roi, tab, opts, s, idx, crb_out, fixed_first):
    """The Levenberg-Marquardt fit from the start ``p`` (updated in place), its CRB into
    ``crb_out`` (8,); returns (status, iterations, log-likelihood without ln z!, whether
    the scratch holds the model at p: False when the model could not be evaluated).

    A fit from the scan's start can fail on a stationary point without information
    (d = 0 of a PSF symmetric in defocus: no astigmatism); it is retried once, half a
    scan step away. An orientation fit first fits position, defocus, N and bg with the
    orientation held at its start for at most :data:`HELD_ITER` iterations
    (:func:`_held_stage`): from a rough start, a joint step in θ, φ can be wild (the PSF's
    orientation and position derivatives are strongly correlated off the optimum).
    ``fixed_first``: a mobility fit converges with γ held at its start before γ is
    released.
    """
    k = idx.shape[0]
    hi = roi.bounds[HI]
    ns = opts.scan_d.shape[0]
    z = roi.z
    _copy(s.p0, p)
    it = 0
    status = FAILED
    lcur = -math.inf
    for attempt in range(2):
        if attempt == 1:
            _copy(p, s.p0)
            h = 0.5 * (opts.scan_d[1] - opts.scan_d[0])
            p[D] = p[D] + h if p[D] + h <= hi[D] else p[D] - h
        done = 0
        if opts.orient_free:
            kpos = 0
            for r in range(k):
                if idx[r] < THETA:
                    kpos += 1
            st, done = _held_stage(p, roi, tab, opts, s, idx[:kpos],
                                   min(HELD_ITER, opts.max_iter))
            if st != OK:
                return st, it + done, lcur, False
        if _refresh(p, roi, tab, opts, s) != OK:
            return HIT_BOUND, it + done, lcur, False
        lcur = _loglik(z, s.mu, s.lx, s.ly, s.le)
        if not math.isfinite(lcur):
            return FAILED, it + done, lcur, False
        if opts.free[GAMMA] and fixed_first:
            at_p = _lm(p, lcur, idx[:k - 1], max(opts.max_iter - done, 1), roi, tab, opts, s)
            done += int(s.info2[INFO_ITERATIONS])
            if not at_p:
                _refresh(p, roi, tab, opts, s)
            lcur = s.info2[INFO_LOGLIK]
        at_p = _lm(p, lcur, idx, max(opts.max_iter - done, 1), roi, tab, opts, s)
        status = int(s.info2[INFO_STATUS])
        lcur = s.info2[INFO_LOGLIK]
        it += done + int(s.info2[INFO_ITERATIONS])
        # Model and CRB at the final estimate: the model re-evaluated only if the scratch
        # holds a rejected trial; the Fisher matrix is the one _lm computed at p (every
        # exit of its loop follows the score and Fisher at the current p).
        if not at_p:
            _refresh(p, roi, tab, opts, s)
        crb_out[:] = 0.0
        if _crb(s.fisher[:k, :k], s.sd[:k], s.work[:k, :k], s.e[:k], s.col[:k]):
            for r in range(k):
                crb_out[idx[r]] = s.sd[r]
        else:  # no CRB at the estimate: the fit is not usable, whatever the loop said
            status = FAILED
        if status != FAILED or ns < 2:
            break
    return status, it, lcur, True


@njit(**NO_REFCOUNT_JIT)
def _held_stage(p, roi, tab, opts, s, idx_pos, max_iter):
    """x, y, d, N, bg (``idx_pos``) fitted with the orientation held at p's, on the ROI's
    banks combined with the held weights (one bank to evaluate instead of six with their
    orientation derivatives). Returns (OK, HIT_BOUND or FAILED, iterations); on OK,
    ``s.info2`` holds the stage's log-likelihood."""
    basis_bank_weights(p[THETA], p[PHI], p[GAMMA], tab.P, s.wbuf)
    for b in range(s.wheld.shape[1]):
        s.wheld[0, b] = s.wbuf[0, b]
    s.comb_ok[:] = False
    held = FitOptions(opts.free, False, opts.roi_norm, opts.n_in_scan, opts.estimate_bg,
                      opts.n_fixed, opts.scan_d, opts.max_iter, opts.gof_table, opts.gof_grid,
                      opts.moment_start, opts.alt_ratio)
    roi_h = RoiData(roi.z, roi.v, roi.banks, s.wheld, roi.start, roi.bounds)
    if _refresh(p, roi_h, tab, held, s) != OK:
        return HIT_BOUND, 0
    lcur = _loglik(roi.z, s.mu, s.lx, s.ly, s.le)
    if not math.isfinite(lcur):
        return FAILED, 0
    _lm(p, lcur, idx_pos, max_iter, roi_h, tab, held, s)
    return OK, int(s.info2[INFO_ITERATIONS])


@njit(**NO_REFCOUNT_JIT)
def _fit_again(p, roi, tab, opts, s, idx, out, first, theta, phi, fixed_first):
    """A second fit from ``s.pstart`` with the orientation (θ, φ); ``first`` = (status,
    iterations, log-likelihood, evaluated) of the fit now in p and ``out.crb``. The better
    likelihood of the two stays in p, ``out.crb`` and the scratch; with both usable, the
    margin and the angle between their axes go to the info columns. Returns the kept
    fit's (status, iterations of both, log-likelihood, evaluated)."""
    status, it, lcur, ok = first
    info = out.info
    _copy(s.pbest, p)
    _copy(s.cbest, out.crb)
    _copy(p, s.pstart)
    p[THETA], p[PHI] = theta, phi
    status2, it2, lcur2, ok2 = _fit_from(p, roi, tab, opts, s, idx, out.crb, fixed_first)
    use1 = ok and status != FAILED
    use2 = ok2 and status2 != FAILED
    if use1 and use2 and not fixed_first:
        info[INFO_ALT_ANGLE] = _axis_angle(p[THETA], p[PHI], s.pbest[THETA], s.pbest[PHI])
        info[INFO_ALT_MARGIN] = abs(lcur2 - lcur)
    if use2 and (not use1 or lcur2 > lcur):
        return status2, it + it2, lcur2, ok2
    _copy(p, s.pbest)
    _copy(out.crb, s.cbest)
    if ok:
        _refresh(p, roi, tab, opts, s)
    return status, it + it2, lcur, ok


@njit(**NO_REFCOUNT_JIT)
def _axis_angle(t1, p1, t2, p2):
    """Angle between the dipole axes (θ1, φ1) and (θ2, φ2), rad in [0, π/2] (μ ≡ −μ)."""
    c = (math.sin(t1) * math.sin(t2) * math.cos(p1 - p2) + math.cos(t1) * math.cos(t2))
    return math.acos(min(1.0, abs(c)))


@njit(**NO_REFCOUNT_JIT)
def fit_one(roi, tab, opts, s, out):
    """Fit one ROI; results into the row views ``out`` (params (8,), crb (8,), info
    (N_INFO,)).

    Parameters
    ----------
    roi : RoiData
        ``z`` (R, R) data plus the camera term v, photons (all >= 0); ``v`` (R, R) the
        camera term (zeros without a camera); ``banks`` (k,), ``wts`` (1, k) the fixed
        bank weights; ``start`` (8,): start values of d (replaced by the scan when
        ``opts.scan_d`` is not empty), of bg (unless ``opts.estimate_bg``), of N (if
        ``opts.n_fixed``), the orientation and γ (replaced by the moment start when
        ``opts.moment_start``; x, y start at the background-corrected centroid, N at the
        background-corrected sum); ``bounds`` (2, 8).
    tab : TableView
    opts : FitOptions
    s : FitScratch
    out : FitOutput of row views
    """
    free = opts.free
    idx_all = s.idx
    k = 0
    for q in range(N_PARAMS):
        if free[q]:
            idx_all[k] = q
            k += 1
    idx = idx_all[:k]
    ns = opts.scan_d.shape[0]
    lo = roi.bounds[LO]
    hi = roi.bounds[HI]
    p = s.p
    trial = s.trial
    z = roi.z
    s.held[:] = False
    s.comb_ok[:] = False  # the combined bank belongs to this ROI's weights
    _copy(p, roi.start)
    signal = _start_values(roi, opts, tab.geom[G_PIXEL], p)
    info = out.info
    info[INFO_ALT_MARGIN] = math.inf
    info[INFO_ALT_ANGLE] = 0.0
    info[INFO_EIG_RATIO] = 0.0
    if not (signal > 0.0):  # no signal above the background: nothing to fit
        out.params[:] = 0.0
        out.crb[:] = 0.0
        out.info[INFO_LOGLIK] = 0.0
        out.info[INFO_ITERATIONS] = 0.0
        out.info[INFO_STATUS] = BAD_INPUT
        return
    _copy(trial, p)
    two = False
    if ns > 0:
        if opts.moment_start:
            _moment_scan(p, roi, tab, opts, s)
            info[INFO_EIG_RATIO] = s.alt[2]
            two = s.alt[2] > opts.alt_ratio
        else:
            _scan_defocus(p, roi, tab, opts, s)
        _copy(trial, p)  # the scan changed N and d of the trial vector
    p_out = out.params
    _copy(s.pstart, p)
    status, it, lcur, ok = _fit_from(p, roi, tab, opts, s, idx, out.crb, free[GAMMA])
    if two:  # the second axis of the moment tensor as a second start; the better wins
        status, it, lcur, ok = _fit_again(p, roi, tab, opts, s, idx, out, (status, it, lcur, ok),
                                          s.alt[0], s.alt[1], free[GAMMA])
    if free[GAMMA] and (status == FAILED or not ok or p[GAMMA] < GAMMA_RETRY
                        or p[GAMMA] >= roi.bounds[HI, GAMMA]):
        # Two ways to γ, the better likelihood wins: from the fixed dipole's optimum
        # alone, 45°-cone fits kept a γ biased by 2 CRB; fitted jointly from the moment
        # start alone, 1 % of the pipeline's fixed dipoles ran to γ ~ 0, where the axis
        # has no information, 100 nm off. Retried where γ is below GAMMA_RETRY or on its
        # bound: the same estimates as retrying every fit (measured), at 1.1x its speed.
        status, it, lcur, ok = _fit_again(p, roi, tab, opts, s, idx, out, (status, it, lcur, ok),
                                          s.pstart[THETA], s.pstart[PHI], False)
    if not ok:  # the model could not be evaluated at the estimate
        info[INFO_STATUS] = status
        _copy(p_out, p)
        return
    ll = 0.0
    dev = 0.0
    dev_mean = 0.0
    dev_var = 0.0
    mu = s.mu
    r = z.shape[0]
    n = r * r
    lx, ly, le = s.lx[:n], s.ly[:n], s.le[:n]
    for i in range(r):
        for j in range(r):
            lx[i * r + j] = mu[i, j]
    mu_logs = _log_many(lx, ly, le)  # ln μ into ly
    for i in range(r):
        for j in range(r):
            lx[i * r + j] = z[i, j] if z[i, j] > 0.0 else 1.0
    z_logs = _log_many(lx, lx, le)  # ln z (0 where z = 0, unused there) in place
    for i in range(r):
        for j in range(r):
            m = mu[i, j]
            zij = z[i, j]
            lm = ly[i * r + j] if mu_logs else math.log(m)
            lz = lx[i * r + j] if z_logs else (math.log(zij) if zij > 0.0 else 0.0)
            ll += zij * lm - m - math.lgamma(zij + 1.0)
            dev += 2.0 * ((zij * (lz - lm) if zij > 0.0 else 0.0) - (zij - m))
            mean, var = _deviance_moments(m, lm, opts.gof_table, opts.gof_grid)
            dev_mean += mean
            dev_var += var
    if status != FAILED:
        for q in (X, Y, D):
            if free[q] and (p[q] <= lo[q] + 1e-9 * (1.0 + abs(lo[q]))
                            or p[q] >= hi[q] - 1e-9 * (1.0 + abs(hi[q]))):
                status = HIT_BOUND
        if free[PHOTONS] and p[PHOTONS] <= lo[PHOTONS] * (1.0 + 1e-9):
            status = HIT_BOUND
    _copy(p_out, p)
    info[INFO_LOGLIK] = ll
    info[INFO_ITERATIONS] = it
    info[INFO_STATUS] = status
    info[INFO_DEVIANCE] = dev
    info[INFO_DEV_MEAN] = dev_mean
    info[INFO_DEV_VAR] = dev_var


@njit(**NO_REFCOUNT_JIT)
def _fit_row(batch, i, tab, opts, s, row):
    """ROI ``i`` of ``batch`` into the row views ``row`` (slice assignments live here, not
    in the parallel loop's body, where numba 0.68 miscompiles them)."""
    if batch.bad[i]:
        _copy(row.params, batch.start[i])
        row.crb[:] = 0.0
        row.info[INFO_LOGLIK] = 0.0
        row.info[INFO_ITERATIONS] = 0.0
        row.info[INFO_STATUS] = BAD_INPUT
        return
    # The ROI is copied into the thread's own (aligned) arrays, so that vectorised loops
    # see the same alignment whatever the ROI's position in its batch (with the sums'
    # order fixed too, _flags.FASTMATH, a ROI's result depends on nothing else).
    n = s.z.size
    _copy(s.z.reshape(n), batch.z[i].reshape(n))
    _copy(s.v.reshape(n), batch.v[i if batch.v.shape[0] > 1 else 0].reshape(n))
    fit_one(RoiData(s.z, s.v, batch.banks[i], batch.wts[i], batch.start[i], batch.bounds[i]),
            tab, opts, s, row)


@njit(**JIT)
def _comb_shape(coef, n_banks):
    """The combined-bank cache's shape: a fixed orientation over several banks, or an
    orientation fit's first stage, which holds the orientation (:func:`_fit_from`)."""
    if n_banks > 1:
        return coef.shape[1], coef.shape[2], coef.shape[3]
    return 1, 1, 1


@njit(**PARALLEL_JIT)
def fit_batch(batch, spline, nodes, scan_nodes, opts, out):
    """:func:`fit_one` for (n,) ROIs in parallel; ROI ``i`` writes only row ``i``.

    Parameters
    ----------
    batch : FitBatch
        ``z`` (n, R, R) float64; ``v`` (n, R, R) or (1, R, R) (one map shared by all
        ROIs); ``banks`` (n, k) int64; ``wts`` (n, 1, k); ``start`` (n, 7);
        ``bounds`` (n, 2, 7); ``bad`` (n,) bool, ROIs not to fit (status BAD_INPUT).
    spline : SplineTable
    nodes, scan_nodes : NodeMap of the ROI and of the scan's central sub-ROI
    opts : FitOptions
    out : FitOutput
        ``params``, ``crb`` (n, 7) and ``info`` (n, N_INFO) float64.
    """
    n = batch.z.shape[0]
    roi = batch.z.shape[1]
    k = batch.banks.shape[1]
    n_comb = 4 if opts.orient_free else batch.wts.shape[1]
    m = nodes.offs.shape[0]
    n_items = (n + CHUNK - 1) // CHUNK
    for item in prange(n_items):
        tab = TableView(spline.coef, spline.P, spline.geom, spline.scan_planes, nodes,
                        scan_nodes)
        s = fit_scratch(roi, m, k, n_comb, opts.scan_d.shape[0],
                        _comb_shape(spline.coef, k))
        for i in range(item * CHUNK, min(n, (item + 1) * CHUNK)):
            _fit_row(batch, i, tab, opts, s, FitOutput(out.params[i], out.crb[i],
                                                       out.info[i]))
