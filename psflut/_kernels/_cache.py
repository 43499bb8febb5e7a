"""numba's on-disk cache, keyed on the sources of every kernel module.

numba checks a cached function against its own file only. A kernel that calls a kernel in
another file (the fitter calls the spline evaluation) would then keep the old callee
after that file changes, in a developer's checkout or after an in-place upgrade. Here the
cache of every function defined in this folder is stamped with a digest of all the
folder's sources, so a change to any of them recompiles all of them.

The locators extend numba's own; where numba lacks the hook this needs, :data:`CACHE` is
False and kernels are compiled without an on-disk cache (slower to start, never stale).
The environment variable ``PSFLUT_NO_KERNEL_CACHE=1`` turns the cache off as well (every
process compiles afresh: how ``scripts/bench_localize.py`` times the compilation).
"""

import functools
import hashlib
import os

from numba.core import caching

__all__ = ["CACHE", "sources_digest"]

_DIR = os.path.dirname(os.path.abspath(__file__))


def _stats():
    out = []
    for name in sorted(os.listdir(_DIR)):
        if name.endswith(".py"):
            st = os.stat(os.path.join(_DIR, name))
            out.append((name, st.st_mtime_ns, st.st_size))
    return tuple(out)


@functools.lru_cache(maxsize=8)
def _digest(stats):
    h = hashlib.sha256()
    for name, _, _ in stats:
        h.update(name.encode())
        with open(os.path.join(_DIR, name), "rb") as fh:
            h.update(fh.read())
    return h.digest()


def sources_digest() -> bytes:
    """SHA-256 of the names and contents of every ``.py`` file of ``psflut._kernels``."""
    return _digest(_stats())


def _ours(py_file) -> bool:
    return os.path.dirname(os.path.abspath(py_file)) == _DIR


class _SourceDigest:
    """Keyed on every kernel source; only for psflut's own kernel files."""

    def get_source_stamp(self):
        return sources_digest()

    @classmethod
    def from_function(cls, py_func, py_file):
        return super().from_function(py_func, py_file) if _ours(py_file) else None


class _InTree(_SourceDigest, caching.InTreeCacheLocator):
    """``__pycache__`` beside the sources (a writable checkout)."""


class _UserWide(_SourceDigest, caching.UserWideCacheLocator):
    """numba's user-wide cache folder (an installed, read-only package)."""


def _install() -> bool:
    impl = getattr(caching, "CacheImpl", None)
    locators = getattr(impl, "_locator_classes", None)
    if not isinstance(locators, list):
        return False
    for cls in (_UserWide, _InTree):  # in front of numba's own, in-tree first
        if cls not in locators:
            locators.insert(0, cls)
    return True


#: Whether kernels may use the on-disk cache (the source-digest locators are installed).
CACHE = os.environ.get("PSFLUT_NO_KERNEL_CACHE", "") in ("", "0") and _install()
