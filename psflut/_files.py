"""Files: written so that readers only ever see the old file or the complete new one,
never over an input or an earlier output, and identified cheaply by their content."""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
from pathlib import Path

from .errors import InputError

__all__ = ["atomic_path", "check_outputs", "fingerprint"]

_UMASK = os.umask(0o022)  # read once at import (os.umask only reads by setting)
os.umask(_UMASK)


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


def fingerprint(path, full_below: int = 64 << 20, blocks: int = 64,
                block: int = 1 << 20) -> dict:
    """A cheap content identity of a file: size, modification time and SHA-256 of the
    whole file when it is below ``full_below`` bytes, else of ``blocks`` blocks of
    ``block`` bytes spread evenly over it (the first and the last included)."""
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
