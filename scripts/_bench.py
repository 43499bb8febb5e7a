"""Shared timing helper of the benchmark scripts (warm-up first, best of repeats)."""

import time


def best_time(fn, repeat):
    """Seconds of the fastest of ``repeat`` calls of ``fn``, after one warm-up call
    (JIT compilation, caches, BLAS start-up)."""
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)
