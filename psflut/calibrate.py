"""Calibration: the microscope's Zernike aberrations from a z-stack of beads.

A bead is a freely rotating emitter: its image is the sum of the x, y and z dipole
images, normalised (docs/physics.md §6). The pupil phase Σ_j c_j Z_j enters the pupil
field as a factor exp(i Σ c_j Z_j), so ∂E/∂c_j = i Z_j E exactly. Because every Zernike
polynomial is a polynomial in the pupil coordinates (kx, ky), the derivative images for
all c_j follow from the "moment" transforms Σ_k A_y(y, ky) ky^n P(k) A_x(x, kx) kx^m of
monomials kx^m ky^n (m + n ≤ the highest radial order), which also give the x and y
derivatives: one first matrix product per power of ky instead of one per coefficient.

Estimation is Poisson maximum likelihood over all planes and beads jointly (the
camera's read noise as in the fitter): per bead x, y and a focus offset, per bead and
plane the photons and the background; shared, the coefficients. Levenberg–Marquardt on
the exact Fisher matrix; standard errors from its inverse (nuisance parameters
included). See docs/calibration.md.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import numpy as np

from . import _stop
from ._roi import rim
from .errors import InputError
from .gof import deviance, deviance_moments, p_value
from .optics import OpticalSystem
from .pupil import (defocus_phase_per_nm, dipole_pupil_fields, noll_to_nm, pupil_grid,
                    zernike_noll)

__all__ = ["BeadModel", "CalibrationResult", "calibrate_stack", "find_beads", "point_reflected",
           "parse_noll_range", "DEFAULT_NOLL"]

#: Coefficients fitted by default: not piston (1), tilts (2, 3; the bead positions
#: absorb them) or defocus (4; the bead focus offsets absorb it).
DEFAULT_NOLL = tuple(range(5, 16))
#: A coefficient whose standard error exceeds this is reported as not determined.
UNDETERMINED_SE_RAD = 0.05
#: Pixel-integration sub-samples per pixel and axis of the calibration model.
OVERSAMPLING = 3


def parse_noll_range(text: str) -> tuple[int, ...]:
    """``"5-15"`` or ``"5,6,11"`` → Noll indices (each ≥ 5)."""
    out = []
    try:
        for part in str(text).split(","):
            part = part.strip()
            if "-" in part:
                a, b = (int(v) for v in part.split("-", 1))
                out.extend(range(a, b + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise InputError(f"--zernike must be Noll indices like 5-15 or 5,6,11, got {text!r}") \
            from None
    if not out or min(out) < 5 or len(set(out)) != len(out):
        raise InputError(f"--zernike must list distinct Noll indices >= 5 (1-4 are piston, "
                         f"tilt and defocus, absorbed per bead), got {text!r}")
    return tuple(sorted(out))


class BeadModel:
    """Isotropic-emitter images and their exact derivatives for a set of coefficients.

    Parameters
    ----------
    optics : OpticalSystem
        Its Zernike coefficients for indices not in ``noll`` stay in the pupil (fixed);
        those in ``noll`` are replaced by the values passed to :meth:`images`.
    noll : sequence of int
        The fitted Noll indices.
    roi : int
        Odd ROI size, pixels.
    oversampling : int
        Sub-samples per pixel and axis.
    """

    def __init__(self, optics: OpticalSystem, noll, roi: int,
                 oversampling: int = OVERSAMPLING):
        self.optics = optics
        self.noll = tuple(int(j) for j in noll)
        self.roi = int(roi)
        self.q = int(oversampling)
        grid = pupil_grid(optics)
        self.grid = grid
        fixed = {j: v for j, v in optics.zernike.items() if j not in self.noll}
        fields = dipole_pupil_fields(optics.replace(zernike=fixed), grid)  # (3, 2, N, N)
        self._fields = fields.reshape(6, *fields.shape[2:])
        n_in = grid.mask.sum()
        f = fields.reshape(3, -1)
        #: Pupil-power matrix P (docs/physics.md §6): a dipole μ collects μᵀPμ.
        self.P = np.real(f @ f.conj().T) / n_in
        p = optics.pixel_size_nm
        #: Pixel value per unit intensity density and unit pupil power.
        self.pixel_scale = (p * grid.dk_per_nm / (2 * math.pi)) ** 2 / n_in
        self._scale = self.pixel_scale / np.trace(self.P)
        self._kdef = defocus_phase_per_nm(optics, grid)
        self._zern = np.zeros((len(self.noll),) + grid.rho.shape)
        for i, j in enumerate(self.noll):
            self._zern[i] = np.where(grid.mask, zernike_noll(j, grid.rho, grid.azimuth), 0.0)
        # Monomial coefficients of each Z_j in (kx, ky) / (k0 NA) (exact: a polynomial).
        self.degree = max([noll_to_nm(j)[0] for j in self.noll] + [1])
        self._monomials = [(m, n) for n in range(self.degree + 1)
                           for m in range(self.degree + 1 - n)]
        u = grid.k_per_nm / (optics.k0_per_nm * optics.na)
        X, Y = np.meshgrid(u, u)
        inside = grid.mask
        basis = np.stack([X[inside] ** m * Y[inside] ** n for m, n in self._monomials], axis=1)
        coef, *_ = np.linalg.lstsq(basis, self._zern[:, inside].T, rcond=None)
        self._zmono = coef.T  # (J, n_monomials)
        self._u = u
        step = p / self.q
        self._sub = (np.arange(self.roi * self.q) - (self.roi * self.q - 1) / 2) * step
        self._dft0 = np.exp(-1j * self._sub[:, None] * grid.k_per_nm[None, :])  # (M, N)

    def images(self, coeffs, x_nm, y_nm, d_nm, derivatives: bool = True):
        """Pixel values of unit-photon beads and their derivatives.

        Parameters
        ----------
        coeffs : (J,) array_like
            Zernike coefficients, rad, in the order of ``noll``.
        x_nm, y_nm, d_nm : (n,) array_like
            Bead position relative to the ROI's central pixel centre, and defocus, nm.

        Returns
        -------
        img : (n, roi, roi) ndarray
        grads : (n, 3 + J, roi, roi) ndarray, only if ``derivatives``
            ∂/∂x, ∂/∂y, ∂/∂d (per nm), then ∂/∂c_j (per rad).
        """
        c = np.asarray(coeffs, float)
        x, y, d = (np.atleast_1d(np.asarray(v, float)) for v in (x_nm, y_nm, d_nm))
        phase = np.exp(1j * np.tensordot(c, self._zern, axes=1)) if c.size else 1.0
        base = self._fields * phase  # (6, N, N)
        n, r, q = x.size, self.roi, self.q
        img = np.empty((n, r, r))
        grads = np.empty((n, 3 + c.size, r, r)) if derivatives else None
        for i in range(n):
            _stop.check()
            pupil = base * np.exp(1j * d[i] * self._kdef)  # (6, N, N)
            ay, ax = self._dft_rows(x[i], y[i])
            e, de = self._transforms(pupil, ay, ax, derivatives)
            img[i] = _pix(np.sum(np.abs(e) ** 2, axis=0), r, q) * self._scale
            if derivatives:
                grads[i] = _pix(_dint(e, de), r, q) * self._scale
        return (img, grads) if derivatives else img


    def _dft_rows(self, x_nm, y_nm):
        """The DFT matrices (M, N) from the pupil to the sub-sampled ROI rows and columns of
        an emitter at (x_nm, y_nm) (the position enters as a phase ramp)."""
        k = self.grid.k_per_nm
        # exp(−i (s − y) k) = exp(−i s k) · exp(i y k): N exponentials per emitter, not M N
        return self._dft0 * np.exp(1j * y_nm * k), self._dft0 * np.exp(1j * x_nm * k)

    def _transforms(self, pupil, ay, ax, derivatives: bool, rows=None):
        """Image fields of pupil fields and their exact derivative fields.

        Parameters
        ----------
        pupil : (F, N, N) complex ndarray
            Pupil fields (defocus and aberration phase applied).
        ay, ax : (M, N) complex ndarray
            From :meth:`_dft_rows`.
        derivatives : bool
        rows : (F, M, N) complex ndarray, optional
            ``ay @ pupil`` when the caller has it already.

        Returns
        -------
        e : (F, M, M) complex ndarray
        de : (3 + J, F, M, M) complex ndarray
            ∂e/∂x, ∂e/∂y, ∂e/∂d (per nm), then ∂e/∂c_j (per rad); empty (length 0)
            without ``derivatives``.
        """
        pows = range(self.degree + 1) if derivatives else range(1)
        # rows: Y_n = (A_y · u_y^n) @ P for each power n of the pupil's y coordinate
        yn = {pw: (ay * self._u[None, :] ** pw) @ pupil for pw in pows
              if pw or rows is None}  # (F, M, N)
        if rows is not None:
            yn[0] = rows
        e = yn[0] @ ax.T  # (F, M, M)
        if not derivatives:
            return e, np.empty((0,) + e.shape, complex)
        # Moment transforms M_mn = Σ A_y u_y^n P A_x^T u_x^m (u = k / (k0 NA)): the Zernike
        # derivatives are combinations of them, and so are ∂E/∂x0 = i k0 NA M_10 and
        # ∂E/∂y0 = i k0 NA M_01 (the rows Y_n are shared, not recomputed).
        moments = np.stack([e if (m, pw) == (0, 0) else yn[pw] @ (ax * self._u[None, :] ** m).T
                            for m, pw in self._monomials])  # (T, F, M, M)
        kna = 1j * self.optics.k0_per_nm * self.optics.na
        de = np.empty((3 + self._zmono.shape[0],) + e.shape, complex)
        de[0] = kna * moments[self._monomials.index((1, 0))]
        de[1] = kna * moments[self._monomials.index((0, 1))]
        de[2] = (ay @ (pupil * (1j * self._kdef))) @ ax.T
        de[3:] = 1j * np.tensordot(self._zmono, moments, axes=1)
        return e, de


def _pix(a, r, q):
    """Sub-samples (..., r q, r q) → pixel means (..., r, r)."""
    return a.reshape(a.shape[:-2] + (r, q, r, q)).mean(axis=(-3, -1))


def _dint(e, de):
    """∂|e|² summed over the fields: 2 Re Σ_f conj(e_f) ∂e_f, for ∂e (..., F, M, M)."""
    return 2.0 * np.real(np.einsum("fij,...fij->...ij", e.conj(), de))


class FittedCoefficients:
    """What every calibration result has: ``noll``, ``coefficients``, ``data``, ``model``."""

    @property
    def deviance(self) -> float:
        """Poisson deviance of the fit over all its data."""
        return float(deviance(self.data, self.model))

    def zernike(self, base: dict) -> dict:
        """``base`` with the fitted coefficients (zeros dropped) as an optics mapping."""
        out = {int(k): float(v) for k, v in dict(base).items() if int(k) not in self.noll}
        out.update({j: float(round(c, 5)) for j, c in zip(self.noll, self.coefficients)})
        return {j: v for j, v in sorted(out.items()) if v != 0.0}


@dataclasses.dataclass
class CalibrationResult(FittedCoefficients):
    """What :func:`calibrate_stack` found.

    Attributes
    ----------
    noll : tuple of int
    coefficients, standard_errors : (J,) ndarray, rad
    beads : (B, 2) ndarray
        Bead positions in the stack's plane 0, (x_px, y_px) in camera pixels.
    drift_nm : (K, 2) ndarray
        Lateral drift of plane k against plane 0, (x, y) nm, shared by every bead (zeros
        when not fitted).
    focus_offsets_nm : (B,) ndarray
    photons, background : (B, K) ndarray
        Per bead and plane.
    plane_p_values : (K,) ndarray
        Goodness of fit of each plane over all beads (docs/fitting.md).
    undetermined : list of int
        Noll indices whose standard error exceeds ``UNDETERMINED_SE_RAD``.
    iterations : int
    converged : bool
    data, model : (B, K, R, R) ndarray
        ROIs (photons, read-noise term included) and the fitted model.
    """

    noll: tuple
    coefficients: np.ndarray
    standard_errors: np.ndarray
    beads: np.ndarray
    focus_offsets_nm: np.ndarray
    photons: np.ndarray
    background: np.ndarray
    plane_p_values: np.ndarray
    undetermined: list
    iterations: int
    converged: bool
    data: np.ndarray
    model: np.ndarray
    defocus_nm: np.ndarray
    drift_nm: np.ndarray



def point_reflected(zernike: dict) -> dict:
    """The coefficients with every even-m term negated: with every defocus negated too,
    the pupil phase W(k) + d k_z becomes −W(−k) − d k_z, the image field its complex
    conjugate, and every image is unchanged (docs/calibration.md, "The z direction")."""
    return {j: (-c if noll_to_nm(j)[1] % 2 == 0 else c) for j, c in zernike.items()}


def find_beads(stack_photons, read_var, roi: int, min_separation_px: float | None = None,
               threshold: float = 8.0):
    """Isolated beads on the stack's mean projection (the detector of ``localize``).

    The mean over the planes, not the maximum: an aberrated bead's defocused images fall
    on different pixels, so its maximum projection has several maxima (16 for 6 beads
    with 0.3 rad aberrations over ±750 nm), its mean one. The difference-of-Gaussians
    widths (1.5, 4 px) and a maximum per ROI/2 radius make one candidate per bead.

    Returns
    -------
    rows, cols : (B,) int arrays
        Centre pixel of each bead.
    dropped : int
        Candidates dropped at the border or too close to another.
    """
    from .localize import LocalizeSettings, detect  # the pipeline's detector
    k = stack_photons.shape[0]
    projection = np.mean(stack_photons, axis=0)
    sep = roi if min_separation_px is None else min_separation_px
    settings = LocalizeSettings(threshold=threshold, min_separation_px=float(sep),
                                nms_radius_px=max(2, roi // 2), sigma_px=(1.5, 4.0))
    rows, cols, border, close = detect(projection, np.asarray(read_var) / k, settings, roi)
    return rows, cols, border + close


def calibrate_stack(stack_photons: np.ndarray, read_var: np.ndarray, optics: OpticalSystem,
                    defocus_nm: np.ndarray, noll=DEFAULT_NOLL, roi: int = 15,
                    start=None, max_iterations: int = 40, progress: Callable | None = None,
                    beads=None, drift: bool = True) -> CalibrationResult:
    """Fit the Zernike coefficients ``noll`` to a bead z-stack.

    Parameters
    ----------
    stack_photons : (K, H, W) ndarray
        Planes in photons (camera offset and gain removed).
    read_var : (H, W) ndarray
        Read-noise variance per pixel, photons² (zeros without a camera file).
    optics : OpticalSystem
        Everything but the fitted coefficients (those not fitted are kept fixed).
    defocus_nm : (K,) array_like
        Defocus of each plane in psflut's convention, nm.
    noll : sequence of int
    roi : int
        Odd ROI size around each bead, pixels.
    start : mapping of int to float, optional
        Start coefficients (default: the optics' own).
    max_iterations : int
    progress : callable, optional
        Called with (iteration, deviance) after each iteration.
    beads : (rows, cols), optional
        Bead centre pixels (default :func:`find_beads`).
    drift : bool
        Fit a lateral shift (x, y) of every plane against plane 0, shared by all beads:
        stage drift or piezo crosstalk while the stack was taken. Unmodelled, 0.25 px per
        plane (13 planes) sends Z6 from 0.55 to 0.59 rad, 50 standard errors off.

    Returns
    -------
    CalibrationResult
    """
    stack = np.asarray(stack_photons, float)
    if stack.ndim != 3:
        raise InputError(f"the bead stack must be (planes, height, width), got {stack.shape}")
    K = stack.shape[0]
    dz = np.asarray(defocus_nm, float).ravel()
    if dz.size != K:
        raise InputError(f"{dz.size} defocus values for {K} planes")
    noll = tuple(noll)
    if K < len(noll) + 3:
        raise InputError(f"{K} planes are too few for {len(noll)} Zernike coefficients "
                         f"(need at least {len(noll) + 3}); take more planes or fit fewer "
                         "(--zernike)")
    if not np.all(np.isfinite(stack)):
        k = int(np.nonzero(~np.isfinite(stack).all(axis=(1, 2)))[0][0])
        raise InputError(f"the bead stack has NaN or inf pixels (plane {k})")
    read_var = np.broadcast_to(np.asarray(read_var, float), stack.shape[1:])
    if beads is None:
        rows, cols, _ = find_beads(stack, read_var, roi)
    else:
        rows, cols = (np.asarray(v, int) for v in beads)
    if rows.size == 0:
        raise InputError("no isolated beads found in the stack's mean projection")
    half = roi // 2
    fixed = {j: v for j, v in optics.zernike.items() if j not in noll}
    base_optics = optics.replace(zernike=fixed)
    model = BeadModel(base_optics, noll, roi)
    # Data ROIs (photons + read-noise variance, as in the fitter).
    B = rows.size
    data = np.empty((B, K, roi, roi))
    rv = np.empty((B, roi, roi))
    for b, (r0, c0) in enumerate(zip(rows, cols)):
        data[b] = stack[:, r0 - half:r0 + half + 1, c0 - half:c0 + half + 1]
        rv[b] = read_var[r0 - half:r0 + half + 1, c0 - half:c0 + half + 1]
    data = data + rv[:, None]
    c = np.array([(start or optics.zernike).get(j, 0.0) for j in noll], float)
    # Per-bead start: centroid over the planes, focus offset 0; photons and background
    # per plane from the ROI sum and its rim.
    pix = optics.pixel_size_nm
    ax = (np.arange(roi) - half) * pix
    bg = np.maximum(np.median(rim(data), axis=-1) - rv.mean(axis=(1, 2))[:, None], 1e-3)
    net = np.maximum(data - bg[..., None, None] - rv[:, None], 0.0)
    if drift:  # per-plane centroids: the beads' mean path starts the drift
        per = np.maximum(net.sum(axis=(-2, -1)), 1e-9)
        px = np.einsum("bkij,j->bk", net, ax) / per
        py = np.einsum("bkij,i->bk", net, ax) / per
        sx, sy = (np.mean(v - v[:, :1], axis=0) for v in (px, py))
        x, y = np.mean(px - sx, axis=1), np.mean(py - sy, axis=1)
    else:
        sx, sy = np.zeros(K), np.zeros(K)
        tot = net.sum(axis=(-2, -1)).sum(axis=1)
        x = np.einsum("bkij,j->b", net, ax) / tot
        y = np.einsum("bkij,i->b", net, ax) / tot
    delta = np.zeros(B)
    photons = np.maximum(net.sum(axis=(-2, -1)) / 0.85, 1.0)
    J = len(noll)

    def evaluate(c, x, y, delta, sx, sy, want):
        img = np.empty((B, K, roi, roi))
        grads = np.empty((B, K, 3 + J, roi, roi)) if want else None
        for b in range(B):
            out = model.images(c, x[b] + sx, y[b] + sy, dz + delta[b], want)
            if want:
                img[b], grads[b] = out
            else:
                img[b] = out
        return img, grads

    def mean_of(img, photons, bg):
        return photons[..., None, None] * img + bg[..., None, None] + rv[:, None]

    lam = 1e-3
    img, grads = evaluate(c, x, y, delta, sx, sy, True)
    mu = mean_of(img, photons, bg)
    dev = float(deviance(data, mu))
    converged = False
    it = 0
    n_local = 2 * B * K
    n_bead = 3 * B
    n_drift = 2 * (K - 1) if drift else 0
    first_c = n_local + n_bead + n_drift
    for it in range(1, max_iterations + 1):
        _stop.check()
        H, g = _normal_equations(data, mu, img, grads, photons, B, K, J, drift)
        accepted = False
        for _ in range(12):
            A = H + lam * np.diag(np.diag(H))
            try:
                step = np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            ph_new = photons + step[:B * K].reshape(B, K)
            bg_new = bg + step[B * K:2 * B * K].reshape(B, K)
            sb = step[n_local:n_local + n_bead].reshape(B, 3)
            x_new, y_new, d_new = x + sb[:, 0], y + sb[:, 1], delta + sb[:, 2]
            sd = step[n_local + n_bead:first_c].reshape(-1, 2)
            sx_new = sx + np.concatenate([[0.0], sd[:, 0]])
            sy_new = sy + np.concatenate([[0.0], sd[:, 1]])
            c_new = c + step[first_c:]
            if np.any(ph_new <= 0) or np.any(bg_new < -rv.min()):
                lam *= 10.0
                continue
            img_new, grads_new = evaluate(c_new, x_new, y_new, d_new, sx_new, sy_new, True)
            mu_new = mean_of(img_new, ph_new, bg_new)
            if np.any(mu_new <= 0):
                lam *= 10.0
                continue
            dev_new = float(deviance(data, mu_new))
            if dev_new <= dev:
                accepted = True
                break
            lam *= 10.0
        if not accepted:
            converged = True  # no improving step: at the optimum to working precision
            break
        change = dev - dev_new
        photons, bg, x, y, delta, c = ph_new, bg_new, x_new, y_new, d_new, c_new
        sx, sy = sx_new, sy_new
        img, grads, mu, dev = img_new, grads_new, mu_new, dev_new
        lam = max(lam / 10.0, 1e-7)
        if progress is not None:
            progress(it, dev)
        if change < 1e-6 * max(1.0, dev) and np.max(np.abs(step[first_c:])) < 1e-5:
            converged = True
            break
    H, _ = _normal_equations(data, mu, img, grads, photons, B, K, J, drift)
    try:
        cov = np.linalg.inv(H)
        se = np.sqrt(np.maximum(np.diag(cov)[first_c:], 0.0))
    except np.linalg.LinAlgError:
        se = np.full(J, np.inf)
    mom_mean, mom_var = deviance_moments(mu)
    # Per plane: its 2 B photon/background parameters and its share of the rest.
    plane_p = p_value(deviance(data, mu, axis=(0, 2, 3)), mom_mean.sum(axis=(0, 2, 3)),
                      mom_var.sum(axis=(0, 2, 3)), 2 * B + (3 * B + n_drift + J) / K)
    undetermined = [j for j, s in zip(noll, se) if not s <= UNDETERMINED_SE_RAD]
    beads_xy = np.stack([cols + x / pix, rows + y / pix], axis=1)
    return CalibrationResult(noll, c, se, beads_xy, delta, photons, bg, plane_p, undetermined,
                             it, converged, data, mu, dz, np.stack([sx, sy], axis=1))


def _normal_equations(data, mu, img, grads, photons, B, K, J, drift):
    """Fisher matrix H and score g of all parameters, order (N, b, bead x y d, drift x y
    of planes 1..K-1, c)."""
    r = data / mu - 1.0  # score: ∂logL/∂θ = Σ (z/μ − 1) ∂μ/∂θ
    fish = 1.0 / mu
    n_local = 2 * B * K
    n_drift = 2 * (K - 1) if drift else 0
    npar = n_local + 3 * B + n_drift + J
    H = np.zeros((npar, npar))
    g = np.zeros(npar)
    # Jacobian blocks per (b, k): dμ/dN = img, dμ/db = 1, dμ/d(x,y,d) = N ∂img, dμ/dc = N ∂img
    for b in range(B):
        for k in range(K):
            moves = drift and k > 0  # plane k's drift: ∂μ/∂(sx, sy) = ∂μ/∂(x, y)
            jac = np.empty((2 + 3 + 2 * moves + J, img.shape[-2] * img.shape[-1]))
            jac[0] = img[b, k].ravel()
            jac[1] = 1.0
            dpos = photons[b, k] * grads[b, k].reshape(3 + J, -1)
            jac[2:5] = dpos[:3]
            if moves:
                jac[5:7] = dpos[:2]
            jac[5 + 2 * moves:] = dpos[3:]
            f = fish[b, k].ravel()
            rr = r[b, k].ravel()
            own_drift = n_local + 3 * B + 2 * (k - 1) + np.arange(2) if moves else []
            idx = np.concatenate([[b * K + k, B * K + b * K + k],
                                  n_local + 3 * b + np.arange(3), own_drift,
                                  n_local + 3 * B + n_drift + np.arange(J)]).astype(int)
            H[np.ix_(idx, idx)] += (jac * f) @ jac.T
            g[idx] += jac @ rr
    return H, g
