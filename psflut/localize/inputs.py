"""The inputs of a chunk, opened once per process: tables and orientation files by file
stamp, camera maps while their files are unchanged, movies with the run's reading
options."""

from __future__ import annotations

import functools
from pathlib import Path

from ..movie import open_movie
from ..table import PSFTable
from .orientations import OrientationTable
from .settings import LocalizeSettings


def _file_stamp(path) -> tuple:
    """(resolved path, modification time, size): an input file as the caches know it."""
    p = Path(path).resolve()
    st = p.stat()
    return str(p), st.st_mtime_ns, st.st_size


#: Tables and orientation files opened in this process, by file stamp (the last few): a
#: run's own check of its inputs and every chunk share one open (a table's open checks
#: its pupil-power matrix against the optics, ~15 ms).
_OPENED: dict = {}


def _opened(kind, path, open_, *args):
    try:
        key = (kind, _file_stamp(path), args)
    except OSError:  # missing or unreadable: the opener says so in its own words
        return open_(path, *args)
    if key not in _OPENED:
        if len(_OPENED) >= 8:
            _OPENED.pop(next(iter(_OPENED)), None)
        _OPENED[key] = open_(path, *args)
    return _OPENED[key]


def _open_table(path):
    return _opened("table", path, PSFTable.open)


@functools.lru_cache(maxsize=4)
def _camera_maps(camera, shape, stamp):
    """The camera's maps, read once per process while the map files are unchanged
    (``stamp``: their paths and modification times); chunks use them read-only."""
    return camera.maps(shape)


def _map_stamp(camera):
    return tuple((str(p), p.stat().st_mtime_ns) for p in camera.map_paths() if p.exists())


def _open_orientations(path, radius):
    return _opened("orientations", path, OrientationTable, radius)


def _open_movie(path, settings: LocalizeSettings):
    return open_movie(path, settings.allow_external_data, settings.max_expansion)
