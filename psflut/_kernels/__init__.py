"""Numba kernels: numpy, numba and math only; no I/O, no validation.

Public wrappers elsewhere in psflut validate inputs and hand these functions plain,
C-contiguous arrays. :mod:`._flags` holds the one set of decorator options.
"""
