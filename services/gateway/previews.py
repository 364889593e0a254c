"""Latest-only fan-out of JPEG previews to browsers, so a slow browser never slows the pipeline.

A ``PreviewChannel`` (one per view) receives frames from the bus thread and offers each to every
connected client's own ``ClientSlot``: a slot of depth one that a newer frame overwrites.  Each
WebSocket has a sender task that waits on its slot, so a client that cannot keep up skips
frames (counted) while the bus callback never waits for any client.
"""

from __future__ import annotations

import asyncio
import threading
from dataclasses import dataclass


@dataclass(frozen=True)
class Frame:
    jpeg: bytes
    seq: int
    width: int
    height: int
    recv_time: float


class ClientSlot:
    """One client's depth-one slot; ``offer`` may be called from any thread."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._event = asyncio.Event()
        self._lock = threading.Lock()
        self._frame: Frame | None = None
        self.offered = 0
        self.skipped = 0
        self.sent = 0
        self.closed = False

    def offer(self, frame: Frame) -> None:
        with self._lock:
            if self._frame is not None:
                self.skipped += 1
            self._frame = frame
            self.offered += 1
        try:
            self._loop.call_soon_threadsafe(self._event.set)
        except RuntimeError:  # the loop is gone: the client is closing
            self.closed = True

    def take(self) -> Frame | None:
        """The pending frame, if any (without waiting)."""
        with self._lock:
            f, self._frame = self._frame, None
            return f

    async def next(self) -> Frame:
        while True:
            f = self.take()
            if f is not None:
                return f
            self._event.clear()
            f = self.take()  # a frame may have arrived between take() and clear()
            if f is not None:
                return f
            await self._event.wait()


class PreviewChannel:
    def __init__(self, view: str) -> None:
        self.view = view
        self._clients: set[ClientSlot] = set()
        self._lock = threading.Lock()
        self.latest: Frame | None = None
        self.received = 0
        self.skipped_closed = 0
        self.sent_closed = 0

    def publish(self, frame: Frame) -> None:
        with self._lock:
            self.latest = frame
            self.received += 1
            clients = list(self._clients)
        for c in clients:
            c.offer(frame)

    def attach(self, slot: ClientSlot) -> None:
        with self._lock:
            self._clients.add(slot)
            latest = self.latest
        if latest is not None:
            slot.offer(latest)  # a new viewer sees the last frame at once

    def detach(self, slot: ClientSlot) -> None:
        with self._lock:
            self._clients.discard(slot)
            self.skipped_closed += slot.skipped
            self.sent_closed += slot.sent

    @property
    def n_clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def totals(self) -> dict[str, int]:
        with self._lock:
            clients = list(self._clients)
        return {
            "received": self.received,
            "clients": len(clients),
            "sent": self.sent_closed + sum(c.sent for c in clients),
            "skipped": self.skipped_closed + sum(c.skipped for c in clients),
        }
