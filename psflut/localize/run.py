"""The run: a whole movie through the pipeline, chunk by chunk, into the output files.

Work is split into chunks of frames, the unit of scale-out and of resumption
(:func:`psflut.localize.chunk.process_chunk`). Finished chunks are written, each
atomically, into a parts folder beside the output; the output is assembled from them at
the end and moved into place. ``resume=True`` skips the chunks already there: a run
killed at any point loses at most the chunks in flight, and nothing is duplicated.
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import os
import shutil
import tempfile
import time
from concurrent.futures import Executor, ThreadPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .._checks import check_number
from .._files import NO_ROOM, atomic_path, check_outputs, fingerprint
from .._kernels import _flags
from .._warmup import warm_up_fit
from ..camera import Camera, CameraMaps
from ..errors import InputError
from ..io import (
    check_formats,
    check_part,
    format_paths,
    psf_sigma_nm,
    read_localizations,
    read_part,
    write_formats,
    write_localizations,
    write_part,
)
from ..movie import Movie
from ..plots import plot_localizations
from ..status import FitStatus
from ..table import PSFTable, table_path as table_path_of
from .chunk import process_chunk
from .detection import detect
from .executors import _as_completed, pipeline_threads, prepare_kernels
from .inputs import _open_movie, _open_orientations, _open_table
from .orientations import _channel_photons, default_match_radius_px
from .settings import COLUMNS, DARK_LEVEL_WARN_ADU, POOR_FIT_P, LocalizeSettings

__all__ = ["localize", "localize_movie", "chunks", "MAX_CHUNK_BYTES"]

#: Bytes a chunk holds per pixel of its frames (float64 photons; twice with the median
#: background), and the most one chunk may hold: a file that declares huge frames is
#: refused before any allocation, with the --chunk-frames that fits.
CHUNK_BYTES_PER_PIXEL = 8
MAX_CHUNK_BYTES = 16 << 30


def chunks(n_frames: int, chunk_frames: int):
    return [(a, min(a + chunk_frames, n_frames)) for a in range(0, n_frames, chunk_frames)]


@dataclasses.dataclass
class _Run:
    """A run's checked inputs, as every chunk gets them."""

    movie: Movie
    movie_path: Path
    table: PSFTable
    table_path: Path
    camera: Camera
    maps: CameraMaps
    settings: LocalizeSettings
    orientation_path: Path | None
    polarization: tuple | None
    radius_px: float
    roi: int

    def chunk_args(self, start: int, stop: int) -> tuple:
        """:func:`process_chunk`'s arguments for frames ``start`` … ``stop − 1``."""
        return (str(self.movie_path), str(self.table_path), self.camera, self.settings,
                start, stop, None if self.orientation_path is None
                else str(self.orientation_path), self.radius_px,
                None if self.polarization is None else tuple(map(str, self.polarization)))


def localize(movie_path, table_path, output, camera: Camera | None = None,
             settings: LocalizeSettings | None = None, orientation_path=None,
             executor: Executor | None = None, resume: bool = False, progress: bool = True,
             provenance: dict | None = None, echo=print, radius_px: float | None = None,
             polarization=None, formats=("native",), plot: bool = False,
             overwrite: bool = False, camera_given: bool | None = None,
             picasso_all_rows: bool = False) -> dict:
    """Localize a whole movie; writes ``output`` (native HDF5) and returns a summary.

    Parameters
    ----------
    movie_path : path
    table_path : path or str
        A table file, or a built-in recipe's name (its cached table: see
        :func:`psflut.table.table_path`).
    output : path
        Native HDF5 localization file (written at the end, atomically).
    camera : Camera, optional
        Default ``Camera()`` (ADU = photons).
    settings : LocalizeSettings, optional
    orientation_path : path, optional
        Per-molecule orientations (:class:`OrientationTable`); otherwise
        ``settings.theta``/``phi`` (required then, unless the orientation is fitted).
    executor : concurrent.futures.Executor, optional
        Runs :func:`process_chunk` calls; default threads in this process
        (:func:`pipeline_threads`).
    resume : bool
        Continue from the chunks finished by an interrupted run with the same output,
        inputs (checked by content) and settings.
    radius_px : float, optional
        Orientation-file match radius, pixels (default :func:`default_match_radius_px`).
    polarization : (path, path), optional
        Movies under excitation polarised along x and along y.
    formats : sequence of str
        ``native`` and names of :data:`psflut.io.OUTPUT_FORMATS`, written beside it.
    plot : bool
        Also write ``OUT.png`` (:func:`psflut.plots.plot_localizations`).
    overwrite : bool
        Replace existing outputs (never inputs).
    camera_given : bool, optional
        Whether the user gave a camera (for the dark-level check); default: ``camera``
        is not None.
    picasso_all_rows : bool
        The Picasso file keeps every fit, with its status (default: CONVERGED only).

    Returns
    -------
    dict
        ``frames``, ``candidates``, dropped counts, ``fits`` by status, ``poor_fits``,
        ``median_crb_x_nm``, ``localizations``, ``seconds`` and ``per_second`` (the
        run itself), ``kernel_warm_up_s`` (loading or compiling the numba kernels,
        before it), ``written`` (the output paths).
    """
    camera_given = camera is not None if camera_given is None else camera_given
    formats = check_formats(formats)
    run = _checked_inputs(movie_path, table_path, Camera() if camera is None else camera,
                          LocalizeSettings() if settings is None else settings,
                          orientation_path, polarization, radius_px, echo, progress)
    if not camera_given:
        _warn_dark_level(run.movie, echo)
    output = Path(output)
    outputs, parts = _checked_outputs(run, output, formats, plot, overwrite)
    lock = _RunLock(parts, output) if parts.exists() else None
    before = {p: _stamp_of(p) for p in outputs.values()}
    created = False
    try:
        if parts.exists() and not resume:
            if not overwrite:
                raise InputError(f"{parts} exists from an interrupted run: use --resume to "
                                 "continue it, or --overwrite to start again")
            shutil.rmtree(parts)
        run = _resolved(run, echo)
        identity = _identity(run)
        run_id = hashlib.sha256(identity.encode()).hexdigest()
        created = not parts.exists()
        parts.mkdir(exist_ok=True)
        if lock is None or created:  # one run at a time writes this output
            if lock is not None:
                lock.release()
            lock = _RunLock(parts, output)
        _stamp_parts(parts, identity)
        work = chunks(run.movie.n_frames, run.settings.chunk_frames)
        todo = _todo(parts, work, run_id, echo)
        if resume:
            echo(f"resuming: {len(work) - len(todo)} of {len(work)} chunks done before")
        fresh, seconds, warm_up_s = _run_chunks(run, todo, parts, run_id, executor, created,
                                                progress, echo)
        all_cols, totals = _assembled(parts, len(work), fresh)
        summary = _summary(run, all_cols, totals, seconds, warm_up_s, bool(todo))
        meta = {"table_sha256": run.table.sha256, "camera": run.camera.to_dict(),
                "camera_sha256": run.camera.sha256(),
                "settings": dataclasses.asdict(run.settings), "movie": str(run.movie_path),
                "frame_shape": list(run.movie.shape), "frames": run.movie.n_frames,
                "roi_px": run.roi, "pixel_size_nm": run.table.optics.pixel_size_nm,
                "psf_sigma_nm": psf_sigma_nm(run.table.optics.wavelength_nm,
                                             run.table.optics.na),
                **(provenance or {})}
        write_localizations(output, all_cols, COLUMNS, meta, summary)
        written = write_formats(output, formats, picasso_all_rows=picasso_all_rows)
        if plot:
            written.append(plot_localizations(all_cols, meta, outputs["plot"]))
        shutil.rmtree(parts)
        summary["written"] = [str(p) for p in written]
        return summary
    except OSError as exc:
        if exc.errno not in NO_ROOM:
            raise
        raise _no_room(exc, parts, created, before) from None
    finally:
        if lock is not None:
            lock.release()


def _checked_inputs(movie_path, table_path, camera, settings, orientation_path,
                    polarization, radius_px, echo, progress) -> _Run:
    """Every input opened and checked against the others: one-line errors before any
    work."""
    if radius_px is not None:
        check_number(radius_px, "radius_px (--match-radius, px)", 0.0, low_open=True)
    movie = _open_movie(movie_path, settings)
    table_path = table_path_of(table_path, echo=echo, progress=progress)
    table = _open_table(table_path)
    if radius_px is None:
        radius_px = default_match_radius_px(table.optics)
    roi = settings.roi or table.config.roi_max_px
    if table.max_offset_nm(roi) < 0:
        raise InputError(f"{table_path}: serves ROIs up to {table.config.roi_max_px} px, "
                         f"not {roi}")
    pix = table.optics.pixel_size_nm
    if movie.pixel_size_nm and abs(movie.pixel_size_nm / pix - 1) > 0.01:
        raise InputError(f"{movie_path}: pixel size {movie.pixel_size_nm:g} nm in the file, "
                         f"the table {table_path} is for {pix:g} nm")
    if min(movie.shape) < roi:
        raise InputError(f"{movie_path}: frames {movie.shape} are smaller than the {roi} px "
                         "ROI of the table")
    _check_chunk_memory(movie, movie_path, settings)
    maps = camera.maps(movie.shape)           # shape and unit checks of the map files
    _check_orientation_source(movie, settings, orientation_path, polarization, radius_px)
    return _Run(movie, Path(movie_path), table, Path(table_path), camera, maps, settings,
                orientation_path, polarization, radius_px, roi)


def _check_chunk_memory(movie, movie_path, settings) -> None:
    frame_bytes = CHUNK_BYTES_PER_PIXEL * (2 if settings.background == "median" else 1) \
        * int(np.prod(movie.shape))
    chunk = min(settings.chunk_frames, movie.n_frames)
    if chunk * frame_bytes > MAX_CHUNK_BYTES:
        fits = MAX_CHUNK_BYTES // frame_bytes
        raise InputError(f"{movie_path}: a chunk of {chunk} frames of {movie.shape[0]} x "
                         f"{movie.shape[1]} px needs {chunk * frame_bytes / 2**30:.1f} GiB; "
                         + (f"use --chunk-frames {fits} or fewer" if fits else
                            "a single frame exceeds the memory limit")
                         + f" (limit {MAX_CHUNK_BYTES >> 30} GiB a chunk)")


def _check_orientation_source(movie, settings, orientation_path, polarization,
                              radius_px) -> None:
    """Exactly one orientation source, and its files readable and matching the movie."""
    if polarization is not None:
        if orientation_path is not None or len(polarization) != 2:
            raise InputError("--polarization takes two movies and excludes --orientation")
        for p in polarization:
            m = _open_movie(p, settings)
            if (m.n_frames, m.shape) != (movie.n_frames, movie.shape):
                raise InputError(f"{p}: {m.n_frames} frames of {m.shape}, the movie has "
                                 f"{movie.n_frames} of {movie.shape}")
    elif orientation_path is not None:
        _open_orientations(orientation_path, radius_px)  # missing columns fail here
    elif "theta" not in settings.params and (settings.theta is None or settings.phi is None):
        raise InputError("give --theta and --phi (rad), --orientation FILE, or --fit-orientation "
                         "(the orientation fitted per molecule)")


def _checked_outputs(run: _Run, output: Path, formats, plot, overwrite):
    """The output paths (never an input; existing ones only with ``overwrite``) and the
    parts folder."""
    if not output.parent.is_dir():
        raise InputError(f"{output}: folder {output.parent} does not exist")
    parts = output.with_name(output.name + ".parts")
    outputs = {"localization file": output, **format_paths(output, formats)}
    if plot:
        outputs["plot"] = output.with_suffix(".png")
    camera = run.camera
    inputs = {"movie": run.movie_path, "table": run.table_path, "camera file": camera.source
              if camera.source != "camera" else None,
              "orientation file": run.orientation_path,
              **{f"camera {p.stem} map": p for p in camera.map_paths()},
              **{f"polarization movie {i + 1}": p
                 for i, p in enumerate(run.polarization or ())},
              **{f"movie's external data {p.name}": p for p in run.movie.sources}}
    check_outputs({**outputs, "parts folder": parts}, inputs, overwrite=True)
    check_outputs(outputs, {}, overwrite=overwrite)
    return outputs, parts


def _resolved(run: _Run, echo) -> _Run:
    """Inputs by absolute path (workers elsewhere open them), and the polarisation scale
    measured once for every chunk."""
    run = dataclasses.replace(
        run, movie_path=run.movie_path.resolve(), table_path=run.table_path.resolve(),
        orientation_path=None if run.orientation_path is None
        else Path(run.orientation_path).resolve(),
        polarization=None if run.polarization is None
        else tuple(Path(p).resolve() for p in run.polarization))
    if run.polarization is not None and run.settings.polarization_max_photons is None:
        i_max = _polarization_max_photons(run.movie, run.polarization, run.maps, run.settings,
                                          run.roi)
        run = dataclasses.replace(run, settings=dataclasses.replace(
            run.settings, polarization_max_photons=i_max))
        echo(f"polarization: an in-plane dipole gives {i_max:.0f} photons per channel (the "
             "99th percentile of a sample of the movie; --polarization-max-photons sets it)")
    return run


def _identity(run: _Run) -> str:
    """The run's identity: a resumed run must be the same run, or parts would mix. Inputs
    are identified by content (size, time, sampled hash), not only by path."""
    pol = run.polarization
    return json.dumps({"movie": str(run.movie_path),
                       "movie_content": fingerprint(run.movie_path),
                       "frames": run.movie.n_frames, "table": run.table.sha256,
                       "camera": run.camera.sha256(),
                       "settings": _identity_settings(run.settings),
                       "orientation": str(run.orientation_path),
                       "orientation_content": run.orientation_path and fingerprint(
                           run.orientation_path),
                       "radius_px": run.radius_px, "polarization": str(pol),
                       "polarization_content": [fingerprint(p) for p in pol or ()],
                       "external_content": _external_content([run.movie_path, *(pol or ())],
                                                             run.settings)},
                      sort_keys=True)


def _identity_settings(settings: LocalizeSettings) -> dict:
    """The settings that shape the results: not the reading limit (``max_expansion``),
    and ``allow_external_data`` only when set (the sources' fingerprints are in the
    identity then), so runs of earlier versions still resume."""
    out = dataclasses.asdict(settings)
    out.pop("max_expansion")
    if not out["allow_external_data"]:
        out.pop("allow_external_data")
    return out


def _stamp_parts(parts: Path, identity: str) -> None:
    stamp = parts / "run.json"
    if stamp.exists() and stamp.read_text() != identity:
        raise InputError(f"{parts} belongs to a run with other inputs or settings (or its "
                         "inputs changed since); use --overwrite to start again")
    if not stamp.exists():
        with atomic_path(stamp) as tmp:
            tmp.write_text(identity)


def _todo(parts: Path, work, run_id: str, echo) -> list:
    """(index, start, stop) of the chunks without a good part of this run."""
    todo = []
    for i, (a, b) in enumerate(work):
        part = parts / f"chunk_{i:06d}.h5"
        if part.exists():
            problem = check_part(part, COLUMNS, run_id, i, a, b)
            if problem is None:
                continue
            echo(f"redoing {part.name}: {problem}")
        todo.append((i, a, b))
    return todo


def _run_chunks(run: _Run, todo, parts, run_id, executor, created, progress, echo):
    """Warm the kernels up, then run ``todo`` on ``executor`` (default: threads here),
    writing each finished chunk's part. Returns ({chunk: (columns, counts)}, seconds of
    the run, seconds of the warm-up)."""
    own = executor is None
    if own:
        # a chunk's frames as read, and as float64 photons with the median background
        per_px = 8 * (2 if run.settings.background == "median" else 1)
        workers, fit_threads = pipeline_threads(len(todo), chunk_bytes=(
            run.settings.chunk_frames * int(np.prod(run.movie.shape)) * per_px))
        executor = ThreadPoolExecutor(max_workers=workers, initializer=_flags.set_threads,
                                      initargs=(fit_threads,))
    # The kernels compile (once per installation) or load from the cache here, outside
    # the timed run: a 2-frame chunk of the movie itself, so every kernel the run needs,
    # and the fitter on one ROI and on a parallel batch of the table's own.
    first = min(2, run.movie.n_frames)

    def warm_up():
        warm_up_fit(run.table, run.settings.params, orientation="theta" in run.settings.params)
        process_chunk(*run.chunk_args(0, first))
    try:
        warm_up_s = prepare_kernels(warm_up, echo if progress else (lambda *_: None),
                                    echo) if todo else 0.0
    except InputError as exc:
        if own:
            executor.shutdown(wait=False)
        if created:
            shutil.rmtree(parts, ignore_errors=True)
        raise InputError(f"frames 0..{first - 1}: {exc}") from None
    t0 = time.perf_counter()
    fresh = {}  # chunk -> (columns, counts) of the chunks this run wrote
    try:
        futures = {executor.submit(process_chunk, *run.chunk_args(a, b)): (i, a, b)
                   for i, a, b in todo}
        for fut in tqdm(_as_completed(futures), total=len(futures), desc="localize",
                        unit="chunk", disable=not progress):
            i, a, b = futures.pop(fut)  # a finished chunk leaves memory once written
            try:
                cols, counts = fut.result()
            except InputError as exc:
                # Bad input fails the same way again: report it where it happened, and
                # leave nothing that would stand in the way of the corrected run.
                for other in futures:
                    other.cancel()
                if created:
                    shutil.rmtree(parts, ignore_errors=True)
                raise InputError(f"frames {a}..{b - 1}: {exc}") from None
            write_part(parts / f"chunk_{i:06d}.h5", cols, counts,
                       {"run": run_id, "chunk": i, "start": a, "stop": b})
            fresh[i] = cols, {k: int(v) for k, v in counts.items()}
    finally:
        if own:
            executor.shutdown(wait=True, cancel_futures=True)
    return fresh, time.perf_counter() - t0, warm_up_s


def _assembled(parts: Path, n_chunks: int, fresh: dict):
    """Every chunk's columns, sorted by frame, y, x (this run's as written, earlier runs'
    from disk), and the summed counts."""
    pieces, totals = [], {}
    for i in range(n_chunks):
        cols, counts = fresh.pop(i) if i in fresh else read_part(
            parts / f"chunk_{i:06d}.h5", tuple(COLUMNS))
        pieces.append(cols)
        for k, v in counts.items():
            totals[k] = totals.get(k, 0) + v
    all_cols = {k: np.concatenate([p[k] for p in pieces]) for k in COLUMNS}
    order = np.lexsort((all_cols["x_px"], all_cols["y_px"], all_cols["frame"]))
    return {k: v[order] for k, v in all_cols.items()}, totals


def _summary(run: _Run, all_cols, totals, seconds, warm_up_s, ran: bool) -> dict:
    fitted = all_cols["status"] != FitStatus.BAD_INPUT
    return {"frames": run.movie.n_frames, **totals,
            "fits": {s.name: int(np.sum(all_cols["status"] == s)) for s in FitStatus},
            "poor_fits": int(np.sum(fitted & (all_cols["p_value"] < POOR_FIT_P))),
            "localizations": int(all_cols["frame"].size),
            # over the fits that ran (a BAD_INPUT row has no CRB); 0 when none did
            "median_crb_x_nm": float(np.median(all_cols["crb_x_nm"][fitted]))
            if fitted.any() else 0.0,
            "seconds": seconds, "kernel_warm_up_s": warm_up_s,
            "per_second": float(all_cols["frame"].size / seconds) if ran and seconds > 0
            else 0.0}


def _stamp_of(path: Path):
    """A file as it is now (device, inode, time), or None when absent."""
    if not path.exists():
        return None
    st = path.stat()
    return st.st_dev, st.st_ino, st.st_mtime_ns


def _no_room(exc: OSError, parts: Path, created: bool, before: dict) -> OSError:
    """A full disk: what this run wrote of its outputs goes, its finished chunks stay for
    --resume (none: the parts folder it created goes too); one line that says so."""
    removed = [p for p, stamp in before.items() if _stamp_of(p) != stamp]
    for p in removed:  # (an earlier file it replaced, --overwrite, was given up then)
        p.unlink(missing_ok=True)
    done = len(list(parts.glob("chunk_*.h5"))) if parts.is_dir() else 0
    if done == 0 and created:
        shutil.rmtree(parts, ignore_errors=True)
        kept = "nothing was kept"
    else:
        kept = (f"{done} finished chunk(s) are kept in {parts}: free space and continue with "
                "--resume")
    if removed:
        kept += f" (removed this run's {', '.join(p.name for p in removed)})"
    out = OSError(f"{exc}; {kept}")
    out.errno = exc.errno
    return out


class _RunLock:
    """An exclusive lock on a run's parts folder (``flock`` on the folder itself), held
    while the run writes there: a second run on the same output, or a ``--resume`` while
    the first still runs, is refused instead of mixing or deleting its parts."""

    def __init__(self, parts: Path, output: Path):
        self.fd = os.open(parts, os.O_RDONLY)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self.fd)
            raise InputError(f"{output}: another psflut localize run is writing it ({parts} "
                             "is locked); wait for it to finish, or choose another -o") \
                from None

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def _warn_dark_level(movie, echo) -> None:
    """One line when the movie looks like raw camera counts and no camera was given."""
    frame = movie.read(0, 1)[0]
    finite = frame[np.isfinite(frame)]
    if finite.size and np.percentile(finite, 5) > DARK_LEVEL_WARN_ADU:
        echo(f"warning: {movie.path}: the darkest pixels read ~{np.percentile(finite, 5):.0f}, "
             "as raw camera ADU with an offset would; without --camera they are taken as "
             "photons and the fits will be poor (give --camera with the baseline and "
             "sensitivity)")


def _polarization_max_photons(movie, polarization, maps, settings, roi,
                              n_sample: int = 100) -> float:
    """The 99th percentile of the summed channel brightness of candidates in up to
    ``n_sample`` frames spread over the movie (the same for every chunk)."""
    frames = np.unique(np.linspace(0, movie.n_frames - 1, min(n_sample, movie.n_frames))
                       .round().astype(int))
    channels = [_open_movie(p, settings) for p in polarization]
    read_var = maps.read_variance_photons2
    bright = []
    for f in frames:
        photons = np.nan_to_num(maps.photons(movie.read(f, f + 1)[0]))
        rows, cols, _, _ = detect(photons, read_var, settings, roi)
        if rows.size:
            bright.append(sum(_channel_photons(c.read(f, f + 1), maps, np.zeros_like(rows),
                                               rows, cols, roi)
                              for c in channels))
    if not bright:
        raise InputError(f"{movie.path}: no emitters found in {frames.size} sampled frames to "
                         "scale the polarisation channels; give --polarization-max-photons")
    return max(float(np.percentile(np.nan_to_num(np.concatenate(bright)), 99)), 1.0)


def _external_content(paths, settings: LocalizeSettings) -> dict:
    """Fingerprints of the other files the movies' frames come from
    (``allow_external_data``): a resumed run refuses data that changed behind a link."""
    return {str(q): fingerprint(q) for p in paths
            for q in _open_movie(p, settings).sources}


def localize_movie(movie, table, output=None, camera: Camera | None = None,
                   settings: LocalizeSettings | None = None, **kwargs):
    """Localize a movie given as an array or a file; what ``psflut.localize(...)`` calls.

    Parameters
    ----------
    movie : (frames, height, width) array_like or path
        Camera counts (ADU), or a movie file as for :func:`localize`.
    table : PSFTable, path or str
        The table: an opened table's file, a table file, or a built-in recipe's name
        (``"default"``: its table, built once into the user cache folder).
    output : path, optional
        Native localization file (plus ``formats``); with None nothing is written (the
        run works in a temporary folder, removed afterwards).
    camera, settings, **kwargs
        As for :func:`localize` (``orientation_path``, ``formats``, ``progress``, …).

    Returns
    -------
    dict
        With ``output`` None: the localization columns (:data:`COLUMNS`, name -> (m,)
        array, sorted by frame, y, x). Otherwise :func:`localize`'s summary.

    Examples
    --------
    >>> import numpy as np, psflut
    >>> movie = np.random.default_rng(0).poisson(20, (2, 32, 32))
    >>> cols = psflut.localize(movie, "default", theta=1.0, phi=0.5)  # doctest: +SKIP
    """
    settings = LocalizeSettings() if settings is None else settings
    for key in ("theta", "phi"):  # the two settings a quick call most often needs
        if key in kwargs:
            settings = dataclasses.replace(settings, **{key: kwargs.pop(key)})
    if isinstance(table, PSFTable):
        if table.path is None:
            raise InputError("table: save the table first (PSFTable.save); the pipeline's "
                             "workers open it from its file")
        table = table.path
    kwargs.setdefault("progress", False)
    if not kwargs["progress"]:
        kwargs.setdefault("echo", lambda *a: None)

    def run(path):
        if output is not None:
            return localize(path, table, output, camera, settings, **kwargs)
        with tempfile.TemporaryDirectory(prefix="psflut-") as tmp:
            localize(path, table, Path(tmp) / "locs.h5", camera, settings, **kwargs)
            return read_localizations(Path(tmp) / "locs.h5")[0]

    if isinstance(movie, (str, Path)):
        return run(movie)
    arr = np.asarray(movie)
    if arr.ndim != 3 or not arr.size:
        raise InputError(f"movie: an array of (frames, height, width) counts, got shape "
                         f"{arr.shape}")
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise InputError(f"movie: numbers needed, got dtype {arr.dtype}")
    with tempfile.TemporaryDirectory(prefix="psflut-") as tmp:
        np.save(Path(tmp) / "movie.npy", arr)
        return run(Path(tmp) / "movie.npy")
