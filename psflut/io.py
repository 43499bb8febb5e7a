"""File formats: ROI stacks, fit results, localization files and their conversions.

- ROI stacks (HDF5, ``psflut-rois`` v1, :func:`write_rois`): dataset ``rois`` (n, roi,
  roi) float64 photon counts; group ``truth`` with one (n,) dataset per
  :class:`psflut.simulate.GroundTruth` field; root attributes ``format``,
  ``format_version``, ``psflut_version``, ``created``, ``optics`` (canonical JSON),
  ``optics_sha256``, ``axial_term`` and ``simulation`` (JSON of the settings).
- Fit results (``psflut-fits`` v1, :func:`write_fits`).
- Localizations (``psflut-localizations`` v1, :func:`write_localizations`) and the
  formats they convert to, :data:`OUTPUT_FORMATS` (Picasso, ThunderSTORM). To add an
  output format, write its ``paths(native_path)`` and ``write(native_path, cols, meta)``
  and add an :class:`OutputFormat` to :data:`OUTPUT_FORMATS`; ``psflut localize
  --format`` offers it.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import warnings
from pathlib import Path
from typing import Callable

import h5py
import numpy as np

from ._files import atomic_hdf5, atomic_path, check_expansion, numbers_dataset, read_hdf5
from ._version import __version__
from .camera import MAP_KEYS, CameraMaps
from .errors import InputError
from .status import FitStatus

__all__ = ["ROIS_FORMAT", "ROIS_FORMAT_VERSION", "FITS_FORMAT", "LOCS_FORMAT", "write_rois",
           "read_rois", "write_fits", "read_orientations", "read_columns", "write_part",
           "read_part", "check_part", "write_localizations", "read_localizations",
           "write_picasso", "picasso_info", "write_thunderstorm", "psf_sigma_nm", "OutputFormat",
           "OUTPUT_FORMATS", "check_formats",
           "format_paths", "write_formats",
           "write_movie_scene"]

FITS_FORMAT = "psflut-fits"
FITS_FORMAT_VERSION = 1

ROIS_FORMAT = "psflut-rois"
ROIS_FORMAT_VERSION = 1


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
    path = Path(path)
    with atomic_hdf5(path) as f:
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


#: Largest ROI file read (bytes of the ROI array, float64).
MAX_ROI_BYTES = 8 << 30


def read_rois(path, max_expansion: float | None = None):
    """Read a ROI stack written by :func:`write_rois`.

    Shapes and sizes are checked before anything is read (a compressed file may declare
    at most ``max_expansion`` times its size: :func:`psflut._files.check_expansion`); a
    damaged file gives one line.

    Returns
    -------
    rois : (n, roi, roi) ndarray
    truth : dict of str to (n,) ndarray (empty if none stored)
    attrs : dict of root attributes
    """
    path = Path(path)
    try:
        f = read_hdf5(path)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except OSError as exc:
        raise InputError(f"{path}: not an HDF5 file ({exc})") from None
    try:
        with f:
            return _read_rois(f, path, max_expansion)
    except InputError:
        raise
    except (OSError, RuntimeError, KeyError, ValueError, TypeError) as exc:
        raise InputError(f"{path}: damaged ROI file ({type(exc).__name__}: {exc})") from None


def _read_rois(f, path, max_expansion=None):
    if f.attrs.get("format") != ROIS_FORMAT:
        raise InputError(f"{path}: not a psflut ROI file (format attribute missing)")
    version = f.attrs.get("format_version", -1)
    if not isinstance(version, (int, np.integer)) or version != ROIS_FORMAT_VERSION:
        raise InputError(f"{path}: ROI format version {version}, this psflut reads "
                         f"{ROIS_FORMAT_VERSION}")
    rois = f.get("rois")
    if not isinstance(rois, h5py.Dataset) or rois.ndim != 3 or rois.shape[1] != rois.shape[2]:
        raise InputError(f"{path}: rois must have shape (n, roi, roi), got "
                         f"{getattr(rois, 'shape', None)}")
    if not numbers_dataset(rois) or 8 * rois.size > MAX_ROI_BYTES:
        raise InputError(f"{path}: rois of {rois.shape} {rois.dtype}: must be numbers, at "
                         f"most {MAX_ROI_BYTES >> 30} GB")
    n = rois.shape[0]
    columns = dict(f["truth"].items() if isinstance(f.get("truth"), h5py.Group) else ())
    for k, v in columns.items():
        if not isinstance(v, h5py.Dataset) or v.shape != (n,):
            raise InputError(f"{path}: truth/{k} must be one value per ROI ({n},), got "
                             f"{getattr(v, 'shape', None)}")
    check_expansion(path, rois.size * rois.dtype.itemsize
                    + sum(v.size * v.dtype.itemsize for v in columns.values()),
                    f"{n} ROIs of {rois.shape[1]} x {rois.shape[2]} px", max_expansion)
    truth = {k: v[...] for k, v in columns.items()}
    return rois[...].astype(float), truth, dict(f.attrs)


def write_fits(path, result, attrs: dict) -> None:
    """Write a :class:`psflut.fit.FitResult` atomically (format ``psflut-fits`` v1).

    Datasets: one (n,) array per estimate (``x_nm`` … ``phi``), ``crb_<param>`` for each
    fitted parameter, ``loglik``, ``iterations``, ``status`` (FitStatus codes; the
    attribute ``status_names`` maps them). Root attributes: ``format``,
    ``format_version``, ``params`` and the given ``attrs`` (provenance).
    """
    with atomic_hdf5(path) as f:
        f.attrs["format"] = FITS_FORMAT
        f.attrs["format_version"] = FITS_FORMAT_VERSION
        f.attrs["params"] = result.params
        f.attrs["status_names"] = json.dumps({s.name: int(s) for s in FitStatus})
        for key, value in attrs.items():
            f.attrs[key] = value
        for name, value in result.columns().items():
            f.create_dataset(name, data=value)


#: Rows at most in a column file (HDF5 datasets are checked before they are read).
MAX_COLUMN_ROWS = 50_000_000
#: Largest CSV column file read, bytes.
MAX_CSV_BYTES = 4 << 30


def read_columns(path, required, max_rows=None, optional=()) -> dict:
    """Named numeric columns from a CSV with a header or an HDF5 file of 1-D datasets.

    Every column in ``required`` must be present, equally long, finite and at least one
    row long; ``optional`` columns are read when present. One line naming the file and
    the problem otherwise; sizes are checked before anything large is read.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    cols = {}
    if path.suffix.lower() in (".h5", ".hdf5"):
        try:
            with read_hdf5(path) as f:
                for k in (*required, *optional):
                    ds = f.get(k)
                    if not isinstance(ds, h5py.Dataset) or ds.ndim != 1:
                        if k in optional:
                            continue
                        raise InputError(f"{path}: needs 1-D datasets {', '.join(required)} "
                                         f"(missing {k!r})")
                    if ds.size > MAX_COLUMN_ROWS or ds.dtype.kind not in "iuf":
                        raise InputError(f"{path}: dataset {k!r} must be at most "
                                         f"{MAX_COLUMN_ROWS} numbers, got {ds.shape} "
                                         f"{ds.dtype}")
                    cols[k] = np.asarray(ds[:max_rows], float)
        except (OSError, RuntimeError) as exc:
            raise InputError(f"{path}: not a readable HDF5 file ({exc})") from None
    else:
        if path.stat().st_size > MAX_CSV_BYTES:
            raise InputError(f"{path}: larger than {MAX_CSV_BYTES >> 30} GB; use HDF5")
        table = _plain_csv(path, max_rows)
        if table is None:  # not plain: numpy's general reader, and its messages
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # an empty file: reported below
                    gen = np.genfromtxt(path, delimiter=",", names=True, dtype=float,
                                        max_rows=max_rows, deletechars="")
            except (ValueError, TypeError, IndexError, UnicodeDecodeError) as exc:
                raise InputError(f"{path}: not a CSV with a header ({type(exc).__name__}: "
                                 f"{exc})") from None
            table = {k: gen[k] for k in gen.dtype.names or ()}
        names = tuple(table)
        for k in (*required, *optional):
            if k not in names:
                if k in optional:
                    continue
                raise InputError(f"{path}: needs CSV columns {', '.join(required)} "
                                 f"(missing {k!r}; header has {', '.join(names) or 'none'})")
            cols[k] = np.atleast_1d(table[k]).astype(float)
    lengths = {v.size for v in cols.values()}
    if len(lengths) > 1:
        raise InputError(f"{path}: columns {', '.join(cols)} differ in length")
    if lengths == {0}:
        raise InputError(f"{path}: no rows")
    for k, v in cols.items():
        if not np.all(np.isfinite(v)):
            raise InputError(f"{path}: column {k!r} has missing, NaN or inf values")
    return cols


def _plain_csv(path, max_rows):
    """The columns of a plain numeric CSV (a header of distinct identifiers, then rows of
    as many numbers) by numpy's fast reader, or None for anything else (which
    ``np.genfromtxt`` reads, 10x slower: 0.09 s for a 20,000-row orientation file)."""
    try:
        with open(path, encoding="utf-8") as fh:
            header = fh.readline()
        names = [n.strip() for n in header.split(",")]
        if (not names or not all(n.isidentifier() for n in names)
                or len(set(names)) != len(names)):
            return None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # no rows: reported by the caller
            data = np.loadtxt(path, delimiter=",", skiprows=1, max_rows=max_rows,
                              ndmin=2, dtype=float, comments=None)
    except (ValueError, OSError, UnicodeDecodeError):
        return None
    if data.size and data.shape[1] != len(names):
        return None
    return {n: data[:, i] if data.size else np.zeros(0) for i, n in enumerate(names)}


def read_orientations(path, n: int):
    """θ and φ per ROI (rad) from a CSV (header with ``theta`` and ``phi``) or an HDF5
    file (datasets ``theta`` and ``phi``); ``n`` rows expected.

    Returns
    -------
    theta, phi : (n,) ndarray
    """
    cols = read_columns(path, ("theta", "phi"), max_rows=n + 1)
    theta, phi = cols["theta"], cols["phi"]
    if theta.shape != (n,):
        raise InputError(f"{path}: {theta.size} orientations for {n} ROIs")
    return theta, phi


# -- localization files (psflut localize) -------------------------------------------------
LOCS_FORMAT = "psflut-localizations"


def write_part(path, cols: dict, counts: dict, ident: dict) -> None:
    """One finished chunk: its columns (as two 2-D datasets, float64 and int64: one
    HDF5 object a column cost ~1.5 ms a part, with the GIL held), counts and identity
    (run, chunk, frame range), written atomically."""
    groups = {_PART_FLOATS: [k for k, v in cols.items() if np.asarray(v).dtype.kind == "f"],
              _PART_INTS: [k for k, v in cols.items() if np.asarray(v).dtype.kind != "f"]}
    n = len(next(iter(cols.values()))) if cols else 0
    with atomic_hdf5(path) as f:
        for name, keys in groups.items():
            dtype = float if name == _PART_FLOATS else np.int64
            data = (np.stack([np.asarray(cols[k], dtype) for k in keys]) if keys
                    else np.zeros((0, n), dtype))
            f.create_dataset(name, data=data).attrs["names"] = json.dumps(keys)
        for k, v in counts.items():
            f.attrs[k] = int(v)
        f.attrs[_PART_IDENT] = json.dumps(ident, sort_keys=True)


_PART_IDENT = "part"
_PART_FLOATS, _PART_INTS = "float_columns", "int_columns"


def _part_columns(f) -> dict:
    """The columns of an open part file: name -> (dataset, row)."""
    out = {}
    for name in (_PART_FLOATS, _PART_INTS):
        for row, k in enumerate(json.loads(f[name].attrs["names"])):
            out[k] = (f[name], row)
    return out


def read_part(path, names) -> tuple[dict, dict]:
    """Columns ``names`` and counts of a part written by :func:`write_part`."""
    with read_hdf5(path) as f:
        data = {name: f[name][()] for name in (_PART_FLOATS, _PART_INTS)}
        where = {k: (ds.name.lstrip("/"), row) for k, (ds, row) in _part_columns(f).items()}
        counts = {k: int(v) for k, v in f.attrs.items() if k != _PART_IDENT}
    return {k: data[where[k][0]][where[k][1]] for k in names}, counts


def check_part(path, names, run: str, chunk: int, start: int, stop: int) -> str | None:
    """Why the part at ``path`` cannot be used for chunk ``chunk`` (frames ``start`` …
    ``stop − 1``) of run ``run``, or None: unreadable, foreign, incomplete."""
    try:
        with read_hdf5(path) as f:
            ident = json.loads(f.attrs[_PART_IDENT])
            if ident != {"run": run, "chunk": chunk, "start": start, "stop": stop}:
                return "written by another run or for other frames"
            where = _part_columns(f)
            for k in names:
                if k not in where or where[k][0].ndim != 2:
                    return f"column {k!r} missing"
            for name in (_PART_FLOATS, _PART_INTS):
                finite = np.isfinite(f[name][()]).all(axis=1)
                if not finite.all():
                    bad = json.loads(f[name].attrs["names"])[int(np.argmin(finite))]
                    return f"column {bad!r} has NaN or inf"
    except (OSError, RuntimeError, KeyError, ValueError, TypeError) as exc:
        return f"unreadable ({type(exc).__name__})"
    return None


def write_localizations(path, cols: dict, units: dict, meta: dict, summary: dict) -> None:
    """The native file: one dataset per column (with its unit), provenance, summary."""
    with atomic_hdf5(path) as f:
        f.attrs["format"] = LOCS_FORMAT
        f.attrs["format_version"] = 1
        f.attrs["provenance"] = json.dumps(meta, sort_keys=True, default=str)
        f.attrs["summary"] = json.dumps(summary, sort_keys=True)
        f.attrs["psflut_version"] = __version__
        g = f.create_group("localizations")
        for k, v in cols.items():
            ds = g.create_dataset(k, data=v)
            ds.attrs["unit"] = units.get(k, "")


def read_localizations(path) -> tuple[dict, dict]:
    """Columns and provenance of a native localization file."""
    path = Path(path)
    try:
        with read_hdf5(path) as f:
            if f.attrs.get("format") != LOCS_FORMAT:
                raise InputError(f"{path}: not a psflut localization file")
            cols = {k: v[()] for k, v in f["localizations"].items()}
            return cols, json.loads(f.attrs["provenance"])
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc})") from None


#: Picasso /locs fields: name -> (native column or None, dtype).
PICASSO_FIELDS = (("frame", "u4"), ("x", "f4"), ("y", "f4"), ("photons", "f4"),
                  ("sx", "f4"), ("sy", "f4"), ("bg", "f4"), ("lpx", "f4"), ("lpy", "f4"),
                  ("z", "f4"), ("lpz", "f4"), ("photons_unc", "f4"), ("bg_unc", "f4"),
                  ("log_likelihood", "f4"), ("iterations", "i4"), ("status", "i4"),
                  ("theta", "f4"), ("phi", "f4"), ("crb_theta", "f4"), ("crb_phi", "f4"),
                  ("ambiguous", "u1"), ("gamma", "f4"), ("crb_gamma", "f4"),
                  ("p_value", "f4"), ("molecule_id", "i4"), ("net_gradient", "f4"),
                  ("group_size", "i4"))


def picasso_info(meta: dict, n_frames: int, all_rows: bool = False) -> list[dict]:
    """Picasso's three metadata documents (movie, identify, fit) from a native file's
    provenance ``meta``: the keys Picasso's own localize writes, plus psflut's."""
    shape = meta.get("frame_shape") or (0, 0)
    st = meta.get("settings") or {}
    cam = meta.get("camera") or {}
    gradient = st.get("detector") == "gradient"
    movie = {"File": str(meta.get("movie", "")), "Frames": int(n_frames),
             "Height": int(shape[0]), "Width": int(shape[1])}
    identify = {"Generated by": f"psflut v{__version__} localize (identify)",
                "Detector": "net gradient" if gradient else "difference of Gaussians",
                "Box Size": int(meta.get("roi_px") or st.get("roi") or 0),
                "Net Gradient Box Size": int(st.get("box_px", 7))}
    if gradient:
        identify["Min. Net Gradient"] = float(st.get("min_net_gradient", 0.0))
    else:
        identify["Threshold (noise units)"] = float(st.get("threshold", 0.0))
        identify["Gaussian Sigmas (px)"] = [float(v) for v in st.get("sigma_px", ())]
    fit = {"Generated by": f"psflut v{__version__} localize",
           "Fit method": f"psflut MLE, vectorial PSF table ({st.get('params', 'xydNb')})",
           "Baseline": cam.get("baseline", 0.0), "Sensitivity": cam.get("sensitivity", 1.0),
           "Gain": cam.get("em_gain", 1.0), "Qe": cam.get("quantum_efficiency", 1.0),
           "Pixelsize": float(meta.get("pixel_size_nm", 0.0)),
           "Table sha256": meta.get("table_sha256", ""),
           "Rows": "all fits (status column; 0 = CONVERGED)" if all_rows
           else "CONVERGED fits only"}
    for key in MAP_KEYS:
        if cam.get(key):
            fit[f"Camera map {key}"] = str(cam[key])
    return [movie, identify, fit]


def write_picasso(path, cols: dict, frame_shape, n_frames: int, pixel_nm: float,
                  info: list[dict] | None = None, all_rows: bool = False) -> Path:
    """Picasso HDF5 (``/locs`` and the embedded ``/metadata``) and its ``_locs.yaml``
    sidecar; returns the YAML path.

    x, y in camera pixels (pixel centre = integer, Picasso's convention), lpx, lpy the CRB
    in pixels, z and lpz in nm, bg photons per pixel, ``photons_unc`` and ``bg_unc`` the
    CRBs of photons and background, ``status`` the :class:`psflut.status.FitStatus` code
    (0 = CONVERGED), ``p_value`` the goodness of fit, ``theta``, ``phi``, ``crb_theta``,
    ``crb_phi`` (rad), ``ambiguous`` (0/1), ``gamma`` and ``crb_gamma`` as in the native
    file (CRBs 0 where not fitted), ``molecule_id`` the orientation
    file's id or −1, ``net_gradient`` Picasso's net gradient at the candidate (NaN for an
    emitter added at a fit's residual), ``group_size`` the emitters fitted together. ``sx``,
    ``sy`` (Gaussian widths, which this model has none of) are 1 so Picasso's filters
    accept the file. Only CONVERGED rows unless ``all_rows``. ``info``: the metadata
    documents (:func:`picasso_info`; default the movie document alone), embedded as
    JSON in ``/metadata`` (as Picasso ≥ 0.11 does, so the file loads without its YAML)
    and written as the YAML's documents.
    """
    if not all_rows and "status" in cols:
        keep = np.asarray(cols["status"]) == 0
        cols = {k: np.asarray(v)[keep] for k, v in cols.items()}
    n = cols["frame"].size
    info = info if info is not None else [
        {"Frames": int(n_frames), "Height": int(frame_shape[0]),
         "Width": int(frame_shape[1])}, {"Pixelsize": float(pixel_nm),
                                          "Generated by": f"psflut v{__version__}"}]
    locs = np.zeros(n, dtype=[(k, t) for k, t in PICASSO_FIELDS])
    src = {"frame": cols["frame"], "x": cols["x_px"], "y": cols["y_px"],
           "photons": cols["photons"], "sx": np.ones(n), "sy": np.ones(n),
           "bg": cols["background"], "lpx": cols["crb_x_nm"] / pixel_nm,
           "lpy": cols["crb_y_nm"] / pixel_nm, "z": cols["z_nm"], "lpz": cols["crb_z_nm"],
           "photons_unc": cols.get("crb_photons", np.full(n, np.nan)),
           "bg_unc": cols.get("crb_background", np.full(n, np.nan)),
           "log_likelihood": cols["loglik"], "iterations": cols["iterations"],
           "status": cols.get("status", np.zeros(n)), "theta": cols["theta"],
           "phi": cols["phi"], "p_value": cols["p_value"],
           "crb_theta": cols.get("crb_theta", np.zeros(n)),
           "crb_phi": cols.get("crb_phi", np.zeros(n)),
           "ambiguous": cols.get("ambiguous", np.zeros(n)),
           "gamma": cols.get("gamma", np.ones(n)), "crb_gamma": cols.get("crb_gamma", np.zeros(n)),
           "molecule_id": cols.get("molecule_id", np.full(n, -1)),
           "net_gradient": cols.get("net_gradient", np.full(n, np.nan)),
           "group_size": cols.get("group_size", np.ones(n))}
    for k, _ in PICASSO_FIELDS:
        locs[k] = src[k]
    path = Path(path)
    with atomic_hdf5(path) as f:
        f.create_dataset("locs", data=locs)
        f.create_dataset("metadata", data=json.dumps(info))
    yaml_path = path.with_suffix(".yaml")
    with atomic_path(yaml_path) as tmp:
        tmp.write_text("---\n".join(_yaml_document(d) for d in info))
    return yaml_path


def _yaml_document(d: dict) -> str:
    """One YAML document of scalars and lists of scalars (JSON scalars are YAML)."""
    return "".join(f"{k}: {json.dumps(v, ensure_ascii=False)}\n" for k, v in d.items())


THUNDERSTORM_HEADER = ('"id","frame","x [nm]","y [nm]","z [nm]","sigma1 [nm]","sigma2 [nm]",'
                       '"intensity [photon]","offset [photon]","uncertainty_xy [nm]",'
                       '"uncertainty_z [nm]","p_value","theta [rad]","phi [rad]",'
                       '"uncertainty_theta [rad]","uncertainty_phi [rad]","gamma",'
                       '"uncertainty_gamma","group_size"')
#: Fixed decimals per ThunderSTORM column: 0.01 nm for positions at any field size;
#: angles to 1e-6 rad.
THUNDERSTORM_FORMATS = ["%d", "%d", "%.2f", "%.2f", "%.2f", "%.2f", "%.2f", "%.2f", "%.4f",
                        "%.4f", "%.4f", "%.6g", "%.6f", "%.6f", "%.6f", "%.6f", "%.6f",
                        "%.6f", "%d"]


def psf_sigma_nm(wavelength_nm: float, na: float) -> float:
    """The equivalent Gaussian width of an in-focus PSF, 0.21 λ/NA, nm (the Gaussian
    that best fits an Airy spot, Zhang et al., Appl. Opt. 2007); ThunderSTORM's and
    Picasso's ``sigma`` columns need one, a fixed dipole's PSF has no single width."""
    return 0.21 * wavelength_nm / na


def write_thunderstorm(path, cols: dict, pixel_nm: float, sigma_nm: float) -> None:
    """ThunderSTORM CSV: 1-based frames, nm from the image corner (+0.5 px), fixed
    decimals, ``sigma1``/``sigma2`` = ``sigma_nm`` (:func:`psf_sigma_nm`); the orientation,
    γ and their CRBs as in the native file (uncertainties 0 where not fitted), and the
    emitters fitted together (``group_size``)."""
    n = cols["frame"].size
    sigma = np.full(n, float(sigma_nm))
    data = np.column_stack([np.arange(1, n + 1), cols["frame"] + 1,
                            (cols["x_px"] + 0.5) * pixel_nm, (cols["y_px"] + 0.5) * pixel_nm,
                            cols["z_nm"], sigma, sigma, cols["photons"], cols["background"],
                            0.5 * (cols["crb_x_nm"] + cols["crb_y_nm"]), cols["crb_z_nm"],
                            cols["p_value"], cols["theta"], cols["phi"],
                            cols.get("crb_theta", np.zeros(n)), cols.get("crb_phi", np.zeros(n)),
                            cols.get("gamma", np.ones(n)), cols.get("crb_gamma", np.zeros(n)),
                            cols.get("group_size", np.ones(n))])
    with atomic_path(path) as tmp:
        np.savetxt(tmp, data, delimiter=",", header=THUNDERSTORM_HEADER, comments="",
                   fmt=THUNDERSTORM_FORMATS)


@dataclasses.dataclass(frozen=True)
class OutputFormat:
    """A localization file format that the native file converts to.

    Attributes
    ----------
    name : str
        The ``--format`` value.
    description : str
        One line for ``--help``: what files it writes.
    paths : callable
        ``paths(native_path) -> list of Path``: the files it will write beside the native
        file (known before the run, so that no output overwrites an input or another).
    write : callable
        ``write(native_path, cols, meta, **options) -> list of Path``: writes them from
        the native file's columns and provenance (:func:`read_localizations`); options
        (``picasso_all_rows``) that concern other formats are ignored.
    """

    name: str
    description: str
    paths: Callable
    write: Callable


def _picasso_paths(native_path) -> list[Path]:
    stem = _stem(native_path).name
    # ``-o run_locs.h5`` gives run_locs.hdf5, not run_locs_locs.hdf5
    name = stem if stem.endswith("_locs") else stem + "_locs"
    locs = _stem(native_path).with_name(name + ".hdf5")
    return [locs, locs.with_suffix(".yaml")]


def _write_picasso_beside(native_path, cols, meta, picasso_all_rows=False) -> list[Path]:
    locs, _ = _picasso_paths(native_path)
    frames = int(meta.get("frames") or (cols["frame"].max() + 1 if cols["frame"].size else 0))
    yaml = write_picasso(locs, cols, meta["frame_shape"], frames,
                         float(meta["pixel_size_nm"]),
                         info=picasso_info(meta, frames, picasso_all_rows),
                         all_rows=picasso_all_rows)
    return [locs, yaml]


def _thunderstorm_paths(native_path) -> list[Path]:
    return [_stem(native_path).with_suffix(".csv")]


def _write_thunderstorm_beside(native_path, cols, meta, **_options) -> list[Path]:
    (csv_path,) = _thunderstorm_paths(native_path)
    sigma = meta.get("psf_sigma_nm") or psf_sigma_nm(680.0, 0.7)
    write_thunderstorm(csv_path, cols, float(meta["pixel_size_nm"]), float(sigma))
    return [csv_path]


def _stem(native_path) -> Path:
    return Path(native_path).with_suffix("")


#: Formats the native localization file converts to, by ``--format`` name.
OUTPUT_FORMATS = {f.name: f for f in (
    OutputFormat("picasso", "OUT_locs.hdf5 + OUT_locs.yaml (Picasso)", _picasso_paths,
                 _write_picasso_beside),
    OutputFormat("thunderstorm", "OUT.csv (ThunderSTORM)", _thunderstorm_paths,
                 _write_thunderstorm_beside))}


def check_formats(formats) -> tuple[str, ...]:
    """``formats`` validated against :data:`OUTPUT_FORMATS` (``native`` is always written)."""
    unknown = sorted(set(formats) - set(OUTPUT_FORMATS) - {"native"})
    if unknown:
        raise InputError(f"--format: unknown {', '.join(unknown)} (known: native, "
                         f"{', '.join(OUTPUT_FORMATS)})")
    return tuple(formats)


def format_paths(native_path, formats) -> dict:
    """Every file the formats will write beside the native file: description -> path."""
    out = {}
    for name in OUTPUT_FORMATS:
        if name in formats:
            for p in OUTPUT_FORMATS[name].paths(native_path):
                out[f"{name} file {p.name}"] = p
    return out


def write_formats(native_path, formats, picasso_all_rows: bool = False) -> list[Path]:
    """Convert the native file to each of ``formats`` (names of :data:`OUTPUT_FORMATS`;
    ``native`` is the file itself) beside it; returns every path, the native file first.
    ``picasso_all_rows``: the Picasso file keeps every fit (default CONVERGED only)."""
    check_formats(formats)
    written = [Path(native_path)]
    if not any(name in formats for name in OUTPUT_FORMATS):
        return written
    cols, meta = read_localizations(native_path)
    for name in OUTPUT_FORMATS:
        if name in formats:
            written += OUTPUT_FORMATS[name].write(native_path, cols, meta,
                                                  picasso_all_rows=picasso_all_rows)
    return written


def write_movie_scene(folder, movie, truth, camera: CameraMaps,
                      noisy_orientations=True) -> dict:
    """Write a simulated movie as a user would have it: ``movie.npy`` (float32 ADU), the
    sCMOS maps (``offset.npy``, ``variance.npy``, ``adu_per_electron.npy``; quantum
    efficiency 1), ``camera.toml`` naming them, and ``orientations.csv`` (frame, x, y,
    theta, phi: the noisy orientations of :class:`psflut.simulate.MovieTruth`, or the
    true ones).

    Returns
    -------
    dict
        ``movie``, ``camera``, ``orientations``: the paths.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    np.save(folder / "movie.npy", np.asarray(movie, np.float32))
    for name, arr in (("offset", camera.offset_adu), ("variance", camera.variance_adu2),
                      ("adu_per_electron", camera.adu_per_photon)):
        np.save(folder / f"{name}.npy", arr)
    (folder / "camera.toml").write_text('[camera]\noffset = "offset.npy"\n'
                                        'variance = "variance.npy"\n'
                                        'adu_per_electron = "adu_per_electron.npy"\n')
    theta = truth.theta_noisy if noisy_orientations else truth.theta
    phi = truth.phi_noisy if noisy_orientations else truth.phi
    rows = np.column_stack([truth.frame, truth.x_px, truth.y_px, theta, phi])
    np.savetxt(folder / "orientations.csv", rows, delimiter=",", comments="",
               header="frame,x,y,theta,phi", fmt=["%d", "%.4f", "%.4f", "%.6f", "%.6f"])
    return {"movie": folder / "movie.npy", "camera": folder / "camera.toml",
            "orientations": folder / "orientations.csv"}
