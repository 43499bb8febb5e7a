"""Camera movies, read a range of frames at a time (never the whole movie in memory).

TIFF / OME-TIFF (tifffile: memory-mapped when the file allows it, page by page
otherwise), ``.npy`` stacks (memory-mapped, ``allow_pickle=False``) and HDF5 stacks (the
dataset ``movie``, or the file's only 3-D dataset). Frames are (height, width) arrays of
camera counts (ADU).
"""

from __future__ import annotations

import contextlib
import html
import logging
import re
from pathlib import Path

import h5py
import numpy as np
import tifffile

from ._files import check_expansion, hdf5_sources, not_regular, numbers_dataset, read_hdf5
from .errors import InputError

__all__ = ["Movie", "open_movie", "MAX_FRAME_PIXELS"]

#: Largest frame read (pixels); a small file cannot make psflut allocate more.
MAX_FRAME_PIXELS = 1 << 28


class Movie:
    """A read-only movie of ``n_frames`` frames of ``shape`` (height, width), ADU.

    Use :func:`open_movie`; :meth:`read` returns frames ``[start, stop)`` as float64.
    Opening is cheap and each call re-opens nothing: workers in other processes open
    their own :class:`Movie` from the path.
    """

    def __init__(self, path, kind, n_frames, shape, reader, pixel_size_nm=None, sources=()):
        self.path = Path(path)
        #: Other files the frames are read from (``allow_external``), for fingerprints.
        self.sources = list(sources)
        #: Pixel size recorded in the file (OME-TIFF PhysicalSizeX), nm, or None.
        self.pixel_size_nm = pixel_size_nm
        self.kind = kind
        self.n_frames = int(n_frames)
        self.shape = tuple(int(s) for s in shape)
        self._reader = reader

    def read(self, start: int, stop: int, dtype=float) -> np.ndarray:
        """Frames ``start`` … ``stop − 1`` as a (k, height, width) array of ``dtype``
        (None: the file's own numeric type, native byte order, C-contiguous; float16
        becomes float32, which holds every float16 value exactly)."""
        if not 0 <= start <= stop <= self.n_frames:
            raise InputError(f"{self.path}: frames {start}..{stop} outside 0..{self.n_frames}")
        try:
            with _quiet_tifffile():
                frames = np.asarray(self._reader(start, stop), dtype=dtype)
                if dtype is None:
                    native = frames.dtype.newbyteorder("=")
                    if native == np.float16:  # no kernel takes half floats
                        native = np.dtype(np.float32)
                    frames = np.ascontiguousarray(frames, dtype=native if native.kind in "iuf"
                                                  else float)
        except Exception as exc:  # noqa: BLE001 - any reader failure is the file's fault
            raise InputError(f"{self.path}: cannot read frames {start}..{stop - 1} "
                             f"({type(exc).__name__}: {exc})") from None
        if frames.shape != (stop - start, *self.shape):
            raise InputError(f"{self.path}: frames {start}..{stop - 1} read as "
                             f"{frames.shape}, expected {(stop - start, *self.shape)} "
                             "(truncated or damaged)")
        return frames

    def __repr__(self):
        return f"Movie({str(self.path)!r}, {self.kind}, {self.n_frames} x {self.shape})"


def open_movie(path, allow_external: bool = False, max_expansion: float | None = None) \
        -> Movie:
    """Open a TIFF/OME-TIFF, .npy or HDF5 movie; one-line errors for unreadable files.

    Parameters
    ----------
    path : path
    allow_external : bool
        Read frames stored in other files (HDF5 external links, external storage,
        virtual datasets; multi-file OME-TIFF); refused by default. They are listed in
        :attr:`Movie.sources`.
    max_expansion : float, optional
        A compressed file may declare at most this many times its size of frames
        (default :data:`psflut._files.MAX_EXPANSION`).
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: movie not found")
    suffix = "".join(p.suffixes[-2:]).lower() if p.name.lower().endswith(".ome.tif") else \
        p.suffix.lower()
    try:
        if suffix in (".tif", ".tiff", ".ome.tif"):
            return _tiff(p, allow_external, max_expansion)
        if suffix == ".npy":
            arr = np.load(p, mmap_mode="r", allow_pickle=False)
            return _array(p, "npy", arr)
        if suffix in (".h5", ".hdf5"):
            return _hdf5(p, allow_external, max_expansion)
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - any parser failure is the file's fault
        raise InputError(f"{p}: not a readable movie ({type(exc).__name__}: {exc})") \
            from None
    raise InputError(f"{p}: unknown movie format {suffix!r} (use .tif, .ome.tif, .npy, .h5)")


def _check_shape(p, shape) -> None:
    if 0 in shape:
        raise InputError(f"{p}: the movie has no frames (shape {tuple(shape)})")
    if shape[1] * shape[2] > MAX_FRAME_PIXELS:
        raise InputError(f"{p}: frames of {shape[1]} x {shape[2]} pixels are larger than "
                         f"{MAX_FRAME_PIXELS} pixels")


def _array(p, kind, arr):
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3:
        raise InputError(f"{p}: a movie must be (frames, height, width), got {arr.shape}")
    _check_shape(p, arr.shape)
    if not np.issubdtype(arr.dtype, np.number) or arr.dtype.kind == "c":
        raise InputError(f"{p}: movie data must be real numbers, got {arr.dtype}")
    return Movie(p, kind, arr.shape[0], arr.shape[1:], lambda a, b: arr[a:b])


def _frames_text(shape, dtype) -> str:
    return f"{shape[0]} frames of {shape[1]} x {shape[2]} {np.dtype(dtype).name}"


def _tiff(p, allow_external=False, max_expansion=None):
    with _quiet_tifffile(), tifffile.TiffFile(p, _multifile=False) as tf:
        companions = _ome_companions(p, tf)  # read from the XML: no other file opened yet
    if companions and not allow_external:
        raise InputError(f"{p}: a multi-file OME-TIFF (frames also in "
                         f"{', '.join(c.name for c in companions)}); psflut reads one file: "
                         "join them, or pass --allow-external-data")
    for c in companions:
        why = not_regular(c)
        if why:
            raise InputError(f"{p}: the multi-file OME-TIFF names {c.name}, which is {why}")
    with _quiet_tifffile(), tifffile.TiffFile(p, _multifile=bool(companions)) as tf:
        if len(tf.series) > 1:  # also pages of unequal size: tifffile splits them apart
            shapes = ", ".join(str(tuple(s.shape)) for s in tf.series[:3])
            raise InputError(f"{p}: {len(tf.series)} image series ({shapes}"
                             f"{', …' if len(tf.series) > 3 else ''}); psflut reads one stack "
                             "of equal frames (save each series as a file of its own)")
        series = tf.series[0]
        shape = series.shape
        pixel_nm = _ome_pixel_nm(tf.ome_metadata, p) if tf.is_ome else None
        if len(shape) == 2:
            shape = (1,) + tuple(shape)
        if len(shape) != 3:
            raise InputError(f"{p}: expected one stack of 2-D frames, got shape {shape}")
        sources = _tiff_sources(p, series) if companions else []
        if not sources:
            _check_tiff_complete(p, tf, series, shape)
        check_expansion(p, series.nbytes, _frames_text(shape, series.dtype), max_expansion,
                        sources)
    if not sources:
        try:
            with _quiet_tifffile():
                arr = tifffile.memmap(p, mode="r")
            movie = _array(p, "tiff", arr.reshape(shape))
            movie.pixel_size_nm = pixel_nm
            return movie
        except (ValueError, OSError):
            pass  # compressed or tiled: page by page

    def read(a, b):
        if b == a:
            return np.empty((0,) + shape[1:])
        with tifffile.TiffFile(p, _multifile=bool(sources)) as tf:
            if sources:  # the series holds the pages of every file
                return tf.asarray(key=range(a, b), series=0).reshape((b - a,) + shape[1:])
            return np.stack([tf.pages[i].asarray() for i in range(a, b)])
    return Movie(p, "tiff", shape[0], shape[1:], read, pixel_nm, sources)


def _ome_companions(p, tf) -> list[Path]:
    """The other files an OME-TIFF's XML names for its frames (``UUID FileName``, beside
    it), without opening them."""
    if not tf.is_ome or not tf.ome_metadata:
        return []
    names = re.findall(r'<(?:\w+:)?UUID\b[^>]*\bFileName="([^"]*)"', tf.ome_metadata)
    own = p.resolve()
    return sorted({(p.parent / html.unescape(n)).resolve() for n in names} - {own})


def _tiff_sources(p, series) -> list[Path]:
    """The files of a multi-file OME-TIFF series' pages; every frame must be there."""
    pages = list(series.pages)
    if None in pages:
        raise InputError(f"{p}: frame {pages.index(None)} of the multi-file OME-TIFF is missing "
                         "(one of its files does not hold it)")
    own = Path(series.parent.filehandle.path).resolve()
    return sorted({Path(pg.parent.filehandle.path).resolve() for pg in pages} - {own})


def _check_tiff_complete(p, tf, series, shape) -> None:
    """Refuse a TIFF that declares more frames or bytes than the file holds (truncated)."""
    if shape[0] == 0 or 0 in shape:
        raise InputError(f"{p}: the movie has no frames")
    declared = [m.get("shape") for m in (tf.shaped_metadata or ()) if isinstance(m, dict)]
    if declared and declared[0] and len(declared[0]) >= 3 and \
            int(np.prod(declared[0][:-2])) != shape[0]:
        raise InputError(f"{p}: declares {int(np.prod(declared[0][:-2]))} frames but holds "
                         f"{shape[0]} (truncated or damaged)")
    size = tf.filehandle.size
    if series.dataoffset is not None:  # contiguous: the whole stack must be in the file
        if series.dataoffset + series.nbytes > size:
            raise InputError(f"{p}: the file ends before its last frame (truncated)")
        return
    pages = series.pages
    if len(pages) < shape[0]:
        raise InputError(f"{p}: {len(pages)} pages for {shape[0]} frames (truncated)")
    last = pages[shape[0] - 1]
    if last is None or max(o + n for o, n in zip(last.dataoffsets, last.databytecounts)) > size:
        raise InputError(f"{p}: the file ends before its last frame (truncated)")


@contextlib.contextmanager
def _quiet_tifffile():
    """tifffile logs its own complaints about damaged files; psflut reports one line."""
    logger = logging.getLogger("tifffile")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


def _hdf5(p, allow_external=False, max_expansion=None):
    sources = hdf5_sources(p) if allow_external else []
    with read_hdf5(p, allow_external) as f:
        if "movie" in f:
            name = "movie"
        else:
            names = [k for k, v in f.items() if isinstance(v, h5py.Dataset) and v.ndim == 3]
            if len(names) != 1:
                raise InputError(f"{p}: no dataset 'movie' and not exactly one 3-D dataset")
            name = names[0]
        ds = f[name]
        if not isinstance(ds, h5py.Dataset) or ds.ndim != 3:
            raise InputError(f"{p}: dataset {name!r} must be (frames, height, width)")
        if not numbers_dataset(ds):
            kind = "an enumeration" if ds.dtype.kind in "iu" else ds.dtype
            raise InputError(f"{p}: movie data must be numbers, got {kind}")
        n, shape = ds.shape[0], ds.shape[1:]
        _check_shape(p, (n, *shape))
        check_expansion(p, ds.size * ds.dtype.itemsize, _frames_text(ds.shape, ds.dtype),
                        max_expansion, sources)

    def read(a, b):
        with read_hdf5(p, allow_external) as f:
            return f[name][a:b]
    return Movie(p, "hdf5", n, shape, read, sources=sources)


def _ome_pixel_nm(xml, path="OME-TIFF"):
    """PhysicalSizeX of the first OME Pixels element, nm (None if absent)."""
    if not xml:
        return None
    m = re.search(r'<Pixels\b[^>]*\bPhysicalSizeX="([0-9.eE+-]+)"', xml)
    if not m:
        return None
    unit = re.search(r'<Pixels\b[^>]*\bPhysicalSizeXUnit="([^"]+)"', xml)
    unit = html.unescape(unit.group(1)).strip() if unit else "µm"  # &#181;m is µm
    scale = _OME_LENGTH_NM.get(unit.replace("\u03bc", "\u00b5"))  # Greek mu, micro sign
    if scale is None:
        if unit in ("pixel", "reference frame"):
            return None  # no physical size recorded
        raise InputError(f"{path}: PhysicalSizeXUnit {unit!r} is not a length unit psflut knows "
                         f"({', '.join(_OME_LENGTH_NM)})")
    return float(m.group(1)) * scale


#: OME length units, nm.
_OME_LENGTH_NM = {"pm": 1e-3, "Å": 0.1, "nm": 1.0, "µm": 1e3, "um": 1e3, "mm": 1e6,
                  "cm": 1e7, "m": 1e9}
