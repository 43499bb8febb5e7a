"""Files: written so that readers only ever see the old file or the complete new one,
never over an input or an earlier output, and identified cheaply by their content."""

from __future__ import annotations

import contextlib
import gc
import hashlib
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path

from .errors import InputError

__all__ = ["atomic_path", "atomic_hdf5", "stderr_closed", "one_line", "check_outputs",
           "fingerprint", "cache_dir", "read_hdf5"]

_UMASK = os.umask(0o022)  # read once at import (os.umask only reads by setting)
os.umask(_UMASK)


def read_hdf5(path, **kwargs):
    """An HDF5 file opened read-only (``h5py.File(path, "r", **kwargs)``), refused with
    one line (:class:`InputError`) when it is not self-contained: an external link, a
    dataset stored in other files (external raw storage) or a virtual dataset (data
    mapped from other files) would make psflut read files the user never named."""
    import h5py

    f = h5py.File(path, "r", **kwargs)
    problems = []

    def link(name, lnk):
        if isinstance(lnk, h5py.ExternalLink):
            problems.append(f"{name!r} is an external link to {lnk.filename}")

    def dataset(name, obj):
        if isinstance(obj, h5py.Dataset):
            if obj.is_virtual:
                problems.append(f"dataset {name!r} is virtual (mapped from other files)")
            elif obj.external:
                where = obj.external[0][0]
                where = where.decode(errors="replace") if isinstance(where, bytes) else where
                problems.append(f"dataset {name!r} is stored outside the file ({where})")
    try:
        f.visititems_links(link)
        if not problems:
            f.visititems(dataset)
    except Exception as exc:  # noqa: BLE001 - an object that cannot be opened: damaged
        f.close()
        raise OSError(f"damaged or truncated ({type(exc).__name__}: {exc})") from None
    if problems:
        f.close()
        raise InputError(f"{path}: {problems[0]}; psflut reads only self-contained files "
                         "(copy the data into the file, e.g. with h5copy or h5repack)")
    return f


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


@contextlib.contextmanager
def atomic_hdf5(path, mode: str = "w", copy_from=None):
    """An HDF5 file for writing, renamed onto ``path`` when the block succeeds.

    The file is built in memory (h5py's ``core`` driver; ``copy_from`` is read in first
    for ``mode="r+"``) and written to a temporary file beside ``path`` when the block
    ends, so a failed write (a full disk, a quota) happens in one place: it becomes one
    :class:`OSError` naming ``path``, with h5py's own complaints (its objects print
    tracebacks as they are freed) sent to the null device.
    """
    import h5py

    with atomic_path(path) as tmp:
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
            raise OSError(f"{path}: cannot write ({one_line(exc)})") from None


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
