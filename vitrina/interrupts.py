"""Ctrl-C and ``kill`` end vitrina the same way: as a ``KeyboardInterrupt`` that the verbs turn into a
checkpoint and one line; and a few renames that must happen together are never split by either.
"""
from __future__ import annotations

import contextlib
import importlib
import signal
import threading


def _terminate(signum, frame):
    raise KeyboardInterrupt


def terminate_as_interrupt() -> None:
    """SIGTERM raises ``KeyboardInterrupt`` in the main thread, as Ctrl-C does. Called at start and again
    after importing pycolmap, whose glog installs a native handler that prints a stack dump instead."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _terminate)


def import_pycolmap():
    """``import pycolmap``, keeping SIGTERM vitrina's (see :func:`terminate_as_interrupt`)."""
    handler = signal.getsignal(signal.SIGTERM)
    module = importlib.import_module("pycolmap")
    if handler is _terminate:
        terminate_as_interrupt()
    return module


@contextlib.contextmanager
def deferred():
    """Hold Ctrl-C and SIGTERM until the block is done, then raise ``KeyboardInterrupt`` if one came:
    for steps that must not be cut in half (renaming a checkpoint's files into place), kept short."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received = []
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in previous:
        signal.signal(s, lambda signum, frame: received.append(signum))
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)  # None: a handler set outside Python
    if received:
        raise KeyboardInterrupt
