"""JPEG previews for the operator's UI, encoded off the full-rate path.

A ``PreviewWorker`` is offered every image from a full-rate thread (cheap: it keeps one only when a
preview is due) and encodes the latest kept one in its own thread, so the browser's stream never
delays acquisition; the camera node and the OCT service each run one.  Nothing is encoded while no
subscriber (a gateway, a recorder) matches the preview topic: a stack running trials or a benchmark
without a UI spends no CPU on JPEGs.
"""

from __future__ import annotations

import logging
import threading

import cv2
import numpy as np

from shared import messages as m
from shared import topics as tp
from shared.bus import BaseBus, Publisher, Slot
from shared.clock import Clock, RealClock

log = logging.getLogger(__name__)


def encode_jpeg(image: np.ndarray, quality: int, max_width: int = 0, rgb: bool = True) -> tuple[bytes, int, int]:
    """JPEG bytes (and size) of an RGB (or gray) image, downscaled to ``max_width`` if wider."""
    img = image
    if max_width and img.shape[1] > max_width:
        h = int(round(img.shape[0] * max_width / img.shape[1]))
        img = cv2.resize(img, (max_width, h), interpolation=cv2.INTER_AREA)
    if rgb and img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".jpg", img, [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes(), int(img.shape[1]), int(img.shape[0])


class PreviewWorker:
    """Encodes at most ``rate_hz`` JPEG previews per second from the latest offered image."""

    def __init__(
        self,
        bus: BaseBus,
        topic: tp.Topic,
        view: str,
        rate_hz: float,
        quality: int,
        max_width: int = 0,
        clock: Clock | None = None,
    ) -> None:
        self.bus = bus
        self.topic = topic
        self.view = view
        self.period = 1.0 / rate_hz
        self.quality = quality
        self.max_width = max_width
        self.clock = clock or RealClock()
        self.slot = Slot(latest_only=True)
        self._next = 0.0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.published = 0
        self.unwatched = 0  # previews due while nobody subscribed, not encoded

    def offer(self, image: np.ndarray, header: m.Header) -> None:
        """Cheap: called from the full-rate thread; keeps the image only when a preview is due."""
        now = self.clock.now()
        if now >= self._next:
            self._next = now + self.period
            self.slot.push((image, header))

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name=f"preview-{self.view}", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        pub = self.bus.publisher(self.topic)
        while not self._stop.is_set():
            item = self.slot.pop(0.2)
            if item is None:
                continue
            try:
                self.publish(pub, *item)
            except Exception:
                log.exception("%s preview failed", self.view)

    def publish(self, pub: Publisher[m.JpegImage], image: np.ndarray, header: m.Header) -> bool:
        """Encode and publish one preview, unless nobody subscribes to it (then False)."""
        if not pub.has_subscribers():
            self.unwatched += 1
            return False
        jpeg, w, h = encode_jpeg(image, self.quality, self.max_width, rgb=image.ndim == 3)
        pub.put(m.JpegImage(header=header.derived("", 0), view=self.view, jpeg=jpeg, width=w, height=h))
        self.published += 1
        return True

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
