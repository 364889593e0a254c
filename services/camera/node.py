"""The camera node: reads the microscope camera and publishes frames plus a reduced-rate JPEG preview.

In the paper the camera hung off the GPU workstation, not the OCT computer; here the camera is its
own service (``eyesurg camera``), which the host composition (``eyesurg.hosts``) places on the OCT
host or the GPU host.  The topics are the camera's own (``camera/frame``, ``camera/preview``), so
consumers do not care which host publishes.

Full-rate frames go out from the capture thread with their capture timestamps; the JPEG preview
is encoded in a second thread from the latest frame only, so the browser's stream never delays
the full-rate path.  Each frame carries the zoom the driver reports or, when it cannot tell, the one
estimated from the images (``zoom_estimate``; setting ``zoom_estimate: off`` reports none), and the
point the zoom scales about as measured at the reported zoom changes so far (``zoom_centre``).
"""

from __future__ import annotations

import logging
import math
import threading

import numpy as np

from services.camera.settings import CameraSettings
from services.camera.zoom_centre import ZoomCentre
from services.camera.zoom_estimate import ZoomEstimator
from shared import messages as m
from shared import topics as tp
from shared.bus import BaseBus
from shared.clock import Clock, RealClock
from shared.devices import CameraDriver
from shared.preview import PreviewWorker

log = logging.getLogger(__name__)


class CameraNode:
    """Camera driver -> ``CAMERA_FRAME`` (full rate) and ``CAMERA_PREVIEW`` (JPEG, reduced rate)."""

    def __init__(
        self, bus: BaseBus, settings: CameraSettings, driver: CameraDriver, *, clock: Clock | None = None
    ) -> None:
        self.settings = settings
        self.bus = bus
        self.clock = clock or RealClock()
        self.driver = driver
        self.preview = PreviewWorker(
            bus,
            tp.CAMERA_PREVIEW,
            "microscope",
            settings.preview_hz,
            settings.jpeg_quality,
            settings.preview_max_width,
            self.clock,
        )
        self._pub = bus.publisher(tp.CAMERA_FRAME)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.frames = 0
        self.errors = 0
        self.paused = threading.Event()  # set: frames are read but not published (calibration owns them)
        self.zoom = ZoomEstimator() if settings.zoom_estimate == "auto" else None
        self.zoom_centre = ZoomCentre()

    def step(self) -> m.CameraFrame | None:
        """Read one frame and publish it (and offer it to the preview)."""
        frame = self.driver.read()
        if self.paused.is_set():
            return None
        mag = frame.magnification
        if mag is None and self.zoom is not None:  # the driver cannot tell: estimate it from the images
            mag = self.zoom.update(frame.image, float(frame.capture_time))
        else:
            self.zoom_centre.observe(frame.image, mag)
        centre = self.zoom_centre.centre_px
        msg = m.CameraFrame(
            image=frame.image,
            exposure_s=float(frame.exposure_s),
            magnification=float(mag) if mag is not None and math.isfinite(mag) and mag > 0 else 0.0,
            zoom_centre_px=np.zeros(0) if centre is None else centre,
        )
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
        self.driver.close()
