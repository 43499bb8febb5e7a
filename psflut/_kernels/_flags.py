"""The numba decorator options, defined once for every kernel.

fastmath without the no-NaN / no-inf assumptions: a NaN must stay visible so the
callers can turn it into a status code instead of a silently wrong number. Division by
zero follows numpy (an inf or NaN, which the callers see), not Python (an exception
raised from inside a parallel kernel).

Nor reassociation: with it, a kernel compiled afresh and the same kernel loaded from the
on-disk cache summed in different orders, so a first run (or a Dask worker that
compiled its own copy) differed from later runs in the last bits (reproduced: a fresh
clone's Dask test). Without it every sum has one order and results are bit for bit the
same in every process; it costs ~23 % of the fitter's speed (docs/performance.md).
"""

import contextlib

import numba

from ._cache import CACHE

FASTMATH = {"nsz", "arcp", "contract", "afn"}

#: Options for serial kernels and helpers callable from other kernels (``njit``). The
#: on-disk cache is keyed on every kernel source (see :mod:`._cache`).
JIT = dict(nogil=True, cache=CACHE, fastmath=FASTMATH, error_model="numpy")

#: Options for the batch kernels that run ``prange`` over emitters.
PARALLEL_JIT = dict(JIT, parallel=True)

#: Helpers of the fitter's inner loop, compiled without numba's reference counting: they
#: allocate nothing and take arrays their caller keeps alive, but every call would take
#: and drop a reference to each array of each tuple argument (an atomic operation on a
#: counter the threads share: hundreds per model evaluation, a sixth of the fit time).
NO_REFCOUNT_JIT = dict(JIT, _nrt=False)


def cores() -> int:
    """Threads numba's parallel kernels may use (``NUMBA_NUM_THREADS``)."""
    return numba.config.NUMBA_NUM_THREADS


@contextlib.contextmanager
def threads_for(n_items: int, serial_max: int):
    """Run the block's parallel kernels on one thread when they have at most
    ``serial_max`` items (numba's setting is per calling thread; restored after)."""
    if n_items > serial_max:
        yield
        return
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(before)


def set_threads(n: int) -> None:
    """Threads of the parallel kernels launched from the calling thread (numba's
    setting is per thread)."""
    numba.set_num_threads(n)
