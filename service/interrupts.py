"""Ctrl-C and SIGTERM (what `ray job stop` and the end of a session send) as a clean stop of the job.

    with stop_on_signals():           # SIGINT / SIGTERM raise KeyboardInterrupt (main thread only)
        while training:
            raise_if_signalled()      # a stop that a library swallowed still comes here
            ...

A KeyboardInterrupt raised while the main thread runs one of Ray's Cython callbacks is printed as
"Exception ignored" and lost (ray#7734), so the handler also records the signal and the loop checks it.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Iterator

SIGNALLED: list[int] = []


def on_signal(signum, frame) -> None:
    """The handler: remember the signal, raise KeyboardInterrupt."""
    SIGNALLED.append(signum)
    raise KeyboardInterrupt(f"signal {signum}")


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
