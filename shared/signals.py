"""SIGINT/SIGTERM to a stop event, without taking a lock inside the signal handler.

A Python signal handler runs in the main thread between two bytecodes, possibly while that thread
holds the lock ``Event.set`` needs (inside its own ``Event.wait``): setting the event from the handler
can deadlock the process, which then never exits on SIGTERM and outlives its launcher.  The handler
here only writes a byte to a pipe; a thread reading the pipe sets the event.
"""

from __future__ import annotations

import logging
import os
import signal
import threading

log = logging.getLogger(__name__)


def stop_on_signals(stop: threading.Event, signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)) -> None:
    """From now on each of ``signals`` sets ``stop`` (call from the main thread)."""
    r, w = os.pipe()
    os.set_blocking(w, False)

    def handler(signum: int, _frame: object) -> None:
        try:
            os.write(w, bytes([signum & 0xFF]))
        except OSError:  # the pipe is full: a stop is already on its way
            pass

    def relay() -> None:
        while data := os.read(r, 1):
            log.info("signal %d: stopping", data[0])
            stop.set()

    threading.Thread(target=relay, name="signals", daemon=True).start()
    for sig in signals:
        signal.signal(sig, handler)
