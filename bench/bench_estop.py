"""E-stop benchmark: ``POST /api/estop`` to the robot commanding zero joint velocity, idle and under floods.

A real gateway and a real robot service (the twin's robot; a solver time limit of
``SOLVE_TIME_LIMIT_S``, so that a loaded machine keeps it moving) run as processes on a loopback Zenoh
router, as ``eyesurg up`` starts them; a stand-in for the operator's browser keeps the state
WebSocket open.  Each sample puts the robot in motion (confirm the sclera entry, then ``retract``:
the needle moves out along its axis), waits for a non-zero joint velocity command, then POSTs the
e-stop and times it until this process receives the robot's first all-zero ``ROBOT_COMMAND``.
Stamps on the way split the path: the gateway publishing the e-stop (``gateway:estop:pub``, seen
on the e-stop topic) and the robot publishing the zero command (``robot:command:pub``).  Every
process is on this host, so all stamps share one clock.

Conditions, each flood from a child process for as long as its samples take:

* ``idle``;
* ``garbage``: random bytes, 5,000 messages per 2 s, on every topic the gateway and the robot
  subscribe to (the e-stop's own included), each with its topic's QoS;
* ``huge``: valid msgpack just under each topic's payload limit, with a header source string and a
  stamp list far over their bounds (refused by the decoder), at the same rate;
* ``http``: 16 connections hammering ``GET /api/state`` and POSTing oversized bodies (declared and
  streamed);
* ``trials``: trial records at their bounds (256 metrics with 256-character names), which the
  gateway keeps and shows, 20 per second.

``python bench/bench_estop.py [--samples N]``; results in ``bench/results/estop.json`` and ``estop.md``.
Target: p99 at most ``TARGET_P99_MS`` under every flood (reported, never asserted).
"""

from __future__ import annotations

import argparse
import http.client
import json
import logging
import os
import random
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.common import RESULTS, emit, pct  # noqa: E402
from eyesurg.launcher import free_port, spawn, stack_env, stop_all  # noqa: E402
from shared import messages as m  # noqa: E402
from shared import topics as tp  # noqa: E402
from shared.bus import PAYLOAD_LIMITS, QOS, ZenohBus, open_session, zenoh_config  # noqa: E402

TARGET_P99_MS = 50.0
CONDITIONS = ("idle", "garbage", "huge", "http", "trials")
FLOOD_RATE_HZ = 2500.0  # 5,000 messages in 2 s
#: What the gateway and the robot subscribe to (the robot: detections, perceptions, operator, e-stop).
FLOOD_TOPICS = (
    tp.CAMERA_PREVIEW,
    tp.BSCAN_PREVIEW,
    tp.TOOL_DETECTION,
    tp.BSCAN_PERCEPTION,
    tp.ROBOT_STATE,
    tp.ROBOT_COMMAND,
    tp.TASK_STATE,
    tp.SUPERVISOR_STOP,
    tp.CALIBRATION,
    tp.TRIAL_RECORD,
    tp.OPERATOR,
    tp.ESTOP,
)
HUGE_BYTES = 60_000  # each huge message: at most this, and under its topic's limit
STOP = threading.Event()  # a flood child: set on SIGTERM
#: Floods run at the niceness of the rig's non-robot services (``eyesurg.hosts.NICENESS``): a flood from a
#: misbehaving service or another host must not also win this host's CPU from the gateway and the robot.
FLOOD_NICE = 10
#: The robot's solver time limit here (its default: 80 % of a 20 ms cycle): on a loaded small machine the
#: default fails the solver, the supervisor stops the motion, and there is nothing left to e-stop.
SOLVE_TIME_LIMIT_S = 0.06


# --------------------------------------------------------------------------------------------
# Floods (child processes)
# --------------------------------------------------------------------------------------------


def _publishers(session: Any, bus: ZenohBus) -> list[tuple[tp.Topic, Any]]:
    import zenoh

    pubs = []
    for t in FLOOD_TOPICS:
        q = QOS[t.qos]
        cc = zenoh.CongestionControl.BLOCK if q.congestion == "block" else zenoh.CongestionControl.DROP
        pubs.append(
            (
                t,
                session.declare_publisher(
                    bus.key(t), congestion_control=cc, priority=getattr(zenoh.Priority, q.priority), express=q.express
                ),
            )
        )
    return pubs


def _huge_payload(t: tp.Topic, rng: random.Random) -> bytes:
    """A message of ``t``'s kind that msgpack reads but the decoder refuses: an over-long source or too many stamps."""
    import msgpack

    raw = msgpack.unpackb(m.encode(t.msg()), raw=False)
    size = min(HUGE_BYTES, int(PAYLOAD_LIMITS[t.id] * 0.9))
    if rng.random() < 0.5:
        raw["m"]["header"]["source"] = "s" * (size - 200)
    else:
        raw["m"]["header"]["stamps"] = [["x", 1.0]] * ((size - 200) // 12)
    return msgpack.packb(raw, use_bin_type=True)


def _paced(seconds: float, rate_hz: float, send: Any) -> int:
    """Call ``send(i)`` at ``rate_hz`` for ``seconds`` (as fast as possible when it cannot keep up)."""
    t0 = time.perf_counter()
    i = 0
    while not STOP.is_set() and time.perf_counter() - t0 < seconds:
        send(i)
        i += 1
        ahead = t0 + i / rate_hz - time.perf_counter()
        if ahead > 0.001:
            time.sleep(ahead)
    return i


def flood_bus(endpoint: str, kind: str, seconds: float) -> int:
    session = open_session(zenoh_config("peer", connect=[endpoint]))
    bus = ZenohBus(session, "flood", alive=False)
    pubs = _publishers(session, bus)
    rng = random.Random(7)
    time.sleep(0.5)  # routes to the subscribers
    if kind == "garbage":
        blobs = [rng.randbytes(rng.randint(1, 2000)) for _ in range(256)]
        send = lambda i: pubs[i % len(pubs)][1].put(blobs[i % len(blobs)])
    elif kind == "huge":
        blobs = [_huge_payload(t, rng) for t, _ in pubs for _ in range(2)]
        send = lambda i: pubs[(i // 2) % len(pubs)][1].put(blobs[i % len(blobs)])
    else:  # trials: valid records at their bounds
        metrics = {f"metric_{k:03d}_" + "m" * 240: float(k) for k in range(m.MAX_ITEMS)}
        pub = bus.publisher(tp.TRIAL_RECORD)
        rec = lambda i: m.TrialRecord(
            trial_id=f"flood-{i}", eye="eye1", success=False, failure="f" * 2000, metrics=metrics
        )
        send = lambda i: pub.put(rec(i))
    n = _paced(seconds, 20.0 if kind == "trials" else FLOOD_RATE_HZ, send)
    session.close()
    return n


def flood_http(port: int, seconds: float, connections: int = 16) -> int:
    deadline = time.monotonic() + seconds
    counts = [0] * connections
    big = b"x" * (1 << 20)

    def worker(k: int) -> None:
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        while not STOP.is_set() and time.monotonic() < deadline:
            try:
                if k % 2 == 0:
                    conn.request("GET", "/api/state")
                elif k % 4 == 1:
                    conn.request("POST", "/api/goal", body=big, headers={"Content-Type": "application/json"})
                else:  # streamed, no Content-Length: refused once past the limit
                    conn.request(
                        "POST",
                        "/api/estop",
                        body=iter([big[:16384]] * 64),
                        headers={"Content-Type": "application/json"},
                        encode_chunked=True,
                    )
                conn.getresponse().read()
                counts[k] += 1
            except (OSError, http.client.HTTPException):
                conn.close()
                conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)

    threads = [threading.Thread(target=worker, args=(k,), daemon=True) for k in range(connections)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(seconds + 15)
    return sum(counts)


def ui_standin(port: int, seconds: float) -> int:
    """The operator's browser: the state WebSocket, read as it comes."""
    from websockets.sync.client import connect

    n = 0
    deadline = time.monotonic() + seconds
    with connect(f"ws://127.0.0.1:{port}/ws/state", origin=f"http://127.0.0.1:{port}", max_size=None) as ws:
        while not STOP.is_set() and time.monotonic() < deadline:
            ws.recv(timeout=5)
            n += 1
    return n


# --------------------------------------------------------------------------------------------
# The measurement
# --------------------------------------------------------------------------------------------


class Observer:
    """This process on the bus: the robot's commands and task state, the e-stops on the wire."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session(zenoh_config("peer", connect=[endpoint]))
        self.bus = ZenohBus(self.session, "bench", alive=False)
        self.lock = threading.Lock()
        # (received here, robot received the e-stop (when it carries one), robot published, max |qd|)
        self.commands: list[tuple[float, float, float, float]] = []
        self.estops: list[float] = []  # gateway:estop:pub stamps
        self.task: m.TaskState | None = None
        self.bus.subscribe(tp.ROBOT_COMMAND, self._on_command)
        self.bus.subscribe(tp.ESTOP, self._on_estop)
        self.bus.subscribe(tp.TASK_STATE, self._on_task)

    def _on_command(self, c: m.RobotCommand) -> None:
        t_recv = c.header.stamp_time("bench:command:recv") or time.time()
        t_pub = c.header.stamp_time("robot:command:pub") or float("nan")
        t_estop = c.header.stamp_time("robot:estop:recv") or float("nan")
        with self.lock:
            self.commands.append((t_recv, t_estop, t_pub, float(np.max(np.abs(c.qd)))))
            del self.commands[:-2000]

    def _on_estop(self, e: m.EStop) -> None:
        t = e.header.stamp_time("gateway:estop:pub")
        if t is not None:
            with self.lock:
                self.estops.append(t)

    def _on_task(self, t: m.TaskState) -> None:
        self.task = t

    def state(self) -> str:
        return self.task.state if self.task is not None else ""

    def first_command(self, after: float, moving: bool, timeout: float) -> tuple[float, float, float] | None:
        """(received here, e-stop received by the robot, published) of the first command received after ``after``
        that moves (or is all zero)."""
        deadline = time.time() + timeout
        while time.time() < deadline:
            with self.lock:
                for t_recv, t_estop, t_pub, qd in self.commands:
                    if t_recv > after and ((qd > 1e-9) if moving else (qd == 0.0)):
                        return t_recv, t_estop, t_pub
            time.sleep(0.001)
        return None

    def estop_after(self, t0: float) -> float | None:
        with self.lock:
            later = [t for t in self.estops if t >= t0]
        return min(later) if later else None

    def close(self) -> None:
        self.session.close()


class Gateway:
    def __init__(self, port: int) -> None:
        self.port = port
        self.conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)

    def post(self, path: str, body: dict[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
        data = json.dumps(body or {}).encode()
        for attempt in range(2):
            try:
                self.conn.request("POST", path, body=data, headers={"Content-Type": "application/json"})
                r = self.conn.getresponse()
                return r.status, json.loads(r.read() or b"{}")
            except (OSError, http.client.HTTPException):
                self.conn.close()
                self.conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=10)
                if attempt:
                    raise
        raise AssertionError("unreachable")


def _set_moving(gw: Gateway, obs: Observer, timeout: float = 10.0) -> str:
    """Get the robot retracting (from whatever state the last sample left) and moving: "" once it moves, else
    what stood in the way."""
    deadline = time.time() + timeout
    why = "no task state"
    while time.time() < deadline:
        st = obs.state()
        if st:
            why = f"{st}: {obs.task.message if obs.task else ''}"
        reply: tuple[int, dict[str, Any]] | None = None
        if st == "estopped":
            reply = gw.post("/api/command/reset")
        elif st == "wait_entry":
            reply = gw.post("/api/command/confirm_entry")
        elif st == "done":
            reply = gw.post("/api/command/new_trial")
        elif st == "paused":  # a supervisor stop (e.g. the solver starved of CPU): start over
            reply = gw.post("/api/command/abort")
        elif st == "retract":
            if obs.first_command(time.time(), True, 1.0) is not None:
                return ""
            why = "retracting without a moving command"
        elif st:
            t = time.time()
            reply = gw.post("/api/command/retract")
            if reply[0] == 200 and obs.first_command(t, True, 1.5) is not None:
                return ""
        if reply is not None and reply[0] != 200:
            why = f"{st}: {reply[1].get('message', reply[0])}"
        time.sleep(0.05)
    return why


def sample(gw: Gateway, obs: Observer, rng: random.Random, failures: list[str]) -> dict[str, float] | None:
    why = _set_moving(gw, obs)
    if why:
        failures.append(f"not moving: {why}")
        return None
    time.sleep(rng.uniform(0.0, 0.03))  # anywhere in the robot's control cycle
    t0 = time.time()
    status, _ = gw.post("/api/estop", {"reason": "bench"})
    t_http = time.time()
    zero = obs.first_command(t0, False, 5.0)
    if status != 200 or zero is None:
        failures.append(f"e-stop HTTP {status}, zero command {'seen' if zero else 'not seen in 5 s'}")
        return None
    t_pub = obs.estop_after(t0)
    return {
        "total_ms": (zero[0] - t0) * 1e3,
        "http_response_ms": (t_http - t0) * 1e3,
        "to_gateway_publish_ms": (t_pub - t0) * 1e3 if t_pub is not None else float("nan"),
        "to_robot_receive_ms": (zero[1] - t0) * 1e3,
        "to_robot_zero_command_ms": (zero[2] - t0) * 1e3,
    }


def _flood(kind: str, endpoint: str, http_port: int, seconds: float) -> subprocess.Popen | None:
    if kind == "idle":
        return None
    args = [sys.executable, __file__, "--flood", kind, "--endpoint", endpoint, "--http-port", str(http_port)]
    return subprocess.Popen(
        [*args, "--seconds", str(seconds)], stdout=subprocess.PIPE, text=True, preexec_fn=lambda: os.nice(FLOOD_NICE)
    )


def run_condition(kind: str, n: int, gw: Gateway, obs: Observer, endpoint: str) -> dict[str, Any]:
    flood = _flood(kind, endpoint, gw.port, seconds=600.0)
    rng = random.Random(hash(kind) & 0xFFFF)
    rows: list[dict[str, float]] = []
    failures: list[str] = []
    try:
        time.sleep(1.5 if flood is not None else 0.2)  # the flood under way
        while len(rows) < n and len(failures) < max(3, n // 3):
            r = sample(gw, obs, rng, failures)
            if r is not None:
                rows.append(r)
    finally:
        sent = _stop_flood(flood)
    total = pct([r["total_ms"] for r in rows])
    return {
        "condition": kind,
        "e_stop_to_zero_command_ms": total,
        "http_response_ms": pct([r["http_response_ms"] for r in rows]),
        "post_to_gateway_publish_ms": _finite_pct(rows, "to_gateway_publish_ms"),
        "post_to_robot_receive_ms": _finite_pct(rows, "to_robot_receive_ms"),
        "post_to_robot_publish_ms": pct([r["to_robot_zero_command_ms"] for r in rows]),
        "max_ms": max((r["total_ms"] for r in rows), default=float("nan")),
        "failed_samples": len(failures),
        "failures": sorted(set(failures))[:5],
        "flood": sent,
        "meets_target": bool(total.get("p99", float("inf")) <= TARGET_P99_MS),
    }


def _finite_pct(rows: list[dict[str, float]], key: str) -> dict[str, float]:
    return pct([r[key] for r in rows if np.isfinite(r[key])])


def _stop_flood(proc: subprocess.Popen | None) -> dict[str, Any]:
    if proc is None:
        return {}
    proc.terminate()
    try:
        out, _ = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    try:
        return json.loads(out.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {"error": f"flood exited {proc.returncode} without a count"}


def _wait_ready(port: int, obs: Observer, procs: list[subprocess.Popen], timeout: float = 90.0) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        dead = [p.args for p in procs if p.poll() is not None]
        if dead:
            raise RuntimeError(f"exited before the bench started: {dead}")
        try:
            c = http.client.HTTPConnection("127.0.0.1", port, timeout=2)
            c.request("GET", "/healthz")
            if c.getresponse().status == 200 and obs.state():
                return
        except OSError:
            pass
        time.sleep(0.3)
    raise RuntimeError("gateway or robot not up in time")


def _markdown(result: dict[str, Any]) -> str:
    mach = result["machine"]
    lines = [
        "# E-stop latency",
        "",
        f"`POST /api/estop` to the robot's first all-zero joint velocity command received on the bus; real gateway "
        f"and robot (twin) processes on loopback Zenoh. Machine: {mach['cpu']}, {mach['cores']} cores. "
        f"Target p99 <= {TARGET_P99_MS:.0f} ms. Load average (1 min) before/after: "
        f"{result['load_average_1m']['before']} / {result['load_average_1m']['after']}.",
        "",
        "| condition | n | p50 ms | p99 ms | max ms | POST to: gateway publish | robot receive | robot publish "
        "(p50 / p99 ms) | target | flood |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in result["conditions"]:
        t, g, r = c["e_stop_to_zero_command_ms"], c["post_to_gateway_publish_ms"], c["post_to_robot_publish_ms"]
        rr = c["post_to_robot_receive_ms"]
        flood = ", ".join(f"{k} {v:.0f}" if isinstance(v, float) else f"{k} {v}" for k, v in c["flood"].items()) or "-"
        lines.append(
            f"| {c['condition']} | {t.get('n', 0)} | {t.get('p50', float('nan')):.1f} | {t.get('p99', float('nan')):.1f} "
            f"| {c['max_ms']:.1f} | {g.get('p50', float('nan')):.1f} / {g.get('p99', float('nan')):.1f} "
            f"| {rr.get('p50', float('nan')):.1f} / {rr.get('p99', float('nan')):.1f} "
            f"| {r.get('p50', float('nan')):.1f} / {r.get('p99', float('nan')):.1f} "
            f"| {'met' if c['meets_target'] else 'MISSED'} | {flood} |"
        )
    return "\n".join(lines) + "\n"


def _start_stack(port: int, http_port: int, logs: Path) -> list[subprocess.Popen]:
    endpoint = f"tcp/127.0.0.1:{port}"
    env = stack_env(port, {"EYESURG_LOG_LEVEL": "WARNING"})
    robot_env = {**env, "EYESURG_LOGIC__MPC__SOLVE_TIME_LIMIT_S": str(SOLVE_TIME_LIMIT_S)}
    py = sys.executable
    procs = [spawn([py, "-m", "eyesurg.cli", "router", "--listen", endpoint], env, logs, name="router")]
    time.sleep(1.0)
    procs.append(spawn([py, "-m", "eyesurg.cli", "robot"], robot_env, logs, name="robot"))
    procs.append(
        spawn([py, "-m", "eyesurg.cli", "gateway"], {**env, "EYESURG_HTTP_PORT": str(http_port)}, logs, name="gateway")
    )
    return procs


def bench(samples: int) -> dict[str, Any]:
    port, http_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    logs = Path(tempfile.mkdtemp(prefix="bench-estop-"))
    load_before = os.getloadavg()[0]
    procs = _start_stack(port, http_port, logs)
    obs = None
    ui = None
    try:
        obs = Observer(endpoint)
        _wait_ready(http_port, obs, procs)
        ui = subprocess.Popen([sys.executable, __file__, "--ui", "--http-port", str(http_port), "--seconds", "3600"])
        gw = Gateway(http_port)
        conditions = [run_condition(kind, samples, gw, obs, endpoint) for kind in CONDITIONS]
    finally:
        if ui is not None:
            ui.terminate()
            ui.wait(10)
        if obs is not None:
            obs.close()
        stop_all(list(reversed(procs)))
    return {
        "what": "POST /api/estop -> first all-zero ROBOT_COMMAND received by a bus subscriber (real gateway and robot processes)",
        "target_p99_ms": TARGET_P99_MS,
        "samples_per_condition": samples,
        "flood_rate_hz": FLOOD_RATE_HZ,
        "conditions": conditions,
        "load_average_1m": {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)},
        "logs": str(logs),
    }


# --------------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------------


def _child(args: argparse.Namespace) -> int:
    import signal

    signal.signal(signal.SIGTERM, lambda *_: STOP.set())
    t0 = time.monotonic()
    if args.ui:
        n = ui_standin(args.http_port, args.seconds)
    elif args.flood == "http":
        n = flood_http(args.http_port, args.seconds)
    else:
        n = flood_bus(args.endpoint, args.flood, args.seconds)
    dt = time.monotonic() - t0
    print(json.dumps({"sent": n, "seconds": round(dt, 1), "per_s": round(n / dt, 1) if dt > 0 else 0.0}), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python bench/bench_estop.py")
    ap.add_argument("--samples", type=int, default=int(os.environ.get("EYESURG_BENCH_ESTOP_SAMPLES", "30")))
    ap.add_argument("--flood", choices=CONDITIONS[1:], help=argparse.SUPPRESS)
    ap.add_argument("--ui", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", default="", help=argparse.SUPPRESS)
    ap.add_argument("--http-port", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=0.0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)  # bad messages on the bus are this bench's business: no warnings
    if args.flood or args.ui:
        return _child(args)
    result = emit("estop", bench(args.samples))
    (RESULTS / "estop.md").write_text(_markdown(result))
    print((RESULTS / "estop.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
