"""File formats. ROI stacks (HDF5, format ``psflut-rois`` version 1).

Layout: dataset ``rois`` (n, roi, roi) float64 photon counts; group ``truth`` with one
(n,) dataset per :class:`psflut.simulate.GroundTruth` field; root attributes ``format``,
``format_version``, ``psflut_version``, ``created``, ``optics`` (canonical JSON),
``optics_sha256``, ``axial_term`` and ``simulation`` (JSON of the simulation settings).
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import tempfile
from pathlib import Path

import h5py
import numpy as np

from .errors import InputError

__all__ = ["ROIS_FORMAT", "ROIS_FORMAT_VERSION", "write_rois", "read_rois", "atomic_path"]

ROIS_FORMAT = "psflut-rois"
ROIS_FORMAT_VERSION = 1


@contextlib.contextmanager
def atomic_path(path):
    """A unique temporary file beside ``path``, renamed onto it when the block succeeds.

    The file is flushed to disk before the rename; on any failure (an exception, Ctrl-C)
    it is removed, so readers only ever see the old file or the complete new one, and
    concurrent writers never share a temporary file.

    Yields
    ------
    Path
        The temporary file (empty; open it for writing).
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise InputError(f"{path}: folder {path.parent} does not exist")
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # never leave a half-written file behind
        raise


def write_rois(path, rois, truth=None, optics=None, axial_term="exact", settings=None):
    """Write a ROI stack atomically (:func:`atomic_path`).

    Parameters
    ----------
    path : str or Path
    rois : (n, roi, roi) ndarray
    truth : GroundTruth, optional
    optics : OpticalSystem, optional
    axial_term : str
    settings : dict, optional
        JSON-serialisable description of how the ROIs were made.
    """
    from . import __version__

    path = Path(path)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["format"] = ROIS_FORMAT
        f.attrs["format_version"] = ROIS_FORMAT_VERSION
        f.attrs["psflut_version"] = __version__
        f.attrs["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat()
        f.attrs["axial_term"] = axial_term
        if optics is not None:
            f.attrs["optics"] = optics.canonical_json()
            f.attrs["optics_sha256"] = optics.sha256()
        f.attrs["simulation"] = json.dumps(settings or {}, sort_keys=True)
        f.create_dataset("rois", data=np.asarray(rois, float), chunks=True)
        if truth is not None:
            g = f.create_group("truth")
            for name, arr in truth.to_dict().items():
                g.create_dataset(name, data=arr)


def read_rois(path):
    """Read a ROI stack written by :func:`write_rois`.

    Returns
    -------
    rois : (n, roi, roi) ndarray
    truth : dict of str to (n,) ndarray (empty if none stored)
    attrs : dict of root attributes
    """
    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except OSError as exc:
        raise InputError(f"{path}: not an HDF5 file ({exc})") from None
    with f:
        if f.attrs.get("format") != ROIS_FORMAT:
            raise InputError(f"{path}: not a psflut ROI file (format attribute missing)")
        version = int(f.attrs.get("format_version", -1))
        if version != ROIS_FORMAT_VERSION:
            raise InputError(f"{path}: ROI format version {version}, this psflut reads "
                             f"{ROIS_FORMAT_VERSION}")
        rois = f["rois"]
        if rois.ndim != 3 or rois.shape[1] != rois.shape[2]:
            raise InputError(f"{path}: rois must have shape (n, roi, roi), got {rois.shape}")
        data = rois[...]
        truth = {k: v[...] for k, v in f["truth"].items()} if "truth" in f else {}
        attrs = dict(f.attrs)
    return data, truth, attrs
