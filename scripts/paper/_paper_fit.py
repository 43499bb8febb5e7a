"""The paper's fitting procedure, on psflut's public table API (``--protocol paper``).

Hinterer, Schneider et al. (PLoS One 2022), section "Fitting": the background b² is
known, N is the background-corrected sum of the ROI, the model is renormalised over the
ROI, and the negative Poisson log-likelihood is minimised from the result of a
non-linear least-squares fit, itself started from x, y uniform in the central 2 × 2
pixels and d uniform in [−500, 500] nm. The paper gives no start for the angles when it
fits them (its Fig. 3); :func:`random_start` draws them at random too (θ₀ uniform in
[0, π/2], φ₀ uniform in [0, 2π)).

psflut's own fitter (:func:`psflut.fit.fit_rois`) starts x, y at the centroid and d at
the best point of a defocus scan, and fits the orientation only with N and b free, so
this module fits by its own batched Levenberg-Marquardt loop on
:meth:`psflut.PSFTable.roi` (values and derivatives, ROI-normalised): the same table and
model, the paper's starts and free parameters. Both stages use Marquardt damping and
stop on the step of every parameter; the ML stage uses the Fisher-scoring Hessian, the
least-squares stage the Gauss-Newton one.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from psflut.status import FitStatus

#: Free parameters of each set; N and b² are known (N = sum(ROI − b²)) in every one.
PAPER_PARAMS = {"xyd": ("x", "y", "d"), "xyd+theta": ("x", "y", "d", "theta"),
                "xyd+thetaphi": ("x", "y", "d", "theta", "phi")}
_ORDER = ("x", "y", "d", "theta", "phi")
#: Convergence: every free parameter's accepted step below these (nm, nm, nm, rad, rad):
#: far below any CRB here (≥ 0.2 nm, ≥ 1e-3 rad).
_STEP_TOL = np.array([1e-3, 1e-3, 1e-2, 1e-5, 1e-5])


@dataclasses.dataclass
class PaperFitResult:
    """Per-ROI results of :func:`paper_fit`; arrays of shape (n,). Angles in rad,
    canonical (θ in [0, π/2], φ in [0, 2π)) when fitted; ``iterations`` of the ML stage,
    ``prefit_iterations`` of the least-squares stage."""

    x_nm: np.ndarray
    y_nm: np.ndarray
    d_nm: np.ndarray
    theta: np.ndarray
    phi: np.ndarray
    photons: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    prefit_iterations: np.ndarray

    def __len__(self) -> int:
        return self.x_nm.size


def random_start(rng, n: int, pixel_nm: float, theta=None, phi=None) -> dict:
    """The paper's start: x, y uniform in the central 2 × 2 pixels (±1 pixel), d uniform
    in [−500, 500] nm; θ₀, φ₀ as given or uniform in [0, π/2] and [0, 2π)."""
    return {"x": rng.uniform(-pixel_nm, pixel_nm, n), "y": rng.uniform(-pixel_nm, pixel_nm, n),
            "d": rng.uniform(-500.0, 500.0, n),
            "theta": (rng.uniform(0.0, math.pi / 2, n) if theta is None
                      else np.broadcast_to(np.asarray(theta, float), (n,))),
            "phi": (rng.uniform(0.0, 2 * math.pi, n) if phi is None
                    else np.broadcast_to(np.asarray(phi, float), (n,)))}


def paper_fit(table, rois, start: dict, background, params: str = "xyd", prefit: bool = True,
              photons=None, max_iter: int = 100, ml: bool = True,
              canonicalize: bool = True) -> PaperFitResult:
    """Fit ROIs the paper's way: least squares from ``start``, then Poisson ML.

    Parameters
    ----------
    table : PSFTable
    rois : (n, R, R) array_like
        Photon counts.
    start : dict
        Start values, keys ``x``, ``y``, ``d`` (nm), ``theta``, ``phi`` (rad), each a
        float or an (n,) array; the orientation is the fixed one where not fitted.
    background : float or (n,) array_like
        Known mean background per pixel (b²), photons.
    params : {"xyd", "xyd+theta", "xyd+thetaphi"}
    prefit : bool
        Run the least-squares stage first (the paper does); False starts ML at ``start``.
    photons : float or (n,) array_like, optional
        N inside the ROI, known; default the background-corrected sum (the paper).
    max_iter : int
        Iterations of each stage at most.
    ml : bool
        Run the ML stage (False: the least-squares result alone).
    canonicalize : bool
        Report fitted angles canonically (θ in [0, π/2], φ in [0, 2π)); False keeps the
        iterate's own values (to start another optimiser from them).

    Returns
    -------
    PaperFitResult
    """
    z = np.asarray(rois, float)
    n, r = z.shape[0], z.shape[1]
    bg = np.broadcast_to(np.asarray(background, float), (n,)).copy()
    n_roi = (z.sum(axis=(1, 2)) - bg * r * r if photons is None
             else np.broadcast_to(np.asarray(photons, float), (n,)).copy())
    free = np.array([k in PAPER_PARAMS[params] for k in _ORDER])
    p = np.stack([np.broadcast_to(np.asarray(start[k], float), (n,)) for k in _ORDER], 1)
    lim = table.max_offset_nm(r)
    g = table.grid
    lo = np.array([-lim, -lim, g.usable_d_min_nm, -np.inf, -np.inf])
    hi = np.array([lim, lim, g.usable_d_max_nm, np.inf, np.inf])
    p = np.clip(p, lo, hi)
    ok = n_roi > 0
    pre_it = np.zeros(n, np.int64)
    if prefit:
        p, _, pre_it = _lm(table, z, n_roi, bg, p, free, lo, hi, "ls", max_iter, ok)
    conv, it = np.ones(n, bool), np.zeros(n, np.int64)
    if ml:
        p, conv, it = _lm(table, z, n_roi, bg, p, free, lo, hi, "ml", max_iter, ok)
    status = np.where(conv, int(FitStatus.CONVERGED), int(FitStatus.MAX_ITERATIONS))
    at_bound = np.any(free[:3] & ((p[:, :3] <= lo[:3] + 1e-6) | (p[:, :3] >= hi[:3] - 1e-6)),
                      axis=1)
    status[at_bound] = FitStatus.HIT_BOUND
    status[~ok] = FitStatus.BAD_INPUT
    theta, phi = p[:, 3], p[:, 4]
    if free[3] and canonicalize:
        theta, phi = canonical(theta, phi)
    return PaperFitResult(x_nm=p[:, 0], y_nm=p[:, 1], d_nm=p[:, 2], theta=theta, phi=phi,
                          photons=n_roi, status=status, iterations=it,
                          prefit_iterations=pre_it)


def canonical(theta, phi):
    """θ in [0, π/2], φ in [0, 2π) of the same dipole axis (μ and −μ are one PSF)."""
    mu = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
    mu = np.where(mu[2] < 0, -mu, mu)
    return (np.arccos(np.clip(mu[2], -1.0, 1.0)),
            np.mod(np.arctan2(mu[1], mu[0]), 2 * math.pi))


def _model(table, z, n_roi, bg, p, free):
    """Expected counts, Jacobian of the free parameters (n, k, R, R) and cost inputs."""
    psf, grads = table.roi(p[:, 3], p[:, 4], p[:, 0], p[:, 1], p[:, 2], roi=z.shape[1],
                           derivatives=True, normalize="roi")
    mu = n_roi[:, None, None] * psf + bg[:, None, None]
    jac = np.stack([n_roi[:, None, None] * grads[k] for k, f in zip(_ORDER, free) if f], 1)
    return mu, jac


def _cost(kind, z, mu):
    if kind == "ls":
        return 0.5 * np.sum((mu - z) ** 2, axis=(1, 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.sum(mu - z * np.log(mu), axis=(1, 2))
    return np.where(np.all(mu > 0, axis=(1, 2)), c, np.inf)


def _lm(table, z, n_roi, bg, p, free, lo, hi, kind, max_iter, ok):
    """Batched Levenberg-Marquardt; returns parameters, converged flags, iterations."""
    n = z.shape[0]
    p = p.copy()
    conv = np.zeros(n, bool)
    iters = np.zeros(n, np.int64)
    lam = np.full(n, 1e-3)
    act = np.flatnonzero(ok)
    mu, jac = _model(table, z[act], n_roi[act], bg[act], p[act], free)
    cost = _cost(kind, z[act], mu)
    tol = _STEP_TOL[free]
    for _ in range(max_iter):
        if act.size == 0:
            break
        za = z[act]
        jf = jac.reshape(jac.shape[0], jac.shape[1], -1)
        if kind == "ls":
            resid = (mu - za).reshape(act.size, -1)
            grad = np.einsum("nkp,np->nk", jf, resid)
            hess = np.einsum("nkp,nlp->nkl", jf, jf)
        else:
            m = mu.reshape(act.size, -1)
            grad = np.einsum("nkp,np->nk", jf, 1.0 - za.reshape(act.size, -1) / m)
            hess = np.einsum("nkp,nlp,np->nkl", jf, jf, 1.0 / m)
        diag = np.einsum("nkk->nk", hess)
        a = hess + lam[act, None, None] * np.einsum("nk,kl->nkl", diag, np.eye(diag.shape[1]))
        try:
            step = -np.linalg.solve(a, grad[..., None])[..., 0]
        except np.linalg.LinAlgError:
            step = -np.stack([np.linalg.lstsq(ai, gi, rcond=None)[0]
                              for ai, gi in zip(a, grad)])
        step = np.where(np.isfinite(step), step, 0.0)
        trial = p[act].copy()
        trial[:, free] += step
        trial = np.clip(trial, lo, hi)
        mu_t, jac_t = _model(table, za, n_roi[act], bg[act], trial, free)
        cost_t = _cost(kind, za, mu_t)
        better = cost_t <= cost
        iters[act] += 1
        taken = np.abs(trial - p[act])[:, free]
        p[act[better]] = trial[better]
        mu[better], jac[better], cost[better] = mu_t[better], jac_t[better], cost_t[better]
        lam[act] = np.where(better, np.maximum(lam[act] / 10, 1e-9), lam[act] * 10)
        done = (better & np.all(taken < tol, axis=1)) | (lam[act] > 1e12)
        conv[act[done]] = True
        keep = ~done
        act, mu, jac, cost = act[keep], mu[keep], jac[keep], cost[keep]
    return p, conv, iters
