"""A stand-in rig for developing and testing the UI without the real services: over real Zenoh,
it publishes what the camera, OCT, inference and robot services publish (previews, detections,
B-scan geometry and perception, robot and task state, calibration, status) and follows the
robot workflow's states (wait_entry -> wait_microscope_goal -> navigate -> wait_bscan_goal ->
insert ...), answering goal and operator-command queries (taken, or refused with the reason, as the
robot answers) and the e-stop (latched, with the robot's supervisor stop; the task state's
``last_stop`` keeps it afterwards, as the robot's does).  Like the robot, it reports the tip-goal
distance only while inserting.

Test-side only: the images are synthetic drawings, not the twin's renderings.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import cv2
import numpy as np

from shared import messages as m
from shared import topics as tp
from shared.bus import ZenohBus

W, H = 640, 480  # microscope
NA, ND = 512, 1024  # B-scan A-lines x depth samples
ALINE_M, DEPTH_M = 5.3e-6, 2.6e-6
UM_PER_PX = 10.0  # microscope scale: 10 µm per pixel


def _ilm_row(col: np.ndarray) -> np.ndarray:
    return 420.0 + 30.0 * np.sin(col / 90.0)


class FakeRig:
    def __init__(self, sessions: dict[str, Any], rate_hz: float = 30.0) -> None:
        self.buses = {name: ZenohBus(s, name) for name, s in sessions.items()}
        for b in self.buses.values():
            b.start_status(0.5)
        self.rate_hz = rate_hz
        self.lock = threading.Lock()
        self.state = "wait_entry"
        self.tip = np.array([250.0, 300.0])  # microscope px
        self.height_um = 400.0  # tip above the ILM
        self.goal: np.ndarray | None = None
        self.bscan_goal: np.ndarray | None = None
        self.estop = False
        self.paused_from: str | None = None
        self.pause_reason = ""
        self.last_stop = ""
        self.new_stop: m.SupervisorStop | None = None  # sent after the next robot state, as the robot does
        self.stale_bscan = False  # True: no B-scan perceptions (as if inference stalled)
        self.no_layers = False  # True: perceptions without segmented layers (e.g. far from the retina)
        self.inserted_um = 0.0
        self.insert_total_um = 0.0
        self.t0 = time.time()
        self.stop = threading.Event()
        self._bg = self._microscope_background()
        self._speckle = [np.random.default_rng(i).normal(0, 1, (ND, NA)).astype(np.float32) for i in range(3)]
        robot = self.buses["robot"]
        robot.queryable(tp.GOAL, self._on_goal)
        robot.queryable(tp.OPERATOR, self._on_operator_query)
        robot.subscribe(tp.OPERATOR, self._on_operator)
        robot.subscribe(tp.ESTOP, self._on_estop)
        self._thread = threading.Thread(target=self._loop, name="fake-rig", daemon=True)

    # ------------------------------------------------------------------ the workflow stand-in

    def waiting_for(self) -> str:
        return {
            "wait_entry": "operator: insert the needle through the sclera, then confirm entry",
            "wait_microscope_goal": "operator: start navigation"
            if self.goal is not None
            else "operator: click the goal in the microscope view",
            "wait_bscan_goal": "operator: start insertion"
            if self.bscan_goal is not None
            else "operator: click the subretinal goal in the B-scan",
            "estopped": "operator: reset the e-stop",
            "paused": f"operator: resume, retract or abort ({self.pause_reason})",
            "done": "operator: new trial",
        }.get(self.state, "")

    def _on_goal(self, g: m.Goal) -> m.GoalReply:
        with self.lock:
            want = {"wait_microscope_goal": "microscope", "wait_bscan_goal": "bscan"}.get(self.state)
            if g.view != want:
                return m.GoalReply(accepted=False, message=f"not waiting for a {g.view} goal (state: {self.state})")
            if g.view == "microscope":
                self.goal = np.asarray(g.px, float).copy()
            else:
                self.bscan_goal = np.asarray(g.px, float).copy()
                tip_c, tip_r = self._bscan_tip()
                d = np.hypot((g.px[0] - tip_c) * ALINE_M, (g.px[1] - tip_r) * DEPTH_M)
                self.insert_total_um = float(d * 1e6)
        return m.GoalReply(accepted=True, message=f"{g.view} goal set")

    def _on_operator_query(self, c: m.OperatorCommand) -> m.GoalReply:
        ok, message = self._on_operator(c)
        return m.GoalReply(accepted=ok, message=message)

    def _on_operator(self, c: m.OperatorCommand) -> tuple[bool, str]:
        with self.lock:
            return self._apply(c.action)

    def _apply(self, a: str) -> tuple[bool, str]:
        st = self.state
        if a == "reset":
            if st != "estopped":
                return False, "reset only clears an engaged e-stop"
            self.estop, self.state = False, "aborted"
            return True, "e-stop reset"
        if st == "estopped":
            return False, f"e-stop engaged: '{a}' refused until reset"
        if a == "confirm_entry" and st == "wait_entry":
            self.state = "wait_microscope_goal"
        elif a == "start" and st == "wait_microscope_goal" and self.goal is not None:
            self.state = "navigate"
        elif a == "start" and st == "wait_bscan_goal" and self.bscan_goal is not None:
            self.state, self.inserted_um = "insert", 0.0
        elif a == "pause" and st in ("navigate", "insert"):
            self.pause("paused by the operator")
        elif a == "resume" and st == "paused" and self.paused_from:
            self.state = self.paused_from
        elif a == "abort" and st not in ("aborted", "wait_entry"):
            self.state = "aborted"
        elif a == "new_trial" and st in ("done", "aborted"):
            self.goal = self.bscan_goal = None
            self.state = "wait_microscope_goal"
        else:
            return False, f"nothing to {a.replace('_', ' ')} in state '{st}'"
        return True, f"{a} done"

    def pause(self, reason: str) -> None:
        """Pause the motion, as the workflow does on the operator's pause or a stale perception."""
        self.paused_from, self.state, self.pause_reason = self.state, "paused", reason

    def _on_estop(self, e: m.EStop) -> None:
        with self.lock:
            if e.engaged:
                self.estop, self.state = True, "estopped"
                text = f"e-stop: {e.reason or 'operator e-stop'}; motion disabled until reset"
                self.last_stop = f"estop: {text}"
                self.new_stop = m.SupervisorStop(code="estop", message=text, latched=True)

    def _advance(self, dt: float) -> float:
        """Move the stand-in needle; returns its speed (m/s)."""
        if self.estop:
            return 0.0
        if self.state == "navigate" and self.goal is not None:
            d = self.goal - self.tip
            dist = float(np.hypot(*d))
            if dist > 0.5:
                step = min(dist, 60.0 * dt)
                self.tip = self.tip + d / dist * step
                return step * UM_PER_PX * 1e-6 / dt
            if self.height_um > 30.0:
                step = min(self.height_um - 30.0, 120.0 * dt)
                self.height_um -= step
                return step * 1e-6 / dt
            self.state = "wait_bscan_goal"
        if self.state == "insert":
            step = min(self.insert_total_um - self.inserted_um, 80.0 * dt)
            self.inserted_um += step
            if self.insert_total_um - self.inserted_um < 0.5:
                self.state = "done"
            return step * 1e-6 / dt
        return 0.0

    # ------------------------------------------------------------------ drawing

    def _microscope_background(self) -> np.ndarray:
        img = np.zeros((H, W, 3), np.uint8)
        yy, xx = np.mgrid[0:H, 0:W]
        r = np.hypot(xx - W / 2, yy - H / 2)
        fundus = np.clip(1.0 - (r / 300.0) ** 2, 0, 1)
        img[..., 2] = (40 + 150 * fundus).astype(np.uint8)
        img[..., 1] = (15 + 60 * fundus).astype(np.uint8)
        img[..., 0] = (10 + 25 * fundus).astype(np.uint8)
        cv2.circle(img, (470, 230), 38, (150, 200, 240), -1, cv2.LINE_AA)
        rng = np.random.default_rng(3)
        for _ in range(7):
            pts = [(470, 230)]
            ang = rng.uniform(0, 2 * math.pi)
            for _k in range(12):
                ang += rng.normal(0, 0.25)
                x, y = pts[-1]
                pts.append((int(x + 40 * math.cos(ang)), int(y + 40 * math.sin(ang))))
            cv2.polylines(img, [np.array(pts)], False, (30, 20, 110), 4, cv2.LINE_AA)
        return cv2.GaussianBlur(img, (5, 5), 0)

    def _axis_px(self) -> tuple[np.ndarray, np.ndarray]:
        base = self.tip + np.array([170.0, -120.0])
        return self.tip.copy(), base

    def _bscan_tip(self) -> tuple[float, float]:
        c = 300.0
        r = float(_ilm_row(np.array([c]))[0]) - self.height_um * 1e-6 / DEPTH_M
        if self.state in ("insert", "done"):
            u = np.array([0.8, 0.6])
            c += self.inserted_um * 1e-6 * u[0] / ALINE_M
            r += self.inserted_um * 1e-6 * u[1] / DEPTH_M
        return c, r

    def _microscope_jpeg(self) -> bytes:
        img = self._bg.copy()
        tip, base = self._axis_px()
        cv2.line(
            img,
            tuple(int(v) for v in base + (base - tip) * 2),
            tuple(int(v) for v in tip),
            (185, 190, 195),
            7,
            cv2.LINE_AA,
        )
        cv2.line(
            img,
            tuple(int(v) for v in base + (base - tip) * 2),
            tuple(int(v) for v in tip),
            (235, 240, 245),
            2,
            cv2.LINE_AA,
        )
        return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()

    def _bscan_jpeg(self, k: int) -> bytes:
        cols = np.arange(NA)
        ilm = _ilm_row(cols)
        rows = np.arange(ND)[:, None]
        depth = rows - ilm[None, :]
        tissue = np.where(depth > 0, 0.55 * np.exp(-depth / 400.0) + 0.25 * (np.abs(depth - 60) < 12), 0.0)
        tissue = (
            tissue
            + np.where(np.abs(depth - 175) < 10, 0.9, 0.0)
            + np.where(depth > 185, 0.35 * np.exp(-(depth - 185) / 90.0), 0)
        )
        img = np.clip(tissue * (1 + 0.35 * self._speckle[k % 3]) * 230 + 10 * self._speckle[(k + 1) % 3] + 12, 0, 255)
        img = img.astype(np.uint8)
        c, r = self._bscan_tip()
        u = np.array([0.8, 0.6])
        base = np.array([c, r]) - u * np.array([1 / ALINE_M, 1 / DEPTH_M]) * 600e-6
        cv2.line(img, (int(base[0]), int(base[1])), (int(c), int(r)), 250, 9, cv2.LINE_AA)
        small = cv2.resize(img, (NA, ND // 2), interpolation=cv2.INTER_AREA)
        return cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()

    # ------------------------------------------------------------------ loop

    def start(self) -> FakeRig:
        b = self.buses
        b["trials"].publish(
            tp.TRIAL_RECORD,
            m.TrialRecord(
                trial_id="trial-001",
                eye="eye1",
                success=True,
                metrics={
                    "navigation_error_m": 21e-6,
                    "insertion_error_m": 24e-6,
                    "rcm_error_m": 5e-6,
                    "duration_s": 52.4,
                },
            ),
        )
        self._thread.start()
        return self

    def _loop(self) -> None:
        b = self.buses
        period = 1.0 / self.rate_hz
        k = 0
        last = time.monotonic()
        perception_header: m.Header | None = None
        while not self.stop.is_set():
            now_m = time.monotonic()
            dt, last = now_m - last, now_m
            t = time.time()
            with self.lock:
                speed = self._advance(dt)
                tip, base = self._axis_px()
                state, goal, bgoal, estop = self.state, self.goal, self.bscan_goal, self.estop
                bt = self._bscan_tip()
                height = self.height_um
                waiting = self.waiting_for()
                remaining = self.insert_total_um - self.inserted_um if state == "insert" else None
                last_stop = self.last_stop
                new_stop, self.new_stop = self.new_stop, None
            cam_t = t - 0.030  # as if captured 30 ms ago and detected since
            b["camera"].publish(
                tp.CAMERA_PREVIEW, m.JpegImage(view="microscope", jpeg=self._microscope_jpeg(), width=W, height=H)
            )
            det = m.ToolDetection(
                tip_px=tip,
                base_px=base,
                confidence=0.97,
                visible=True,
                frame_seq=k,
                image_width=W,
                image_height=H,
                model_version="fake-microscope",
            )
            det.header.capture_time = cam_t
            det.header.stamp("camera:captured", cam_t)
            det.header.stamp("inference:tool:done", t - 0.018)
            b["inference"].publish(tp.TOOL_DETECTION, det)
            axis = (base - tip) / np.hypot(*(base - tip))
            geo = m.ScanGeometry(
                x0_px=tip + axis * 60.0,
                dx_px=-axis * 130.0,
                n_alines=NA,
                n_depth=ND,
                aline_spacing_m=ALINE_M,
                depth_spacing_m=DEPTH_M,
                tracking=True,
            )
            if (
                k % 3 == 0 and not self.stale_bscan
            ):  # geometry-only B-scans for the scan line (the gateway never shows their pixels)
                bs = m.BScan(image=np.zeros((ND, NA), np.uint8), geometry=geo)
                bs.header.capture_time = t - 0.008
                bs.header.stamps = list(det.header.stamps)
                bs.header.stamp("oct:scan_from_detection", t - 0.014)
                bs.header.stamp("oct:acquired", t - 0.002)
                sent = b["oct"].publish(tp.BSCAN, bs)
                cols = np.arange(NA, dtype=np.float32)
                ilm = _ilm_row(cols).astype(np.float32)
                p = m.BScanPerception(
                    tip_px=np.array(bt),
                    base_px=np.array(bt) - np.array([0.8 / ALINE_M, 0.6 / DEPTH_M]) * 400e-6,
                    tool_confidence=0.93,
                    tool_visible=True,
                    ilm_row=ilm,
                    rpe_row=ilm + 175.0,
                    layer_valid=np.full(NA, not self.no_layers),
                    geometry=geo,
                    bscan_seq=sent.header.seq,
                    model_version="fake-bscan",
                )
                p.header = sent.header.derived("", 0)
                p.header.stamp("inference:bscan:done", time.time())
                perception_header = b["inference"].publish(tp.BSCAN_PERCEPTION, p).header
            b["oct"].publish(
                tp.BSCAN_PREVIEW, m.JpegImage(view="bscan", jpeg=self._bscan_jpeg(k), width=NA, height=ND // 2)
            )
            q = np.array(
                [
                    (tip[0] - W / 2) * UM_PER_PX * 1e-6,
                    (tip[1] - H / 2) * UM_PER_PX * 1e-6,
                    height * 1e-6,
                    0.0,
                    math.radians(45.0),
                ]
            )
            b["robot"].publish(
                tp.ROBOT_STATE,
                m.RobotState(
                    q=q,
                    tip_m=q[:3].copy(),
                    twist=np.array([speed, 0, 0, 0, 0, 0]),
                    operating_state="FAULT" if estop else ("PAUSED" if state in ("paused", "aborted") else "ENABLED"),
                    mode="move" if speed > 0 else "hold",
                    rcm_error_m=4.2e-6 + 1e-6 * math.sin(t),
                    estop=estop,
                ),
            )
            if new_stop is not None:
                b["robot"].publish(tp.SUPERVISOR_STOP, new_stop)
            if speed > 0 and perception_header is not None:
                cmd = m.RobotCommand(qd=np.zeros(5), mode="move", bscan_seq=int(perception_header.seq))
                cmd.header = perception_header.derived("", 0)
                b["robot"].publish(tp.ROBOT_COMMAND, cmd)
            if k % 3 == 0:
                b["robot"].publish(
                    tp.TASK_STATE,
                    m.TaskState(
                        state=state,
                        waiting_for=waiting,
                        message="",
                        last_stop=last_stop,
                        microscope_goal_px=goal if goal is not None else np.full(2, np.nan),
                        bscan_goal_px=bgoal if bgoal is not None else np.full(2, np.nan),
                        tip_to_ilm_m=height * 1e-6 if state not in ("insert", "done") else -1e-6,
                        tip_to_goal_m=remaining * 1e-6 if remaining is not None else math.nan,
                        trial_id="trial-002",
                        durations_s={"navigation": round(time.time() - self.t0, 1)},
                    ),
                )
            if k % 30 == 0:
                b["oct"].publish(
                    tp.CALIBRATION,
                    m.Calibration(status="ok", rms_residual_px=0.62, max_residual_px=1.4, n_points=49, rig_id="rig0"),
                )
            k += 1
            self.stop.wait(max(0.0, period - (time.monotonic() - now_m)))

    def close(self) -> None:
        self.stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)
        for bus in self.buses.values():
            bus.close()
