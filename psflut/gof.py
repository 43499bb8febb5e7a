"""Goodness of fit: the Poisson deviance of a fit and its p-value.

The deviance of a ROI is the log-likelihood ratio of the fitted model against the
saturated model (every pixel its own mean), D = 2 Σ_k [z_k ln(z_k/μ_k) − (z_k − μ_k)],
with z ln z = 0 at z = 0; with a camera both z and μ carry the read-noise term of the
Poisson approximation. Under the fitted model, for large counts, D is χ² with
(pixels − fitted parameters) degrees of freedom. At the counts of real ROIs (a few
photons of background per pixel) that approximation is biased, so psflut uses the exact
mean and variance of each pixel's deviance under Poisson(μ_k) (:func:`deviance_moments`,
from a table over μ), subtracts the fitted parameters' share (one degree of freedom each
in mean, two in variance) and takes the upper tail of the gamma distribution with that
mean and variance: ``p = P(D' >= D)``.

Small p means the data are unlikely under the fitted model: a table for another
microscope, a wrong orientation, a hot pixel, two emitters in one ROI, ADU fitted as
photons.
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.special import gammaincc, gammaln

__all__ = ["moments_table", "deviance_moments", "deviance", "p_value", "kernel_grid",
           "GRID_LOG_MU"]

#: ln μ of the first node, node spacing and node count of the moments table (μ from
#: 1e-4 to 100; above, the asymptotic series of :func:`deviance_moments` is exact to 1e-6).
GRID_LOG_MU = (np.log(1e-4), 0.02, 691)


@functools.lru_cache(maxsize=1)
def moments_table() -> np.ndarray:
    """Mean and variance of one pixel's deviance under Poisson(μ), (n, 2), on the ln μ
    grid :data:`GRID_LOG_MU`: exact sums over the Poisson distribution, computed once
    per process (a few ms)."""
    start, step, n = GRID_LOG_MU
    mu = np.exp(start + step * np.arange(n))[:, None]
    k = np.arange(0.0, np.ceil(mu.max() + 12.0 * np.sqrt(mu.max()) + 30.0))[None, :]
    p = np.exp(k * np.log(mu) - mu - gammaln(k + 1.0))
    p /= p.sum(axis=1, keepdims=True)
    klogk = np.where(k > 0, k * np.log(np.maximum(k, 1.0) / mu), 0.0)
    d = 2.0 * (klogk - (k - mu))
    mean = np.sum(p * d, axis=1)
    return np.stack([mean, np.sum(p * (d - mean[:, None]) ** 2, axis=1)], axis=1)


def series_constant() -> float:
    """The 1/μ² coefficient of the variance's large-μ series that continues the table."""
    start, step, n = GRID_LOG_MU
    top = np.exp(start + step * (n - 1))
    return float((moments_table()[-1, 1] - 2.0 - 2.0 / (3.0 * top)) * top * top)


def kernel_grid() -> np.ndarray:
    """The grid vector the fit kernel takes with :func:`moments_table` (``GOF_*``)."""
    start, step, n = GRID_LOG_MU
    return np.array([start, step, n, series_constant()])


def _series(mu):
    """Large-μ series of the mean and variance (exact to ~1e-6 above μ = 100)."""
    c = series_constant()
    return 1.0 + 1.0 / (6.0 * mu) + 1.0 / (6.0 * mu * mu), 2.0 + 2.0 / (3.0 * mu) + c / (mu * mu)


def deviance_moments(mu) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance of the deviance of pixels of expected counts ``mu`` (any shape).

    Linear interpolation in ln μ on :func:`moments_table` up to μ = 100 (below 1e-4, μ is
    taken at 1e-4: such a pixel contributes ~1e-3), the large-μ series above.
    """
    start, step, n = GRID_LOG_MU
    table = moments_table()
    mu = np.asarray(mu, float)
    t = (np.log(np.maximum(mu, np.exp(start))) - start) / step
    i = np.clip(np.floor(t).astype(int), 0, n - 2)
    f = np.clip(t - i, 0.0, 1.0)
    mean = (1 - f) * table[i, 0] + f * table[i + 1, 0]
    var = (1 - f) * table[i, 1] + f * table[i + 1, 1]
    high = t > n - 1
    if np.any(high):
        sm, sv = _series(np.maximum(mu, 1.0))
        mean, var = np.where(high, sm, mean), np.where(high, sv, var)
    return mean, var


def deviance(z, mu, axis=None):
    """Poisson deviance 2 Σ [z ln(z/μ) − (z − μ)] of data ``z`` against means ``mu``."""
    z = np.asarray(z, float)
    mu = np.asarray(mu, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        zlog = np.where(z > 0, z * np.log(np.where(z > 0, z, 1.0) / mu), 0.0)
    return 2.0 * np.sum(zlog - (z - mu), axis=axis)


def p_value(dev, mean, var, n_params):
    """Upper-tail probability of a deviance ``dev`` whose per-pixel moments sum to
    ``mean`` and ``var``, after fitting ``n_params`` parameters (arrays broadcast)."""
    m = np.maximum(np.asarray(mean, float) - n_params, 1e-12)
    v = np.maximum(np.asarray(var, float) - 2.0 * n_params, 1e-12)
    return gammaincc(m * m / v, np.maximum(np.asarray(dev, float), 0.0) * m / v)
