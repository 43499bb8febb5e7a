"""The direct model: pixel-integrated fixed-dipole PSF with exact derivatives.

Implements docs/physics.md §5–§6. The image field is a matrix DFT of the pupil field,
evaluated on any output grid (an equivalent of the chirp-z transform for the small,
arbitrary-pitch grids used here); the emitter position enters as a phase ramp folded
into the DFT matrices, defocus as a pupil phase. Derivatives in x, y and d multiply the
pupil by the derivative of the phase; θ and φ go through the dipole basis. No finite
differences anywhere.

Normalisation: a pixel value is ``pixel_area · mean over q×q sub-samples of the
intensity density``, and the density integrates to 1 over the whole image plane (one
period of the DFT, by Parseval the pupil power μᵀPμ).
"""

from __future__ import annotations

import math

import numpy as np

from ._checks import check_choice, check_roi_size, finite
from ._roi import (
    DERIVATIVE_KEYS,
    broadcast_emitters,
    check_normalize,
    check_oversampling,
    finish_roi,
    subsample_offsets,
)
from .errors import InputError
from .optics import OpticalSystem
from .orientation import BASIS_PAIRS, basis_weights, dipole_vector
from .pupil import AXIAL_TERMS, defocus_phase_per_nm, dipole_pupil_fields, pupil_grid

__all__ = ["DirectPSF", "basis_to_psf"]

# Emitters evaluated per batched matrix product (at most), and the scratch memory one
# batch may use: large pupils and fine sub-sampling run in smaller batches, which also
# keeps them in cache (~20 % faster at 385 pupil samples and 408 image samples).
_CHUNK = 16
_CHUNK_BYTES = 64e6
#: Emitters per distinct position from which the direct model evaluates the three dipole
#: components once per position instead of every emitter's field (3x the work per
#: position, then any number of orientations nearly free).
SHARED_POSITION_RATIO = 3


class DirectPSF:
    """Exact vectorial PSF of a fixed dipole (docs/physics.md §3–§6).

    Parameters
    ----------
    optics : OpticalSystem, optional
        Defaults to ``OpticalSystem()`` (the paper's system).
    axial_term : {"exact", "hinterer2022"}
        ``"hinterer2022"`` reproduces the published code's axial term (× n_sample).

    Examples
    --------
    >>> from psflut import DirectPSF
    >>> model = DirectPSF()
    >>> img = model.roi(theta=1.0, phi=0.5, d_nm=-200.0, roi=17, oversampling=3)
    >>> img.shape
    (17, 17)
    >>> bool(0.8 < img.sum() < 1.0)
    True
    """

    def __init__(self, optics: OpticalSystem | None = None, axial_term: str = "exact"):
        check_choice(axial_term, "axial_term", AXIAL_TERMS)
        self.optics = OpticalSystem() if optics is None else optics
        self.axial_term = axial_term
        self.grid = pupil_grid(self.optics)
        self._fields = dipole_pupil_fields(self.optics, self.grid, axial_term)  # (3,2,N,N)
        self._kdef = defocus_phase_per_nm(self.optics, self.grid)  # (N,N) rad/nm
        n_in = int(self.grid.mask.sum())
        f = self._fields.reshape(3, -1)
        half = f.shape[1] // 2
        # P_ab = Re Σ_c Σ_k E^a_c conj(E^b_c), divided by the number of pupil samples so
        # that it does not depend on the sampling density.
        raw = np.real(f[:, :half] @ f[:, :half].conj().T + f[:, half:] @ f[:, half:].conj().T)
        self._P = raw / n_in
        # Continuous Parseval over one period L = 2π/dk: pixel value =
        # (p·dk/2π)² · mean(|E_img|²) / Σ_k |E_k|².
        p = self.optics.pixel_size_nm
        self._scale = (p * self.grid.dk_per_nm / (2 * math.pi)) ** 2 / n_in
        self._k = self.grid.k_per_nm
        self._dft_cache: dict[bytes, np.ndarray] = {}

    # -- public API -----------------------------------------------------------------
    def pupil_power(self) -> np.ndarray:
        """The 3×3 pupil-power matrix P (docs/physics.md §6), symmetric positive definite.

        ``μᵀPμ`` is the power collected from dipole μ, in units of the mean pupil
        intensity; only ratios and the pairing with :meth:`basis_roi` carry meaning.

        Returns
        -------
        (3, 3) ndarray
        """
        return self._P.copy()

    @property
    def period_nm(self) -> float:
        """Period of the sampled image plane, 2π/dk, nm (the 'whole plane')."""
        return 2 * math.pi / self.grid.dk_per_nm

    def roi(self, theta, phi, x_nm=0.0, y_nm=0.0, d_nm=0.0, roi: int = 17,
            oversampling: int = 9, derivatives: bool = False, normalize: str = "plane"):
        """Pixel-integrated, normalised PSF of a ROI.

        Parameters
        ----------
        theta, phi : float or (n,) array_like
            Dipole inclination and azimuth, rad.
        x_nm, y_nm : float or (n,) array_like
            Emitter position relative to the centre of the central pixel, nm
            (x along columns, y along rows).
        d_nm : float or (n,) array_like
            Defocus, nm (negative: focus into the sample).
        roi : int
            Odd ROI size, pixels.
        oversampling : int
            Sub-samples per pixel and axis (q); the pixel value is their mean times the
            pixel area.
        derivatives : bool or sequence of str
            Also return the derivatives: all of :data:`DERIVATIVE_KEYS`, or only the
            keys given (e.g. ``("x", "y", "d")``, cheaper).
        normalize : {"plane", "roi"}
            ``"plane"`` (default): the PSF integrates to 1 over the whole image plane.
            ``"roi"``: renormalised to sum to 1 over the ROI (the paper's convention);
            derivatives follow by the quotient rule.

        Returns
        -------
        img : (roi, roi) or (n, roi, roi) ndarray
        grads : dict, only if ``derivatives``
            Keys :data:`DERIVATIVE_KEYS`, arrays shaped like ``img``; per nm for x, y,
            d and per rad for θ, φ.
        """
        if isinstance(derivatives, (bool, np.bool_)):
            want = DERIVATIVE_KEYS if derivatives else ()
        else:
            want = tuple(derivatives)
            unknown = [k for k in want if k not in DERIVATIVE_KEYS]
            if unknown or not want:
                raise InputError(f"derivatives must be True, False or some of "
                                 f"{', '.join(DERIVATIVE_KEYS)}, got {derivatives!r}")
        img, grads = self._roi(theta, phi, x_nm, y_nm, d_nm, roi, oversampling, want,
                               normalize)
        return (img, grads) if want else img

    def basis_roi(self, x_nm=0.0, y_nm=0.0, d_nm=0.0, roi: int = 17, oversampling: int = 9):
        """The six pixel-integrated basis images B_ab (docs/physics.md §6).

        ``PSF(μ) = Σ_k w_k(μ) B_k / (μᵀPμ)`` with the weights of
        :func:`psflut.orientation.basis_weights` and ``P = pupil_power()``.

        Parameters
        ----------
        x_nm, y_nm, d_nm : float
            Emitter position and defocus, nm.
        roi, oversampling : int

        Returns
        -------
        (6, roi, roi) ndarray, order :data:`psflut.orientation.BASIS_NAMES`.
        """
        roi = check_roi_size(roi)
        q = check_oversampling(oversampling)
        xs = subsample_offsets(roi, q, self.optics.pixel_size_nm)
        b = self.basis_samples(xs, xs, d_nm, x_nm, y_nm)
        return b.reshape(6, roi, q, roi, q).mean(axis=(2, 4))

    def basis_samples(self, xs_nm, ys_nm, d_nm=0.0, x_nm=0.0, y_nm=0.0) -> np.ndarray:
        """The six basis images at arbitrary image points (point samples).

        Scaled like :meth:`samples`: the mean over a pixel's sub-samples is that
        pixel's basis value.

        Parameters
        ----------
        xs_nm : (mx,) array_like
            Image x coordinates (columns), nm.
        ys_nm : (my,) array_like
            Image y coordinates (rows), nm.
        d_nm, x_nm, y_nm : float

        Returns
        -------
        (6, my, mx) ndarray
        """
        xs, ys = finite("xs_nm", xs_nm).ravel(), finite("ys_nm", ys_nm).ravel()
        x0, y0, d = (float(finite(n, v)) for n, v in
                     (("x_nm", x_nm), ("y_nm", y_nm), ("d_nm", d_nm)))
        pupils = self._fields * np.exp(1j * d * self._kdef)  # (3, 2, N, N)
        ay, axt = self._dft(ys, y0), self._dft(xs, x0).T
        e = ay @ pupils.reshape(6, *pupils.shape[2:]) @ axt
        e = e.reshape(3, 2, ys.size, xs.size)
        out = np.empty((6, ys.size, xs.size))
        for k, (a, b) in enumerate(BASIS_PAIRS):
            out[k] = np.real(e[a, 0] * e[b, 0].conj() + e[a, 1] * e[b, 1].conj())
        return out * self._scale

    def samples(self, theta, phi, xs_nm, ys_nm, d_nm=0.0, x_nm=0.0, y_nm=0.0) -> np.ndarray:
        """Normalised intensity at arbitrary image points (point samples).

        Values are the intensity density times the pixel area, so the mean over a
        pixel's sub-samples is the pixel value of :meth:`roi`.

        Parameters
        ----------
        theta, phi : float
            Orientation, rad.
        xs_nm : (mx,) array_like
        ys_nm : (my,) array_like
            Image coordinates, nm (relative to the same origin as x_nm, y_nm).
        d_nm, x_nm, y_nm : float

        Returns
        -------
        (my, mx) ndarray
        """
        xs, ys = finite("xs_nm", xs_nm).ravel(), finite("ys_nm", ys_nm).ravel()
        vals = self._evaluate(*broadcast_emitters(theta, phi, x_nm, y_nm, d_nm), xs, ys, ())[0]
        if vals.shape[0] != 1:
            raise InputError("samples() takes a single emitter (scalar arguments)")
        return vals[0]

    # -- internals ------------------------------------------------------------------
    def _roi(self, theta, phi, x_nm, y_nm, d_nm, roi, oversampling, want, normalize):
        check_normalize(normalize)
        roi = check_roi_size(roi)
        q = check_oversampling(oversampling)
        scalar = all(np.ndim(v) == 0 for v in (theta, phi, x_nm, y_nm, d_nm))
        args = broadcast_emitters(theta, phi, x_nm, y_nm, d_nm)
        xs = subsample_offsets(roi, q, self.optics.pixel_size_nm)
        def pix(a):  # the mean of each pixel's q x q sub-samples (any leading axes)
            return a.reshape(*a.shape[:-2], roi, q, roi, q).mean(axis=(-3, -1))

        img, g = self._evaluate(*args, xs, xs, want, reduce=pix)
        return finish_roi(img, g, normalize, scalar)

    def _dft(self, coords: np.ndarray, shift: float) -> np.ndarray:
        """DFT matrix (m, N) for output coordinates ``coords`` of an emitter at ``shift``."""
        key = coords.tobytes()
        base = self._dft_cache.get(key)
        if base is None:
            base = np.exp(-1j * coords[:, None] * self._k[None, :])
            if coords.size <= 1024:  # ROI grids repeat; large one-off grids are not kept
                if len(self._dft_cache) >= 32:
                    self._dft_cache.clear()
                self._dft_cache[key] = base
        return base * np.exp(1j * shift * self._k)[None, :]

    def _evaluate(self, theta, phi, x0, y0, d, xs, ys, want, reduce=None):
        """Point samples (n, my, mx) and the requested derivatives, batched over emitters,
        each passed through ``reduce`` (a linear map of the last two axes, such as the
        pixel integration; default none)."""
        reduce = (lambda a: a) if reduce is None else reduce
        mu, mu_t, mu_p = dipole_vector(theta, phi)
        quad = np.einsum("na,ab,nb->n", mu, self._P, mu)
        n = theta.size
        pos, inv = np.unique(np.stack([x0, y0, d], axis=1), axis=0, return_inverse=True)
        if n and SHARED_POSITION_RATIO * pos.shape[0] <= n:
            return self._evaluate_by_position(mu, mu_t, mu_p, quad, pos, inv.reshape(-1),
                                              xs, ys, want, reduce)
        vals = np.empty((n, ys.size, xs.size))
        grads = {k: np.empty_like(vals) for k in want}
        chunk = self._chunk(2 * (1 + sum(k in want for k in ("d", "theta", "phi"))), xs, ys)
        for lo in range(0, n, chunk):
            sl = slice(lo, min(lo + chunk, n))
            defocus = np.exp(1j * d[sl, None, None] * self._kdef)[:, None]
            stack = [np.einsum("na,acij->ncij", mu[sl], self._fields) * defocus]
            if "d" in want:
                stack.append(1j * self._kdef * stack[0])
            if "theta" in want:
                stack.append(np.einsum("na,acij->ncij", mu_t[sl], self._fields) * defocus)
            if "phi" in want:
                stack.append(np.einsum("na,acij->ncij", mu_p[sl], self._fields) * defocus)
            e_all, lateral = self._image_fields(np.concatenate(stack, axis=1), x0[sl], y0[sl],
                                                xs, ys, 2, want)
            e = e_all[:, :2]
            scale = self._scale / quad[sl, None, None]
            vals[sl] = (np.abs(e[:, 0]) ** 2 + np.abs(e[:, 1]) ** 2) * scale
            for key, de in lateral.items():
                grads[key][sl] = _dint(e, de) * scale
            f = 2
            if "d" in want:
                grads["d"][sl] = _dint(e, e_all[:, f:f + 2]) * scale
                f += 2
            for key, dmu in (("theta", mu_t), ("phi", mu_p)):
                if key in want:
                    dquad = 2.0 * np.einsum("na,ab,nb->n", mu[sl], self._P, dmu[sl])
                    grads[key][sl] = (_dint(e, e_all[:, f:f + 2]) * scale
                                      - vals[sl] * (dquad / quad[sl])[:, None, None])
                    f += 2
        return reduce(vals), {k: reduce(v) for k, v in grads.items()}


    def _chunk(self, n_fields: int, xs, ys) -> int:
        """Emitters (or positions) per batch of ``n_fields`` pupil fields each."""
        per_item = 16.0 * n_fields * self._k.size * (ys.size + xs.size) * max(ys.size, 1)
        return int(max(1, min(_CHUNK, _CHUNK_BYTES // per_item)))

    def _image_fields(self, pupils, x0, y0, xs, ys, k: int, want):
        """Image-plane fields of (m, F, N, N) pupil fields for emitters at ``x0``, ``y0``
        (nm) on the grid ``xs``, ``ys``: (m, F, my, mx), and the x and y derivatives (as
        ``want`` asks) of the first ``k`` fields, by key."""
        ik = 1j * self._k
        ay = np.stack([self._dft(ys, v) for v in y0])           # (m, my, N)
        axt = np.stack([self._dft(xs, v).T for v in x0])        # (m, N, mx)
        t = ay[:, None] @ pupils                                # (m, F, my, N)
        lateral = {}
        if "x" in want:
            lateral["x"] = t[:, :k] @ (axt * ik[None, :, None])[:, None]
        if "y" in want:
            lateral["y"] = (ay * ik[None, None, :])[:, None] @ pupils[:, :k] @ axt[:, None]
        return t @ axt[:, None], lateral

    def _evaluate_by_position(self, mu, mu_t, mu_p, quad, pos, inv, xs, ys, want, reduce):
        """:meth:`_evaluate` for emitters that share positions (several orientations at
        each x, y, d). The image field is linear in μ, e = Σ_a μ_a E_a, so the intensity
        is Σ_ab μ_a μ_b G_ab with G_ab = Re Σ_c conj(E_ac) E_bc, and its x, y, d
        derivatives Σ_ab μ_a μ_b D_ab with D_ab = 2 Re Σ_c conj(E_ac) ∂E_bc; θ, φ
        derivatives weight G by ∂μ. These dipole-pair images are found once per
        position, integrated over pixels (``reduce``, linear) and combined per emitter."""
        n = mu.shape[0]
        vals = grads = None
        fields = self._fields.reshape(6, *self._fields.shape[2:])  # (dipole, polarisation)
        chunk = self._chunk(6 * (1 + ("d" in want) + ("x" in want) + ("y" in want)), xs, ys)
        order = np.argsort(inv, kind="stable")
        starts = np.searchsorted(inv[order], np.arange(pos.shape[0] + 1))
        for lo in range(0, pos.shape[0], chunk):
            hi = min(lo + chunk, pos.shape[0])
            x0, y0, d = pos[lo:hi].T
            stack = [fields[None] * np.exp(1j * d[:, None, None] * self._kdef)[:, None]]
            if "d" in want:
                stack.append(1j * self._kdef * stack[0])
            e_all, parts = self._image_fields(np.concatenate(stack, axis=1), x0, y0, xs, ys, 6,
                                              want)                 # (m, 6 or 12, my, mx)
            if "d" in want:
                parts["d"] = e_all[:, 6:]
            for j in range(lo, hi):
                idx = order[starts[j]:starts[j + 1]]
                e = e_all[j - lo, :6].reshape(3, 2, *e_all.shape[2:])
                ec = e.conj()
                gram = reduce(np.einsum("acyx,bcyx->abyx", ec, e).real)   # (3, 3, ...)
                scale = self._scale / quad[idx]
                v = np.einsum("na,nb,abij->nij", mu[idx], mu[idx], gram)
                if vals is None:
                    vals = np.empty((n, *v.shape[1:]))
                    grads = {k: np.empty_like(vals) for k in want}
                vals[idx] = v * scale[:, None, None]
                for key, part in parts.items():
                    de = part[j - lo].reshape(3, 2, *part.shape[2:])
                    pair = reduce(2.0 * np.einsum("acyx,bcyx->abyx", ec, de).real)
                    grads[key][idx] = (np.einsum("na,nb,abij->nij", mu[idx], mu[idx], pair)
                                       * scale[:, None, None])
                for key, dmu in (("theta", mu_t), ("phi", mu_p)):
                    if key in want:
                        dquad = 2.0 * np.einsum("na,ab,nb->n", mu[idx], self._P, dmu[idx])
                        grads[key][idx] = (2.0 * np.einsum("na,nb,abij->nij", mu[idx],
                                                           dmu[idx], gram)
                                           * scale[:, None, None]
                                           - vals[idx] * (dquad / quad[idx])[:, None, None])
        return vals, grads


def _dint(e, de):
    """Derivative of |E_x|² + |E_y|² given the field derivative ``de`` (component axis 1)."""
    return 2.0 * np.real(e[:, 0].conj() * de[:, 0] + e[:, 1].conj() * de[:, 1])


def basis_to_psf(basis: np.ndarray, P: np.ndarray, theta: float, phi: float) -> np.ndarray:
    """Combine six basis images into the normalised PSF of one orientation.

    Parameters
    ----------
    basis : (6, ...) ndarray
    P : (3, 3) ndarray
    theta, phi : float, rad

    Returns
    -------
    (...) ndarray
    """
    mu = dipole_vector(theta, phi)[0]
    w = basis_weights(mu)
    return np.tensordot(w, basis, axes=1) / (mu @ P @ mu)

