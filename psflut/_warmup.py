"""One-time work, timed apart from the run it precedes: numba compiling the kernels (once
per installation, or after an upgrade) or loading them from its on-disk cache.

Every speed psflut prints is timed after a warm-up that calls the same kernels with the
same argument types (:func:`warm_up_fit`, :func:`warm_up_table`), under
:func:`one_time`, which reports on a line of its own whether the kernels were compiled
or loaded, and how long that took.
"""

from __future__ import annotations

import contextlib
import importlib
import math
import time

import numpy as np

__all__ = ["one_time", "kernel_counts", "warm_up_fit", "warm_up_table", "warm_up_all"]

#: The modules of :mod:`psflut._kernels` whose functions are numba dispatchers.
KERNEL_MODULES = ("detect", "group", "mle", "spline", "weights")


def _dispatchers():
    from numba.core.registry import CPUDispatcher

    for name in KERNEL_MODULES:
        mod = importlib.import_module(f"psflut._kernels.{name}")
        for value in vars(mod).values():
            if isinstance(value, CPUDispatcher):
                yield value


def kernel_counts() -> tuple[int, int]:
    """(specialisations loaded from numba's cache, specialisations compiled) so far in
    this process, over every psflut kernel."""
    hits = misses = 0
    for d in set(_dispatchers()):
        hits += sum(getattr(d, "_cache_hits", {}).values())
        misses += sum(getattr(d, "_cache_misses", {}).values())
    return hits, misses


def describe(seconds: float, loaded: int, compiled: int) -> str | None:
    """The one-time line for a warm-up that loaded and compiled these many
    specialisations in ``seconds`` (None when it did neither)."""
    from ._kernels._cache import CACHE

    if compiled:
        how = ("once per installation; later runs load them from the cache" if CACHE else
               "the kernel cache is off, PSFLUT_NO_KERNEL_CACHE: every run compiles")
        return (f"compiled the numba kernels in {seconds:.0f} s ({compiled} specialisations, "
                f"{how}); not included in the speeds below")
    if loaded:
        return (f"loaded the compiled numba kernels from the cache in {seconds:.1f} s; not "
                "included in the speeds below")
    return None


@contextlib.contextmanager
def one_time(echo=print):
    """Time the block as one-time work; on leaving it, ``echo`` one line saying whether
    kernels were compiled or loaded and how long that took (nothing when neither).

    Yields a dict that receives ``seconds``, ``loaded`` and ``compiled``.
    """
    hits0, misses0 = kernel_counts()
    t0 = time.perf_counter()
    out = {}
    try:
        yield out
    finally:
        hits, misses = kernel_counts()
        out.update(seconds=time.perf_counter() - t0, loaded=hits - hits0,
                   compiled=misses - misses0)
    line = describe(out["seconds"], out["loaded"], out["compiled"])
    if line:
        echo(line)


def _sample_rois(table, n: int, rng, photons: float = 2e4, bg: float = 20.0):
    """``n`` noisy ROIs of the table itself (random orientations and positions)."""
    roi = table.config.roi_max_px
    lim = min(0.5 * table.optics.pixel_size_nm, table.max_offset_nm(roi))
    theta = np.arccos(rng.uniform(0.0, 1.0, n))
    phi = rng.uniform(0.0, 2 * math.pi, n)
    x, y = rng.uniform(-lim, lim, (2, n))
    g = table.grid
    d = rng.uniform(0.5 * g.usable_d_min_nm, 0.5 * g.usable_d_max_nm, n)
    img = np.asarray(table.roi(theta, phi, x, y, d, roi=roi))
    return rng.poisson(photons * img + bg).astype(np.float64), theta, phi


def warm_up_table(table) -> None:
    """Evaluate the table's ROIs (one and a parallel batch, with and without
    derivatives) and a CRB, as simulations, CRBs and the table's own checks do."""
    from ._kernels import spline
    from .crb import crb_table

    n = spline.SERIAL_MAX + 1
    roi = table.config.roi_max_px
    rng = np.random.default_rng(0)
    lim = min(0.5 * table.optics.pixel_size_nm, table.max_offset_nm(roi))
    for k in (1, n):
        args = (np.full(k, 1.0), np.full(k, 0.5), np.zeros(k), rng.uniform(-lim, lim, k),
                np.zeros(k))
        table.roi(*args, roi=roi, derivatives=True)
        table.roi(*args, roi=roi)
    crb_table(table, 1.0, 0.5, 0.0, 0.0, 0.0, 1e4, 10.0, roi=roi)


def warm_up_fit(table, params: str = "xydNb", orientation: bool = False) -> None:
    """Fit one ROI (on one thread) and a parallel batch of the table's own, with and
    without camera maps, as :func:`psflut.fit.fit_rois` (known orientation: one combined
    bank for a scalar orientation, the banks for per-ROI ones) or, with
    ``orientation``, :func:`psflut.fit.fit_orientation` will."""
    from ._kernels import spline
    from .camera import CameraMaps
    from .fit import fit_orientation, fit_rois

    rng = np.random.default_rng(0)
    rois, theta, phi = _sample_rois(table, spline.SERIAL_MAX + 1, rng)
    shape = rois.shape[1:]
    camera = CameraMaps(np.zeros(shape), np.ones(shape), np.ones(shape))
    for sl in (slice(0, 1), slice(None)):
        if orientation:
            fit_orientation(table, rois[sl], params=params)
            fit_orientation(table, rois[sl], params=params, camera=camera)
        else:  # a scalar orientation (one combined bank), per-ROI ones, camera maps
            fit_rois(table, rois[sl], float(theta[0]), float(phi[0]), params=params)
            fit_rois(table, rois[sl], theta[sl], phi[sl], params=params)
            fit_rois(table, rois[sl], theta[sl], phi[sl], params=params, camera=camera)
    if "N" in params:  # the crowded-field stage's joint fit (psflut.groups)
        from .groups import fit_groups

        c = shape[0] // 2
        start = np.zeros((2, 8))
        start[:, 3:7] = (2e4, 20.0, theta[0], phi[0])
        fit_groups(table, rois[:1], [0, 0], [0, 0], [c, c], [c, c], start,
                   fitted=[True, False], params=params)


#: The table the warm-up builds when it is given none: small and quick (its kernels and
#: their argument types are those of every table of its layout).
WARM_UP_TABLE = dict(roi_max_px=9, emitter_max_px=1.0, defocus_min_nm=-200.0,
                     defocus_max_nm=200.0, defocus_step_nm=100.0)


def warm_up_all(table=None, echo=print, fit: bool = True) -> dict:
    """Compile (or load) every kernel a psflut run may use: the table's (building,
    checking, evaluating) and, with ``fit``, the fitter's and the detection's. Without a
    ``table``, builds a small one (:data:`WARM_UP_TABLE`) for it. Returns
    :func:`one_time`'s figures."""
    from ._kernels import spline
    from .localize import LocalizeSettings, detect
    from .recipe import Recipe
    from .table import build_table

    with one_time(echo) as out:
        if table is None:
            table = build_table(Recipe().replace_table(**WARM_UP_TABLE), progress=False)
            table.validate(n=spline.SERIAL_MAX + 1)
        warm_up_table(table)
        if not fit:
            return out
        warm_up_fit(table)
        if table.layout_rule.fits_orientation:
            warm_up_fit(table, "xydNb+thetaphi", orientation=True)
            warm_up_fit(table, "xydNb+thetaphi+gamma", orientation=True)
        frame = np.random.default_rng(0).poisson(20.0, (1, 64, 64)).astype(np.float64)
        for detector in ("dog", "gradient"):
            detect(frame, np.zeros((64, 64)), LocalizeSettings(detector=detector),
                   table.config.roi_max_px)
    return out
