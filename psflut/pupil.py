"""Pupil grid, Fresnel stack, fixed-dipole back-focal-plane fields and Zernike phase.

Implements docs/physics.md §3–§4. Everything here depends only on the optics (and on the
axial-term variant), so :class:`DirectPSF` computes it once and caches it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .optics import OpticalSystem

__all__ = ["AXIAL_TERMS", "PupilGrid", "pupil_grid", "fresnel_stack", "dipole_pupil_fields",
           "defocus_phase_per_nm", "focus_shift_per_depth",
           "noll_to_nm", "zernike_noll", "aberration_phase"]

#: ``"exact"``: the correct p-channel axial term (passes the homogeneous-medium check);
#: ``"hinterer2022"``: the published MATLAB code's term, over-weighted by n_sample.
AXIAL_TERMS = ("exact", "hinterer2022")


@dataclass(frozen=True)
class PupilGrid:
    """Square pupil grid of ``n`` samples across the pupil diameter.

    Attributes
    ----------
    k_per_nm : (n,) ndarray
        Pupil coordinate of each column (k_x) and each row (k_y), rad/nm; spacing
        ``2·k0·NA/n``.
    dk_per_nm : float
        Sample spacing, rad/nm.
    rho, azimuth : (n, n) ndarray
        Normalised pupil radius and pupil azimuth Φ (from +x towards +y), rad.
    mask : (n, n) ndarray of bool
        ``rho <= 1``.
    sin3 : (n, n) ndarray
        sin θ3 = ρ·NA/n_immersion (0 outside the pupil).
    """

    k_per_nm: np.ndarray
    dk_per_nm: float
    rho: np.ndarray
    azimuth: np.ndarray
    mask: np.ndarray
    sin3: np.ndarray


def pupil_grid(optics: OpticalSystem) -> PupilGrid:
    """The pupil sampling of ``optics`` (docs/physics.md §5: spacing 2·k0·NA/N)."""
    n = optics.pupil_samples
    k_na = optics.k0_per_nm * optics.na
    dk = 2.0 * k_na / n
    k = (np.arange(n) - (n - 1) / 2.0) * dk
    kx = k[None, :]
    ky = k[:, None]
    rho = np.hypot(kx, ky) / k_na
    mask = rho <= 1.0
    azimuth = np.arctan2(np.broadcast_to(ky, rho.shape), np.broadcast_to(kx, rho.shape))
    sin3 = np.where(mask, rho * optics.na / optics.n_immersion, 0.0)
    return PupilGrid(k, dk, rho, azimuth, mask, sin3)


def _cos_from_sin(sin: np.ndarray) -> np.ndarray:
    # Principal branch: evanescent waves get Im(cos) >= 0, i.e. decay with distance.
    return np.sqrt(1.0 - sin.astype(complex) ** 2)


def fresnel_stack(optics: OpticalSystem, sin3: np.ndarray):
    """Transmission of the stack 1 → 2 → 3 for p and s polarisation (docs/physics.md §3).

    Parameters
    ----------
    optics : OpticalSystem
    sin3 : ndarray
        sin θ3 of each ray in the immersion medium.

    Returns
    -------
    t_p, t_s : complex ndarray, shape of ``sin3``
        Amplitude transmission coefficients, each divided by cos θ1. Every Fresnel
        coefficient out of medium 1 carries a factor cos θ1, which cancels the pupil
        amplitude's 1/cos θ1 exactly; dividing it out analytically keeps the amplitude
        finite at the critical angle (cos θ1 = 0), where the quotient would be 0/0.
    cos1, sin1, cos3 : complex ndarray
        Ray angles in the sample (1) and immersion (3) media. Beyond the critical angle
        (n3 sin θ3 > n1) cos θ1 is imaginary with Im > 0: the wave decays away from the
        interface (evanescent coupling).
    """
    n1, n2, n3 = optics.n_sample, optics.n_intermediate, optics.n_immersion
    sin1 = n3 * sin3 / n1
    sin2 = n3 * sin3 / n2
    cos1, cos2, cos3 = _cos_from_sin(sin1), _cos_from_sin(sin2), _cos_from_sin(sin3)

    def two(ni, ci, nj, cj, numerator):
        # Interface i → j; ``numerator`` is ci, or 1 for the coefficient divided by ci.
        tp = 2 * ni * numerator / (ni * cj + nj * ci)
        ts = 2 * ni * numerator / (ni * ci + nj * cj)
        rp = (nj * ci - ni * cj) / (ni * cj + nj * ci)
        rs = (ni * ci - nj * cj) / (ni * ci + nj * cj)
        return tp, ts, rp, rs

    tp12, ts12, rp12, rs12 = two(n1, cos1, n2, cos2, 1.0)
    tp23, ts23, rp23, rs23 = two(n2, cos2, n3, cos3, cos2)
    phase = np.exp(1j * optics.k0_per_nm * n2 * optics.d_intermediate_nm * cos2)
    t_p = tp12 * tp23 * phase / (1 + rp12 * rp23 * phase**2)
    t_s = ts12 * ts23 * phase / (1 + rs12 * rs23 * phase**2)
    return t_p, t_s, cos1, sin1.astype(complex), cos3


def dipole_pupil_fields(optics: OpticalSystem, grid: PupilGrid,
                        axial_term: str = "exact") -> np.ndarray:
    """Pupil fields of unit dipoles along x, y and z, aberration phase included.

    Returns
    -------
    fields : (3, 2, n, n) complex ndarray
        ``fields[a, c]``: component c ∈ (E_x, E_y) of the dipole along axis
        a ∈ (x, y, z); zero outside the pupil. The field of any orientation μ is
        ``Σ_a μ_a fields[a]`` (docs/physics.md §6).
    """
    if axial_term not in AXIAL_TERMS:
        raise InputError(f"axial_term must be one of {', '.join(AXIAL_TERMS)}, "
                         f"got {axial_term!r}")
    t_p, t_s, cos1, sin1, cos3 = fresnel_stack(optics, grid.sin3)
    k0 = optics.k0_per_nm
    # A = √cos θ3 / cos θ1 · …; the 1/cos θ1 is already inside t_p, t_s (see above).
    # e^{i k1 z cos θ1} decays as exp(−k0 z √(n3² sin² θ3 − n1²)) beyond the critical angle.
    amp = (np.sqrt(cos3)
           * np.exp(1j * k0 * optics.n_sample * optics.z_dipole_nm * cos1)
           * np.exp(-1j * k0 * optics.n_immersion * optics.d_intermediate_nm * cos3))
    axial = optics.n_sample if axial_term == "hinterer2022" else 1.0
    c, s = np.cos(grid.azimuth), np.sin(grid.azimuth)
    # E_p and E_s per unit dipole component, then rotated to Cartesian (docs/physics.md §3).
    ep = amp * t_p
    es = amp * t_s
    e = np.empty((3, 2) + grid.rho.shape, complex)
    # x dipole: mu_p = cos(Phi), mu_s = -sin(Phi)
    e[0, 0] = ep * cos1 * c * c + es * s * s
    e[0, 1] = (ep * cos1 - es) * c * s
    # y dipole: mu_p = sin(Phi), mu_s = cos(Phi)
    e[1, 0] = (ep * cos1 - es) * c * s
    e[1, 1] = ep * cos1 * s * s + es * c * c
    # z dipole: E_p = -axial * A t_p sin(theta1), E_s = 0
    e[2, 0] = -axial * ep * sin1 * c
    e[2, 1] = -axial * ep * sin1 * s
    e *= np.exp(1j * aberration_phase(optics, grid)) * grid.mask
    return e


def defocus_phase_per_nm(optics: OpticalSystem, grid: PupilGrid) -> np.ndarray:
    """Pupil phase per nm of defocus, k0·n3·(cos θ3 − mean over the pupil), rad/nm.

    Returns
    -------
    (n, n) float ndarray, zero outside the pupil.
    """
    cos3 = np.sqrt(1.0 - grid.sin3**2)
    mean = cos3[grid.mask].mean()
    return np.where(grid.mask, optics.k0_per_nm * optics.n_immersion * (cos3 - mean), 0.0)


def focus_shift_per_depth(optics: OpticalSystem) -> float:
    """How far the best focus moves per nm of emitter depth, d nm per z_dipole nm.

    An emitter ``z`` nm deeper in the sample adds the pupil phase k0·n1·z·cos θ1 (the
    index-mismatch aberration of docs/physics.md §3). Its defocus-like part is the
    least-squares projection on the defocus phase k0·n3·(cos θ3 − mean), weighted by an
    isotropic emitter's pupil intensity over the rays that propagate in the sample
    (evanescent rays carry no depth phase, only decay); what is left is spherical
    aberration. The result is negative: a deeper emitter is in best focus at a more
    negative d (focus further into the sample). Paraxially it is −n3/n1.

    >>> round(focus_shift_per_depth(OpticalSystem()), 3)
    -0.698
    """
    grid = pupil_grid(optics)
    fields = dipole_pupil_fields(optics.replace(z_dipole_nm=0.0, zernike={}), grid)
    weight = (np.abs(fields) ** 2).sum(axis=(0, 1))
    sin1 = grid.sin3 * optics.n_immersion / optics.n_sample
    use = grid.mask & (sin1 < 1.0)
    w = weight[use] / weight[use].sum()
    depth = optics.n_sample * np.sqrt(1.0 - sin1[use] ** 2)
    focus = optics.n_immersion * np.sqrt(1.0 - grid.sin3[use] ** 2)
    depth = depth - w @ depth
    focus = focus - w @ focus
    return float(-(w @ (depth * focus)) / (w @ (focus * focus)))


def aberration_phase(optics: OpticalSystem, grid: PupilGrid) -> np.ndarray:
    """Σ w_j Z_j(ρ, Φ) over the optics' Zernike coefficients, rad; (n, n), 0 outside."""
    w = np.zeros(grid.rho.shape)
    for j, coeff in optics.zernike.items():
        w += coeff * zernike_noll(j, grid.rho, grid.azimuth)
    return np.where(grid.mask, w, 0.0)


def noll_to_nm(j: int) -> tuple[int, int]:
    """Radial order n and signed azimuthal frequency m of Noll index ``j`` (>= 1).

    Even j carry cos(mΦ), odd j sin(mΦ) (returned as negative m); m = 0 is rotationally
    symmetric.
    """
    if j < 1:
        raise InputError(f"Noll index must be >= 1, got {j}")
    n = int((math.isqrt(8 * (j - 1) + 1) - 1) // 2)
    p = j - n * (n + 1) // 2  # position within the row, 1 .. n+1
    k = n % 2
    m = 2 * ((p + k) // 2) - k
    return n, (m if (j % 2 == 0 or m == 0) else -m)


def zernike_noll(j: int, rho: np.ndarray, azimuth: np.ndarray) -> np.ndarray:
    """RMS-normalised Zernike polynomial Z_j (Noll) on the unit disk.

    Parameters
    ----------
    j : int
        Noll index (>= 1).
    rho, azimuth : ndarray
        Normalised radius and azimuth (rad), broadcastable.

    Returns
    -------
    ndarray
        Values with unit RMS over the unit disk (e.g. Z6 = √6 ρ² cos 2Φ).
    """
    n, m = noll_to_nm(j)
    ma = abs(m)
    radial = np.zeros(np.broadcast(rho, azimuth).shape)
    for s in range((n - ma) // 2 + 1):
        coef = ((-1) ** s * math.factorial(n - s)
                / (math.factorial(s) * math.factorial((n + ma) // 2 - s)
                   * math.factorial((n - ma) // 2 - s)))
        radial = radial + coef * rho ** (n - 2 * s)
    if m == 0:
        return math.sqrt(n + 1) * radial
    ang = np.cos(ma * azimuth) if m > 0 else np.sin(ma * azimuth)
    return math.sqrt(2 * (n + 1)) * radial * ang
