"""Noisy ROIs with ground truth, following the paper's protocol.

For one parameter set (orientation, defocus) the normalised intensity is evaluated once
on a fine grid whose pitch δ (≤ 1 nm) divides the sub-sample spacing p/q; true
positions are drawn uniformly on the lattice of pitch δ inside the central 2 × 2
pixels (±p), so every ROI is the mean of q × q fine-grid samples per pixel: exact to the
direct model with q sub-samples, at the cost of one image evaluation.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np

from ._checks import check_roi_size, per_roi
from ._roi import check_oversampling
from .camera import CameraMaps
from .direct import DirectPSF
from .errors import InputError
from .optics import OpticalSystem
from .orientation import basis_weights, dipole_vector, mobile_moments, moment_weights

__all__ = ["GroundTruth", "simulate_rois", "MAX_LATTICE_PITCH_NM", "MovieTruth",
           "simulate_movie", "render_movie", "scmos_camera", "BeadTruth",
           "simulate_bead_stack"]

#: Largest pitch of the lattice on which true positions are drawn, nm.
MAX_LATTICE_PITCH_NM = 1.0


@dataclasses.dataclass(frozen=True)
class GroundTruth:
    """Ground truth of simulated ROIs; every array has shape (n,).

    Attributes
    ----------
    x_nm, y_nm : ndarray
        True emitter position relative to the centre of the central pixel, nm.
    d_nm : ndarray
        True defocus, nm.
    photons : ndarray
        Photons N: all collected photons, or the photons inside the ROI when simulated
        with ``photons_in_roi=True``.
    background : ndarray
        Mean background per pixel, photons (b²).
    theta, phi : ndarray
        True orientation, rad.
    theta_fit, phi_fit : ndarray
        Orientation handed to the fitter (true plus Normal(0, σ) noise), rad.
    """

    x_nm: np.ndarray
    y_nm: np.ndarray
    d_nm: np.ndarray
    photons: np.ndarray
    background: np.ndarray
    theta: np.ndarray
    phi: np.ndarray
    theta_fit: np.ndarray
    phi_fit: np.ndarray

    def to_dict(self) -> dict[str, np.ndarray]:
        """Field name -> array."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def background_from_b(b, background, where: str) -> float:
    """The background in photons per pixel from ``background`` or the deprecated
    ``b = √background`` (a DeprecationWarning); checked finite and >= 0."""
    if b is not None:
        if background is not None:
            raise InputError(f"{where}: give background (photons per pixel), not also b")
        warnings.warn(f"{where}(..., b): b is the square root of the background and is "
                      "deprecated; give background=b**2 (photons per pixel) instead",
                      DeprecationWarning, stacklevel=3)
        if not (np.isfinite(b) and b >= 0):
            raise InputError(f"b must be >= 0 (background std), got {b!r}")
        return float(b) ** 2
    background = 0.0 if background is None else background
    if isinstance(background, bool) or not (np.isfinite(background) and background >= 0):
        raise InputError(f"background must be >= 0 photons per pixel, got {background!r}")
    return float(background)


def simulate_rois(optics: OpticalSystem | None, n: int, theta: float, phi: float,
                  d_nm: float, photons: float, b: float | None = None, roi: int = 17,
                  oversampling: int = 9, rng=None, reduced_excitation: bool = False,
                  angle_noise_deg=(0.0, 0.0), axial_term: str = "exact",
                  photons_in_roi: bool = False, model: DirectPSF | None = None,
                  gamma=1.0, *, background: float | None = None):
    """Simulate ``n`` noisy ROIs of one fixed dipole configuration.

    Parameters
    ----------
    optics : OpticalSystem or None
        None means ``OpticalSystem()``.
    n : int
        Number of ROIs.
    theta, phi : float or (n,) array_like
        True orientation, rad: one for all ROIs, or one per ROI (e.g. random
        orientations; then the six basis images are evaluated on the fine grid once and
        combined per ROI, still exact to the direct model).
    d_nm : float
        Defocus, nm.
    photons : float
        N (or N_max under ``reduced_excitation``), photons.
    b : float, optional
        Deprecated: the paper's background standard deviation, b = √background; give
        ``background=b**2`` instead.
    roi : int
        Odd ROI size, pixels.
    oversampling : int
        Sub-samples per pixel and axis (≥ 9 recommended: exact to the model).
    rng : numpy.random.Generator, int or None
        Random generator or seed.
    reduced_excitation : bool
        Polarised excitation: N = photons · sin²θ.
    angle_noise_deg : (float, float)
        Standard deviations of the orientation error handed to the fitter, θ and φ, degrees.
    axial_term : {"exact", "hinterer2022"}
    photons_in_roi : bool
        N counts the photons inside the ROI (the paper's code) instead of all collected.
    model : DirectPSF, optional
        Reuse a model (its optics and axial term win over ``optics`` and ``axial_term``).
    gamma : float or (n,) array_like
        Rotational constraint in [0, 1]: the emitter's second-moment tensor is
        γ μμᵀ + (1 − γ) I/3 (1 a fixed dipole, the default; a dipole wobbling uniformly
        in a cone of half-angle α has γ = cos α (1 + cos α) / 2, :func:`cone_gamma`).
    background : float
        Mean Poisson background, photons per pixel (default 0), as everywhere in psflut.

    Returns
    -------
    rois : (n, roi, roi) ndarray
        Photon counts (integers stored as float64).
    truth : GroundTruth

    Notes
    -----
    True positions are uniform on a lattice of pitch δ = p / (q · ceil(p / (q · 1 nm)))
    ≤ 1 nm covering [−p, p] in x and y (p = pixel size): the central 2 × 2 pixels.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InputError(f"n must be a positive integer, got {n!r}")
    roi = check_roi_size(roi)
    q = check_oversampling(oversampling)
    if not np.isfinite(d_nm):
        raise InputError(f"d_nm must be finite, got {d_nm!r}")
    theta, phi = (per_roi(name, v, n) for name, v in (("theta", theta), ("phi", phi)))
    if not (np.isfinite(photons) and photons > 0):
        raise InputError(f"photons must be > 0, got {photons!r}")
    background = background_from_b(b, background, "simulate_rois")
    noise = np.asarray(angle_noise_deg, float)
    if noise.shape != (2,) or np.any(noise < 0) or not np.all(np.isfinite(noise)):
        raise InputError(f"angle_noise_deg must be two standard deviations >= 0, "
                         f"got {angle_noise_deg!r}")
    rng = np.random.default_rng(rng)
    if model is None:
        model = DirectPSF(optics, axial_term=axial_term)
    gamma = per_roi("gamma", gamma, n)
    if np.any((gamma < 0) | (gamma > 1)):
        raise InputError("gamma must be in [0, 1] (1 a fixed dipole, 0 freely rotating)")
    kx, ky, delta, psf = lattice_psfs(model, n, theta, phi, d_nm, roi, q, rng, gamma)
    if photons_in_roi:
        psf /= psf.sum(axis=(1, 2))[:, None, None]
    n_photons = photons * (np.sin(theta) ** 2 if reduced_excitation else np.ones(n))
    bg = background
    rois = rng.poisson(n_photons[:, None, None] * psf + bg).astype(float)

    ones = np.ones(n)
    theta_fit = theta + rng.normal(0.0, math.radians(noise[0]), n) if noise[0] else theta
    phi_fit = phi + rng.normal(0.0, math.radians(noise[1]), n) if noise[1] else phi
    truth = GroundTruth(x_nm=kx * delta, y_nm=ky * delta, d_nm=d_nm * ones,
                        photons=n_photons, background=bg * ones, theta=theta, phi=phi,
                        theta_fit=np.asarray(theta_fit, float),
                        phi_fit=np.asarray(phi_fit, float))
    return rois, truth


def lattice_psfs(model: DirectPSF, n: int, theta, phi, d_nm: float,
                 roi: int, q: int, rng: np.random.Generator, gamma=None):
    """Noise-free PSFs of ``n`` emitters at random lattice positions in the central 2×2 px.

    ``theta`` and ``phi`` are floats or (n,) arrays, rad; when all equal the PSF is
    evaluated once on the fine grid, otherwise the six basis images are, and combined per
    emitter.

    Returns
    -------
    kx, ky : (n,) int ndarray
        Positions in lattice units (x = kx·δ, y = ky·δ).
    delta : float
        Lattice pitch δ, nm.
    psf : (n, roi, roi) ndarray
        Pixel-integrated, plane-normalised PSFs (q × q sub-samples per pixel).
    """
    p = model.optics.pixel_size_nm
    m = int(math.ceil(p / (q * MAX_LATTICE_PITCH_NM)))  # fine samples per sub-sample
    delta = p / (q * m)
    big_k = q * m  # lattice half-range in units of delta: exactly one pixel
    # Sub-sample centres of the ROI in units of delta, relative to an emitter at 0.
    sub = (np.arange(roi * q) - (roi * q - 1) / 2.0) * m
    lo = sub[0] - big_k
    n_fine = int(round(sub[-1] - sub[0])) + 2 * big_k + 1
    fine_coords = (lo + np.arange(n_fine)) * delta
    theta, phi = (np.broadcast_to(np.asarray(v, float), (n,)) for v in (theta, phi))
    gamma = np.ones(n) if gamma is None else np.broadcast_to(np.asarray(gamma, float), (n,))
    single = bool(np.all(theta == theta[0]) and np.all(phi == phi[0]) and np.all(gamma == 1))
    if single:
        fine = model.samples(theta[0], phi[0], fine_coords, fine_coords, d_nm)[None]
    else:
        fine = model.basis_samples(fine_coords, fine_coords, d_nm)  # (6, n_fine, n_fine)
        mu = dipole_vector(theta, phi)[0]  # (n, 3)
        if np.all(gamma == 1):
            weights = basis_weights(mu) / np.einsum("ni,ij,nj->n", mu, model.pupil_power(),
                                                    mu)[:, None]
        else:
            moments = mobile_moments(mu, gamma)
            weights = moment_weights(moments) / np.einsum("nij,ji->n", moments,
                                                          model.pupil_power())[:, None]

    kx = rng.integers(-big_k, big_k + 1, size=n)
    ky = rng.integers(-big_k, big_k + 1, size=n)
    # For an emitter at k·delta the sub-sample at image point s·delta reads the centred
    # PSF at (s - k)·delta, i.e. fine index s - lo - k.
    base = np.rint(sub - lo).astype(np.int64)
    psf = np.empty((n, roi, roi))
    for i in range(n):
        block = fine[:, (base - ky[i])[:, None], base - kx[i]]
        pix = block.reshape(-1, roi, q, roi, q).mean(axis=(2, 4))
        psf[i] = pix[0] if single else np.tensordot(weights[i], pix, axes=1)
    return kx, ky, delta, psf


@dataclasses.dataclass(frozen=True)
class MovieTruth:
    """Ground truth of a simulated movie; every array has shape (k,), one per emitter.

    ``x_px``, ``y_px`` are camera pixels (pixel centre = integer, x along columns),
    ``d_nm`` the defocus, ``photons`` all collected photons, ``theta``/``phi`` the true
    orientation and ``theta_noisy``/``phi_noisy`` what an orientation file reports.
    """

    frame: np.ndarray
    x_px: np.ndarray
    y_px: np.ndarray
    d_nm: np.ndarray
    photons: np.ndarray
    theta: np.ndarray
    phi: np.ndarray
    theta_noisy: np.ndarray
    phi_noisy: np.ndarray


def simulate_movie(optics: OpticalSystem | None, n_frames: int, shape=(256, 256),
                   per_frame: int = 20, photons=(5e4, 5e5), d_range_nm=(-400.0, 400.0),
                   background: float = 100.0, angle_noise_deg: float = 2.0,
                   camera: CameraMaps | None = None, patch: int = 25, min_separation_px=None,
                   oversampling: int = 9, rng=None, model: DirectPSF | None = None,
                   margin_px: float | None = None):
    """A movie of isolated fixed dipoles, in camera ADU, with its ground truth.

    Each frame holds ``per_frame`` emitters at random positions at least
    ``min_separation_px`` apart (default ``patch``) and ``margin_px`` (default
    ``patch/2 + 1``) from the border (a patch beyond the frame is cut off there),
    random orientations (uniform on the hemisphere), defocus uniform in ``d_range_nm``,
    photons log-uniform in ``photons``; each PSF is the direct model on a ``patch`` x
    ``patch`` pixel square (``oversampling`` sub-samples). Background: ``background``
    photons per pixel; Poisson noise, then ADU by the (h, w) ``camera``
    (:meth:`psflut.camera.CameraMaps.adu`) plus Normal read noise of its variance
    (default: an ideal camera, ADU = photons).

    Returns
    -------
    movie : (n_frames, h, w) float64, ADU
    truth : MovieTruth
    """
    rng = np.random.default_rng(rng)
    model = DirectPSF(optics) if model is None else model
    h, w = shape
    half = patch // 2
    sep = patch if min_separation_px is None else min_separation_px
    edge = half + 1 if margin_px is None else float(margin_px)
    camera = CameraMaps.uniform(shape) if camera is None else camera
    frames, xs, ys = [], [], []
    for f in range(n_frames):
        pts = []
        for _ in range(200 * per_frame):
            if len(pts) == per_frame:
                break
            p = rng.uniform([edge, edge], [w - edge - 1, h - edge - 1])
            if all((p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 >= sep * sep for q in pts):
                pts.append(p)
        frames += [f] * len(pts)
        xs += [p[0] for p in pts]
        ys += [p[1] for p in pts]
    k = len(frames)
    frame = np.asarray(frames, np.int64)
    x, y = np.asarray(xs), np.asarray(ys)
    theta = np.arccos(rng.uniform(0.0, 1.0, k))
    phi = rng.uniform(0.0, 2 * math.pi, k)
    d = rng.uniform(*d_range_nm, k)
    n_ph = np.exp(rng.uniform(math.log(photons[0]), math.log(photons[1]), k))
    movie = render_movie(model, n_frames, shape, frame, x, y, theta, phi, d, n_ph,
                         background, camera, rng, patch, oversampling)
    noise = math.radians(angle_noise_deg)
    truth = MovieTruth(frame=frame, x_px=x, y_px=y, d_nm=d, photons=n_ph, theta=theta,
                       phi=phi, theta_noisy=theta + rng.normal(0.0, noise, k),
                       phi_noisy=phi + rng.normal(0.0, noise, k))
    return movie, truth


def render_movie(model: DirectPSF, n_frames: int, shape, frame, x_px, y_px, theta, phi,
                 d_nm, photons, background: float, camera: CameraMaps, rng, patch: int = 25,
                 oversampling: int = 9) -> np.ndarray:
    """Noisy camera frames (ADU) of given emitters: each the direct model on a ``patch``
    square, plus ``background`` photons per pixel; Poisson, then gain, offset and
    Normal read noise from ``camera`` (see :func:`simulate_movie`).

    Parameters
    ----------
    frame, x_px, y_px, theta, phi, d_nm, photons : (k,) arrays
        Emitters: frame index, camera-pixel position (pixel centre = integer), orientation
        (rad), defocus (nm), photons (all collected).
    """
    rng = np.random.default_rng(rng)
    h, w = shape
    half = patch // 2
    pix = model.optics.pixel_size_nm
    x_px, y_px = np.asarray(x_px, float), np.asarray(y_px, float)
    cx, cy = np.rint(x_px).astype(int), np.rint(y_px).astype(int)
    # padded by half a patch on each side, so that a patch beyond the frame is cut off
    expected = np.full((n_frames, h + 2 * half, w + 2 * half), float(background))
    k = len(frame)
    for lo in range(0, k, 64):
        sl = slice(lo, lo + 64)
        psf = model.roi(theta[sl], phi[sl], (x_px[sl] - cx[sl]) * pix,
                        (y_px[sl] - cy[sl]) * pix, d_nm[sl], roi=patch,
                        oversampling=oversampling)
        for j, i in enumerate(range(lo, min(lo + 64, k))):
            expected[frame[i], cy[i]:cy[i] + patch, cx[i]:cx[i] + patch] += photons[i] * psf[j]
    expected = expected[:, half:half + h, half:half + w]
    counts = rng.poisson(expected).astype(float)
    return camera.adu(counts) + rng.normal(0.0, 1.0, counts.shape) * np.sqrt(
        camera.variance_adu2)


def scmos_camera(shape, rng=None, offset_adu: float = 100.0, offset_sd_adu: float = 3.0,
                 adu_per_photon: float = 2.0, gain_spread: float = 0.05,
                 variance_mean_adu2: float = 4.0) -> CameraMaps:
    """Random per-pixel sCMOS maps of ``shape``, as a calibration would find them.

    Offsets Normal(``offset_adu``, ``offset_sd_adu``), ADU per photon
    ``adu_per_photon`` · (1 + Normal(0, ``gain_spread``)), read-noise variances Gamma
    (shape 2) with mean ``variance_mean_adu2``.
    """
    rng = np.random.default_rng(rng)
    return CameraMaps(offset_adu + rng.normal(0.0, offset_sd_adu, shape),
                      adu_per_photon * (1.0 + gain_spread * rng.normal(size=shape)),
                      rng.gamma(2.0, variance_mean_adu2 / 2.0, shape))


@dataclasses.dataclass
class BeadTruth:
    """Ground truth of :func:`simulate_bead_stack`: bead positions (camera pixels, pixel
    centre = integer), focus offsets (nm) and the defocus of each plane (nm)."""

    x_px: np.ndarray
    y_px: np.ndarray
    focus_offset_nm: np.ndarray
    defocus_nm: np.ndarray


def simulate_bead_stack(optics: OpticalSystem | None, n_beads: int, shape=(128, 128),
                        z_first_nm: float = -750.0, z_step_nm: float = 50.0,
                        n_planes: int = 31, photons: float = 1e5, background: float = 10.0,
                        camera: CameraMaps | None = None, rng=None, patch: int = 31,
                        oversampling: int = 5, focus_spread_nm: float = 50.0,
                        drift_px=None):
    """A noisy z-stack (ADU) of sub-diffraction beads: freely rotating emitters.

    Beads sit on a jittered lattice with at least ``patch`` pixels between them, each
    with a focus offset Normal(0, ``focus_spread_nm``); plane k is taken at defocus
    ``z_first_nm + k·z_step_nm`` (plus the bead's offset). Each image is the isotropic
    sum of the x, y, z dipole images of the direct model (docs/physics.md §6) on a
    ``patch`` square with ``photons`` collected photons, plus ``background`` photons per
    pixel; Poisson, then ``camera`` gain, offset and Normal read noise (none without a
    camera: photons). ``drift_px`` ((n_planes, 2), px) moves every bead by (x, y) in
    plane k: stage drift while the stack was taken (``truth`` holds plane 0's positions
    when plane 0 does not move).

    Returns
    -------
    stack : (n_planes, H, W) ndarray
    truth : BeadTruth
    """
    rng = np.random.default_rng(rng)
    model = DirectPSF(optics)
    h, w = shape
    half = patch // 2
    per_row, per_col = (max(0, (n - patch - 3) // patch + 1) for n in (w, h))
    if per_row * per_col < n_beads:
        raise InputError(f"{n_beads} beads do not fit {shape} with {patch} px between them")
    slots = rng.permutation(per_row * per_col)[:n_beads]
    cx = half + 1 + (slots % per_row) * patch + rng.integers(0, 3, n_beads)
    cy = half + 1 + (slots // per_row) * patch + rng.integers(0, 3, n_beads)
    x_px = cx + rng.uniform(-0.5, 0.5, n_beads)
    y_px = cy + rng.uniform(-0.5, 0.5, n_beads)
    offsets = rng.normal(0.0, focus_spread_nm, n_beads)
    planes = z_first_nm + z_step_nm * np.arange(n_planes)
    expected = np.full((n_planes, h, w), float(background))
    pix = model.optics.pixel_size_nm
    norm = np.trace(model.pupil_power())
    drift = (np.zeros((n_planes, 2)) if drift_px is None
             else np.broadcast_to(np.asarray(drift_px, float), (n_planes, 2)))
    for b in range(n_beads):
        for k, d in enumerate(planes):
            basis = model.basis_roi((x_px[b] + drift[k, 0] - cx[b]) * pix,
                                    (y_px[b] + drift[k, 1] - cy[b]) * pix,
                                    d + offsets[b], roi=patch, oversampling=oversampling)
            expected[k, cy[b] - half:cy[b] + half + 1, cx[b] - half:cx[b] + half + 1] += \
                photons * (basis[0] + basis[1] + basis[2]) / norm
    counts = rng.poisson(expected).astype(float)
    if camera is None:
        return counts, BeadTruth(x_px, y_px, offsets, planes)
    stack = camera.adu(counts) + rng.normal(0.0, 1.0, counts.shape) * np.sqrt(
        camera.variance_adu2)
    return stack, BeadTruth(x_px, y_px, offsets, planes)
