"""Maximum-likelihood fitting.

:func:`fit_rois` fits ROIs with a PSF table: a numba Levenberg-Marquardt kernel
(``psflut._kernels.mle``) in parallel over ROIs, with a defocus-scan start, per-fit CRBs
and status codes. :func:`fit_direct` fits with the direct model through
``scipy.optimize`` (trust region, exact gradient, Fisher-information Hessian); it is
slow by nature and exists as the reference every faster fitter is compared with, and as
the speed baseline.

Model (docs/physics.md §5, §8): ``μ_k = N · PSF_k(x, y, d; θ, φ) + bg``. With
``params="xyd"`` and no ``photons`` given, N is fixed to ``sum(ROI − bg)`` and the PSF is
renormalised over the ROI, as in the paper ("paper mode"); with ``photons`` given, N is
that number of collected photons and the PSF is normalised over the whole plane.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import scipy.optimize
from scipy.special import gammaln
from tqdm import tqdm

from . import gof
from ._checks import check_int, check_roi_size, per_roi, read_only_view
from ._roi import rim
from ._kernels import _flags
from ._kernels import detect as _detect
from ._kernels import mle
from ._kernels import spline as _spline
from ._kernels.weights import canonical_orientation
from .camera import CameraMaps
from .crb import crb_from_fisher, expected_counts, poisson_fisher
from .errors import InputError
from .params import (BACKGROUND, GAMMA, PARAM_NAMES, PHI, PHOTONS, THETA, D, X, Y,
                     param_indices)
from .status import FitStatus
from .table import PSFTable

__all__ = ["FitResult", "fit_rois", "fit_direct", "fit_orientation", "best_of",
           "estimate_background", "SCAN_DEFOCUS_NM", "SCAN_STEP_NM", "ORIENTATION_STARTS"]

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
    gamma : ndarray
        Rotational constraint γ used or fitted (1: a fixed dipole; 0: freely rotating);
        with a known moment tensor (``fit_rois(..., moments=M)``), its γ-like anisotropy
        is not reported and this is 1.
    crb : dict of str to ndarray
        Cramér-Rao bound of each fitted parameter at the estimate (same units).
    loglik : ndarray
        Poisson log-likelihood Σ z ln μ − μ − ln z! at the estimate.
    iterations : ndarray of int
    status : ndarray of int
        :class:`psflut.status.FitStatus` codes; parameters of BAD_INPUT rows are 0.
    deviance : ndarray
        Poisson deviance against the saturated model at the estimate (:mod:`psflut.gof`).
    p_value : ndarray
        Goodness of fit: the probability, under the fitted model, of a deviance at least
        as large (:func:`psflut.gof.p_value`); 0 where nothing was fitted (BAD_INPUT).
    ambiguous : ndarray of bool
        The fitted dipole axis is not determined by the data (orientation fits only;
        False otherwise): a second start reached a likelihood within
        :data:`AMBIGUOUS_LOGLIK` of the best with an axis more than
        :data:`AMBIGUOUS_ANGLE_DEG` away, or the axis's CRB
        sqrt(crb_θ² + sin²θ crb_φ²) exceeds :data:`UNDETERMINED_AXIS_RAD` (γ near 0,
        too few photons).
    """

    params: str
    x_nm: np.ndarray
    y_nm: np.ndarray
    d_nm: np.ndarray
    photons: np.ndarray
    background: np.ndarray
    theta: np.ndarray
    phi: np.ndarray
    gamma: np.ndarray
    crb: dict
    loglik: np.ndarray
    iterations: np.ndarray
    status: np.ndarray
    deviance: np.ndarray
    p_value: np.ndarray
    ambiguous: np.ndarray

    def __len__(self) -> int:
        return self.x_nm.size

    def __getattr__(self, name):
        # res.crb_x, res.crb_d, ...: shorthand for res.crb["x"], res.crb["d"], ...
        if name.startswith("crb_") and name[4:] in self.__dict__.get("crb", {}):
            return self.crb[name[4:]]
        raise AttributeError(name)

    def status_counts(self) -> dict[str, int]:
        """Status name -> number of fits."""
        return {s.name: int(np.sum(self.status == s)) for s in FitStatus}

    def columns(self) -> dict[str, np.ndarray]:
        """Every per-fit array by name (``crb_x``, … for the CRBs), in fit order."""
        out = {}
        for k, v in self.__dict__.items():
            if isinstance(v, dict):
                out.update({f"crb_{c}": a for c, a in v.items()})
            elif isinstance(v, np.ndarray):
                out[k] = v
        return out

    def to_pandas(self):
        """The fits as a pandas DataFrame (one row per ROI, :meth:`columns`); needs
        pandas, which psflut does not depend on."""
        try:
            import pandas
        except ImportError:
            raise InputError("FitResult.to_pandas needs pandas (pip install pandas); "
                             "FitResult.columns() gives the same as numpy arrays") from None
        return pandas.DataFrame(self.columns())

    def rows(self, idx) -> "FitResult":
        """The fits at indices (or a boolean mask) ``idx``, in that order."""
        return FitResult(**{k: ({c: a[idx] for c, a in v.items()} if isinstance(v, dict)
                                else v[idx] if isinstance(v, np.ndarray) else v)
                            for k, v in self.__dict__.items()})


def best_of(results) -> tuple[FitResult, np.ndarray, np.ndarray]:
    """Per ROI, the fit with the highest likelihood among fits of the same ROIs (other
    starts, other candidate orientations).

    Parameters
    ----------
    results : sequence of FitResult, each (n,)

    Returns
    -------
    best : FitResult
    choice : (n,) int ndarray
        Which result each row came from.
    margin : (n,) ndarray
        Log-likelihood of the best over the second best (inf with one result, or when
        the others did not fit); below ~1 the data cannot tell them apart.
    """
    ll = np.stack([r.loglik for r in results])
    ll[np.stack([r.status for r in results]) >= FitStatus.BAD_INPUT] = -np.inf
    choice = ll.argmax(axis=0)
    n = choice.size
    srt = np.sort(ll, axis=0)
    margin = srt[-1] - srt[-2] if len(results) > 1 else np.full(n, np.inf)
    margin = np.where(np.isfinite(srt[-1]), margin, np.inf)
    best = {}
    for k, v in results[0].__dict__.items():
        if isinstance(v, np.ndarray):
            best[k] = np.stack([getattr(r, k) for r in results])[choice, np.arange(n)]
        elif isinstance(v, dict):
            best[k] = {c: np.stack([r.crb[c] for r in results])[choice, np.arange(n)]
                       for c in v}
        else:
            best[k] = v
    return FitResult(**best), choice, margin


#: Starts of the older multi-start orientation fit (``fit_orientation(...,
#: starts=ORIENTATION_STARTS)``): θ = π/4 and four azimuths. The default start needs no
#: search over orientations (the moment start of :func:`fit_orientation`).
ORIENTATION_STARTS = tuple((math.pi / 4, math.pi / 4 + k * math.pi / 2) for k in range(4))
#: The moment start tries the moment tensor's second axis as well where its eigenvalue
#: exceeds this fraction of the first's (at 0.5 a quarter of the fits took a second
#: start, 10 % more time, and no fewer gross outliers: those are the likelihood's own).
SECOND_START_RATIO = 0.8
#: Defocus step of the moment start's scan, nm: four solves over the default table's
#: ±600 nm (seven at 200 nm cost 20 % more time for no fewer outliers).
MOMENT_SCAN_STEP_NM = 400.0
#: ``ambiguous``: another start within this log-likelihood of the best ...
AMBIGUOUS_LOGLIK = 1.0
#: ... with a dipole axis more than this many degrees away (μ ≡ −μ);
AMBIGUOUS_ANGLE_DEG = 10.0
#: or the axis's own CRB, sqrt(crb_θ² + sin²θ crb_φ²), above this (rad; ~29°).
UNDETERMINED_AXIS_RAD = 0.5


def fit_orientation(table, rois, starts=None, params="xydNb+thetaphi",
                    **kwargs) -> tuple[FitResult, np.ndarray]:
    """Fit with the orientation free (and γ, with ``params="xydNb+thetaphi+gamma"``).

    The default start needs no search over orientations: at each defocus of the start
    scan the ROI's image is linear in the dipole's six second moments, so a weighted
    linear solve gives the moment tensor M, whose principal axis starts θ, φ (and whose
    eigenvalues start γ and N); where the second eigenvalue exceeds
    :data:`SECOND_START_RATIO` of the first, the second axis is tried as well and the better
    likelihood kept. Position, defocus, N and bg are then fitted with the orientation
    held (three iterations at most), then everything together. The moment start scans
    every :data:`MOMENT_SCAN_STEP_NM` unless ``scan_step_nm`` is given.

    Parameters
    ----------
    table, rois, params, **kwargs
        As :func:`fit_rois` (``params`` must fit the orientation).
    starts : sequence of (θ, φ), rad, optional
        Instead of the moment start: fit from each of these orientations (with the
        defocus scan at that orientation) and keep the best likelihood
        (:data:`ORIENTATION_STARTS` is the older default; also used when ``d_start_nm``
        is given, since the moment start needs the scan).

    Returns
    -------
    result : FitResult
    ambiguous : (n,) bool ndarray
        ``result.ambiguous``: the data do not pin the dipole axis down.
    """
    if not isinstance(params, str) or "theta" not in params:
        raise InputError(f"fit_orientation needs a parameter set that fits θ, got {params!r}")
    if starts is None and kwargs.get("d_start_nm") is None:
        kwargs.setdefault("scan_step_nm", MOMENT_SCAN_STEP_NM)
        res = _fit(table, rois, math.pi / 4, math.pi / 4, params=params, moment_start=True,
                   **kwargs)
        return res, res.ambiguous
    if starts is None:
        starts = ORIENTATION_STARTS
    fits = [fit_rois(table, rois, t, p, params=params, **kwargs) for t, p in starts]
    best, choice, _ = best_of(fits)
    axis = [_axis(f.theta, f.phi) for f in fits]
    chosen = np.stack(axis)[choice, np.arange(choice.size)]
    ambiguous = best.ambiguous.copy()
    for f, a in zip(fits, axis):
        close = (f.loglik > best.loglik - AMBIGUOUS_LOGLIK) & (f.status < FitStatus.BAD_INPUT)
        far = np.abs(np.sum(a * chosen, axis=1)) < math.cos(math.radians(AMBIGUOUS_ANGLE_DEG))
        ambiguous |= close & far
    best.ambiguous = ambiguous
    return best, ambiguous


def _axis(theta, phi):
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                     np.cos(theta)], axis=1)


def estimate_background(rois: np.ndarray) -> np.ndarray:
    """Mean background per pixel from the one-pixel rim of each ROI, (n,) photons."""
    return rim(rois).mean(axis=1)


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


def fit_direct(model, rois, theta, phi, params: str = "xydNb", background=None, photons=None,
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
        ``"xydNb"`` (default), ``"xyd"`` (paper), ``"xydNb+theta"`` or
        ``"xydNb+thetaphi"``.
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
    if GAMMA in idx:
        raise InputError("fit_direct fits fixed dipoles; fit γ with a table (fit_orientation)")
    if start not in ("scan", "paper"):
        raise InputError(f"start must be 'scan' or 'paper', got {start!r}")
    rois = np.asarray(rois, float)
    if rois.ndim != 3 or rois.shape[1] != rois.shape[2]:
        raise InputError(f"rois must have shape (n, roi, roi), got {rois.shape}")
    roi = check_roi_size(rois.shape[1], "ROI size")
    n = rois.shape[0]
    theta = per_roi("theta", theta, n)
    phi = per_roi("phi", phi, n)
    rng = np.random.default_rng(rng)
    bad = ~np.all(np.isfinite(rois), axis=(1, 2)) | np.any(rois < 0, axis=(1, 2))
    safe = np.where(bad[:, None, None], 0.0, rois)
    bg_all = (estimate_background(safe) if background is None
              else per_roi("background", background, n))
    paper_mode = params == "xyd" and photons is None
    n_given = None if photons is None else per_roi("photons", photons, n)
    if np.any(bg_all < 0):
        raise InputError("background must be >= 0 (mean photons per pixel)")

    out = {k: np.zeros(n) for k in PARAM_NAMES}
    crb = {k: np.zeros(n) for k in names}
    loglik = np.zeros(n)
    dev = np.zeros(n)
    dev_moments = np.zeros((n, 2))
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
                     "theta": theta[i], "phi": phi[i], "gamma": 1.0}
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
        if ok:
            dev[i] = gof.deviance(z, mu)
            dev_moments[i] = [np.sum(m) for m in gof.deviance_moments(mu)]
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
    fitted = status != FitStatus.BAD_INPUT
    p = np.where(fitted, gof.p_value(dev, dev_moments[:, 0], dev_moments[:, 1],
                                     len(idx) + paper_mode), 0.0)
    return FitResult(params=params, x_nm=out["x"], y_nm=out["y"], d_nm=out["d"],
                     photons=out["photons"], background=out["background"],
                     theta=out["theta"], phi=out["phi"], gamma=np.ones(n), crb=crb,
                     loglik=loglik, iterations=iterations, status=status, deviance=dev,
                     p_value=p, ambiguous=np.zeros(n, bool))


def _least_squares(prob: _Problem, u0: np.ndarray) -> np.ndarray:
    """The paper's non-linear least-squares pre-fit (start for the ML fit)."""
    def resid(u):
        mu, _ = prob.evaluate(u)
        return (mu - prob.z).ravel()

    def jac(u):
        _, j = prob.evaluate(u)
        return j.reshape(j.shape[0], -1).T

    return scipy.optimize.least_squares(resid, u0, jac=jac, method="lm", max_nfev=200).x


#: Defocus step of the table fitter's start scan, nm (over the table's usable range).
SCAN_STEP_NM = 200.0
#: The scan evaluates the likelihood on the central SCAN_ROI_PX² pixels only: the
#: astigmatic shape that encodes d sits there, and it costs a fraction of a full ROI.
SCAN_ROI_PX = 9
#: Smallest photon number a fit may reach before it is flagged HIT_BOUND.
_PHOTONS_FLOOR = 1.0


def fit_rois(table, rois, theta, phi, params: str = "xydNb", background=None, photons=None,
             camera=None, max_iter: int = 50, d_start_nm=None,
             scan_step_nm: float = SCAN_STEP_NM, moments=None) -> FitResult:
    """Maximum-likelihood fit of ROIs with a PSF table (numba, parallel over ROIs).

    Parameters
    ----------
    table : PSFTable
    rois : (n, roi, roi) array_like
        Photon counts, or camera ADU when ``camera`` is given. 3 <= roi, and the table
        must serve the ROI size (:meth:`PSFTable.max_offset_nm` >= 0).
    theta, phi : float or (n,) array_like
        Orientation, rad (estimates handed to the fitter; start values when fitted). Any
        real values: they are mapped by the PSF's symmetries; fitted orientations are
        reported with θ in [0, π/2] and φ in [0, 2π) (μ and −μ give the same PSF).
        Scalars evaluate the table collapsed to one bank (faster; its float32 rounding
        moves fits by ~1e-5 nm against per-ROI arrays of the same values).
    params : str
        ``"xydNb"`` (default), ``"xyd"`` (the paper: background given or from the ROI
        rim, N = sum(ROI − bg) with the ROI-normalised model unless ``photons`` is
        given), ``"xydNb+theta"``, ``"xydNb+thetaphi"``, ``"xydNb+thetaphi+gamma"``
        (dipole-basis tables only; γ the rotational constraint of a wobbling dipole,
        docs/fitting.md). From a poor start an orientation fit may end in a wrong
        orientation: :func:`fit_orientation` starts it from the data.
    background : float or (n,) array_like, optional
        Mean background per pixel, photons: fixed for ``xyd``, the start value
        otherwise. Default: the mean of the ROI's one-pixel rim.
    photons : float or (n,) array_like, optional
        For ``xyd``: N fixed to these collected photons (whole-plane normalisation).
    camera : CameraMaps or mapping, optional
        The camera (:class:`psflut.camera.CameraMaps`, or a mapping of its fields
        ``offset_adu``, ``adu_per_photon``, ``variance_adu2``), each a scalar, a (roi,
        roi) or an (n, roi, roi) array: photons = (ADU − offset) / (ADU per photon).
        Read noise enters by the usual Poisson approximation: var / (ADU per photon)² is
        added to data and model; data still negative after that are set to 0 for the
        likelihood. EMCCD excess noise is not modelled.
    max_iter : int
        Levenberg-Marquardt iterations at most (status MAX_ITERATIONS beyond).
    d_start_nm : float or (n,) array_like, optional
        Start the fits at this defocus (nm) instead of scanning (the paper's random
        start, for example).
    scan_step_nm : float
        Step of the defocus scan over the table's usable range, nm.
    moments : (3, 3) or (n, 3, 3) array_like, optional
        A known second-moment tensor of the emission dipole instead of θ, φ (which must
        then be None): symmetric, positive semidefinite, any scale (a fixed dipole's is
        μμᵀ, a partially mobile one's γ μμᵀ + (1 − γ) I/3). Dipole-basis tables only;
        the result reports its principal axis as θ, φ and
        (λ1 − (λ2 + λ3)/2) / tr M as γ.

    Returns
    -------
    FitResult
        Also ``res.crb_x`` etc. for each fitted parameter. Status codes: CONVERGED;
        MAX_ITERATIONS; HIT_BOUND (x, y or d at the table's usable range, N at its
        floor); BAD_INPUT (NaN, inf or, without a camera, negative pixels; no signal
        above the background; not fitted, parameters 0); FAILED (singular Fisher
        matrix, no ascent possible).

    Examples
    --------
    >>> from psflut import build_table
    >>> from psflut.fit import fit_rois
    >>> from psflut.simulate import simulate_rois
    >>> t = build_table(progress=False, roi_max_px=11, defocus_min_nm=-400,
    ...                 defocus_max_nm=400, defocus_step_nm=50)
    >>> rois, truth = simulate_rois(t.optics, 20, 1.2, 0.8, -200.0, 5e4, background=100.0,
    ...                             roi=11, rng=1)
    >>> res = fit_rois(t, rois, 1.2, 0.8)
    >>> bool(abs(np.median(res.d_nm - truth.d_nm)) < 20)
    True
    """
    return _fit(table, rois, theta, phi, params, background, photons, camera, max_iter,
                d_start_nm, scan_step_nm, moments, moment_start=False)


def _fit(table, rois, theta, phi, params="xydNb", background=None, photons=None, camera=None,
         max_iter=50, d_start_nm=None, scan_step_nm=SCAN_STEP_NM, moments=None,
         moment_start=False) -> FitResult:
    """:func:`fit_rois`; ``moment_start`` starts an orientation fit from the moment
    solve of the defocus scan (:func:`fit_orientation`) instead of ``theta``, ``phi``."""
    if not isinstance(table, PSFTable):
        raise InputError(f"table must be a PSFTable, got {type(table).__name__}")
    if not isinstance(params, str):
        raise InputError(f"params must be a string such as 'xydNb', got {params!r}")
    idx = param_indices(params)
    names = [PARAM_NAMES[i] for i in idx]
    orient_free = THETA in idx
    if orient_free and not table.layout_rule.fits_orientation:
        raise InputError(f"params {params!r} fit the orientation, which a {table.layout} "
                         f"table cannot ({table.path or 'this table'}); use a dipole-basis "
                         "table")
    max_iter = check_int(max_iter, "max_iter", 1)
    rois = np.asarray(rois, float)
    if rois.ndim == 2:
        rois = rois[None]
    if rois.ndim != 3 or rois.shape[1] != rois.shape[2]:
        raise InputError(f"rois must have shape (n, roi, roi), got {rois.shape}")
    roi = check_roi_size(rois.shape[1], "ROI size")
    if roi < 3:
        raise InputError("ROI size must be at least 3 pixels")
    lim = table.max_offset_nm(roi)
    if lim < 0:
        raise InputError(f"ROI size {roi} exceeds the table's usable width (its largest is "
                         f"{2 * int(table.grid.usable_px) + 1} px with the emitter centred)")
    n = rois.shape[0]
    if n == 0:
        raise InputError("rois is empty")
    if moments is not None:
        if theta is not None or phi is not None:
            raise InputError("give either theta and phi or moments, not both")
        if orient_free:
            raise InputError(f"params {params!r} fit the orientation; moments fixes it")
        shared = np.ndim(moments) == 2
        moments = table.check_moments(moments, n)
        theta, phi, gamma = _moment_axes(moments)
    else:
        shared = np.ndim(theta) == 0 and np.ndim(phi) == 0
        theta = per_roi("theta", theta, n)
        phi = per_roi("phi", phi, n)
        gamma = np.ones(n)
    # Start values (rim background, sum, centroid) and the no-signal check happen in the
    # kernel, per ROI and in parallel; here only what needs the whole array: bad rows.
    if camera is None:
        data = np.ascontiguousarray(rois, dtype=float)
        v = read_only_view(np.zeros((1, roi, roi)))
        bad = ~np.isfinite(data).all(axis=(1, 2)) | (data < 0).any(axis=(1, 2))
    else:
        cam = CameraMaps.coerce(camera, rois.shape)
        v = read_only_view(cam.read_variance_photons2)
        data = np.empty(rois.shape)
        bad = np.empty(n, bool)
        _detect.rois_to_photons(rois, *map(read_only_view, cam.arrays()[:2]), v, data, bad)
    start = np.zeros((n, mle.N_PARAMS))
    if background is not None:
        bg = per_roi("background", background, n)
        if np.any(bg < 0):
            raise InputError("background must be >= 0 (mean photons per pixel)")
        start[:, BACKGROUND] = bg
    paper_mode = params == "xyd" and photons is None
    g = table.grid
    if d_start_nm is not None:
        start[:, D] = per_roi("d_start_nm", d_start_nm, n)
        if np.any((start[:, D] < g.usable_d_min_nm) | (start[:, D] > g.usable_d_max_nm)):
            raise InputError(f"d_start_nm outside the table's usable range "
                             f"[{g.usable_d_min_nm:g}, {g.usable_d_max_nm:g}] nm")
    if photons is not None:
        if params != "xyd":
            raise InputError("photons can be fixed only with params='xyd'")
        start[:, PHOTONS] = per_roi("photons", photons, n)
        if np.any(start[:, PHOTONS] <= 0):
            raise InputError("photons must be > 0")
    start[:, THETA] = theta
    start[:, PHI] = phi
    start[:, GAMMA] = 1.0
    bounds = fit_bounds(table, lim, n)
    free = np.zeros(mle.N_PARAMS, bool)
    free[list(idx)] = True

    coef, banks, wts = _fit_banks(table, theta, phi, orient_free, shared, moments)
    if d_start_nm is None:
        if not (isinstance(scan_step_nm, (int, float, np.number))
                and scan_step_nm >= g.dd_nm):
            raise InputError(f"scan_step_nm must be a number >= the table's defocus step "
                             f"({g.dd_nm:g} nm), got {scan_step_nm!r}")
        span = g.usable_d_max_nm - g.usable_d_min_nm
        steps = max(1, int(math.ceil(span / scan_step_nm - 1e-9)))
        scan = np.linspace(g.usable_d_min_nm, g.usable_d_max_nm, steps + 1)
    else:
        scan = np.empty(0)
    geom = geometry(table)
    if scan.size:
        if orient_free or not shared:
            scan_planes = table.defocus_planes(scan)
        elif moments is not None:
            scan_planes = table.defocus_planes(scan, moments=moments[0])
        else:
            scan_planes = table.defocus_planes(scan, (float(theta[0]), float(phi[0])))
    else:  # read-only like the planes: one kernel type (each compiles for ~15 s)
        scan_planes = np.zeros((coef.shape[0], 0, 1, 1))
        scan_planes.setflags(write=False)
    spline = mle.SplineTable(coef, table.P, geom, scan_planes)
    opts = mle.FitOptions(free, orient_free, paper_mode, PHOTONS in idx, background is None,
                          photons is not None, scan, max_iter, gof.moments_table(),
                          gof.kernel_grid(), bool(moment_start and orient_free and scan.size),
                          float(SECOND_START_RATIO))
    out = mle.FitOutput(np.zeros((n, mle.N_PARAMS)), np.zeros((n, mle.N_PARAMS)),
                        np.zeros((n, mle.N_INFO)))
    with _flags.threads_for(n, _spline.SERIAL_MAX):
        mle.fit_batch(mle.FitBatch(data, v, read_only_view(banks), wts, start, bounds, bad),
                      spline, table.node_map(roi), table.node_map(min(roi, SCAN_ROI_PX)),
                      opts, out)
    p_out, info = out.params, out.info
    status = info[:, mle.INFO_STATUS].astype(np.int64)
    bad = status == FitStatus.BAD_INPUT
    p_out[bad] = 0.0
    ambiguous = np.zeros(n, bool)
    if orient_free:
        for i in np.flatnonzero(~bad):
            p_out[i, THETA], p_out[i, PHI], _ = canonical_orientation(float(p_out[i, THETA]),
                                                                     float(p_out[i, PHI]))
        ambiguous = _ambiguous(p_out[:, THETA], out.crb[:, THETA], out.crb[:, PHI],
                               info[:, mle.INFO_ALT_MARGIN], info[:, mle.INFO_ALT_ANGLE]) & ~bad
    else:
        p_out[:, GAMMA] = gamma
    return FitResult(params=params, x_nm=p_out[:, X], y_nm=p_out[:, Y], d_nm=p_out[:, D],
                     photons=p_out[:, PHOTONS], background=p_out[:, BACKGROUND],
                     theta=p_out[:, THETA], phi=p_out[:, PHI], gamma=p_out[:, GAMMA],
                     ambiguous=ambiguous,
                     crb={k: out.crb[:, i] for k, i in zip(names, idx)},
                     loglik=np.where(bad, 0.0, info[:, mle.INFO_LOGLIK]),
                     iterations=info[:, mle.INFO_ITERATIONS].astype(np.int64),
                     status=status, deviance=np.where(bad, 0.0, info[:, mle.INFO_DEVIANCE]),
                     p_value=np.where(bad, 0.0, gof.p_value(
                         info[:, mle.INFO_DEVIANCE], info[:, mle.INFO_DEV_MEAN],
                         info[:, mle.INFO_DEV_VAR], len(idx) + paper_mode)))


def fit_bounds(table, lim_nm: float, n: int) -> np.ndarray:
    """(n, 2, 8) bounds of the fit kernels: x, y within ±``lim_nm``, d in the table's
    usable range, N above :data:`_PHOTONS_FLOOR`, bg >= 0, γ in [0, 1]."""
    g = table.grid
    bounds = np.empty((n, 2, mle.N_PARAMS))
    bounds[:, mle.LO] = (-lim_nm, -lim_nm, g.usable_d_min_nm, _PHOTONS_FLOOR, 0.0, -1e3, -1e3,
                         0.0)
    bounds[:, mle.HI] = (lim_nm, lim_nm, g.usable_d_max_nm, np.inf, np.inf, 1e3, 1e3, 1.0)
    return bounds


def geometry(table) -> np.ndarray:
    """The fit kernels' geometry vector of a table (``mle.G_*``)."""
    g = table.grid
    geom = np.empty(mle.N_GEOM)
    geom[mle.G_S] = g.nodes_per_px
    geom[mle.G_HALF] = g.half_nodes
    geom[mle.G_PIXEL] = table.optics.pixel_size_nm
    geom[mle.G_D0] = g.d0_nm
    geom[mle.G_DD] = g.dd_nm
    return geom


def _ambiguous(theta, crb_theta, crb_phi, alt_margin, alt_angle):
    """Per fit: the dipole axis is not determined (see :attr:`FitResult.ambiguous`)."""
    axis_sd = np.hypot(crb_theta, np.sin(theta) * crb_phi)
    two_modes = (alt_margin < AMBIGUOUS_LOGLIK) & (alt_angle > math.radians(AMBIGUOUS_ANGLE_DEG))
    return two_modes | ~(axis_sd <= UNDETERMINED_AXIS_RAD)


def _moment_axes(moments):
    """θ, φ of the principal axis (μz >= 0) and γ = (λ1 − (λ2 + λ3)/2) / tr M of (n, 3, 3)
    moment tensors."""
    vals, vecs = np.linalg.eigh(moments)  # ascending
    mu = vecs[:, :, 2] * np.where(vecs[:, 2:3, 2] < 0, -1.0, 1.0)
    theta = np.arccos(np.clip(mu[:, 2], -1.0, 1.0))
    phi = np.mod(np.arctan2(mu[:, 1], mu[:, 0]), 2 * math.pi)
    gamma = (vals[:, 2] - 0.5 * (vals[:, 0] + vals[:, 1])) / vals.sum(axis=1)
    return theta, phi, np.clip(gamma, 0.0, 1.0)


def _fit_banks(table, theta, phi, orient_free, shared, moments=None):
    """Coefficients, per-ROI banks (n, k) and weights (n, 1, k) for the fit kernel.

    One orientation given for all ROIs (scalars, the common case) precombines the table
    into a single bank once, so every evaluation touches one bank instead of all the
    layout's. The choice follows the caller's arguments, not their values: per-ROI arrays
    always take the per-bank path, so a ROI's fit never depends on which other ROIs share
    its call (the two paths differ by the float32 rounding of the combined bank).
    """
    n = theta.size
    if orient_free:  # the kernel recomputes the weights at every step
        banks, _ = table.bank_weights(theta, phi)
        return table.coefficients, banks, np.ones((n, 1, banks.shape[1]))
    if shared:
        coef = (table.combined(float(theta[0]), float(phi[0])) if moments is None
                else table.combined(moments=moments[0]))
        return coef, np.zeros((n, 1), np.int64), np.ones((n, 1, 1))
    banks, w = (table.bank_weights(theta, phi) if moments is None
                else table.moment_weights(moments))
    return table.coefficients, banks, w
