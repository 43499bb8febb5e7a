"""Orientation -> bank weights for the two table layouts, with θ and φ derivatives.

Dipole basis (docs/physics.md §6): ``PSF = Σ_b w_b(μ) B_b / (μᵀPμ)`` with
``w = (μx², μy², μz², 2μxμy, 2μxμz, 2μyμz)``; exact and closed-form. A partially mobile
emitter's second-moment tensor M weights the same banks by ``c(M) / tr(PM)``.

Orientation grid: Catmull-Rom (cubic, interpolating) weights over the 4 × 4 nearest
(θ, φ) nodes, periodic in φ; beyond the θ range [0, π/2] the nodes are mirrored with
PSF(−θ, φ) = PSF(θ, φ + π) and PSF(π/2 + α, φ) = PSF(π/2 − α, φ + π).
"""

import math

import numpy as np
from numba import njit

from ._flags import JIT

TWO_PI = 2.0 * math.pi


@njit(**JIT)
def basis_bank_weights(theta, phi, gamma, P, out):
    """Bank weights of the dipole basis and their θ, φ (and γ) derivatives.

    The second-moment tensor ``M = γ μμᵀ + (1 − γ) I/3`` (γ = 1 a fixed dipole, 0 a
    freely rotating one) weights the six banks by ``c(M) / tr(PM)`` with
    ``c(M) = (Mxx, Myy, Mzz, 2Mxy, 2Mxz, 2Myz)``; at γ = 1 these are the fixed dipole's
    ``w(μ) / μᵀPμ`` bit for bit.

    Parameters
    ----------
    theta, phi : float, rad
    gamma : float, in [0, 1]
    P : (3, 3) float64, pupil-power matrix
    out : (3, 6) or (4, 6) float64
        Row 0 the weights, rows 1 and 2 their θ and φ derivatives, row 3 (if present)
        the γ derivative.
    """
    st = math.sin(theta)
    ct = math.cos(theta)
    sp = math.sin(phi)
    cp = math.cos(phi)
    mu = (st * cp, st * sp, ct)
    dmu_t = (ct * cp, ct * sp, -st)
    dmu_p = (-st * sp, st * cp, 0.0)
    q = 0.0
    for a in range(3):
        for b in range(3):
            q += mu[a] * P[a, b] * mu[b]
    iso = (1.0 - gamma) / 3.0  # the isotropic part's weight of each diagonal bank
    trp = P[0, 0] + P[1, 1] + P[2, 2]
    qm = gamma * q + iso * trp  # tr(PM)
    w = (mu[0] * mu[0], mu[1] * mu[1], mu[2] * mu[2],
         2.0 * mu[0] * mu[1], 2.0 * mu[0] * mu[2], 2.0 * mu[1] * mu[2])
    c = (gamma * w[0] + iso, gamma * w[1] + iso, gamma * w[2] + iso,
         gamma * w[3], gamma * w[4], gamma * w[5])
    for b in range(6):
        out[0, b] = c[b] / qm
    for r in range(2):
        dm = dmu_t if r == 0 else dmu_p
        dq = 0.0
        for a in range(3):
            for b in range(3):
                dq += 2.0 * mu[a] * P[a, b] * dm[b]
        dw = (2.0 * mu[0] * dm[0], 2.0 * mu[1] * dm[1], 2.0 * mu[2] * dm[2],
              2.0 * (dm[0] * mu[1] + mu[0] * dm[1]),
              2.0 * (dm[0] * mu[2] + mu[0] * dm[2]),
              2.0 * (dm[1] * mu[2] + mu[1] * dm[2]))
        for b in range(6):
            out[1 + r, b] = gamma * dw[b] / qm - c[b] * (gamma * dq) / (qm * qm)
    if out.shape[0] > 3:
        dqm = q - trp / 3.0
        for b in range(6):
            dc = w[b] - (1.0 / 3.0 if b < 3 else 0.0)
            out[3, b] = dc / qm - c[b] * dqm / (qm * qm)


@njit(**JIT)
def catmull_rom(f, w, dw):
    """Catmull-Rom weights of nodes i-1 … i+2 at fraction ``f`` in [0, 1], and d/df."""
    f2 = f * f
    f3 = f2 * f
    w[0] = 0.5 * (-f3 + 2.0 * f2 - f)
    w[1] = 0.5 * (3.0 * f3 - 5.0 * f2 + 2.0)
    w[2] = 0.5 * (-3.0 * f3 + 4.0 * f2 + f)
    w[3] = 0.5 * (f3 - f2)
    dw[0] = 0.5 * (-3.0 * f2 + 4.0 * f - 1.0)
    dw[1] = 0.5 * (9.0 * f2 - 10.0 * f)
    dw[2] = 0.5 * (-9.0 * f2 + 8.0 * f + 1.0)
    dw[3] = 0.5 * (3.0 * f2 - 2.0 * f)


@njit(**JIT)
def canonical_orientation(theta, phi):
    """Map (θ, φ) to θ in [0, π/2], φ in [0, 2π) with the same PSF.

    Returns
    -------
    theta, phi : float
    sign : float
        ±1, the factor of dPSF/dθ between the two (dφ is unchanged).
    """
    t = theta % TWO_PI
    p = phi
    sign = 1.0
    if t > math.pi:  # μ(2π − θ, φ) = μ(θ, φ + π)
        t = TWO_PI - t
        p += math.pi
        sign = -sign
    if t > 0.5 * math.pi:  # μ(π − θ, φ + π) = −μ(θ, φ)
        t = math.pi - t
        p += math.pi
        sign = -sign
    return t, p % TWO_PI, sign


@njit(**JIT)
def grid_bank_weights(theta, phi, dtheta, dphi, n_theta, n_phi, banks, out):
    """Banks and Catmull-Rom weights of one orientation on the (θ, φ) grid.

    Node ``(i, j)`` is θ = i·dtheta (i < n_theta, the last at π/2), φ = j·dphi
    (j < n_phi, ``n_phi`` even); bank index ``i*n_phi + j``.

    Non-finite θ or φ give bank index −1 (which :func:`roi_eval` reports as OUTSIDE).

    Parameters
    ----------
    banks : (16,) int64, output
    out : (3, 16) float64, output
        Row 0 the weights, rows 1 and 2 their θ and φ derivatives (per rad).
    """
    if not (math.isfinite(theta) and math.isfinite(phi)):
        banks[:] = -1  # no bank: roi_eval reports OUTSIDE
        out[:] = 0.0
        return
    t, p, sign = canonical_orientation(theta, phi)
    x = t / dtheta
    i = min(int(math.floor(x)), n_theta - 2)
    f = x - i
    y = p / dphi
    j = int(math.floor(y)) % n_phi
    g = y - math.floor(y)
    wt_a = np.empty(4)
    dwt_a = np.empty(4)
    wp_a = np.empty(4)
    dwp_a = np.empty(4)
    catmull_rom(f, wt_a, dwt_a)
    catmull_rom(g, wp_a, dwp_a)
    half = n_phi // 2
    last = n_theta - 1
    for a in range(4):
        it = i - 1 + a
        shift = 0
        if it < 0:
            it = -it
            shift = half
        elif it > last:
            it = 2 * last - it
            shift = half
        for b in range(4):
            jp = (j - 1 + b + shift) % n_phi
            n = 4 * a + b
            banks[n] = it * n_phi + jp
            out[0, n] = wt_a[a] * wp_a[b]
            out[1, n] = sign * dwt_a[a] * wp_a[b] / dtheta
            out[2, n] = wt_a[a] * dwp_a[b] / dphi


@njit(**JIT)
def basis_bank_weights_batch(theta, phi, gamma, P, out):
    """:func:`basis_bank_weights` for (n,) orientations and constraints γ (n,);
    ``out`` (n, 3 or 4, 6)."""
    for i in range(theta.shape[0]):
        basis_bank_weights(theta[i], phi[i], gamma[i], P, out[i])


@njit(**JIT)
def grid_bank_weights_batch(theta, phi, dtheta, dphi, n_theta, n_phi, banks, out):
    """:func:`grid_bank_weights` for (n,) orientations; ``banks`` (n, 16), ``out`` (n, 3, 16)."""
    for i in range(theta.shape[0]):
        grid_bank_weights(theta[i], phi[i], dtheta, dphi, n_theta, n_phi, banks[i], out[i])
