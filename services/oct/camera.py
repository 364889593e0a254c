"""The camera node: reads the microscope camera and publishes frames plus a reduced-rate JPEG preview.

In the paper the camera hung off the GPU workstation, not the OCT computer, so this node is a
self-contained class either service can host: the OCT service by default
(``camera_enabled: true``), or the inference service with ``CameraNode(bus, settings)`` from its
own shell (then set ``EYESURG_CAMERA_ENABLED=false`` for the OCT service).  The topics are the
camera component's own (``camera/frame``, ``camera/preview``), so consumers do not care which
host publishes.

Full-rate frames go out from the capture thread with their capture timestamps; the JPEG preview
is encoded in a second thread from the latest frame only, so the browser's stream never delays
the full-rate path.
"""
from __future__ import annotations

import logging
import threading
from typing import Any, Callable

import cv2
import numpy as np

from shared import messages as m
from shared import topics as tp
from shared.bus import BaseBus, Slot
from shared.clock import Clock, RealClock
from shared.devices import CameraDriver, make_camera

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

    def __init__(self, bus: BaseBus, topic: tp.Topic, view: str, rate_hz: float, quality: int,
                 max_width: int = 0, clock: Clock | None = None) -> None:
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
            image, header = item
            try:
                jpeg, w, h = encode_jpeg(image, self.quality, self.max_width, rgb=image.ndim == 3)
                msg = m.JpegImage(header=header.derived("", 0), view=self.view, jpeg=jpeg, width=w, height=h)
                pub.put(msg)
                self.published += 1
            except Exception:
                log.exception("%s preview failed", self.view)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)


def device_kwargs(device_type: str, options: dict[str, Any], *, clock: Clock, seed: int, eye: str,
                  truth: Callable[[float], Any] | None, rig: Any = None) -> dict[str, Any]:
    """Constructor arguments for a device backend: the twin's get the simulation context."""
    kw = dict(options)
    if device_type == "sim":
        kw.update(clock=clock, seed=seed, eye=eye, truth=truth)
        if rig is not None:
            kw["rig"] = rig
    return kw


class CameraNode:
    """Camera driver -> ``CAMERA_FRAME`` (full rate) and ``CAMERA_PREVIEW`` (JPEG, reduced rate).

    ``settings`` is a ``CameraSettings`` or any service settings object with a ``camera`` field
    (then its ``seed`` and ``eye`` are used for the twin's camera).  ``driver`` overrides the
    configured backend (tests, or a camera shared with the calibration routine).
    """

    def __init__(self, bus: BaseBus, settings: Any, *, clock: Clock | None = None,
                 truth: Callable[[float], Any] | None = None, driver: CameraDriver | None = None,
                 rig: Any = None, seed: int | None = None, eye: str | None = None) -> None:
        cam = getattr(settings, "camera", settings)
        self.settings = cam
        self.bus = bus
        self.clock = clock or RealClock()
        self._feed = None
        if driver is None:
            if cam.device.type == "sim" and truth is None:
                from shared.twin.feed import SimTruthFeed
                from shared.twin.rig import Rig

                rig = rig or Rig(eye=str(eye if eye is not None else getattr(settings, "eye", "eye1")))
                self._feed = SimTruthFeed(bus, fallback=lambda t: rig.static_truth(None, t))
                truth = self._feed.truth
            driver = make_camera(cam.device.type, **device_kwargs(
                cam.device.type, cam.device.options, clock=self.clock,
                seed=int(seed if seed is not None else getattr(settings, "seed", 0)),
                eye=str(eye if eye is not None else getattr(settings, "eye", "eye1")), truth=truth, rig=rig))
        self.driver = driver
        self.preview = PreviewWorker(bus, tp.CAMERA_PREVIEW, "microscope", cam.preview_hz, cam.jpeg_quality,
                                     cam.preview_max_width, self.clock)
        self._pub = bus.publisher(tp.CAMERA_FRAME)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.frames = 0
        self.errors = 0
        self.paused = threading.Event()  # set: frames are read but not published (calibration owns them)

    def step(self) -> m.CameraFrame | None:
        """Read one frame and publish it (and offer it to the preview)."""
        frame = self.driver.read()
        if self.paused.is_set():
            return None
        msg = m.CameraFrame(image=frame.image, exposure_s=float(frame.exposure_s))
        msg.header.capture_time = float(frame.capture_time)
        msg.header.stamp("camera:captured", float(frame.capture_time))
        self._pub.put(msg)
        self.frames += 1
        self.preview.offer(frame.image, msg.header)
        return msg

    def _loop(self, stop: threading.Event) -> None:
        while not stop.is_set() and not self._stop.is_set():
            try:
                self.step()
            except Exception:
                self.errors += 1
                log.exception("camera read failed")
                stop.wait(0.1)

    def start(self, stop: threading.Event | None = None) -> None:
        """Run in background threads until ``stop`` (or ``close``)."""
        self.preview.start()
        self._thread = threading.Thread(target=self._loop, args=(stop or self._stop,), name="camera", daemon=True)
        self._thread.start()

    def run(self, stop: threading.Event) -> None:
        """Blocking form, for a host that has nothing else to do."""
        self.start(stop)
        stop.wait()
        self.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self.preview.stop()
        if self._feed is not None:
            self._feed.close()
        self.driver.close()
