"""Slow, obviously-correct twins of fast code (style.md habit 4).

Everything here is written straight from docs/physics.md, pixel by pixel and pupil point by
pupil point, sharing no code with psflut's model beyond the optics dataclass.
"""

import cmath
import math

import numpy as np


def _zernike6(rho, az):
    return math.sqrt(6.0) * rho**2 * math.cos(2 * az)


def pupil_field(optics, mu, rho, az, axial_term="exact"):
    """(E_x, E_y) at one pupil point for dipole vector mu, without defocus (docs/physics.md §3)."""
    n1, n2, n3 = optics.n_sample, optics.n_intermediate, optics.n_immersion
    k0 = 2 * math.pi / optics.wavelength_nm
    s3 = rho * optics.na / n3
    s1, s2 = n3 * s3 / n1, n3 * s3 / n2
    c1, c2, c3 = (cmath.sqrt(1 - s * s) for s in (s1, s2, s3))

    def coeffs(ni, ci, nj, cj):
        return (2 * ni * ci / (ni * cj + nj * ci), 2 * ni * ci / (ni * ci + nj * cj),
                (nj * ci - ni * cj) / (ni * cj + nj * ci),
                (ni * ci - nj * cj) / (ni * ci + nj * cj))

    tp12, ts12, rp12, rs12 = coeffs(n1, c1, n2, c2)
    tp23, ts23, rp23, rs23 = coeffs(n2, c2, n3, c3)
    ph = cmath.exp(1j * k0 * n2 * optics.d_intermediate_nm * c2)
    tp = tp12 * tp23 * ph / (1 + rp12 * rp23 * ph * ph)
    ts = ts12 * ts23 * ph / (1 + rs12 * rs23 * ph * ph)
    a = (cmath.sqrt(c3) / c1 * cmath.exp(1j * k0 * n1 * optics.z_dipole_nm * c1)
         * cmath.exp(-1j * k0 * n3 * optics.d_intermediate_nm * c3))
    mx, my, mz = mu
    sin_t = math.sqrt(mx * mx + my * my)
    phi = math.atan2(my, mx)
    mu_p = sin_t * math.cos(phi - az)
    mu_s = sin_t * math.sin(phi - az)
    f = n1 if axial_term == "hinterer2022" else 1.0
    ep = a * tp * (mu_p * c1 - f * mz * s1)
    es = a * ts * mu_s
    w = sum(coef * (_zernike6(rho, az) if j == 6 else 0.0) for j, coef in optics.zernike.items())
    assert set(optics.zernike) <= {6}, "the naive twin knows Z6 only"
    aberr = cmath.exp(1j * w)
    return ((math.cos(az) * ep - math.sin(az) * es) * aberr,
            (math.sin(az) * ep + math.cos(az) * es) * aberr)


def psf_roi(optics, theta, phi, x_nm, y_nm, d_nm, roi, q, axial_term="exact"):
    """Pixel-integrated PSF by explicit quadrature over pupil points and sub-samples."""
    n = optics.pupil_samples
    k0 = 2 * math.pi / optics.wavelength_nm
    dk = 2 * k0 * optics.na / n
    mu = (math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta))
    pts, fields, cos3 = [], [], []
    for j in range(n):
        for col in range(n):
            kx, ky = (col - (n - 1) / 2) * dk, (j - (n - 1) / 2) * dk
            rho = math.hypot(kx, ky) / (k0 * optics.na)
            if rho > 1:
                continue
            pts.append((kx, ky))
            fields.append(pupil_field(optics, mu, rho, math.atan2(ky, kx), axial_term))
            cos3.append(math.sqrt(1 - (rho * optics.na / optics.n_immersion) ** 2))
    pts = np.array(pts)
    fields = np.array(fields)
    cos3 = np.array(cos3)
    defocus = np.exp(1j * k0 * optics.n_immersion * d_nm * (cos3 - cos3.mean()))
    fields = fields * defocus[:, None]
    power = np.sum(np.abs(fields) ** 2)
    p = optics.pixel_size_nm
    out = np.zeros((roi, roi))
    for r in range(roi):
        for c in range(roi):
            acc = 0.0
            for sr in range(q):
                for sc in range(q):
                    y = (r - (roi - 1) / 2) * p + (sr + 0.5) * p / q - p / 2 - y_nm
                    x = (c - (roi - 1) / 2) * p + (sc + 0.5) * p / q - p / 2 - x_nm
                    ph = np.exp(-1j * (pts[:, 0] * x + pts[:, 1] * y))
                    e = ph @ fields
                    acc += abs(e[0]) ** 2 + abs(e[1]) ** 2
            # density = |E|^2 / (L^2 * power), L = 2 pi / dk; pixel = area * mean density
            out[r, c] = acc / (q * q) * (p * dk / (2 * math.pi)) ** 2 / power
    return out


def fisher_finite_difference(func, params, steps):
    """Poisson Fisher matrix from central finite differences of ``func(params) -> mu``."""
    params = np.asarray(params, float)
    mu = func(params)
    grads = []
    for i, h in enumerate(steps):
        up, dn = params.copy(), params.copy()
        up[i] += h
        dn[i] -= h
        grads.append(((func(up) - func(dn)) / (2 * h)).ravel())
    g = np.array(grads)
    return (g / mu.ravel()) @ g.T
