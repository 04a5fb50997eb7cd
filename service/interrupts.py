"""Ctrl-C and SIGTERM (what `ray job stop` and the end of a session send) as a clean stop of the job.

    with stop_on_signals():           # SIGINT / SIGTERM raise KeyboardInterrupt (main thread only)
        while training:
            raise_if_signalled()      # a stop that a library swallowed still comes here
            ...

A KeyboardInterrupt raised while the main thread runs one of Ray's Cython callbacks is printed as
"Exception ignored" and lost (ray#7734), so the handler also records the signal and the loop checks it.

    with signals_deferred():          # driver state updated from one result: a signal waits for the block's end
        ...
"""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Iterator

SIGNALLED: list[int] = []
_DEFERRING: list[bool] = []


def on_signal(signum, frame) -> None:
    """The handler: remember the signal, raise KeyboardInterrupt (inside `signals_deferred`: at its end)."""
    SIGNALLED.append(signum)
    if not _DEFERRING:
        raise KeyboardInterrupt(f"signal {signum}")


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """A block that a stop must not cut in two (e.g. the driver taking an update's result into its step count,
    version and ledger): a signal that arrives inside it is raised when the block has run to its end."""
    before = len(SIGNALLED)
    _DEFERRING.append(True)
    try:
        yield
    finally:
        _DEFERRING.pop()
    if len(SIGNALLED) > before and not _DEFERRING:
        raise KeyboardInterrupt(f"signal {SIGNALLED[-1]}")


def raise_if_signalled() -> None:
    if SIGNALLED:
        raise KeyboardInterrupt(f"signal {SIGNALLED[-1]}")


@contextlib.contextmanager
def stop_on_signals() -> Iterator[None]:
    """`on_signal` for SIGINT and SIGTERM inside the block (where this is the main thread); the previous
    handlers and a clean record after it."""
    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        SIGNALLED.clear()
