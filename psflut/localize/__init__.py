"""The movie pipeline: camera movie -> candidates -> ROIs -> orientation -> fit -> table.

One module per stage: :mod:`.settings` (settings, output columns), :mod:`.detection`
(candidates and ROIs), :mod:`.orientations` (orientation files, polarisation),
:mod:`.inputs` (inputs opened once per process), :mod:`.chunk` (one chunk of frames),
:mod:`.run` (a whole movie: parts, resume, outputs), :mod:`.executors` (threads, Dask,
the kernels' warm-up) and :mod:`.evaluate` (matching to ground truth).

Coordinates: ``x_px``, ``y_px`` are camera pixels with the centre of pixel (row 0,
column 0) at (0, 0), x along columns; ``z_nm`` is the fitted defocus d.

``psflut.localize`` is this package and, called, :func:`localize_movie` (an array or a
file in, the columns out); :func:`localize` is the file-to-file run.
"""

from __future__ import annotations

import sys
import types

from .chunk import process_chunk
from .detection import Candidates, detect, detect_frames, extract_rois, fill_missing, net_gradient
from .evaluate import match_localizations
from .executors import (
    MAX_PIPELINE_BYTES,
    MAX_PIPELINE_THREADS,
    dask_executor,
    pipeline_threads,
    prepare_kernels,
)
from .orientations import OrientationTable, default_match_radius_px, polarization_orientations
from .run import MAX_CHUNK_BYTES, chunks, localize, localize_movie
from .settings import COLUMNS, POOR_FIT_P, LocalizeSettings, poor_fit_hint

__all__ = ["LocalizeSettings", "detect", "detect_frames", "extract_rois", "process_chunk",
           "localize", "localize_movie", "dask_executor", "match_localizations", "COLUMNS",
           "Candidates", "OrientationTable", "polarization_orientations",
           "default_match_radius_px", "pipeline_threads", "prepare_kernels", "net_gradient",
           "fill_missing", "chunks", "poor_fit_hint", "POOR_FIT_P", "MAX_CHUNK_BYTES",
           "MAX_PIPELINE_THREADS", "MAX_PIPELINE_BYTES"]


class _CallableModule(types.ModuleType):
    """``psflut.localize`` is this package and, called, :func:`localize_movie`."""

    def __call__(self, *args, **kwargs):
        return localize_movie(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
