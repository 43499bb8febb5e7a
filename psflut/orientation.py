"""Dipole orientation: unit vector, its angular derivatives and the six basis weights.

Conventions (docs/physics.md §2): μ = (sin θ cos φ, sin θ sin φ, cos θ); θ from the optical
axis, φ from +x towards +y, both in radians. The six basis images of docs/physics.md §6 are
ordered :data:`BASIS_NAMES` and combined with :func:`basis_weights`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["BASIS_NAMES", "BASIS_PAIRS", "dipole_vector", "basis_weights", "moment_weights",
           "mobile_moments", "cone_gamma"]

#: Order of the six independent basis images B_ab.
BASIS_NAMES = ("xx", "yy", "zz", "xy", "xz", "yz")
#: Axis index pairs (a, b) of each basis image, same order as :data:`BASIS_NAMES`.
BASIS_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def dipole_vector(theta, phi):
    """Unit dipole vector and its derivatives in θ and φ.

    Parameters
    ----------
    theta, phi : float or (n,) array_like
        Inclination and azimuth, rad.

    Returns
    -------
    mu, dmu_dtheta, dmu_dphi : (..., 3) ndarray
    """
    theta = np.asarray(theta, float)
    phi = np.asarray(phi, float)
    st, ct, sp, cp = np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi)
    mu = np.stack(np.broadcast_arrays(st * cp, st * sp, ct), axis=-1)
    d_theta = np.stack(np.broadcast_arrays(ct * cp, ct * sp, -st), axis=-1)
    d_phi = np.stack(np.broadcast_arrays(-st * sp, st * cp, 0.0 * st), axis=-1)
    return mu, d_theta, d_phi


def basis_weights(mu):
    """Weights of the six basis images for dipole vector(s) ``mu``.

    ``I(μ) = Σ_k w_k B_k`` with w = (μx², μy², μz², 2μxμy, 2μxμz, 2μyμz): the
    off-diagonal images are stored once, so they count twice.

    Parameters
    ----------
    mu : (..., 3) array_like

    Returns
    -------
    (..., 6) ndarray
    """
    mu = np.asarray(mu, float)
    return np.stack([mu[..., a] * mu[..., b] * (1.0 if a == b else 2.0)
                     for a, b in BASIS_PAIRS], axis=-1)


def moment_weights(moments):
    """Weights of the six basis images for second-moment tensor(s) ``moments``.

    ``I(M) = Σ_k c_k B_k`` with c = (Mxx, Myy, Mzz, 2Mxy, 2Mxz, 2Myz): the images are
    linear in M, and a fixed dipole's M = μμᵀ gives :func:`basis_weights`.

    Parameters
    ----------
    moments : (..., 3, 3) array_like, symmetric

    Returns
    -------
    (..., 6) ndarray
    """
    m = np.asarray(moments, float)
    return np.stack([m[..., a, b] * (1.0 if a == b else 2.0) for a, b in BASIS_PAIRS],
                    axis=-1)


def mobile_moments(mu, gamma):
    """Second-moment tensor γ μμᵀ + (1 − γ) I/3 of a partially mobile dipole (unit trace).

    Parameters
    ----------
    mu : (..., 3) array_like, unit vectors
    gamma : float or (...) array_like, in [0, 1] (1 fixed, 0 freely rotating)

    Returns
    -------
    (..., 3, 3) ndarray
    """
    mu = np.asarray(mu, float)
    g = np.asarray(gamma, float)[..., None, None]
    return g * mu[..., :, None] * mu[..., None, :] + (1.0 - g) / 3.0 * np.eye(3)


def cone_gamma(alpha):
    """γ of a dipole that wobbles uniformly (in solid angle) within a cone of half-angle
    ``alpha`` (rad) about its mean axis: γ = cos α (1 + cos α) / 2, the order parameter
    ⟨(3 cos²β − 1)/2⟩ over the cone (β the angle from the axis)."""
    c = np.cos(np.asarray(alpha, float))
    return c * (1.0 + c) / 2.0
