"""Poisson Fisher information and Cramér-Rao bounds (docs/physics.md §8).

The expected count in pixel k is ``μ_k = N · PSF_k + bg``. With ``photons_in_roi=True``
the PSF is renormalised over the ROI (the paper's convention: N counts the photons
inside the ROI). :func:`crb_direct` uses the direct model's exact derivatives,
:func:`crb_table` a table's spline derivatives; the table validation checks that they agree.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .params import PARAM_NAMES, param_indices

__all__ = ["crb_direct", "crb_table", "poisson_fisher", "crb_from_fisher", "expected_counts"]


def expected_counts(model, theta, phi, x_nm, y_nm, d_nm, photons, background, roi=17,
                    oversampling=9, photons_in_roi=False, params=None, gamma=None):
    """Expected counts and their Jacobian for one or many emitters.

    Parameters
    ----------
    model : DirectPSF or PSFTable
    theta, phi, x_nm, y_nm, d_nm, photons, background : float or (n,) array_like
        Orientation (rad), position and defocus (nm), photons N and mean background per
        pixel (photons, b²).
    roi : int
    oversampling : int or None
        Sub-samples per pixel for a DirectPSF; None for a PSFTable.
    photons_in_roi : bool
        Renormalise the PSF over the ROI.
    params : str or None
        Parameter set of :data:`psflut.params.PARAM_SETS`; None for values only.
    gamma : float or (n,) array_like, optional
        Rotational constraint of a partially mobile emitter (a PSFTable only).

    Returns
    -------
    mu : (n, roi, roi) ndarray
    jac : (n, n_params, roi, roi) ndarray or None
    """
    want = params is not None
    norm = "roi" if photons_in_roi else "plane"
    # A table integrates pixels as it was built; only the direct model takes q.
    kw = {} if oversampling is None else {"oversampling": oversampling}
    if gamma is not None:
        kw["gamma"] = gamma
    out = model.roi(np.atleast_1d(theta), phi, x_nm, y_nm, d_nm, roi=roi,
                    derivatives=want, normalize=norm, **kw)
    psf, grads = out if want else (out, None)
    n = psf.shape[0]
    photons = np.broadcast_to(np.asarray(photons, float), (n,))[:, None, None]
    background = np.broadcast_to(np.asarray(background, float), (n,))[:, None, None]
    mu = photons * psf + background
    if not want:
        return mu, None
    cols = []
    for i in param_indices(params):
        name = PARAM_NAMES[i]
        if name == "photons":
            cols.append(psf)
        elif name == "background":
            cols.append(np.ones_like(psf))
        else:
            cols.append(photons * grads[name])
    return mu, np.stack(cols, axis=1)


def poisson_fisher(jac: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """Fisher information Σ_k ∂μ_k/∂ξ_i ∂μ_k/∂ξ_j / μ_k.

    Parameters
    ----------
    jac : (n, p, ...) ndarray
    mu : (n, ...) ndarray, all > 0

    Returns
    -------
    (n, p, p) ndarray
    """
    n, p = jac.shape[:2]
    j = jac.reshape(n, p, -1)
    w = 1.0 / mu.reshape(n, -1)
    return np.einsum("npk,nqk,nk->npq", j, j, w)


def crb_from_fisher(fisher: np.ndarray) -> np.ndarray:
    """Square roots of the diagonal of the inverse Fisher matrix, (n, p).

    A parameter without any information (a zero diagonal: its derivative vanishes in
    every pixel, as d at the focus of a PSF symmetric in defocus) has an infinite bound;
    the others come from the rest of the matrix.
    """
    fisher = np.asarray(fisher, float)
    none = ~(np.diagonal(fisher, axis1=1, axis2=2) > 0)
    if not none.any():
        return np.sqrt(np.diagonal(np.linalg.inv(fisher), axis1=1, axis2=2))
    out = np.full(none.shape, np.inf)
    for i in range(fisher.shape[0]):
        keep = ~none[i]
        if keep.any():
            out[i, keep] = np.sqrt(np.diag(np.linalg.inv(fisher[i][np.ix_(keep, keep)])))
    return out


def crb_direct(model, theta, phi, x_nm, y_nm, d_nm, photons, background, roi=17,
               params="xydNb", oversampling=9, photons_in_roi=False):
    """Cramér-Rao bound from the direct model's exact derivatives.

    Parameters
    ----------
    model : DirectPSF
    theta, phi : float or (n,) array_like
        Orientation, rad.
    x_nm, y_nm, d_nm : float or (n,) array_like
        Position and defocus, nm.
    photons : float or (n,) array_like
        N, all photons collected from the emitter (or, with ``photons_in_roi``, those
        inside the ROI).
    background : float or (n,) array_like
        Mean background per pixel, photons (= b² for the paper's b). Must be >= 0.
    roi, oversampling : int
    params : str
        ``"xydNb"`` (default, as for the fitters), ``"xyd"`` (N and bg known),
        ``"xydNb+theta"``, ``"xydNb+thetaphi"`` or ``"xydNb+thetaphi+gamma"``.
    photons_in_roi : bool

    Returns
    -------
    dict
        Parameter name -> standard deviation (nm for x, y, d; photons for ``photons``;
        photons/pixel for ``background``; rad for θ, φ): floats for scalar input,
        (n,) arrays otherwise.

    Examples
    --------
    >>> from psflut import DirectPSF
    >>> from psflut.crb import crb_direct
    >>> crb = crb_direct(DirectPSF(), 1.5708, 0.785, 0, 0, -300, 5e5, 1e4, roi=17,
    ...                  oversampling=3)
    >>> bool(0.5 < crb["x"] < 1.5)
    True
    """
    if "gamma" in str(params):
        raise InputError("crb_direct is for fixed dipoles; the CRB of γ is crb_table's")
    return _crb(model, theta, phi, x_nm, y_nm, d_nm, photons, background, roi, params,
                oversampling, photons_in_roi)


def crb_table(table, theta, phi, x_nm, y_nm, d_nm, photons, background, roi=17,
              params="xydNb", photons_in_roi=False, gamma=None):
    """Cramér-Rao bound from a PSF table's spline derivatives (the fitter's own).

    Same parameters and return value as :func:`crb_direct`, with a
    :class:`psflut.PSFTable` instead of the direct model (no ``oversampling``: the table
    integrates pixels as it was built). Queries outside the table's usable range raise
    :class:`psflut.errors.InputError`. ``gamma`` (float or (n,), in [0, 1]; dipole-basis
    tables): the rotational constraint of a partially mobile emitter (default 1, a fixed
    dipole, when ``params`` fits γ: ``"xydNb+thetaphi+gamma"``).

    Examples
    --------
    >>> from psflut import build_table
    >>> from psflut.crb import crb_table
    >>> t = build_table(progress=False, roi_max_px=9, emitter_max_px=0.5,
    ...                 defocus_min_nm=-350, defocus_max_nm=-250, defocus_step_nm=25)
    >>> crb = crb_table(t, 1.5708, 0.785, 0, 0, -300, 5e5, 1e4, roi=9)
    >>> bool(0.5 < crb["x"] < 1.5)
    True
    """
    if gamma is None and "gamma" in str(params):
        gamma = 1.0
    return _crb(table, theta, phi, x_nm, y_nm, d_nm, photons, background, roi, params,
                None, photons_in_roi, gamma)


def _crb(model, theta, phi, x_nm, y_nm, d_nm, photons, background, roi, params,
         oversampling, photons_in_roi, gamma=None):
    if np.any(np.asarray(photons, float) <= 0):
        raise InputError("photons must be > 0")
    if np.any(np.asarray(background, float) < 0):
        raise InputError("background must be >= 0 (mean photons per pixel)")
    idx = param_indices(params)
    mu, jac = expected_counts(model, theta, phi, x_nm, y_nm, d_nm, photons, background,
                              roi, oversampling, photons_in_roi, params, gamma)
    if np.any(mu <= 0):
        raise InputError("expected counts must be > 0 in every pixel (raise background)")
    sd = crb_from_fisher(poisson_fisher(jac, mu))
    scalar = all(np.ndim(v) == 0 for v in (theta, phi, x_nm, y_nm, d_nm, photons,
                                           background, gamma))
    return {PARAM_NAMES[i]: (float(sd[0, k]) if scalar else sd[:, k])
            for k, i in enumerate(idx)}
