"""Where chunks run: threads in this process (sized to the cores and the memory), a
Dask cluster, and the kernels' warm-up before anything is timed."""

from __future__ import annotations

import threading
from concurrent.futures import FIRST_COMPLETED, wait

from .. import _stop
from .._kernels import _flags
from .._warmup import one_time
from ..errors import InputError

__all__ = ["pipeline_threads", "prepare_kernels", "dask_executor", "MAX_PIPELINE_THREADS",
           "MAX_PIPELINE_BYTES"]


#: Chunks in flight at most in the default pipeline (its memory is this many chunks).
MAX_PIPELINE_THREADS = 8
#: ... and beyond two chunks, no more than this many bytes of chunks in flight.
MAX_PIPELINE_BYTES = 2 << 30


def pipeline_threads(n_chunks: int, cores: int | None = None,
                     chunk_bytes: int = 0) -> tuple[int, int]:
    """(chunk threads, fitter threads per chunk) of the default pipeline: one chunk per
    core, each fitting its ROIs in cores // chunks threads: whole chunks side by side
    keep every core busy with detection and fits alike (3-6 % faster on 2 cores than two
    chunks whose fits each take both cores), and a movie of fewer chunks than cores still
    fits in parallel. At most :data:`MAX_PIPELINE_THREADS` chunks, and beyond two only
    as many as :data:`MAX_PIPELINE_BYTES` holds at ``chunk_bytes`` each (large frames:
    memory stays that of two chunks, as in a pipeline of two).
    ``cores``: numba's thread count (``NUMBA_NUM_THREADS``) by default."""
    cores = _flags.cores() if cores is None else cores
    fit_in_memory = MAX_PIPELINE_BYTES // chunk_bytes if chunk_bytes > 0 else cores
    workers = min(cores, MAX_PIPELINE_THREADS, n_chunks, max(2, fit_in_memory))
    workers = max(1, workers)
    return workers, max(1, cores // workers)


#: A warm-up still running after this many seconds is compiling: say so.
COMPILE_NOTE_AFTER_S = 3.0


def prepare_kernels(work, echo=print, report=None) -> float:
    """Run ``work()`` (a small job that calls every kernel a run needs) and return its
    seconds; when it takes longer than :data:`COMPILE_NOTE_AFTER_S`, numba is compiling
    (the first run after installing or upgrading) and ``echo`` says so meanwhile.
    ``report`` (default ``echo``) gets the line saying what was compiled or loaded
    (:func:`psflut._warmup.one_time`)."""
    done = threading.Event()

    def note():
        if not done.wait(COMPILE_NOTE_AFTER_S):
            echo("compiling the numba kernels (once per installation; a few minutes)...")
    threading.Thread(target=note, daemon=True).start()
    try:
        with one_time(echo if report is None else report) as out:
            work()
    finally:
        done.set()
    return out["seconds"]


def _as_completed(futures, poll_s: float = 0.2):
    """``as_completed`` that looks for a stop request while it waits."""
    pending = set(futures)
    while pending:
        done, pending = wait(pending, timeout=poll_s, return_when=FIRST_COMPLETED)
        _stop.check()
        yield from done


def dask_executor(workers: int | None = None, scheduler: str | None = None):
    """A Dask ``distributed`` executor: a local cluster of ``workers`` processes, or the
    scheduler at ``scheduler``. Returns (executor, close)."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise InputError("--workers/--scheduler need Dask: pip install 'psflut[dask]'") \
            from None
    if scheduler:
        client = Client(scheduler)
        cluster = None
    else:
        cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1,
                               processes=True, dashboard_address=None)
        client = Client(cluster)

    def close():
        client.close()
        if cluster is not None:
            cluster.close()
    return client.get_executor(), close
