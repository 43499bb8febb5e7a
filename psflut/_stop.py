"""Stopping long work cleanly: a stop request (the command line's SIGTERM handler) is a
flag that long loops look at between steps, so that the stop always lands in ordinary
code, where the usual cleanup (temporary files removed, finished chunks kept) runs."""

import threading

__all__ = ["request", "check", "clear"]

_requested = threading.Event()


def request() -> None:
    """Ask running work to stop at its next check."""
    _requested.set()


def clear() -> None:
    _requested.clear()


def check() -> None:
    """Raise KeyboardInterrupt if a stop was requested."""
    if _requested.is_set():
        raise KeyboardInterrupt
