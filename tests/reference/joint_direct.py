"""Slow twin of :func:`psflut.groups.fit_groups`: the joint Poisson likelihood of
emitters with known orientations over the union of their ROIs, each emitter's
direct-model PSF (:class:`psflut.DirectPSF`) on its model window around its ROI centre
and zero outside, one background shared by the group; scipy's trust region with the
exact gradient and the Fisher information as Hessian. No table, no numba."""

import numpy as np
import scipy.optimize


def _images(model, p, theta, phi, centres, window, origin, shape, oversampling):
    """μ − bg and its Jacobian (4k, h, w) over a box at ``origin`` of ``shape``."""
    h, w = shape
    half = window // 2
    k = len(centres)
    mu = np.zeros(shape)
    jac = np.zeros((4 * k, h, w))
    for i, (r, c) in enumerate(centres):
        x, y, d, n = p[4 * i:4 * i + 4]
        img, g = model.roi(theta[i], phi[i], x, y, d, roi=window, oversampling=oversampling,
                           derivatives=True)
        r0, c0 = r - half - origin[0], c - half - origin[1]
        a0, a1 = max(r0, 0), min(r0 + window, h)
        b0, b1 = max(c0, 0), min(c0 + window, w)
        sl = (slice(a0 - r0, a1 - r0), slice(b0 - c0, b1 - c0))
        mu[a0:a1, b0:b1] += n * img[sl]
        for j, key in enumerate(("x", "y", "d")):
            jac[4 * i + j, a0:a1, b0:b1] = n * g[key][sl]
        jac[4 * i + 3, a0:a1, b0:b1] = img[sl]
    return mu, jac


def fit_jointly(model, data, mask, theta, phi, centres, start, bg, window, origin,
                oversampling=3):
    """Joint ML estimate of (x, y, d, N) per emitter (x, y from its ROI centre, nm) and the
    shared bg; returns (params (k, 4), bg, crb (k, 4), crb_bg)."""
    z = data[mask]
    scales = np.array([10.0, 10.0, 20.0, 1e4] * len(centres) + [1.0])

    def evaluate(u):
        q = u * scales
        mu, jac = _images(model, q[:-1], theta, phi, centres, window, origin, data.shape,
                          oversampling)
        mu = mu[mask] + q[-1]
        jac = np.concatenate([jac[:, mask], np.ones((1, mask.sum()))]) * scales[:, None]
        return mu, jac

    def nll(u):
        mu, jac = evaluate(u)
        if np.any(mu <= 0):
            return np.inf, np.zeros(u.size)
        return np.sum(mu - z * np.log(mu)), jac @ (1.0 - z / mu)

    def fisher(u):
        mu, jac = evaluate(u)
        return (jac / mu) @ jac.T

    u0 = np.append(np.ravel(start), bg) / scales
    res = scipy.optimize.minimize(nll, u0, jac=True, hess=fisher, method="trust-exact",
                                  options={"gtol": 1e-9, "maxiter": 200})
    crb = np.sqrt(np.diag(np.linalg.inv(fisher(res.x)))) * scales
    q = res.x * scales
    k = len(centres)
    return q[:-1].reshape(k, 4), q[-1], crb[:-1].reshape(k, 4), crb[-1]
