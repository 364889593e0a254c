"""Closed-loop benchmark: the live stack on the twin, one autonomous trial, rates and end-to-end latency.

Starts the router and the robot, OCT and inference services as processes on loopback Zenoh
(optionally with the paper's 11 Hz B-scan link, ``--profile paper-11hz``), runs one trial with the
operator script, and reports from the messages' own header stamps:

* B-scan acquisition (``oct:acquired``) -> the robot command that used it (``robot:command``);
* camera capture (``camera:captured``) -> the scan update that used it (``oct:scan_from_detection``);
* the B-scan rate along the chain: published by the OCT, delivered to inference, processed, used by
  control (distinct ``bscan_seq`` in robot commands), from the services' status reports.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.common import emit, pct  # noqa: E402
from eyesurg.launcher import free_port, spawn, stack_env, stop_all, twin_env  # noqa: E402
from shared import messages as m  # noqa: E402
from shared import topics as tp  # noqa: E402
from shared.bus import ZenohBus, alive_services, collect_status, open_session, zenoh_config  # noqa: E402


def run(
    profile: str | None,
    seconds: float,
    twin_bscan_hz: float | None = None,
    window_rows: int | None = None,
    inference_env: dict[str, str] | None = None,
) -> dict:
    port = free_port()
    extra = {"EYESURG_LOG_LEVEL": "WARNING", **twin_env(twin_bscan_hz)}
    if profile:
        extra["EYESURG_ZENOH__CONFIG_FILE"] = str(ROOT / "deploy" / "profiles" / f"{profile}.json5")
    if window_rows is not None:
        extra["EYESURG_BSCAN_WINDOW_ROWS"] = str(window_rows)
    extra.update(inference_env or {})
    env = stack_env(port, extra)
    logs = ROOT / "bench" / "results" / "logs"
    procs = [
        spawn([sys.executable, "-m", "eyesurg.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"], env, logs, "router")
    ]
    time.sleep(0.5)
    for s in ("robot", "oct", "camera", "inference"):
        procs.append(spawn([sys.executable, "-m", "eyesurg.cli", s], env, logs, s))
    session = open_session(zenoh_config("peer", [f"tcp/127.0.0.1:{port}"]))
    try:
        out = measure(session)
    finally:
        session.close()
        stop_all(procs)
    return {
        "profile": profile or "full-rate",
        **out,
        "inference": {**out["inference"], "settings": inference_env or {}},
        "bscan_window_rows": 512 if window_rows is None else window_rows,
        "twin_oct_options": extra.get("EYESURG_SCANNER__OPTIONS", "{}"),
    }


def measure(session: object, seed: int = 0, ready_s: float = 180.0) -> dict:
    """One autonomous trial (eye1, operator ``seed``) on the stack ``session`` reaches, and what its messages'
    stamps and the services' status reports say about rates and latency."""
    from eyesurg.runtime.live import LiveRig
    from eyesurg.trials.harness import TrialProcedure

    e2e: list[float] = []
    cam_scan: list[float] = []
    used: set[int] = set()
    lock = threading.Lock()

    def on_cmd(c: m.RobotCommand) -> None:
        acq = c.header.stamp_time("oct:acquired")
        cmd = c.header.stamp_time("robot:command")
        with lock:
            if acq is not None and cmd is not None and c.bscan_seq not in used:
                used.add(c.bscan_seq)
                e2e.append(cmd - acq)

    def on_bscan_perc(p: m.BScanPerception) -> None:
        cap = p.header.stamp_time("camera:captured")
        upd = p.header.stamp_time("oct:scan_from_detection")
        if cap is not None and upd is not None:
            with lock:
                cam_scan.append(upd - cap)

    deadline = time.time() + ready_s
    while time.time() < deadline and not {"robot", "oct", "camera", "inference"} <= set(alive_services(session)):
        time.sleep(0.5)
    bus = ZenohBus(session, "bench", alive=False)
    bus.subscribe(tp.ROBOT_COMMAND, on_cmd, latest_only=False)
    bus.subscribe(tp.BSCAN_PERCEPTION, on_bscan_perc, latest_only=False)
    rig = LiveRig(session, "eye1")
    t0 = time.time()
    outcome = TrialProcedure(rig, seed).run()
    trial_s = time.time() - t0
    status = collect_status(session, 3.0)
    oct_s, inf_s, rob_s = status.get("oct"), status.get("inference"), status.get("robot")
    cam_s = status.get("camera")
    chain = {
        "acquired_hz": oct_s.pub_hz.get(tp.BSCAN.id) if oct_s else None,
        "delivered_to_inference_hz": inf_s.sub_hz.get(tp.BSCAN.id) if inf_s else None,
        "processed_hz": inf_s.pub_hz.get(tp.BSCAN_PERCEPTION.id) if inf_s else None,
        "received_by_control_hz": rob_s.sub_hz.get(tp.BSCAN_PERCEPTION.id) if rob_s else None,
        "camera_hz": cam_s.pub_hz.get(tp.CAMERA_FRAME.id) if cam_s else None,
        "microscope_net_hz": inf_s.pub_hz.get(tp.TOOL_DETECTION.id) if inf_s else None,
        "control_hz": rob_s.pub_hz.get(tp.ROBOT_COMMAND.id) if rob_s else None,
    }
    with lock:
        used_rate = len(used) / trial_s if trial_s > 0 else 0.0
    rig.close()
    bus.close()
    info = inf_s.info if inf_s else {}
    return {
        "inference": {
            "path": info.get("backend"),
            "networks": info.get("networks"),
            "microscope_cropped_fraction": info.get("microscope.cropped_fraction"),
        },
        "robot_scheduling": rob_s.info.get("scheduling") if rob_s else None,
        "bscan_windowed_fraction": info.get("bscan.windowed_fraction"),
        "trial": {
            "success": outcome.success,
            "failure": outcome.failure,
            "metrics": outcome.metrics,
            "wall_s": trial_s,
        },
        "bscan_to_robot_command_ms": pct(e2e, 1e3),
        "camera_to_scan_update_ms": pct(cam_scan, 1e3),
        "bscans_used_by_control_hz": used_rate,
        "chain_hz": chain,
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--only", choices=("full", "paper-11hz"), default=None)
    ap.add_argument(
        "--twin-bscan-hz",
        type=float,
        default=None,
        help="cap the twin OCT (0: none; default as `eyesurg up`: capped on small machines)",
    )
    ap.add_argument(
        "--compare-window",
        action="store_true",
        help="also run the full-rate case with the B-scan nets on whole B-scans (no row window)",
    )
    ap.add_argument("--networks", choices=("auto", "paper", "student"), default=None, help="inference networks")
    ap.add_argument("--precision", default=None, help="inference path (auto, fp32, bf16, onnxruntime)")
    ap.add_argument("--crop", type=int, nargs=2, default=None, metavar=("ROWS", "COLS"), help="microscope crop")
    args = ap.parse_args()
    inf_env = {}
    if args.networks:
        inf_env["EYESURG_NETWORKS"] = args.networks
    if args.precision:
        inf_env["EYESURG_PRECISION"] = args.precision
    if args.crop:
        inf_env["EYESURG_MICROSCOPE_CROP"] = json.dumps(args.crop)
    cases = []
    for prof in (None, "paper-11hz") if args.only is None else ((None,) if args.only == "full" else ("paper-11hz",)):
        cases.append(run(prof, args.seconds, args.twin_bscan_hz, inference_env=inf_env))
    out: dict = {"cases": cases}
    if args.compare_window:
        whole = run(None, args.seconds, args.twin_bscan_hz, window_rows=0, inference_env=inf_env)
        out["whole_bscans"] = whole
        out["ratio_window_over_whole_processed_hz"] = (cases[0]["chain_hz"]["processed_hz"] or 0.0) / max(
            whole["chain_hz"]["processed_hz"] or 0.0, 1e-9
        )
    if len(cases) == 2:
        a, b = cases
        out["ratio_full_over_11hz_bscans_used"] = a["bscans_used_by_control_hz"] / max(
            b["bscans_used_by_control_hz"], 1e-9
        )
    emit("closed_loop", out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
