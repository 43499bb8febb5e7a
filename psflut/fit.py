"""Maximum-likelihood fitting.

:func:`fit_direct` fits ROIs with the direct model through ``scipy.optimize`` (trust
region, exact gradient, Fisher-information Hessian). It is slow by nature and exists as
the reference every faster fitter is compared with, and as the speed baseline.

Model (physics.md §5, §8): ``μ_k = N · PSF_k(x, y, d; θ, φ) + bg``. With
``params="xyd"`` and no ``photons`` given, N is fixed to ``sum(ROI − bg)`` and the PSF is
renormalised over the ROI, as in the paper ("paper mode"); with ``photons`` given, N is
that number of collected photons and the PSF is normalised over the whole plane.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.optimize
from scipy.special import gammaln
from tqdm import tqdm

from .crb import crb_from_fisher, expected_counts, poisson_fisher
from .direct import check_roi_size
from .errors import InputError
from .params import PARAM_NAMES, param_indices
from .status import FitStatus

__all__ = ["FitResult", "fit_direct", "estimate_background", "SCAN_DEFOCUS_NM"]

#: Defocus values of the start scan, nm.
SCAN_DEFOCUS_NM = np.arange(-600.0, 601.0, 50.0)
#: Parameter scales for the optimiser (nm, nm, nm, fraction of N, fraction of bg, rad).
_SCALES = {"x": 10.0, "y": 10.0, "d": 20.0, "theta": 0.05, "phi": 0.05}


@dataclasses.dataclass
class FitResult:
    """Per-ROI fit results; every array has shape (n,).

    Attributes
    ----------
    params : str
        The parameter set fitted.
    x_nm, y_nm, d_nm : ndarray
        Position (relative to the centre of the central pixel) and defocus, nm.
    photons : ndarray
        N, photons (all collected; inside the ROI in paper mode).
    background : ndarray
        Mean background per pixel, photons.
    theta, phi : ndarray
        Orientation used or fitted, rad.
    crb : dict of str to ndarray
        Cramér-Rao bound of each fitted parameter at the estimate (same units).
    loglik : ndarray
        Poisson log-likelihood Σ z ln μ − μ − ln z! at the estimate.
    iterations : ndarray of int
    status : ndarray of int
        :class:`psflut.status.FitStatus` codes; parameters of BAD_INPUT rows are 0.
    """

    params: str
    x_nm: np.ndarray
    y_nm: np.ndarray
    d_nm: np.ndarray
    photons: np.ndarray
    background: np.ndarray
    theta: np.ndarray
    phi: np.ndarray
    crb: dict
    loglik: np.ndarray
    iterations: np.ndarray
    status: np.ndarray

    def __len__(self) -> int:
        return self.x_nm.size

    def status_counts(self) -> dict[str, int]:
        """Status name -> number of fits."""
        return {s.name: int(np.sum(self.status == s)) for s in FitStatus}


def estimate_background(rois: np.ndarray) -> np.ndarray:
    """Mean background per pixel from the one-pixel rim of each ROI, (n,) photons."""
    rim = np.concatenate([rois[:, 0, :], rois[:, -1, :], rois[:, 1:-1, 0], rois[:, 1:-1, -1]],
                         axis=1)
    return rim.mean(axis=1)


def _as_per_roi(name, value, n):
    arr = np.asarray(value, float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise InputError(f"{name} must be a scalar or an array of length {n} (one per ROI), "
                         f"got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite")
    return arr


class _Problem:
    """Negative log-likelihood of one ROI in scaled parameters, with a one-point cache."""

    def __init__(self, model, z, fixed, params, scales, roi, q, paper_mode):
        self.model, self.z, self.fixed = model, z, fixed
        self.params, self.scales = params, scales
        self.names = [PARAM_NAMES[i] for i in param_indices(params)]
        self.roi, self.q, self.paper_mode = roi, q, paper_mode
        self._key = None

    def full(self, u):
        p = dict(self.fixed)
        for name, val, s in zip(self.names, u, self.scales):
            p[name] = val * s
        return p

    def evaluate(self, u):
        key = u.tobytes()
        if key != self._key:
            p = self.full(u)
            mu, jac = expected_counts(self.model, p["theta"], p["phi"], p["x"], p["y"],
                                      p["d"], p["photons"], p["background"], self.roi,
                                      self.q, self.paper_mode, self.params)
            jac = jac[0] * np.asarray(self.scales)[:, None, None]
            self._key, self._mu, self._jac = key, mu[0], jac
        return self._mu, self._jac

    def nll(self, u):
        mu, jac = self.evaluate(u)
        if np.any(mu <= 0):
            return np.inf, np.zeros(len(u))
        f = np.sum(mu - self.z * np.log(mu))
        g = np.einsum("pij,ij->p", jac, 1.0 - self.z / mu)
        return f, g

    def fisher(self, u):
        mu, jac = self.evaluate(u)
        return poisson_fisher(jac[None], np.maximum(mu, 1e-300)[None])[0]


def _scan_start(model, z, theta, phi, x0, y0, bg, n_fixed, roi, q, paper_mode):
    """Best and second-best local minima of the NLL over a defocus scan."""
    d = SCAN_DEFOCUS_NM
    psf = model.roi(np.full(d.size, theta), phi, x0, y0, d, roi=roi, oversampling=q,
                    normalize="roi" if paper_mode else "plane")
    if n_fixed is None:
        n_est = np.maximum((z.sum() - bg * z.size) / psf.sum(axis=(1, 2)), 1.0)
    else:
        n_est = np.full(d.size, n_fixed)
    mu = n_est[:, None, None] * psf + bg
    nll = np.sum(mu - z * np.log(mu), axis=(1, 2))
    interior = [i for i in range(d.size)
                if (i == 0 or nll[i] <= nll[i - 1]) and (i == d.size - 1 or nll[i] <= nll[i + 1])]
    interior.sort(key=lambda i: nll[i])
    return [(d[i], n_est[i]) for i in interior[:2]]


def fit_direct(model, rois, theta, phi, params: str = "xyd", background=None, photons=None,
               start: str = "scan", rng=None, oversampling: int = 3, max_iter: int = 100,
               d_bounds_nm=(-1000.0, 1000.0), progress: bool = False) -> FitResult:
    """Maximum-likelihood fit of ROIs with the direct model (reference and baseline).

    Parameters
    ----------
    model : DirectPSF
    rois : (n, roi, roi) array_like
        Photon counts.
    theta, phi : float or (n,) array_like
        Orientation (estimates handed to the fitter), rad; starting values when fitted.
    params : str
        ``"xyd"`` (paper), ``"xydNb"``, ``"xydNb+theta"`` or ``"xydNb+thetaphi"``.
    background : float or (n,) array_like, optional
        Mean background per pixel, photons. Fixed for ``xyd``, start value otherwise;
        estimated from the ROI rim when None.
    photons : float or (n,) array_like, optional
        For ``xyd``: N fixed to these collected photons (plane-normalised model). When
        None, N = sum(ROI − bg) with the ROI-normalised model (paper mode).
    start : {"scan", "paper"}
        ``"scan"``: x, y from the centroid, d from the best likelihood over
        :data:`SCAN_DEFOCUS_NM`, refined from the two best scan minima. ``"paper"``:
        least squares from a random position in the central 2 × 2 pixels and a random
        defocus in [−500, 500] nm, then ML (the paper's procedure).
    rng : numpy.random.Generator, int or None
        For ``start="paper"``.
    oversampling : int
        Sub-samples per pixel of the fit model (3 as the paper's fitter).
    max_iter : int
    d_bounds_nm : (float, float)
        Estimates outside are flagged HIT_BOUND.
    progress : bool
        Show a progress bar (tqdm) over the ROIs.

    Returns
    -------
    FitResult
    """
    idx = param_indices(params)
    names = [PARAM_NAMES[i] for i in idx]
    if start not in ("scan", "paper"):
        raise InputError(f"start must be 'scan' or 'paper', got {start!r}")
    rois = np.asarray(rois, float)
    if rois.ndim != 3 or rois.shape[1] != rois.shape[2]:
        raise InputError(f"rois must have shape (n, roi, roi), got {rois.shape}")
    roi = check_roi_size(rois.shape[1], "ROI size")
    n = rois.shape[0]
    theta = _as_per_roi("theta", theta, n)
    phi = _as_per_roi("phi", phi, n)
    rng = np.random.default_rng(rng)
    bad = ~np.all(np.isfinite(rois), axis=(1, 2)) | np.any(rois < 0, axis=(1, 2))
    safe = np.where(bad[:, None, None], 0.0, rois)
    bg_all = (estimate_background(safe) if background is None
              else _as_per_roi("background", background, n))
    paper_mode = params == "xyd" and photons is None
    n_given = None if photons is None else _as_per_roi("photons", photons, n)
    if np.any(bg_all < 0):
        raise InputError("background must be >= 0 (mean photons per pixel)")

    out = {k: np.zeros(n) for k in PARAM_NAMES}
    crb = {k: np.zeros(n) for k in names}
    loglik = np.zeros(n)
    iterations = np.zeros(n, np.int64)
    status = np.full(n, int(FitStatus.BAD_INPUT), np.int64)
    yy, xx = np.mgrid[:roi, :roi] - (roi - 1) / 2.0
    pix = model.optics.pixel_size_nm
    for i in tqdm(range(n), desc="fit_direct", unit="ROI", disable=not progress):
        z = safe[i]
        bg = bg_all[i]
        signal = z.sum() - bg * z.size
        if bad[i] or signal <= 0:
            continue
        if paper_mode:
            n_fix = signal
        elif n_given is not None:
            n_fix = n_given[i]
        else:
            n_fix = None
        w = np.clip(z - bg, 0, None)
        cx = float((w * xx).sum() / w.sum()) * pix if w.sum() > 0 else 0.0
        cy = float((w * yy).sum() / w.sum()) * pix if w.sum() > 0 else 0.0
        if start == "scan":
            starts = [(cx, cy, d0, n0) for d0, n0 in
                      _scan_start(model, z, theta[i], phi[i], cx, cy, bg, n_fix, roi,
                                  oversampling, paper_mode)]
        else:
            starts = [(rng.uniform(-pix, pix), rng.uniform(-pix, pix), rng.uniform(-500, 500),
                       signal if n_fix is None else n_fix)]
        best = None
        for sx, sy, sd, sn in starts:
            fixed = {"x": sx, "y": sy, "d": sd, "photons": sn, "background": bg,
                     "theta": theta[i], "phi": phi[i]}
            scales = [_SCALES.get(k) or max(0.05 * fixed[k], 1.0) for k in names]
            prob = _Problem(model, z, fixed, params, scales, roi, oversampling, paper_mode)
            u0 = np.array([fixed[k] / s for k, s in zip(names, scales)])
            if start == "paper":
                u0 = _least_squares(prob, u0)
            res = scipy.optimize.minimize(prob.nll, u0, jac=True, hess=prob.fisher,
                                          method="trust-exact",
                                          options={"maxiter": max_iter, "gtol": 1e-6})
            if best is None or res.fun < best[0].fun:
                best = (res, prob)
        res, prob = best
        p = prob.full(res.x)
        for k in PARAM_NAMES:
            out[k][i] = p[k]
        mu, jac = prob.evaluate(res.x)
        ok = np.all(mu > 0)
        loglik[i] = (np.sum(z * np.log(mu) - mu - gammaln(z + 1)) if ok else -np.inf)
        iterations[i] = res.nit
        try:
            sd = crb_from_fisher(prob.fisher(res.x)[None])[0] * np.asarray(prob.scales)
            for k, v in zip(names, sd):
                crb[k][i] = v
            sd_ok = np.all(np.isfinite(sd))
        except np.linalg.LinAlgError:
            sd_ok = False
        if not ok or not sd_ok:
            status[i] = FitStatus.FAILED
        elif not (d_bounds_nm[0] <= p["d"] <= d_bounds_nm[1]) or p["photons"] <= 0 \
                or p["background"] < 0:
            status[i] = FitStatus.HIT_BOUND
        elif res.success:
            status[i] = FitStatus.CONVERGED
        elif res.nit >= max_iter:
            status[i] = FitStatus.MAX_ITERATIONS
        else:
            # trust-exact stops with "precision loss" when the NLL no longer changes
            # at machine precision: converged for our purposes if the gradient is small.
            g = prob.nll(res.x)[1]
            status[i] = FitStatus.CONVERGED if np.max(np.abs(g)) < 1e-2 else FitStatus.FAILED
    return FitResult(params=params, x_nm=out["x"], y_nm=out["y"], d_nm=out["d"],
                     photons=out["photons"], background=out["background"],
                     theta=out["theta"], phi=out["phi"], crb=crb, loglik=loglik,
                     iterations=iterations, status=status)


def _least_squares(prob: _Problem, u0: np.ndarray) -> np.ndarray:
    """The paper's non-linear least-squares pre-fit (start for the ML fit)."""
    def resid(u):
        mu, _ = prob.evaluate(u)
        return (mu - prob.z).ravel()

    def jac(u):
        _, j = prob.evaluate(u)
        return j.reshape(j.shape[0], -1).T

    return scipy.optimize.least_squares(resid, u0, jac=jac, method="lm", max_nfev=200).x
