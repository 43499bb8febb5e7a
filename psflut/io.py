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

_UMASK = os.umask(0o022)  # read once at import (os.umask only reads by setting)
os.umask(_UMASK)

__all__ = ["ROIS_FORMAT", "ROIS_FORMAT_VERSION", "FITS_FORMAT", "write_rois", "read_rois",
           "atomic_path", "write_fits", "read_orientations"]

FITS_FORMAT = "psflut-fits"
FITS_FORMAT_VERSION = 1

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
        # mkstemp creates 0600; a finished file gets the usual umask-based mode, so
        # tables and results can be shared (other users, cluster workers).
        os.chmod(tmp, 0o666 & ~_UMASK)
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


def write_fits(path, result, attrs: dict) -> None:
    """Write a :class:`psflut.fit.FitResult` atomically (format ``psflut-fits`` v1).

    Datasets: one (n,) array per estimate (``x_nm`` … ``phi``), ``crb_<param>`` for each
    fitted parameter, ``loglik``, ``iterations``, ``status`` (FitStatus codes; the
    attribute ``status_names`` maps them). Root attributes: ``format``,
    ``format_version``, ``params`` and the given ``attrs`` (provenance).
    """
    from .status import FitStatus

    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["format"] = FITS_FORMAT
        f.attrs["format_version"] = FITS_FORMAT_VERSION
        f.attrs["params"] = result.params
        f.attrs["status_names"] = json.dumps({s.name: int(s) for s in FitStatus})
        for key, value in attrs.items():
            f.attrs[key] = value
        for name in ("x_nm", "y_nm", "d_nm", "photons", "background", "theta", "phi",
                     "loglik", "iterations", "status"):
            f.create_dataset(name, data=getattr(result, name))
        for key, value in result.crb.items():
            f.create_dataset(f"crb_{key}", data=value)


def read_orientations(path, n: int):
    """θ and φ per ROI (rad) from a CSV (header with ``theta`` and ``phi``) or an HDF5
    file (datasets ``theta`` and ``phi``); ``n`` rows expected.

    Returns
    -------
    theta, phi : (n,) ndarray
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such orientation file")
    if path.suffix.lower() in (".h5", ".hdf5"):
        try:
            with h5py.File(path, "r") as f:
                theta, phi = (np.asarray(f[k][...], float) for k in ("theta", "phi"))
        except (OSError, KeyError) as exc:
            raise InputError(f"{path}: needs datasets theta and phi ({exc})") from None
    else:
        try:
            table = np.genfromtxt(path, delimiter=",", names=True, dtype=float,
                                  max_rows=n + 1)
            theta, phi = np.atleast_1d(table["theta"]), np.atleast_1d(table["phi"])
        except (ValueError, TypeError) as exc:
            raise InputError(f"{path}: needs a CSV header with theta and phi columns "
                             f"({exc})") from None
    if theta.shape != (n,) or phi.shape != (n,):
        raise InputError(f"{path}: {theta.size} orientations for {n} ROIs")
    if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(phi))):
        raise InputError(f"{path}: theta and phi must be finite numbers (radians)")
    return theta, phi
