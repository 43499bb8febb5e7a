"""The numba decorator options, defined once for every kernel.

fastmath without the no-NaN / no-inf assumptions: a NaN must stay visible so the
callers can turn it into a status code instead of a silently wrong number. Division by
zero follows numpy (an inf or NaN, which the callers see), not Python (an exception
raised from inside a parallel kernel).
"""

from ._cache import CACHE

FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}

#: Options for serial kernels and helpers callable from other kernels (``njit``). The
#: on-disk cache is keyed on every kernel source (see :mod:`._cache`).
JIT = dict(nogil=True, cache=CACHE, fastmath=FASTMATH, error_model="numpy")

#: Options for the batch kernels that run ``prange`` over emitters.
PARALLEL_JIT = dict(JIT, parallel=True)
