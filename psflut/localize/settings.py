"""Settings of the movie pipeline, its output columns, and the thresholds of its
warnings."""

from __future__ import annotations

import dataclasses

from .._checks import check_choice, check_int, check_number, check_roi_size
from .._files import MAX_EXPANSION
from ..errors import InputError
from ..params import PARAM_SETS

__all__ = ["LocalizeSettings", "COLUMNS", "poor_fit_hint", "POOR_FIT_P"]

#: Native columns: name -> unit / meaning.
COLUMNS = {
    "frame": "0-based frame index", "x_px": "camera pixels (pixel centre = integer)",
    "y_px": "camera pixels", "x_nm": "nm (x_px · pixel size)", "y_nm": "nm",
    "z_nm": "fitted defocus, nm", "photons": "photons", "background": "photons per pixel",
    "crb_x_nm": "nm", "crb_y_nm": "nm", "crb_z_nm": "nm", "crb_photons": "photons",
    "crb_background": "photons per pixel", "loglik": "log-likelihood",
    "p_value": "goodness of fit: probability of a worse fit under the model",
    "iterations": "", "status": "psflut.status.FitStatus", "theta": "rad (used or fitted)",
    "phi": "rad (used or fitted)",
    "crb_theta": "rad (0 when the orientation was not fitted)",
    "crb_phi": "rad (0 when the orientation was not fitted; large near θ = 0)",
    "ambiguous": "1: the fitted dipole axis is not determined by the data, else 0",
    "gamma": "rotational constraint (1 fixed dipole, 0 freely rotating; 1 unless fitted)",
    "crb_gamma": "(0 when γ was not fitted)",
    "molecule_id": "id from the orientation file, or -1",
    "net_gradient": "Picasso's net gradient at the candidate (box_px), photons",
    "group_size": "emitters fitted together with this one, itself included (1: alone)",
}


@dataclasses.dataclass(frozen=True)
class LocalizeSettings:
    """Detection and chunking settings.

    Attributes
    ----------
    chunk_frames : int
        Frames per work unit.
    threshold : float
        Detection threshold of the filtered image, in units of its noise (background shot
        noise plus read noise, so camera-independent).
    sigma_px : (float, float)
        Difference-of-Gaussians widths, pixels.
    nms_radius_px : int
        A candidate is the maximum within this radius (one per PSF, even an elongated one).
    min_separation_px : float or None
        Candidates closer than this to another are dropped (``dropped_close``; default
        none with ``multi_emitter``, which fits them together, else (roi + 1)/2).
    roi : int or None
        ROI size, pixels (default the table's ``roi_max_px``).
    theta, phi : float or None
        One orientation for every candidate, rad (or an orientation file instead).
    params : str
        Fit parameter set (``xydNb`` default; ``xydNb+thetaphi`` fits the orientation).
    background : {"rim", "median"}
        Start value of each ROI's background: the mean of its one-pixel rim, or of the
        chunk's per-pixel temporal median (photons; for sparse, blinking emitters).
    polarization_max_photons : float or None
        With two polarisation channels: the background-corrected photons (per channel)
        of an in-plane dipole along that channel's polarisation; default the 99th
        percentile of the chunk's summed brightness.
    detector : {"dog", "gradient"}
        Difference of Gaussians with a noise-unit threshold (default), or Picasso's
        rule: maxima of the net gradient (the image gradient projected onto the unit
        vectors towards a ``box_px`` box's centre, summed) above ``min_net_gradient``
        (photons per pixel, on photon-converted frames).
    allow_external_data : bool
        Read movies whose frames are stored in other files (HDF5 external links,
        external storage, virtual datasets; multi-file OME-TIFF); those files are
        fingerprinted into the run's identity, so ``--resume`` refuses changed data.
    max_expansion : float
        A compressed movie may declare at most this many times its file size of frames.
    multi_emitter : bool
        Fit candidates whose ROIs overlap together and add an emitter where a poor fit's
        residual asks for it (``psflut.localize.crowded``; needs N and bg fitted); False:
        the single-emitter pipeline (``--single-emitter``).
    """

    chunk_frames: int = 200
    threshold: float = 6.0
    sigma_px: tuple = (1.5, 4.0)
    nms_radius_px: int = 4
    min_separation_px: float | None = None
    roi: int | None = None
    theta: float | None = None
    phi: float | None = None
    params: str = "xydNb"
    background: str = "rim"
    polarization_max_photons: float | None = None
    detector: str = "dog"
    box_px: int = 7
    min_net_gradient: float = 5000.0
    allow_external_data: bool = False
    max_expansion: float = MAX_EXPANSION
    multi_emitter: bool = True

    def __post_init__(self):
        check_choice(self.detector, "detector", ("dog", "gradient"))
        check_choice(self.background, "background", ("rim", "median"))
        check_choice(self.params, "params", PARAM_SETS)
        if check_int(self.box_px, "box_px (--box)", 3) % 2 == 0:
            raise InputError(f"box_px (--box) must be odd, got {self.box_px}")
        check_int(self.chunk_frames, "chunk_frames (--chunk-frames)", 1, 1_000_000)
        check_int(self.nms_radius_px, "nms_radius_px", 1, 100)
        check_number(self.threshold, "threshold (--threshold, noise units)", 0.0,
                     low_open=True)
        check_number(self.min_net_gradient, "min_net_gradient (--min-net-gradient, photons)",
                     0.0, low_open=True)
        check_number(self.max_expansion, "max_expansion (--max-expansion)", 1.0)
        if not isinstance(self.multi_emitter, bool):
            raise InputError(f"multi_emitter must be True or False, got {self.multi_emitter!r}")
        if self.polarization_max_photons is not None:
            check_number(self.polarization_max_photons,
                         "polarization_max_photons (--polarization-max-photons)", 0.0,
                         low_open=True)
        if self.min_separation_px is not None:
            check_number(self.min_separation_px, "min_separation_px", 0.0, low_open=True)
        if self.roi is not None:
            check_roi_size(self.roi, "roi")
        for name in ("theta", "phi"):
            if getattr(self, name) is not None:
                check_number(getattr(self, name), f"{name} (--{name}, rad)")
        if len(self.sigma_px) != 2:
            raise InputError(f"sigma_px must be two widths, got {self.sigma_px!r}")
        for v in self.sigma_px:
            check_number(v, "sigma_px", 0.0, low_open=True)


#: Variance (photons²) added to every pixel's noise in the detection threshold.
NOISE_FLOOR_PHOTONS = 1.0

#: Without a camera file, a movie whose darkest pixels (5th percentile of the first
#: frame) read above this many ADU gets a warning: it looks like raw camera counts.
DARK_LEVEL_WARN_ADU = 50.0

#: Fits below this p-value are counted as poor (the data are unlikely under the model).
POOR_FIT_P = 1e-3
#: When more than this fraction of fits is poor, the summary says what usually causes it.
POOR_FIT_WARN_FRACTION = 0.2


def poor_fit_hint(summary) -> str | None:
    """One line on the usual causes when many fits are poor, else None."""
    fitted = sum(v for k, v in summary["fits"].items() if k != "BAD_INPUT")
    if not fitted or summary["poor_fits"] <= POOR_FIT_WARN_FRACTION * fitted:
        return None
    return (f"{summary['poor_fits']} of {fitted} fits have p < {POOR_FIT_P:g}: the model does "
            "not describe the data; usually the table is for another microscope (pixel "
            "size, NA, wavelength, aberrations), the movie is in ADU without --camera, or "
            "the orientations are wrong")
