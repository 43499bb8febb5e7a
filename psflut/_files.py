"""Files: written so that readers only ever see the old file or the complete new one,
never over an input or an earlier output, and identified cheaply by their content."""

from __future__ import annotations

import contextlib
import errno
import gc
import hashlib
import math
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path

from .errors import InputError

__all__ = ["atomic_path", "atomic_hdf5", "stderr_closed", "one_line", "check_outputs",
           "fingerprint", "cache_dir", "read_hdf5", "hdf5_sources", "check_expansion",
           "MAX_EXPANSION", "NO_ROOM", "write_error", "WriteError", "not_regular"]

_UMASK = os.umask(0o022)  # read once at import (os.umask only reads by setting)
os.umask(_UMASK)


#: A file may declare at most this many times its own size of data (compression ratio):
#: a small file of mostly nothing cannot make psflut read (or allocate) gigabytes.
MAX_EXPANSION = 100.0
#: ... below this much declared data, any ratio is accepted (small, very regular files).
EXPANSION_FLOOR_BYTES = 64 << 20


def read_hdf5(path, allow_external: bool = False, **kwargs):
    """An HDF5 file opened read-only (``h5py.File(path, "r", **kwargs)``), refused with
    one line (:class:`InputError`) when it is not self-contained: an external link, a
    dataset stored in other files (external raw storage) or a virtual dataset (data
    mapped from other files) would make psflut read files the user never named.

    ``allow_external`` accepts them when every file they name holds what it should: a
    regular file (not a pipe or ``/dev/zero``: endless data), long enough for the
    external storage declared, an HDF5 file holding the linked object or the virtual
    source's dataset at its shape (a missing one would read as fill values), and itself
    self-contained (one level only). See :func:`hdf5_sources`.
    """
    import h5py

    f = h5py.File(path, "r", **kwargs)
    try:
        problems, sources = _outside(f, Path(path))
        bad = problems[:1] if not allow_external else [
            why for why in (_source_problem(*src) for src in sources) if why][:1]
    except Exception as exc:  # noqa: BLE001 - an object that cannot be opened: damaged
        f.close()
        raise OSError(f"damaged or truncated ({type(exc).__name__}: {exc})") from None
    if bad:
        f.close()
        raise InputError(f"{path}: {bad[0]}; " + (
            "psflut reads only self-contained files (copy the data into the file, e.g. with "
            "h5copy or h5repack, or pass --allow-external-data)" if not allow_external else
            "--allow-external-data reads only sources that hold the data"))
    return f


def numbers_dataset(ds) -> bool:
    """An HDF5 dataset of plain real numbers: integers or floats, not an enumeration
    (h5py shows those as integers; their values are labels, not counts)."""
    import h5py

    return ds.dtype.kind in "iuf" and h5py.check_enum_dtype(ds.dtype) is None


def hdf5_sources(path) -> list[Path]:
    """The other files an HDF5 file's data come from (external links and virtual
    datasets' sources resolved beside the file, external raw storage where HDF5 looks
    for it: ``$HDF5_EXTFILE_PREFIX`` or the working directory); [] for a self-contained
    file or one that is not HDF5."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            return sorted({src for _, src, _ in _outside(f, Path(path))[1]})
    except (OSError, RuntimeError):
        return []


def _outside(f, path: Path):
    """(problems, [(what, source path, check)]) for everything in ``f`` stored in other
    files; ``check(source)`` says what is wrong with a regular source file ("" if
    nothing)."""
    import h5py

    problems, sources = [], []

    def named(name) -> str:
        return name.decode(errors="replace") if isinstance(name, bytes) else str(name)

    def beside(name) -> Path:
        q = Path(named(name))
        return q if q.is_absolute() else path.parent / q

    def link(name, lnk):
        if isinstance(lnk, h5py.ExternalLink):
            problems.append(f"{name!r} is an external link to {lnk.filename}")
            sources.append((f"the external link {name!r}", beside(lnk.filename),
                            _holds(lnk.path, None)))

    def dataset(name, obj):
        if not isinstance(obj, h5py.Dataset):
            return
        if obj.is_virtual:
            problems.append(f"dataset {name!r} is virtual (mapped from other files)")
            sources.extend((f"virtual dataset {name!r}", beside(v.file_name),
                            _holds(v.dset_name, v.src_space.shape))
                           for v in obj.virtual_sources() if v.file_name != ".")
        elif obj.external:
            segments = [(_raw_place(path, named(e[0])), e[1], e[2]) for e in obj.external]
            problems.append(f"dataset {name!r} is stored outside the file "
                            f"({segments[0][0].name})")
            sources.extend((f"dataset {name!r}", where, _raw_long_enough(segments, obj.nbytes))
                           for where in dict.fromkeys(s[0] for s in segments))
    f.visititems_links(link)
    f.visititems(dataset)
    return problems, sources


def _raw_place(path: Path, name: str) -> Path:
    """Where HDF5 reads external raw storage named ``name``: ``$HDF5_EXTFILE_PREFIX``
    (``${ORIGIN}`` = the file's folder) or the working directory, not beside the file."""
    q = Path(name)
    if q.is_absolute():
        return q
    prefix = os.environ.get("HDF5_EXTFILE_PREFIX", "")
    base = Path(prefix.replace("${ORIGIN}", str(path.parent.resolve()))) if prefix else \
        Path.cwd()
    return base / q


def _raw_long_enough(segments, nbytes: int):
    """The external storage segments (file, offset, size) hold ``nbytes`` of data."""
    def check(_src) -> str:
        have = sum(max(0, min(size, q.stat().st_size - offset)) for q, offset, size in segments
                   if q.is_file())
        return "" if have >= nbytes else (f"external storage of {have} bytes for a dataset of "
                                          f"{nbytes} (the rest would read as zeros)")
    return check


def _holds(name: str, shape):
    """The source is a self-contained HDF5 file with ``name`` (a dataset of ``shape``)."""
    def check(src) -> str:
        try:
            with read_hdf5(src) as g:
                obj = g.get(name)
                if obj is None:
                    return f"{src} has no {name!r} (it would read as fill values)"
                if shape is not None and getattr(obj, "shape", None) != tuple(shape):
                    return (f"{src}: {name!r} is {getattr(obj, 'shape', None)}, the mapping "
                            f"expects {tuple(shape)}")
        except InputError as exc:  # itself not self-contained: one level only
            return str(exc).split(";")[0]
        except OSError:
            return f"{src} is not a readable HDF5 file"
        return ""
    return check


def not_regular(path: Path) -> str:
    """Why ``path`` cannot be read as data: "missing", "not a regular file" (a pipe, a
    device: endless or blocking), or "" when it is a regular file."""
    if not path.exists():
        return "missing"
    return "" if path.is_file() else "not a regular file"


def _source_problem(what: str, src: Path, check) -> str:
    why = not_regular(src)
    if why:
        return f"{what} names {src}, which is {why}"
    why = check(src)
    return f"{what}: {why}" if why else ""


def check_expansion(path, declared_bytes: int, what: str, limit: float | None = None,
                    sources=(), option: str = "--max-expansion") -> None:
    """Refuse a file that declares more than ``limit`` (default :data:`MAX_EXPANSION`)
    times its own size (with its ``sources``, the files it draws data from) of data,
    from :data:`EXPANSION_FLOOR_BYTES` on, before anything is read: one line with what
    it declares and the option that raises the limit."""
    limit = MAX_EXPANSION if limit is None else limit
    if not (isinstance(limit, (int, float)) and math.isfinite(limit) and limit >= 1):
        raise InputError(f"{option} must be a finite number >= 1, got {limit!r}")
    size = max(sum(Path(q).stat().st_size for q in (path, *sources)), 1)
    if declared_bytes <= max(EXPANSION_FLOOR_BYTES, limit * size):
        return
    raise InputError(f"{path}: declares {what} ({declared_bytes / 1e9:.3g} GB) in a file of "
                     f"{_size_text(size)}, {declared_bytes / size:,.0f} times its size (a "
                     f"compressed file of mostly nothing?); reading it means "
                     f"{declared_bytes / 1e9:.3g} GB of work; {option} "
                     f"{math.ceil(declared_bytes / size)} reads it anyway")


def _size_text(n: int) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("KB", 1e3)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n} bytes"


def cache_dir() -> Path:
    """psflut's user cache folder: ``$PSFLUT_CACHE``, else the platform's cache directory
    (``$XDG_CACHE_HOME/psflut`` or ``~/.cache/psflut`` on Linux, ``~/Library/Caches/psflut``
    on macOS, ``%LOCALAPPDATA%\\psflut\\Cache`` on Windows). Not created here."""
    env = os.environ.get("PSFLUT_CACHE")
    if env:
        return Path(env).expanduser()
    home = Path.home()
    if sys.platform == "darwin":
        return home / "Library" / "Caches" / "psflut"
    if os.name == "nt":
        base = os.environ.get("LOCALAPPDATA")
        return (Path(base) if base else home / "AppData" / "Local") / "psflut" / "Cache"
    base = os.environ.get("XDG_CACHE_HOME")
    return (Path(base) if base and os.path.isabs(base) else home / ".cache") / "psflut"


#: Write errors that mean "no room": reported as one line naming the file.
NO_ROOM = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


@contextlib.contextmanager
def atomic_path(path, then=None):
    """A unique temporary file beside ``path``, renamed onto it when the block succeeds.

    The file is flushed to disk before the rename; on any failure (an exception, Ctrl-C)
    it is removed, so readers only ever see the old file or the complete new one, and
    concurrent writers never share a temporary file. A full disk, a quota or a file-size
    limit becomes one :class:`OSError` naming ``path``. ``then`` (no arguments) runs
    after the file is complete and before the rename: what must succeed with it (a
    MANIFEST line), so that a failure there leaves neither.

    Yields
    ------
    Path
        The temporary file (empty; open it for writing).
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise InputError(f"{path}: folder {path.parent} does not exist")
    try:
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    except OSError as exc:  # no room even for an empty file (inodes, a quota)
        if exc.errno in NO_ROOM:
            raise write_error(path, exc) from None
        raise
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        if then is not None:
            then()
        # mkstemp creates 0600; a finished file gets the usual umask-based mode, so
        # tables and results can be shared (other users, cluster workers).
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if exc.errno in NO_ROOM and not isinstance(exc, WriteError):
            raise write_error(path, exc) from None
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)  # never leave a half-written file behind
        raise


@contextlib.contextmanager
def atomic_hdf5(path, mode: str = "w", copy_from=None, then=None):
    """An HDF5 file for writing, renamed onto ``path`` when the block succeeds.

    The file is built in memory (h5py's ``core`` driver; ``copy_from`` is read in first
    for ``mode="r+"``) and written to a temporary file beside ``path`` when the block
    ends, so a failed write (a full disk, a quota) happens in one place: it becomes one
    :class:`OSError` naming ``path``, with h5py's own complaints (its objects print
    tracebacks as they are freed) sent to the null device. ``then`` as for
    :func:`atomic_path`.
    """
    import h5py

    with atomic_path(path, then) as tmp:
        if copy_from is not None:
            shutil.copyfile(copy_from, tmp)
        f = h5py.File(tmp, mode, driver="core", backing_store=True)
        try:
            yield f
        except BaseException:
            with stderr_closed():
                _close(f)
            raise
        try:
            with stderr_closed():
                f.close()  # the file is written here
        except (RuntimeError, OSError) as exc:
            with stderr_closed():
                _close(f)
            raise write_error(path, exc) from None


class WriteError(OSError):
    """A failed write, its message naming the file (not renamed by an outer writer)."""


def write_error(path, exc: Exception) -> OSError:
    """One-line :class:`OSError` naming ``path`` for a failed write, with the system's
    reason (h5py reports a full disk as a RuntimeError whose text holds the errno)."""
    code = getattr(exc, "errno", None)
    if code is None:
        m = re.search(r"errno = (\d+)", str(exc))
        code = int(m.group(1)) if m else None
    err = WriteError(f"{path}: cannot write: {os.strerror(code) if code else one_line(exc)}")
    err.errno = code
    return err


def _close(f) -> None:
    try:
        f.close()
    except Exception:  # noqa: BLE001 - already failing; the temporary file goes away
        pass
    del f
    gc.collect()


@contextlib.contextmanager
def stderr_closed():
    """The process's standard error (file descriptor 2) sent to the null device."""
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def one_line(exc) -> str:
    """The gist of an exception in one line (the system's error message if it gives one)."""
    text = str(exc)
    m = re.search(r"error message = '([^']+)'", text)
    return m.group(1) if m else text.strip().splitlines()[0] if text.strip() else \
        type(exc).__name__


def check_outputs(outputs, inputs, overwrite: bool = False) -> None:
    """Refuse (one line, :class:`InputError`) outputs that would destroy or mix files.

    An output may not be an input (the same path or the same file through a link), two
    outputs may not be the same file, and an existing output is an error unless
    ``overwrite``.

    Parameters
    ----------
    outputs : mapping of str to path
        What each output is (for the message) -> its path.
    inputs : mapping of str to path
        What each input is -> its path (None entries are skipped).
    overwrite : bool
    """
    ins = {k: Path(v).resolve() for k, v in inputs.items() if v is not None}
    seen = {}
    for what, path in outputs.items():
        p = Path(path).resolve()
        for kind, q in ins.items():
            if p == q or (p.exists() and q.exists() and os.path.samefile(p, q)):
                raise InputError(f"{path}: the {what} would overwrite the {kind}; choose "
                                 "another output name")
        if p in seen:
            raise InputError(f"{path}: the {what} and the {seen[p]} would be the same file; "
                             "choose another output name")
        seen[p] = what
        if p.exists() and not overwrite:
            raise InputError(f"{path}: exists (the {what}); use --overwrite to replace it")


def fingerprint(path, full_below: int = 4 << 20, blocks: int = 64,
                block: int = 64 << 10) -> dict:
    """A cheap content identity of a file: size, modification time and SHA-256 of the
    whole file when it is below ``full_below`` bytes, else of ``blocks`` blocks of
    ``block`` bytes spread evenly over it (the first and the last included): 4 MB at
    most, ~3 ms (a different movie of the same size and time differs in every block;
    64 MB took 40 ms of every run)."""
    p = Path(path)
    st = p.stat()
    h = hashlib.sha256()
    with open(p, "rb") as fh:
        if st.st_size <= full_below:
            for piece in iter(lambda: fh.read(1 << 20), b""):
                h.update(piece)
        else:
            last = st.st_size - block
            for k in range(blocks):
                fh.seek(last * k // (blocks - 1))
                h.update(fh.read(block))
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": h.hexdigest()}
