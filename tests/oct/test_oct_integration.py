"""The OCT service as a real process on loopback Zenoh, with the twin: tool tracking keeps the tip in view.

This test stands in for the robot service (a simulated robot in this process, moving the needle on
a scripted trajectory and publishing ``SIM_TRUTH``) and for perception (``ToolDetection`` at 30 Hz
from the twin's true tip/base pixels plus noise, ~20 ms after the frame's capture time).  The OCT
service self-calibrates on the twin at its first start, then scans; the twin's evaluation API
(``scan_coordinates``) says whether the true tip lay in each received B-scan.  With the needle
moving and the eye breathing, the tracked B-scan holds the tip in >= 99 % of B-scans, while a fixed
scan (``planner.mode: fixed``, placed at the first detection) loses it.
"""

from __future__ import annotations

import bisect
import math
import sys
import threading
import time

import numpy as np
import pytest

from eyesurg.launcher import spawn, stop_all
from shared import messages as m
from shared import topics as tp
from shared.bus import ZenohBus, open_session, zenoh_config
from shared.devices import make_robot
from shared.twin.feed import truth_message
from shared.twin.rig import Rig
from shared.twin.tool import ToolTruth
from shared.twin.truth import microscope_label, scan_coordinates

# Scripted needle motion: sinusoids per joint (amplitude, frequency Hz, phase rad) about the start pose.
# y is across the needle's image axis (the tracking has to follow it), x along it, plus a little
# depth and roll (the axis turns in the image).
MOTION = [
    (1.0e-3, 0.07, 0.0),
    (0.25e-3, 0.08, 0.5),
    (0.15e-3, 0.1, 1.0),
    (math.radians(1.0), 0.05, 0.0),
    (0.0, 0.0, 0.0),
]


def _qd(t: float) -> np.ndarray:
    return np.array([a * 2 * math.pi * f * math.cos(2 * math.pi * f * t + ph) for a, f, ph in MOTION])


class StandIn:
    """Robot service (truth publisher) and perception (detections) stand-ins, plus the B-scan log."""

    def __init__(self, endpoint: str, rng_seed: int = 0, noise_px: float = 0.3) -> None:
        self.session = open_session(zenoh_config("peer", connect=[endpoint], shared_memory=False))
        self.bus = ZenohBus(self.session, "teststand", alive=False)
        self.rig = Rig(eye="eye1")
        self.robot = make_robot("sim", rig=self.rig, enabled=True)
        self.rng = np.random.default_rng(rng_seed)
        self.noise_px = noise_px
        self.lock = threading.Lock()
        self.truth_t: list[float] = []
        self.truth_q: list[np.ndarray] = []
        self.scans: list[tuple[float, np.ndarray, np.ndarray, int, bool]] = []
        self.recording = threading.Event()
        self.moving = threading.Event()
        self.stop = threading.Event()
        self.bscans_seen = 0
        self.cal = self.bus.subscribe(tp.CALIBRATION)
        self.bus.subscribe(tp.BSCAN, self._on_bscan)
        self.cscans = self.bus.subscribe(tp.CSCAN)
        self._threads = [threading.Thread(target=f, daemon=True) for f in (self._robot_loop, self._perception_loop)]
        self.t_motion0 = 0.0

    def _on_bscan(self, b: m.BScan) -> None:
        self.bscans_seen += 1
        if self.recording.is_set():
            g = b.geometry
            self.scans.append(
                (0.5 * (g.start_time + g.end_time), np.array(g.v0), np.array(g.dv), g.n_alines, g.tracking)
            )

    def _robot_loop(self) -> None:
        pub = self.bus.publisher(tp.SIM_TRUTH)
        while not self.stop.wait(0.005):
            now = time.time()
            with self.lock:
                if self.moving.is_set():
                    self.robot.servo_jv(_qd(now - self.t_motion0))
                tr = self.robot.truth_now()
                self.truth_t.append(tr.time)
                self.truth_q.append(np.asarray(tr.q))
            pub.put(truth_message(tr))

    def _perception_loop(self) -> None:
        pub = self.bus.publisher(tp.TOOL_DETECTION)
        period = 1 / 30
        while not self.stop.is_set():
            t_cap = (math.floor(time.time() / period) + 1) * period
            self.stop.wait(max(0.0, t_cap - time.time()))
            with self.lock:
                lab = microscope_label(self.rig, self.robot.truth_at(t_cap))
            self.stop.wait(0.02)  # inference time
            det = m.ToolDetection(
                tip_px=lab.tip_px + self.rng.normal(0, self.noise_px, 2),
                base_px=lab.base_px + self.rng.normal(0, self.noise_px, 2),
                confidence=0.95,
                visible=lab.visible,
            )
            det.header.capture_time = t_cap
            pub.put(det)

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def forget_calibration(self) -> None:
        """Drop what a stopped service published, so the next wait hears only the next one."""
        while self.cal.recv(0.2) is not None:
            pass

    def wait_bscans(self, proc, timeout: float) -> None:
        """Until the service publishes B-scans (it may still be starting after its calibration message)."""
        n0 = self.bscans_seen
        deadline = time.monotonic() + timeout
        while self.bscans_seen == n0 and time.monotonic() < deadline:
            assert proc.poll() is None, f"oct service exited with {proc.returncode}"
            time.sleep(0.05)
        assert self.bscans_seen > n0, f"no B-scan within {timeout} s"

    def wait_calibrated(self, proc, timeout: float) -> m.Calibration:
        deadline = time.monotonic() + timeout
        last = None
        while time.monotonic() < deadline:
            c = self.cal.recv(1.0)
            if c is not None:
                last = c
                if c.status == "ok":
                    return c
            assert proc.poll() is None, f"oct service exited with {proc.returncode}"
        raise AssertionError(f"no usable calibration within {timeout} s: {last}")

    def run_motion(self, seconds: float) -> None:
        with self.lock:
            self.robot.reset()
            self.t_motion0 = time.time()
            self.moving.set()
        time.sleep(0.5)  # the first detections place the scan
        self.scans.clear()
        t_rec = time.time()
        self.recording.set()
        time.sleep(seconds)
        self.recording.clear()
        self.scans = [s for s in self.scans if s[0] >= t_rec]  # acquired within the window
        self.moving.clear()
        with self.lock:
            self.robot.hold()

    def truth_at(self, t: float) -> ToolTruth:
        i = min(max(bisect.bisect_left(self.truth_t, t), 1), len(self.truth_t) - 1)
        t0, t1 = self.truth_t[i - 1], self.truth_t[i]
        a = float(np.clip((t - t0) / (t1 - t0), 0.0, 1.0)) if t1 > t0 else 0.0
        q = (1 - a) * self.truth_q[i - 1] + a * self.truth_q[i]
        model = self.rig.model
        return ToolTruth(time=t, q=q.tolist(), tip=model.tip(q).tolist(), direction=model.needle_direction(q).tolist())

    def in_view_fraction(self) -> tuple[float, int, float]:
        """(fraction of B-scans holding the true tip, number of B-scans, largest tip-plane distance m)."""
        o = self.rig.cfg.oct
        hits, worst = [], 0.0
        for t_mid, v0, dv, n, _tracking in self.scans:
            col, row, dist = scan_coordinates(self.rig, v0, dv, n, self.truth_at(t_mid).tip_array)
            ok = dist <= o.in_plane_tol_m and -0.5 <= col <= n - 0.5 and 0 <= row <= o.n_depth - 1
            hits.append(ok)
            worst = max(worst, dist)
        return (float(np.mean(hits)) if hits else 0.0), len(hits), worst

    def volume_check(self, n_slices: int = 21) -> tuple[m.CScan, int, int]:
        """Request a C-scan with the needle still; (volume, slice nearest the tip, slices holding the tip)."""
        time.sleep(0.5)  # the needle settles and tracking catches up
        self.bus.publish(
            tp.VOLUME_REQUEST,
            m.VolumeRequest(n_slices=n_slices, slice_spacing_m=13.6e-6, request_id="after-insertion-1"),
        )
        vol = self.cscans.recv(10.0)
        assert vol is not None, "no C-scan within 10 s"
        o = self.rig.cfg.oct
        dists, holding = [], 0
        for g in vol.geometries:
            col, row, dist = scan_coordinates(
                self.rig, g.v0, g.dv, g.n_alines, self.truth_at(0.5 * (g.start_time + g.end_time)).tip_array
            )
            dists.append(dist)
            holding += int(dist <= o.in_plane_tol_m and -0.5 <= col <= g.n_alines - 0.5)
        return vol, int(np.argmin(dists)), holding

    def tip_travel_px(self) -> float:
        """How far the true tip moved in the image during the recording (sanity of the script)."""
        ts = [s[0] for s in self.scans]
        uv = np.array([microscope_label(self.rig, self.truth_at(t)).tip_px for t in ts[:: max(1, len(ts) // 50)]])
        return float(np.linalg.norm(uv.max(axis=0) - uv.min(axis=0)))

    def close(self) -> None:
        self.stop.set()
        for t in self._threads:
            if t.is_alive():
                t.join(timeout=2)
        self.bus.close()
        self.session.close()


def _run(zenoh_router, stack_env, tmp_path, track_s: float, fixed_s: float) -> None:
    env = dict(stack_env)
    env.update(
        {
            "EYESURG_CALIBRATION__PATH": str(tmp_path / "galvo_rig0.json"),
            "EYESURG_CAMERA_ENABLED": "false",
            "EYESURG_LOG_LEVEL": "WARNING",
        }
    )
    stand = StandIn(zenoh_router)
    stand.start()
    procs = []
    try:
        proc = spawn([sys.executable, "-m", "eyesurg.cli", "oct"], env, tmp_path, "oct-track")
        procs.append(proc)
        cal = stand.wait_calibrated(proc, 90.0)  # self-calibration of the twin at first start
        assert cal.n_points >= 20 and cal.rms_residual_px < 1.0
        stand.wait_bscans(proc, 60.0)
        stand.run_motion(track_s)
        tracked, n_tracked, worst = stand.in_view_fraction()
        travel = stand.tip_travel_px()
        tracking_flags = np.mean([s[4] for s in stand.scans])
        vol, nearest, holding = stand.volume_check(21)
        stop_all([proc])
        stand.forget_calibration()

        env["EYESURG_PLANNER__MODE"] = "fixed"
        proc = spawn([sys.executable, "-m", "eyesurg.cli", "oct"], env, tmp_path, "oct-fixed")
        procs.append(proc)
        stand.wait_calibrated(proc, 60.0)  # loads the saved calibration
        stand.wait_bscans(proc, 60.0)
        stand.run_motion(fixed_s)
        fixed, n_fixed, _ = stand.in_view_fraction()
    finally:
        stop_all(procs)
        stand.close()
    print(
        f"tracked: tip in {tracked:.2%} of {n_tracked} B-scans (worst {worst * 1e6:.0f} um); "
        f"fixed: {fixed:.2%} of {n_fixed}; tip travel {travel:.0f} px"
    )
    assert vol.volume.shape == (21, 1024, 512) and vol.request_id == "after-insertion-1"
    assert np.allclose(np.diff([g.slice_offset_m for g in vol.geometries]), 13.6e-6)
    assert abs(nearest - 10) <= 1 and holding >= 1, (nearest, holding)  # centred on the tool
    assert travel > 20.0, "the scripted motion should move the tip across the image"
    assert n_tracked >= 100 and n_fixed >= 50
    assert tracking_flags > 0.99
    assert tracked >= 0.99, (
        f"tip in {tracked:.1%} of {n_tracked} tracked B-scans (worst plane distance {worst * 1e6:.0f} um)"
    )
    assert fixed < 0.6, f"a fixed scan kept the tip in {fixed:.1%} of {n_fixed} B-scans"


def test_tracking_keeps_tip_in_view_short(zenoh_router, stack_env, tmp_path):
    _run(zenoh_router, stack_env, tmp_path, track_s=12.0, fixed_s=8.0)


@pytest.mark.slow
def test_tracking_keeps_tip_in_view_30s(zenoh_router, stack_env, tmp_path):
    _run(zenoh_router, stack_env, tmp_path, track_s=30.0, fixed_s=30.0)
