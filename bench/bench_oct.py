"""OCT service benchmark: achieved B-scan rate and per-stage latency with the twin at default settings.

The OCT service runs as its own process (``python -m eyesurg.cli oct``, default settings: twin
camera and scanner, self-calibration on first start) on a loopback router.  This process stands
in for the robot service (a simulated robot publishing ``SIM_TRUTH``) and for perception
(``ToolDetection`` at 30 Hz from the twin's true tip and base pixels plus 0.3 px noise, published
``--inference-delay`` after the frame's capture time), and subscribes to the B-scans.

Figures: B-scans/s received here, camera frames/s, and from the header stamps of every B-scan:
acquisition time (first to last A-line), acquired -> published, published -> received
(transport), detection capture -> scan update at the OCT, detection capture -> B-scan acquired,
and the fraction of B-scans that hold the true tip (twin labels).  Target: >= 100 B-scans/s
(the paper received 11/s at its GPU workstation).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.common import emit, pct  # noqa: E402
from eyesurg.launcher import free_port, spawn, stack_env, stop_all  # noqa: E402
from shared import messages as m  # noqa: E402
from shared import topics as tp  # noqa: E402
from shared.bus import ZenohBus, open_session, zenoh_config  # noqa: E402
from shared.devices import make_robot  # noqa: E402
from shared.twin.feed import truth_message  # noqa: E402
from shared.twin.rig import Rig  # noqa: E402
from shared.twin.truth import microscope_label, scan_coordinates  # noqa: E402


def _span(h: m.Header, a: str, b: str) -> float | None:
    ta, tb = h.stamp_time(a), h.stamp_time(b)
    return None if ta is None or tb is None else tb - ta


def tip_in_view(rig: Rig, truth, v0: np.ndarray, dv: np.ndarray, n: int) -> bool:
    """The twin's criterion: the tip within ``in_plane_tol_m`` of the scan plane and inside the image."""
    col, row, dist = scan_coordinates(rig, v0, dv, n, truth.tip_array)
    o = rig.cfg.oct
    return bool(dist <= o.in_plane_tol_m and -0.5 <= col <= n - 0.5 and 0 <= row <= o.n_depth - 1)


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="bench_oct")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--inference-delay", type=float, default=0.02, help="s from frame capture to detection publish")
    ap.add_argument("--startup-timeout", type=float, default=90.0)
    ap.add_argument(
        "--no-camera",
        action="store_true",
        help="camera hosted elsewhere (the paper's wiring): the OCT service runs only the scanner",
    )
    return ap.parse_args(argv)


def _bscan_recorder(records: list[dict], measuring: threading.Event) -> Callable[[m.BScan], None]:
    """A B-scan callback: while ``measuring``, each B-scan's stage spans and scan go to ``records``."""

    def on_bscan(b: m.BScan) -> None:
        if not measuring.is_set():
            return
        h, g = b.header, b.geometry
        rec = {
            "recv": time.time(),
            "tracking": g.tracking,
            "stale": g.stale,
            "acq": g.end_time - g.start_time,
            "acq_to_pub": _span(h, "oct:acquired", "oct:bscan:pub"),
            "transport": _span(h, "oct:bscan:pub", "bench:bscan:recv"),
            "capture_to_scan_update": _span(h, "oct:detection_capture", "oct:scan_from_detection"),
            "capture_to_acquired": _span(h, "oct:detection_capture", "oct:acquired"),
            "acquired_to_recv": _span(h, "oct:acquired", "bench:bscan:recv"),
        }
        rec["scan"] = (0.5 * (g.start_time + g.end_time), np.array(g.v0), np.array(g.dv), g.n_alines)
        records.append(rec)

    return on_bscan


def _robot_loop(bus: ZenohBus, robot, lock: threading.Lock, stop: threading.Event) -> None:
    """The robot service's stand-in: truth at 100 Hz."""
    pub = bus.publisher(tp.SIM_TRUTH)
    while not stop.wait(0.01):
        with lock:
            tr = robot.truth_now()
        pub.put(truth_message(tr))


def _perception_loop(
    bus: ZenohBus,
    rig: Rig,
    robot,
    lock: threading.Lock,
    stop: threading.Event,
    rng: np.random.Generator,
    inference_delay: float,
) -> None:
    """The inference service's stand-in: detections at 30 Hz, ``inference_delay`` after capture."""
    pub = bus.publisher(tp.TOOL_DETECTION)
    seq = 0
    while not stop.is_set():
        t_cap = time.time()
        with lock:
            lab = microscope_label(rig, robot.truth_at(t_cap))
        seq += 1
        time.sleep(inference_delay)
        det = m.ToolDetection(
            tip_px=lab.tip_px + rng.normal(0, 0.3, 2),
            base_px=lab.base_px + rng.normal(0, 0.3, 2),
            confidence=0.95,
            visible=lab.visible,
            frame_seq=seq,
        )
        det.header.capture_time = t_cap
        pub.put(det)
        stop.wait(max(0.0, 1 / 30 - (time.time() - t_cap)))


def _wait_for_calibration(cal_sub, proc, timeout_s: float) -> float:
    """Seconds to the OCT service's first usable calibration (raises if none comes in ``timeout_s``)."""
    t0 = time.monotonic()
    status = None
    while time.monotonic() - t0 < timeout_s:
        c = cal_sub.recv(1.0)
        if c is not None:
            status = c.status
            if status == "ok":
                break
        if proc.poll() is not None:
            raise RuntimeError(f"oct service exited with {proc.returncode}")
    if status != "ok":
        raise RuntimeError(f"no usable calibration after {timeout_s} s (last status {status})")
    return time.monotonic() - t0


def _result(args: argparse.Namespace, recs: list[dict], span: float, n_frames: int, startup_s: float) -> dict:
    def col(k: str) -> list[float]:
        return [r[k] for r in recs if r.get(k) is not None]

    return {
        "settings": "defaults (twin camera 640x480 @ 30 Hz, 512 A-lines x 1024, 100 kHz A-line rate)"
        + ("; camera not on the OCT host" if args.no_camera else ""),
        "seconds": round(span, 2),
        "startup_to_calibrated_s": round(startup_s, 2),
        "bscans_per_s_received": len(recs) / span,
        "target_bscans_per_s": 100.0,
        "paper_bscans_per_s": 11.0,
        "camera_frames_per_s_received": n_frames / span,
        "tracking_fraction": float(np.mean([r["tracking"] for r in recs])) if recs else 0.0,
        "tip_in_view_fraction": float(np.mean([r["tip_in_view"] for r in recs])) if recs else 0.0,
        "latency_ms": {
            "acquisition": pct(col("acq"), 1e3),
            "acquired_to_published": pct(col("acq_to_pub"), 1e3),
            "published_to_received": pct(col("transport"), 1e3),
            "acquired_to_received": pct(col("acquired_to_recv"), 1e3),
            "detection_capture_to_scan_update": pct(col("capture_to_scan_update"), 1e3),
            "detection_capture_to_bscan_acquired": pct(col("capture_to_acquired"), 1e3),
        },
        "inference_delay_ms": args.inference_delay * 1e3,
    }


def main(argv: list[str] | None = None) -> int:
    args = _parse_args(argv)
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = open_session(zenoh_config("router", listen=[ep]))
    tmp = tempfile.mkdtemp(prefix="bench_oct_")
    env = stack_env(
        port,
        {
            "EYESURG_CALIBRATION__PATH": os.path.join(tmp, "galvo.json"),
            "EYESURG_LOG_LEVEL": "WARNING",
            "EYESURG_CAMERA_ENABLED": "false" if args.no_camera else "true",
        },
    )
    proc = spawn([sys.executable, "-m", "eyesurg.cli", "oct"], env)
    session = open_session(zenoh_config("peer", connect=[ep]))
    bus = ZenohBus(session, "bench", alive=False)
    rig = Rig(eye="eye1")
    robot = make_robot("sim", rig=rig, enabled=True)
    lock = threading.Lock()
    rng = np.random.default_rng(0)
    records: list[dict] = []
    frames = bus.subscribe(tp.CAMERA_FRAME, lambda _f: None)
    cal_sub = bus.subscribe(tp.CALIBRATION)
    measuring = threading.Event()
    bus.subscribe(tp.BSCAN, _bscan_recorder(records, measuring))
    stop = threading.Event()
    threads = [
        threading.Thread(target=_robot_loop, args=(bus, robot, lock, stop), daemon=True),
        threading.Thread(
            target=_perception_loop, args=(bus, rig, robot, lock, stop, rng, args.inference_delay), daemon=True
        ),
    ]
    for t in threads:
        t.start()
    result: dict = {}
    try:
        startup_s = _wait_for_calibration(cal_sub, proc, args.startup_timeout)
        time.sleep(1.0)
        n_frames0 = frames.rate.count
        measuring.set()
        t_start = time.time()
        time.sleep(args.seconds)
        measuring.clear()
        span = time.time() - t_start
        n_frames = frames.rate.count - n_frames0
        recs = list(records)
        tr = robot.truth_now()  # the needle stands still here
        for r in recs:
            _t, v0, dv, n = r.pop("scan")
            r["tip_in_view"] = tip_in_view(rig, tr, v0, dv, n)
        result = _result(args, recs, span, n_frames, startup_s)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=2)
        stop_all([proc])
        bus.close()
        session.close()
        router.close()
    emit("oct_no_camera" if args.no_camera else "oct", result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
