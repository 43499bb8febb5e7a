"""In-situ calibration: the microscope's Zernike aberrations from fixed-dipole molecules.

Every molecule of a movie is an image of a fixed (or wobbling) dipole at an unknown
position, defocus and orientation. Together they determine the pupil phase: the fit is
Poisson maximum likelihood over all molecules jointly, each with its own x, y, d, N, b,
θ, φ (and γ with ``fit_mobility``), shared by all the coefficients c_j. The image model is
the direct model's (docs/physics.md §5–§6) with the derivatives in c_j from the bead
calibration's moment transforms (:class:`psflut.calibrate.BeadModel`): the field of
dipole μ is Σ_a μ_a e_a, so a fixed dipole needs the moments of its own two polarisation
fields only, and θ, φ go through the three dipole fields.

The per-molecule parameters are a block-diagonal nuisance. Each Levenberg–Marquardt step
eliminates them by a Schur complement: with the Fisher matrix [[A, B], [Bᵀ, C]] (A block
diagonal, one 7 × 7 block per molecule), the coefficients' step solves
(C − Σ_m B_mᵀ A_m⁻¹ B_m) δc = g_c − Σ_m B_mᵀ A_m⁻¹ g_m and each molecule's step follows
from its own block. That is the exact joint step, at the cost of a J × J solve and one
small solve per molecule; alternating localization with pupil updates would converge
linearly through the strong coupling between the coefficients and each molecule's
defocus and position (Z5/Z6 against d, the comas against x, y). Standard errors come
from the inverse of the Schur complement: the nuisance parameters' uncertainty
included. See docs/calibration.md, "In situ".
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import numpy as np

from . import _stop
from .calibrate import (DEFAULT_NOLL, OVERSAMPLING, UNDETERMINED_SE_RAD, BeadModel,
                        FittedCoefficients, _dint, _pix, point_reflected)
from .errors import InputError
from .gof import deviance, deviance_moments, p_value
from .optics import OpticalSystem
from .orientation import dipole_vector
from .pupil import noll_to_nm

__all__ = ["MoleculeModel", "InSituResult", "calibrate_molecules", "select_molecules",
           "reflect", "astigmatism_flipped", "mirror_is_exact", "LOCAL_NAMES", "OUTLIER_P"]

#: Converged when a near-Gauss-Newton step (damping ≤ STEP_DAMPING_MAX) moves every
#: coefficient by at most this fraction of its standard error: a molecule or two still
#: walking out of a poor start (dropped afterwards at p < 1e-6) cannot hold the fit.
STEP_TOL_SE = 0.05
STEP_DAMPING_MAX = 1e-4
#: Molecules whose fit has p below this near the optimum are dropped from the fit:
#: ~1 in 10⁶ molecules the model describes would be.
OUTLIER_P = 1e-6
#: ... once a near-Gauss-Newton step moves no coefficient by more than this many
#: standard errors.
DROP_AFTER_SE = 0.5
#: At most this fraction of the molecules is dropped; beyond it they stay (and the fit
#: reports ``drop_limit_reached``): so many rejections are the model's fault.
MAX_DROPPED = 0.2
#: γ is kept in [GAMMA_MIN, 1]: at γ = 0 the orientation leaves the image.
GAMMA_MIN = 1e-3
#: Ridge added to every molecule's damped block, relative to its largest diagonal.
RIDGE = 1e-12
#: Per-molecule parameters, in the order of the fit's local blocks.
LOCAL_NAMES = ("x", "y", "d", "N", "b", "theta", "phi")


def _combine(fields, w):
    """Σ_a w_a f_a over the three dipole components of fields (6, ...) ordered (a, pol):
    the two polarisation fields (2, ...) of the dipole vector w."""
    return w[0] * fields[0:2] + w[1] * fields[2:4] + w[2] * fields[4:6]


class MoleculeModel(BeadModel):
    """Fixed or partially mobile dipole images and their exact derivatives, c_j included.

    Parameters
    ----------
    optics, noll, roi, oversampling
        As :class:`psflut.calibrate.BeadModel`.
    """

    def images(self, coeffs, x_nm, y_nm, d_nm, theta, phi, gamma=None,
               derivatives: bool = True):
        """Pixel values of unit-photon molecules and their derivatives.

        Parameters
        ----------
        coeffs : (J,) array_like
            Zernike coefficients, rad, in the order of ``noll``.
        x_nm, y_nm, d_nm : (n,) array_like
            Position relative to the ROI's central pixel centre, and defocus, nm.
        theta, phi : (n,) array_like
            Dipole inclination and azimuth, rad.
        gamma : (n,) array_like, optional
            Rotational constraint in [0, 1] (moment tensor γμμᵀ + (1 − γ)I/3); None: fixed
            dipoles and no γ derivative.
        derivatives : bool

        Returns
        -------
        img : (n, roi, roi) ndarray
            Normalised: the density integrates to 1 over the image plane.
        grads : (n, 5 + (γ given) + J, roi, roi) ndarray, only if ``derivatives``
            ∂/∂x, ∂/∂y, ∂/∂d (per nm), ∂/∂θ, ∂/∂φ (per rad), ∂/∂γ (with ``gamma``), then
            ∂/∂c_j (per rad).
        """
        c = np.asarray(coeffs, float)
        x, y, d, th, ph = (np.atleast_1d(np.asarray(v, float))
                           for v in (x_nm, y_nm, d_nm, theta, phi))
        mobile = gamma is not None
        g = np.atleast_1d(np.asarray(gamma, float)) if mobile else np.ones(x.size)
        phase = np.exp(1j * np.tensordot(c, self._zern, axes=1)) if c.size else 1.0
        base = self._fields * phase  # (6, N, N)
        n, r, q = x.size, self.roi, self.q
        n_local = 5 + mobile
        img = np.empty((n, r, r))
        grads = np.empty((n, n_local + c.size, r, r)) if derivatives else None
        mu, mu_t, mu_p = dipole_vector(th, ph)
        trace3 = np.trace(self.P) / 3.0
        for i in range(n):
            _stop.check()
            pupil6 = base * np.exp(1j * d[i] * self._kdef)
            ay, ax = self._dft_rows(x[i], y[i])
            if mobile:  # the isotropic part needs all six fields' moments
                e6, de6 = self._transforms(pupil6, ay, ax, derivatives)
                e = _combine(e6, mu[i])
                de = _combine(de6.swapaxes(0, 1), mu[i]).swapaxes(0, 1)
            else:  # its own two fields; θ and φ through the rows of all six
                rows6 = ay @ pupil6 if derivatives else None
                e, de = self._transforms(_combine(pupil6, mu[i]), ay, ax, derivatives,
                                         None if rows6 is None else _combine(rows6, mu[i]))
            fixed = np.sum(np.abs(e) ** 2, axis=0)
            power = mu[i] @ self.P @ mu[i]
            inten = g[i] * fixed
            norm = g[i] * power + (1.0 - g[i]) * trace3
            if mobile:
                iso = np.sum(np.abs(e6) ** 2, axis=0) / 3.0
                inten = inten + (1.0 - g[i]) * iso
            value = _pix(inten, r, q) * self.pixel_scale / norm
            img[i] = value
            if not derivatives:
                continue
            # ∂ intensity per parameter (the image is intensity / norm): x, y, d, θ, φ,
            # (γ), c_j; ∂ norm only for θ, φ (and γ).
            di = np.empty((n_local + c.size,) + fixed.shape)
            dn = np.zeros(n_local + c.size)
            di[:3], di[n_local:] = (g[i] * _dint(e, de[:3]), g[i] * _dint(e, de[3:]))
            if mobile:
                di[:3] += (1.0 - g[i]) / 3.0 * _dint(e6, de6[:3])
                di[n_local:] += (1.0 - g[i]) / 3.0 * _dint(e6, de6[3:])
            for k, dmu in ((3, mu_t[i]), (4, mu_p[i])):
                de_mu = _combine(e6, dmu) if mobile else _combine(rows6, dmu) @ ax.T
                di[k] = g[i] * _dint(e, de_mu)
                dn[k] = g[i] * 2.0 * (mu[i] @ self.P @ dmu)
            if mobile:
                di[5], dn[5] = fixed - iso, power - trace3
            grads[i] = (_pix(di, r, q) * self.pixel_scale - value * dn[:, None, None]) / norm
        return (img, grads) if derivatives else img


@dataclasses.dataclass
class InSituResult(FittedCoefficients):
    """What :func:`calibrate_molecules` found.

    Attributes
    ----------
    noll : tuple of int
    coefficients, standard_errors : (J,) ndarray, rad
    local : dict of str to (n,) ndarray
        Per molecule used, :data:`LOCAL_NAMES` (and ``gamma`` when fitted): x, y relative to
        the ROI's central pixel centre and d, nm; N, b photons; θ, φ rad.
    p_values_start : (n,) ndarray
        Goodness of fit of every molecule given, at the start.
    p_values : (m,) ndarray
        Goodness of fit of each molecule used, at the end.
    undetermined : list of int
        Noll indices whose standard error exceeds ``UNDETERMINED_SE_RAD``.
    reflected : bool
        The fit's optimum was the point-reflected partner (even-m coefficients, every d
        and every θ → π − θ negated together), returned as its mirror so that the
        astigmatism has the base recipe's sign (fitted again from there where the mirror
        is not exact: :func:`mirror_is_exact`).
    iterations : int
    converged : bool
    data, model : (m, R, R) ndarray
        ROIs of the molecules used (photons, read-noise term included) and the model.
    used : (n,) bool ndarray
        The molecules that stayed in the fit (the others were dropped at ``outlier_p``);
        ``local``, ``p_values``, ``data`` and ``model`` are theirs.
    drop_limit_reached : bool
        Dropping more would have left fewer than 1 − ``MAX_DROPPED`` of the molecules:
        the model itself fits badly.
    """

    noll: tuple
    coefficients: np.ndarray
    standard_errors: np.ndarray
    local: dict
    p_values_start: np.ndarray
    p_values: np.ndarray
    undetermined: list
    reflected: bool
    iterations: int
    converged: bool
    data: np.ndarray
    model: np.ndarray
    used: np.ndarray
    drop_limit_reached: bool = False


class _Problem:
    """The joint likelihood: data, read noise, the model and the parameter layout."""

    def __init__(self, model, data, rv, mobile):
        self.model, self.data, self.rv, self.mobile = model, data, rv, mobile
        self.n_local = len(LOCAL_NAMES) + mobile

    def mean(self, c, p, derivatives):
        """Expected counts (n, R, R) and, with ``derivatives``, the Jacobians of the local
        parameters (n, L, R·R) and of the coefficients (n, J, R·R)."""
        gamma = p[:, 7] if self.mobile else None
        out = self.model.images(c, p[:, 0], p[:, 1], p[:, 2], p[:, 5], p[:, 6], gamma,
                                derivatives)
        img, grads = out if derivatives else (out, None)
        mu = p[:, 3, None, None] * img + p[:, 4, None, None] + self.rv
        if not derivatives:
            return mu, None, None
        n, npx = img.shape[0], img[0].size
        scaled = p[:, 3, None, None] * grads.reshape(n, grads.shape[1], npx)
        jl = np.empty((n, self.n_local, npx))
        jl[:, :3] = scaled[:, :3]
        jl[:, 3] = img.reshape(n, npx)
        jl[:, 4] = 1.0
        jl[:, 5:] = scaled[:, 3:self.n_local - 2]
        return mu, jl, scaled[:, self.n_local - 2:]

    def normal_equations(self, mu, jl, jc):
        """Fisher blocks A (n, L, L), B (n, L, J), C (J, J) and scores g_l (n, L), g_c (J)."""
        n = mu.shape[0]
        w = 1.0 / mu.reshape(n, -1)
        r = self.data.reshape(n, -1) * w - 1.0
        a = np.einsum("nip,np,njp->nij", jl, w, jl, optimize=True)
        b = np.einsum("nip,np,njp->nij", jl, w, jc, optimize=True)
        cc = np.einsum("nip,np,njp->ij", jc, w, jc, optimize=True)
        return a, b, cc, np.einsum("nip,np->ni", jl, r), np.einsum("nip,np->i", jc, r)


def _schur_step(a, b, cc, gl, gc, lam_local, lam_c):
    """The damped joint step (δ local (n, L), δc (J,)) with the local blocks eliminated.

    Each molecule's block has its own damping ``lam_local`` (n,), the coefficients'
    ``lam_c``: a molecule far from its optimum damps its own step, not everyone's."""
    eye = np.eye(a.shape[1])
    diag = np.einsum("nii->ni", a)
    # plus a ridge of RIDGE × the block's largest diagonal: a parameter the data do not
    # touch (θ, φ of a freely rotating molecule) has a zero row, left unmoved
    ridge = RIDGE * diag.max(axis=1, keepdims=True)
    da = a + (lam_local[:, None] * diag + ridge)[:, :, None] * eye
    dc = cc + lam_c * np.diag(np.diag(cc))
    ainv_b = np.linalg.solve(da, b)  # (n, L, J)
    ainv_g = np.linalg.solve(da, gl[..., None])[..., 0]
    s = dc - np.einsum("nli,nlj->ij", b, ainv_b)
    step_c = np.linalg.solve(s, gc - np.einsum("nli,nl->i", b, ainv_g))
    step_l = ainv_g - np.einsum("nlj,j->nl", ainv_b, step_c)
    return step_l, step_c


def _standard_errors(a, b, cc):
    """The coefficients' standard errors: the diagonal of the inverse Schur complement
    (the molecules' parameters eliminated, their uncertainty included)."""
    try:
        s = cc - np.einsum("nli,nlj->ij", b, np.linalg.solve(a, b))
        return np.sqrt(np.maximum(np.diag(np.linalg.inv(s)), 0.0))
    except np.linalg.LinAlgError:
        return np.full(cc.shape[0], np.inf)


def _p_values(data, mu, n_params):
    dev = deviance(data, mu, axis=(1, 2))
    mean, var = deviance_moments(mu)
    return p_value(dev, mean.sum(axis=(1, 2)), var.sum(axis=(1, 2)), n_params)


def reflect(coefficients, noll, local):
    """The point-reflected partner of a solution: even-m coefficients, every defocus and
    every dipole's z component negated (θ → π − θ). Below the critical angle every image
    is unchanged (docs/calibration.md, "The z direction").

    Returns
    -------
    coefficients : (J,) ndarray
    local : (n, L) ndarray
    """
    mirrored = point_reflected(dict(zip(noll, coefficients)))
    c = np.array([mirrored[j] for j in noll])
    p = local.copy()
    p[:, 2] = -p[:, 2]
    p[:, 5] = math.pi - p[:, 5]
    return c, p


def calibrate_molecules(rois, read_var, optics: OpticalSystem, start: dict, noll=DEFAULT_NOLL,
                        fit_mobility: bool = False, max_iterations: int = 40,
                        progress: Callable | None = None, oversampling: int = OVERSAMPLING,
                        start_coefficients: dict | None = None,
                        outlier_p: float | None = OUTLIER_P) -> InSituResult:
    """Fit the Zernike coefficients ``noll`` to images of single molecules.

    Parameters
    ----------
    rois : (n, R, R) ndarray
        Each molecule's ROI in photons (camera offset and gain removed), odd R.
    read_var : (n, R, R) or (R, R) ndarray
        Read-noise variance per pixel, photons² (zeros without a camera file).
    optics : OpticalSystem
        The base system: its coefficients of ``noll`` start the fit (unless
        ``start_coefficients``), the others stay; its astigmatism's sign picks which of
        the two mirror-image optima is returned.
    start : mapping
        Per molecule (n,) arrays ``x``, ``y`` (nm from the ROI's central pixel centre),
        ``d`` (nm), ``N``, ``b`` (photons), ``theta``, ``phi`` (rad), and ``gamma`` with
        ``fit_mobility``: for example a table fit with the orientation free.
    noll : sequence of int
        Fitted Noll indices (each ≥ 5: piston, tilts and defocus are absorbed by each
        molecule's position and defocus).
    fit_mobility : bool
        Fit each molecule's γ (wobbling dipoles).
    max_iterations : int
    progress : callable, optional
        Called with (iteration, deviance) after each iteration.
    oversampling : int
        Sub-samples per pixel and axis of the model.
    start_coefficients : mapping of int to float, optional
        Start values of the coefficients instead of the optics' own.
    outlier_p : float or None
        Once the coefficients are within half a standard error of their optimum, molecules
        whose fit has a p-value below this are dropped (two molecules in one ROI, a
        start in a wrong optimum, a cosmic ray) and the fit goes on without them; None
        keeps every molecule.

    Returns
    -------
    InSituResult
    """
    data = np.asarray(rois, float)
    if data.ndim != 3 or data.shape[1] != data.shape[2] or data.shape[1] % 2 == 0:
        raise InputError(f"rois must be (n, R, R) with an odd R, got {data.shape}")
    noll = tuple(int(j) for j in noll)
    if not noll or min(noll) < 5 or len(set(noll)) != len(noll):
        raise InputError(f"noll must list distinct Noll indices >= 5 (1-4 are absorbed by "
                         f"each molecule's position and defocus), got {noll}")
    n, roi = data.shape[0], data.shape[1]
    names = LOCAL_NAMES + (("gamma",) if fit_mobility else ())
    missing = [k for k in names if k not in start]
    if missing:
        raise InputError(f"start needs {', '.join(missing)}")
    try:
        p = np.stack([np.broadcast_to(np.asarray(start[k], float), (n,)) for k in names], 1)
        rv = np.broadcast_to(np.asarray(read_var, float), data.shape)
    except ValueError as exc:
        raise InputError(f"start values must be (n,) = ({n},) arrays and read_var "
                         f"(n, R, R) or (R, R): {exc}") from None
    if n * roi * roi <= len(noll) + n * len(names):
        raise InputError(f"{n} molecules are too few for {len(noll)} Zernike coefficients")
    if not (np.all(np.isfinite(data)) and np.all(np.isfinite(p)) and np.all(np.isfinite(rv))):
        raise InputError("rois, read_var and start values must be finite")
    if fit_mobility:
        p[:, 7] = np.clip(p[:, 7], GAMMA_MIN, 1.0)
    model = MoleculeModel(optics, noll, roi, oversampling)
    fit = _Fit(_Problem(model, data + rv, rv, fit_mobility), p)
    c = np.array([(start_coefficients or optics.zernike).get(j, 0.0) for j in noll], float)
    p_start = _p_values(fit.prob.data, fit.prob.mean(c, p, False)[0], len(names))
    c, it, converged = _iterate(fit, c, max_iterations, progress, outlier_p)
    reflected = astigmatism_flipped(c, noll, optics)
    if reflected:
        c, fit.p = reflect(c, noll, fit.p)
        if not mirror_is_exact(optics, noll):  # only near an optimum there: fit again
            c, more, converged = _iterate(fit, c, max_iterations, progress, None)
            it += more
    mu, jl, jc = fit.prob.mean(c, fit.p, True)
    a, b, cc, _, _ = fit.prob.normal_equations(mu, jl, jc)
    se = _standard_errors(a, b, cc)
    p = fit.p
    undetermined = [j for j, s_ in zip(noll, se) if not s_ <= UNDETERMINED_SE_RAD]
    local = {k: p[:, i].copy() for i, k in enumerate(names)}
    local["theta"], local["phi"] = _canonical_angles(local["theta"], local["phi"])
    used = np.zeros(n, bool)
    used[fit.index] = True
    n_params = len(names) + len(noll) / used.sum()
    return InSituResult(noll, c, se, local, p_start, _p_values(fit.prob.data, mu, n_params),
                        undetermined, reflected, it, converged and not fit.failed,
                        fit.prob.data, mu, used, fit.drop_limit_reached)


def _iterate(fit, c, max_iterations, progress, outlier_p):
    """Levenberg–Marquardt steps from ``c`` and ``fit.p`` until converged; molecules at p
    below ``outlier_p`` near the optimum leave ``fit``. Returns (c, iterations,
    converged)."""
    names = fit.p.shape[1]
    mu, jl, jc = fit.prob.mean(c, fit.p, True)
    dev_m = deviance(fit.prob.data, mu, axis=(1, 2))
    lam_m, lam_c, converged, it = np.full(fit.p.shape[0], 1e-3), 1e-3, False, 0
    for it in range(1, max_iterations + 1):
        _stop.check()
        a, b, cc, gl, gc = fit.prob.normal_equations(mu, jl, jc)
        step = fit.step(a, b, cc, gl, gc, c, dev_m, lam_m, lam_c)
        if step is None:
            converged = True  # no improving step: at the optimum to working precision
            break
        p_new, c, dev_new, lam_m, lam_c, damped = step
        change = float(dev_m.sum() - dev_new.sum())
        fit.p, dev_m = p_new, dev_new
        mu, jl, jc = fit.prob.mean(c, fit.p, True)
        if progress is not None:
            progress(it, float(dev_m.sum()))
        se = _standard_errors(a, b, cc)
        moved = float(np.max(np.abs(fit.last_c) / np.maximum(se, 1e-300)))
        if outlier_p is not None and damped <= STEP_DAMPING_MAX and moved <= DROP_AFTER_SE:
            poor = _p_values(fit.prob.data, mu, names + c.size / fit.p.shape[0]) < outlier_p
            if poor.any() and fit.index.size - poor.sum() < (1 - MAX_DROPPED) * fit.n_given:
                fit.drop_limit_reached = True  # the model, not a few starts, is at fault
            elif poor.any():
                keep = ~poor
                fit.drop(keep)
                mu, jl, jc, dev_m, lam_m = mu[keep], jl[keep], jc[keep], dev_m[keep], \
                    lam_m[keep]
                continue
        if (damped <= STEP_DAMPING_MAX and moved <= STEP_TOL_SE) or (
                change < 1e-6 * max(1.0, float(dev_m.sum()))
                and np.max(np.abs(fit.last_c)) < 1e-5):
            converged = True
            break
    return c, it, converged


class _Fit:
    """The molecules still in the fit, their parameters, and one damped step."""

    def __init__(self, prob: _Problem, p):
        self.prob, self.p = prob, p
        self.index = np.arange(p.shape[0])
        self.n_given = p.shape[0]
        #: More than MAX_DROPPED of the molecules would have been dropped.
        self.drop_limit_reached = False
        self.floor = -prob.rv.min(axis=(1, 2))
        self.last_c = np.zeros(0)
        #: Every try of a step met a singular system (the fit stopped short).
        self.failed = False

    def drop(self, keep):
        """Only the molecules ``keep`` (bool over those still in) from now on."""
        prob = self.prob
        self.prob = _Problem(prob.model, prob.data[keep], prob.rv[keep], prob.mobile)
        self.p, self.index, self.floor = self.p[keep], self.index[keep], self.floor[keep]

    def step(self, a, b, cc, gl, gc, c, dev_m, lam_m, lam_c):
        """The first damped step that lowers the total deviance (up to 12 tries).

        Returns None when none does, else (p, c, per-molecule deviance, next lam_m, next
        lam_c, the lam_c used)."""
        lam_m = lam_m.copy()
        singular = 0
        for _ in range(12):
            try:
                step_l, step_c = _schur_step(a, b, cc, gl, gc, lam_m, lam_c)
            except np.linalg.LinAlgError:
                lam_m, lam_c, singular = lam_m * 10.0, lam_c * 10.0, singular + 1
                continue
            p_new, c_new = self.p + step_l, c + step_c
            if self.prob.mobile:
                p_new[:, 7] = np.clip(p_new[:, 7], GAMMA_MIN, 1.0)
            # a molecule whose step leaves N > 0, b > −read variance stays where it is
            # (more damped from now on): one such molecule must not veto everyone's step
            outside = (p_new[:, 3] <= 0) | (p_new[:, 4] <= self.floor)
            p_new[outside] = self.p[outside]
            lam_m[outside] *= 10.0
            mu_new = self.prob.mean(c_new, p_new, False)[0]
            dev_new = np.where(np.all(mu_new > 0, axis=(1, 2)),
                               deviance(self.prob.data, mu_new, axis=(1, 2)), math.inf)
            worse = dev_new > dev_m
            if dev_new.sum() <= dev_m.sum():
                self.last_c = step_c
                lam_next = np.clip(np.where(worse, lam_m * 10.0, lam_m / 10.0), 1e-7, 1e8)
                return p_new, c_new, dev_new, lam_next, max(lam_c / 10.0, 1e-7), lam_c
            lam_c *= 10.0
            lam_m[worse] *= 10.0
        self.failed = singular == 12
        return None


def astigmatism_flipped(c, noll, optics) -> bool:
    """The fitted astigmatism (the larger of the base recipe's Z5, Z6) has the other sign
    than the base recipe's."""
    base = {j: optics.zernike.get(j, 0.0) for j in (5, 6) if j in noll}
    base = {j: v for j, v in base.items() if v != 0.0}
    if not base:
        return False
    j = max(base, key=lambda k: abs(base[k]))
    return bool(c[noll.index(j)] * base[j] < 0)


def mirror_is_exact(optics: OpticalSystem, noll) -> bool:
    """The mirror partner (:func:`reflect`) gives exactly the same images: no light above
    the critical angle of any interface (the Fresnel coefficients real) and no even-m
    coefficient held fixed outside ``noll`` (it would not be negated)."""
    below = optics.na <= min(optics.n_sample, optics.n_intermediate)
    fixed_even = any(v != 0.0 and noll_to_nm(j)[1] % 2 == 0
                     for j, v in optics.zernike.items() if j not in noll)
    return below and not fixed_even


def _canonical_angles(theta, phi):
    """θ in [0, π/2], φ in (−π, π]: μ and −μ are the same dipole."""
    mu = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1)
    mu = np.where(mu[:, 2:3] < 0, -mu, mu)
    return np.arccos(np.clip(mu[:, 2], -1.0, 1.0)), np.arctan2(mu[:, 1], mu[:, 0])


def select_molecules(cols: dict, shape, roi: int, max_molecules: int) -> np.ndarray:
    """Localizations fit for calibration: converged, their ROI inside the frame, no other
    localization of the frame within ``roi`` px (its light would be in the ROI), the
    ``max_molecules`` brightest.

    Parameters
    ----------
    cols : mapping
        Localization columns (``frame``, ``x_px``, ``y_px``, ``photons``, ``status``) as
        :func:`psflut.localize` returns them.
    shape : (height, width)
    roi : int
    max_molecules : int

    Returns
    -------
    (m,) int ndarray
        Indices into the columns, brightest first.
    """
    from .status import FitStatus

    frame = np.asarray(cols["frame"])
    x, y = np.asarray(cols["x_px"], float), np.asarray(cols["y_px"], float)
    half = roi // 2
    r, c = np.rint(y).astype(int), np.rint(x).astype(int)
    ok = ((np.asarray(cols["status"]) == FitStatus.CONVERGED) & (r >= half) & (c >= half)
          & (r < shape[0] - half) & (c < shape[1] - half))
    alone = np.ones(frame.size, bool)
    for f in np.unique(frame):
        idx = np.nonzero(frame == f)[0]
        if idx.size > 1:
            dist = np.hypot(x[idx, None] - x[idx], y[idx, None] - y[idx])
            np.fill_diagonal(dist, np.inf)
            alone[idx] = dist.min(axis=1) >= roi
    keep = np.nonzero(ok & alone)[0]
    order = np.argsort(-np.asarray(cols["photons"], float)[keep], kind="stable")
    return keep[order[:max_molecules]]
