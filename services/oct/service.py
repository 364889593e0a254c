"""The OCT service: galvo calibration, tool-tracking B-scans and C-scan volumes, on the bus.

Threads:

* scanner: ``set_scan`` -> ``acquire`` back to back, at the OCT's own rate (A-line rate, A-lines
  per B-scan, flyback), never waiting for the camera or for consumers; each B-scan goes to a
  publish thread (latest-only hand-off) with the geometry that produced it, plus a reduced-rate
  JPEG preview;
* bus callbacks: every ``ToolDetection`` updates the scan planner (V0 = R⁻¹(X0 - T),
  ΔV = R⁻¹ ΔX), and each B-scan's scan is planned with the tip predicted to that B-scan's middle;
  every ``VolumeRequest`` queues a C-scan, interleaved with tracking; every ``BScanPerception``
  tells the planner whether its B-scan showed the tip (the plane search);
* status: the ``Calibration`` state (ok/missing/stale/invalid) every ``publish_period_s``, and the
  calibration file is reloaded when it changes.

Without a usable calibration the scanner keeps imaging a fixed scan (``tracking`` false,
``x0_px``/``dx_px`` zero: the image mapping is unknown), tool detections are ignored and volume
requests refused.  With a simulated scanner (the twin's) a missing calibration is produced at start
by the same sweep as ``eyesurg calibrate galvo`` when ``calibration.auto_calibrate`` is "sim", with
the camera ``calibration.camera`` built in this process (the twin's camera and scanner of one
process share the viewing card and the aiming beam).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import replace
from typing import Any, cast

import numpy as np

from services.oct.calibrate import DeviceGrab, sweep_and_fit
from services.oct.calibration import Assessment, CalibrationError, GalvoCalibration, load_and_assess
from services.oct.cross_scan import needle_voltage
from services.oct.scan_planner import Detection, PlannerConfig, ScanPlan, ScanPlanner, geometry_for
from services.oct.settings import OctSettings
from services.oct.volume import NextScan, ScanScheduler, VolumeRequestError
from shared import messages as m
from shared import topics as tp
from shared import zoom
from shared.bus import BaseBus, Slot
from shared.clock import Clock, RealClock
from shared.devices import DeviceContext, OCTScanner, ScanCommand, make_camera, make_scanner
from shared.layers import layer_row_at
from shared.preview import PreviewWorker
from shared.service import run_service

log = logging.getLogger(__name__)


def planner_config(settings: OctSettings, cal: GalvoCalibration) -> PlannerConfig:
    """The planner works in the calibration's image, whose pixels are ``magnification`` times smaller."""
    cfg = settings.planner.config()
    mag = cal.magnification
    return cfg if mag is None else replace(cfg, microscope_px_m=cfg.microscope_px_m / mag)


def to_uint8(image: np.ndarray) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype == np.uint8:
        return a
    a = a.astype(np.float32, copy=False)
    if a.size and float(np.nanmax(a)) <= 1.0 + 1e-6:
        a = a * 255.0
    return np.clip(np.nan_to_num(a), 0, 255).astype(np.uint8)


def _tip_height_m(p: m.BScanPerception) -> float | None:
    """The tip's height above the ILM in a B-scan perception (m), or None without tip or ILM under it."""
    if not p.tool_visible or len(p.ilm_row) != len(p.layer_valid) or not np.isfinite(p.tip_px).all():
        return None
    ilm = layer_row_at(p.ilm_row, p.layer_valid, float(p.tip_px[0]))
    return None if ilm is None else (ilm - float(p.tip_px[1])) * float(p.geometry.depth_spacing_m)


def _tip_along_m(p: m.BScanPerception) -> float | None:
    """Where along the B-scan line its tip lies, from the line's centre towards its end (m), or None."""
    g = p.geometry
    if not p.tool_visible or not np.isfinite(p.tip_px).all() or g.n_alines <= 0:
        return None
    return (float(p.tip_px[0]) - (g.n_alines - 1) / 2.0) * float(g.aline_spacing_m)


class OctService:
    def __init__(
        self,
        bus: BaseBus,
        settings: OctSettings,
        *,
        clock: Clock | None = None,
        scanner: OCTScanner | None = None,
        context: DeviceContext | None = None,
    ) -> None:
        self.bus = bus
        self.s = settings
        self.clock = clock or RealClock()
        self.context = context or DeviceContext(clock=self.clock, bus=bus, seed=settings.seed, eye=settings.eye)
        if scanner is None:
            st = settings.scanner
            scanner = make_scanner(st.type, self.context, **st.options)
        self.scanner = scanner
        lo, hi = scanner.voltage_limits()
        self.v_min, self.v_max = np.asarray(lo, float), np.asarray(hi, float)

        self._lock = threading.RLock()
        self.cal_path = settings.calibration.file_for(settings.rig)
        self._cal_mtime: float | None = None
        self.cal: GalvoCalibration | None = None
        self.assessment = Assessment("missing", "not loaded yet")
        self.planner: ScanPlanner | None = None
        self._load_calibration()
        if not self.assessment.usable and settings.calibration.auto_calibrate == "sim" and scanner.simulated:
            self._auto_calibrate()
        self.scheduler = ScanScheduler(
            settings.volume.interleave, settings.volume.max_queued, settings.planner.microscope_px_m
        )

        self._bscan_pub = bus.publisher(tp.BSCAN)
        self._cscan_pub = bus.publisher(tp.CSCAN)
        self._cal_pub = bus.publisher(tp.CALIBRATION)
        self.preview = PreviewWorker(
            bus,
            tp.BSCAN_PREVIEW,
            "bscan",
            settings.scanner.bscan_preview_hz,
            settings.scanner.jpeg_quality,
            0,
            self.clock,
        )
        self._out = Slot(latest_only=True)
        self._cscan_out: list[m.CScan] = []
        self._cscan_cv = threading.Condition()
        self._det_header: dict[int, m.Header] = {}
        self.counts = {
            "bscans": 0,
            "published": 0,
            "detections": 0,
            "volumes": 0,
            "volume_rejected": 0,
            "acquire_errors": 0,
        }
        self.det_sub = bus.subscribe(tp.TOOL_DETECTION, self._on_detection)
        self.vol_sub = bus.subscribe(tp.VOLUME_REQUEST, self._on_volume_request)
        self.perc_sub = bus.subscribe(tp.BSCAN_PERCEPTION, self._on_perception)
        self.task_sub = bus.subscribe(tp.TASK_STATE, self._on_task)
        self._threads: list[threading.Thread] = []
        self.last_plan: ScanPlan | None = None
        self._bscan_half_s = 0.0  # half the duration of the last B-scan: where its middle will be
        # The microscope's zoom relative to the calibration's, from the latest detection: the planner works in
        # the calibration's image frame, B-scan geometries are published in the image as it is now.
        self.zoom = 1.0
        self._zoom_centre = zoom.image_centre(640, 480)

    # ------------------------------------------------------------------ calibration
    def _set_calibration(self, a: Assessment) -> None:
        with self._lock:
            self.assessment = a
            self.cal = a.calibration if a.usable else None
            self.planner = (
                ScanPlanner(
                    cast(GalvoCalibration, a.calibration),  # usable: a calibration is there
                    self.v_min,
                    self.v_max,
                    planner_config(self.s, cast(GalvoCalibration, a.calibration)),
                )
                if a.usable
                else None
            )
        self.bus.info["calibration"] = a.status
        (log.info if a.usable else log.warning)("galvo calibration %s: %s", a.status, a.message)

    def _load_calibration(self) -> None:
        try:
            self._cal_mtime = self.cal_path.stat().st_mtime
        except OSError:
            self._cal_mtime = None
        self._set_calibration(
            load_and_assess(
                self.cal_path, self.s.rig, time.time(), self.s.calibration.max_age_s, self.s.calibration.limits()
            )
        )

    def _auto_calibrate(self) -> None:
        """Simulated scanner only: run the galvo sweep with the calibration camera of this process."""
        log.info("no usable galvo calibration (%s): calibrating the simulated rig", self.assessment.status)
        dev = self.s.calibration.camera
        cam = make_camera(dev.type, self.context, **dev.options)
        try:
            cal = sweep_and_fit(self.scanner, DeviceGrab(cam), self.s.calibration, self.s.rig, clock=self.clock.now)
            cal.notes["auto"] = "twin self-calibration at service start"
            cal.save(self.cal_path)
            self._load_calibration()
        except (CalibrationError, RuntimeError, OSError) as exc:
            self._set_calibration(Assessment("invalid", f"self-calibration failed: {exc}"))
        finally:
            cam.close()

    def calibration_message(self) -> m.Calibration:
        with self._lock:
            a = self.assessment
        # Re-judge age and rig each time: a calibration may go stale while the service runs.
        if a.calibration is not None:
            a = (
                load_and_assess(
                    self.cal_path, self.s.rig, time.time(), self.s.calibration.max_age_s, self.s.calibration.limits()
                )
                if a.usable
                else a
            )
        cal = a.calibration
        msg = m.Calibration(status=a.status, message=a.message, rig_id=self.s.rig)
        if cal is not None:
            msg.R, msg.T, msg.rig_id = cal.R.copy(), cal.T.copy(), cal.rig_id
            msg.created_unix = float(cal.created_unix)
            msg.rms_residual_px, msg.max_residual_px = cal.rms_px, cal.max_px
            msg.n_points = int(cal.residuals_px.size)
        return msg

    def _calibration_loop(self, stop: threading.Event) -> None:
        while True:
            try:
                mtime = self.cal_path.stat().st_mtime if self.cal_path.exists() else None
                if mtime != self._cal_mtime:
                    log.info("calibration file %s changed: reloading", self.cal_path)
                    self._load_calibration()
                msg = self.calibration_message()
                if msg.status != self.assessment.status:  # went stale while running
                    self._set_calibration(
                        load_and_assess(
                            self.cal_path,
                            self.s.rig,
                            time.time(),
                            self.s.calibration.max_age_s,
                            self.s.calibration.limits(),
                        )
                    )
                self._cal_pub.put(msg)
            except Exception:
                log.exception("calibration publish failed")
            if stop.wait(self.s.calibration.publish_period_s):
                return

    # ------------------------------------------------------------------ inputs
    def _on_detection(self, det: m.ToolDetection) -> None:
        now = self.clock.now()
        self.counts["detections"] += 1
        with self._lock:
            if self.planner is None:
                return
            self._det_header[det.header.seq] = det.header
            if len(self._det_header) > 64:
                self._det_header.pop(next(iter(self._det_header)))
            self._follow_zoom(det)
            back = 1.0 / self.zoom  # image now -> the calibration's image
            self.planner.update(
                Detection(
                    zoom.rescale(np.asarray(det.tip_px, float), back, self._zoom_centre),
                    zoom.rescale(np.asarray(det.base_px, float), back, self._zoom_centre),
                    float(det.confidence),
                    bool(det.visible),
                    now,
                    int(det.header.seq),
                    capture_time=float(det.header.capture_time) or math.nan,
                )
            )

    def _follow_zoom(self, det: m.ToolDetection) -> None:
        """The zoom of the detection's frame against the calibration's (a calibration made without a
        reported zoom counts as made at the nominal one), about the centre the camera measured."""
        if self.cal is None or not zoom.known(det.magnification):
            return
        w, h = int(det.image_width), int(det.image_height)
        if 0 < w <= 65536 and 0 < h <= 65536:
            self._zoom_centre = zoom.centre(det.zoom_centre_px, w, h)
        r = zoom.ratio(float(det.magnification), self.cal.magnification or 1.0)
        if r != self.zoom:
            log.info("microscope zoom %.3f x the calibration's: scan planning follows it", r)
            self.zoom = r

    def image_calibration(self) -> GalvoCalibration | None:
        """The galvo calibration of the microscope image as it is now (zoom followed)."""
        with self._lock:
            cal, r = self.cal, self.zoom
        return cal if cal is None or r == 1.0 else cal.zoomed(r, self._zoom_centre)

    def _on_task(self, t: m.TaskState) -> None:
        """The robot's phase: while it moves the needle only along its axis, the scan line is held."""
        with self._lock:
            if self.planner is not None:
                self.planner.hold_line(t.state in m.TaskState.AXIAL_STATES)

    def _on_perception(self, p: m.BScanPerception) -> None:
        with self._lock:
            if self.planner is None:
                return
            self.planner.observe(
                float(p.geometry.start_time),
                bool(p.tool_visible),
                float(p.tool_confidence),
                bool(p.geometry.tracking),
                self.clock.now(),
                tip_height_m=_tip_height_m(p),
                tip_along_m=_tip_along_m(p),
            )

    def _on_volume_request(self, req: m.VolumeRequest) -> None:
        with self._lock:
            if self.cal is None:
                self.counts["volume_rejected"] += 1
                log.warning(
                    "volume %r refused: no usable galvo calibration (%s)", req.request_id, self.assessment.status
                )
                return
            try:
                self.scheduler.request(req.request_id, req.n_slices, req.slice_spacing_m, self.clock.now())
            except VolumeRequestError as exc:
                self.counts["volume_rejected"] += 1
                log.warning("volume %r refused: %s", req.request_id, exc)

    # ------------------------------------------------------------------ scanning
    def _fixed_plan(self) -> ScanPlan:
        v0 = 0.5 * (self.v_min + self.v_max)
        return ScanPlan(
            x0_px=np.zeros(2),
            dx_px=np.zeros(2),
            v0=v0,
            dv=np.asarray(self.s.scanner.fixed_scan_dv, float),
            tracking=False,
            stale=False,
            reason="no calibration",
        )

    def next_scan(self) -> NextScan:
        with self._lock:
            if self.planner is None:
                return NextScan("track", self._fixed_plan())
            now = self.clock.now()
            plan = self.planner.plan(now, now + self._bscan_half_s)
            return self.scheduler.next(plan, self.cal, (self.v_min, self.v_max))

    def _cross_scan(self) -> bool:
        """A B-scan across the needle's axis, when the plane search asks for one; whether it ran."""
        with self._lock:
            plan = None if self.planner is None or self.scheduler.busy else self.planner.cross_plan()
        if plan is None:
            return False
        self.scanner.set_scan(ScanCommand(plan.v0.copy(), plan.dv.copy(), self.s.scanner.n_alines))
        raw = self.scanner.acquire()
        with self._lock:
            if self.planner is not None:
                self.planner.observe_cross(needle_voltage(raw.image, raw.v0, raw.dv), self.clock.now())
        return True

    def step(self) -> m.BScan | None:
        """One B-scan: plan, acquire, hand over for publishing (tracking) or to the volume (or a cross-scan)."""
        if self._cross_scan():
            return None
        nxt = self.next_scan()
        plan = nxt.plan
        self.scanner.set_scan(ScanCommand(plan.v0.copy(), plan.dv.copy(), self.s.scanner.n_alines))
        raw = self.scanner.acquire()
        self._bscan_half_s = 0.5 * max(raw.end_time - raw.start_time, 0.0)
        self.counts["bscans"] += 1
        self.last_plan = plan
        cal = self.image_calibration()
        image = to_uint8(raw.image)
        slice_offset = 0.0
        if nxt.kind == "slice" and nxt.job is not None:
            slice_offset = nxt.job.offsets_m[nxt.index]
        geo = geometry_for(
            cal,
            raw.v0,
            raw.dv,
            n_alines=image.shape[1],
            n_depth=image.shape[0],
            aline_spacing_m=raw.aline_spacing,
            depth_spacing_m=raw.depth_spacing,
            start_time=raw.start_time,
            end_time=raw.end_time,
            tracking=plan.tracking and nxt.kind == "track",
            stale=plan.stale,
            slice_offset_m=slice_offset,
        )
        if nxt.kind == "slice":
            with self._lock:
                job = self.scheduler.add_slice(nxt, image, geo)
            if job is not None:
                self._queue_cscan(job)
            return None
        msg = m.BScan(image=image, geometry=geo)
        h = msg.header
        h.capture_time = 0.5 * (raw.start_time + raw.end_time)
        det_h = self._det_header.get(plan.detection_seq) if plan.detection_seq >= 0 else None
        if det_h is not None:
            h.stamps = list(det_h.stamps)
            h.stamp("oct:detection_capture", det_h.capture_time)
            h.stamp("oct:scan_from_detection", plan.detection_time)
        h.stamp("oct:scan_start", raw.start_time)
        h.stamp("oct:acquired", raw.end_time)
        self._out.push(msg)
        return msg

    def _queue_cscan(self, job: Any) -> None:
        msg = m.CScan(
            volume=job.volume(),
            geometries=list(job.geometries),
            slice_spacing_m=job.slice_spacing_m,
            request_id=job.request_id,
        )
        msg.header.capture_time = job.geometries[0].start_time
        msg.header.stamp("oct:volume_requested", job.requested_at)
        msg.header.stamp("oct:acquired", job.geometries[-1].end_time)
        with self._cscan_cv:
            self._cscan_out.append(msg)
            self._cscan_cv.notify()

    def _scan_loop(self, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                self.step()
            except Exception:
                self.counts["acquire_errors"] += 1
                log.exception("B-scan acquisition failed")
                stop.wait(0.05)

    def publish_pending(self, timeout: float = 0.0) -> int:
        """Publish the newest acquired B-scan and any finished volumes; returns how many messages.

        The Zenoh service calls this from its publish thread; the lockstep runtime after each step.
        """
        n = 0
        msg = self._out.pop(timeout)
        if msg is not None:
            self._bscan_pub.put(msg)
            self.counts["published"] += 1
            self.preview.offer(msg.image, msg.header)
            n += 1
        with self._cscan_cv:
            vols, self._cscan_out = self._cscan_out, []
        for v in vols:
            self._cscan_pub.put(v)
            self.counts["volumes"] += 1
            n += 1
        return n

    def _publish_loop(self, stop: threading.Event) -> None:
        while not stop.is_set():
            self.publish_pending(0.2)

    # ------------------------------------------------------------------ lifecycle
    def start(self, stop: threading.Event) -> None:
        self.preview.start()
        for name, target in (
            ("oct-scan", self._scan_loop),
            ("oct-publish", self._publish_loop),
            ("oct-calibration", self._calibration_loop),
        ):
            t = threading.Thread(target=target, args=(stop,), name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def run(self, stop: threading.Event) -> None:
        self.start(stop)
        while not stop.wait(1.0):
            plan = self.last_plan
            self.bus.info.update(
                calibration=self.assessment.status,
                scan="none"
                if plan is None
                else ("tracking" if plan.tracking else ("stale" if plan.stale else "fixed")),
                bscans=str(self.counts["bscans"]),
                volumes=str(self.counts["volumes"]),
                bscans_not_published=str(self._out.drops),
                detections=str(self.counts["detections"]),
                plane_offset_um=f"{plan.plane_offset_m * 1e6:.0f}" if plan is not None else "0",
            )

    def close(self) -> None:
        for t in self._threads:
            t.join(timeout=3.0)
        self.preview.stop()
        self.scanner.close()


def main(argv: list[str] | None = None) -> int:
    return run_service("oct", OctSettings, OctService, argv)
