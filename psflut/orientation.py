"""Dipole orientation: unit vector, its angular derivatives and the six basis weights.

Conventions (docs/physics.md §2): μ = (sin θ cos φ, sin θ sin φ, cos θ); θ from the optical
axis, φ from +x towards +y, both in radians. The six basis images of docs/physics.md §6 are
ordered :data:`BASIS_NAMES` and combined with :func:`basis_weights`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["BASIS_NAMES", "BASIS_PAIRS", "dipole_vector", "basis_weights"]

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
