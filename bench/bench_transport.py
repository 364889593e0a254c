"""Transport benchmark: B-scan and camera-frame throughput and latency between two processes.

A publisher (this process) and a subscriber (a child process) meet at a loopback router; each
message's header carries its send time, the subscriber records receive time minus send time (the
same host clock).  Run over TCP and over shared memory, B-scans under BLOCK, frames under DROP.
Three network namespaces joined by 1 Gb/s-shaped veth links stand in for the paper's three
computers when the machine allows it (root and `ip netns`); otherwise that part is skipped with
the reason.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.common import emit, pct  # noqa: E402
from eyesurg.launcher import free_port  # noqa: E402
from shared import messages as m  # noqa: E402
from shared import topics as tp  # noqa: E402
from shared.bus import ZenohBus, open_session, zenoh_config  # noqa: E402

SUBSCRIBER = r"""
import json, sys, time
sys.path.insert(0, {root!r})
from shared import messages as m, topics as tp
from shared.bus import ZenohBus, open_session, zenoh_config
s = open_session(zenoh_config("peer", connect=[{ep!r}], shared_memory={shm}))
bus = ZenohBus(s, "bench-sub", alive=False)
topic = tp.{topic}
lat = []
n = 0
t_first = t_last = None
def on(msg):
    global n, t_first, t_last
    now = time.time()
    lat.append(now - msg.header.stamps[0][1])
    n += 1
    t_first = t_first or now
    t_last = now
bus.subscribe(topic, on)
print("ready", flush=True)
sys.stdin.readline()
print(json.dumps({{"n": n, "lat": lat, "span": (t_last - t_first) if n > 1 else 0.0}}), flush=True)
s.close()
"""


def run_case(topic_name: str, shape: tuple[int, ...], count: int, shm: bool, rate_hz: float | None) -> dict:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = open_session(zenoh_config("router", listen=[ep], shared_memory=shm))
    child = subprocess.Popen(
        [sys.executable, "-c", SUBSCRIBER.format(root=str(ROOT), ep=ep, shm=shm, topic=topic_name)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert child.stdout.readline().strip() == "ready"
    s = open_session(zenoh_config("peer", connect=[ep], shared_memory=shm))
    bus = ZenohBus(s, "bench-pub", alive=False)
    topic = getattr(tp, topic_name)
    pub = bus.publisher(topic)
    pub.wait_for_subscribers(5)
    time.sleep(0.3)
    img = np.random.default_rng(0).integers(0, 255, shape, dtype=np.uint8)
    make = (lambda: m.BScan(image=img)) if topic_name == "BSCAN" else (lambda: m.CameraFrame(image=img))
    t0 = time.perf_counter()
    for i in range(count):
        pub.put(make())
        if rate_hz:
            due = t0 + (i + 1) / rate_hz
            while time.perf_counter() < due:
                time.sleep(max(0.0, min(0.001, due - time.perf_counter())))
    send_s = time.perf_counter() - t0
    time.sleep(1.0)
    out, _ = child.communicate("done\n", timeout=30)
    res = json.loads(out.strip().splitlines()[-1])
    s.close()
    router.close()
    return {
        "topic": topic.id,
        "shape": list(shape),
        "transport": "shm" if shm else "tcp",
        "sent": count,
        "received": res["n"],
        "offered_hz": rate_hz or "max",
        "send_rate_hz": count / send_s,
        "receive_rate_hz": (res["n"] - 1) / res["span"] if res["span"] else 0.0,
        "latency_ms": pct(res["lat"], 1e3),
    }


HOSTS = {"robot": "10.77.0.1", "oct": "10.77.0.2", "gpu": "10.77.0.3"}

PUBLISHER = r"""
import sys, time
sys.path.insert(0, {root!r})
import numpy as np
from shared import messages as m, topics as tp
from shared.bus import ZenohBus, open_session, zenoh_config
s = open_session(zenoh_config("peer", connect=[{ep!r}], shared_memory=False))
bus = ZenohBus(s, "bench-pub", alive=False)
pub = bus.publisher(tp.BSCAN)
pub.wait_for_subscribers(10)
time.sleep(0.5)
img = np.random.default_rng(0).integers(0, 255, (1024, 512), dtype=np.uint8)
t0 = time.perf_counter()
for i in range({count}):
    pub.put(m.BScan(image=img))
    if {rate}:
        due = t0 + (i + 1) / {rate}
        while time.perf_counter() < due:
            time.sleep(max(0.0, min(0.001, due - time.perf_counter())))
print(time.perf_counter() - t0, flush=True)
time.sleep(1.0)
s.close()
"""


def _sh(*cmd: str) -> None:
    subprocess.run(list(cmd), check=True, capture_output=True)


def setup_three_hosts(rate: str = "1gbit") -> None:
    """Three namespaces (robot, oct, gpu) on a bridge, each link shaped like 1 Gb Ethernet."""
    teardown_three_hosts()
    _sh("ip", "netns", "add", "eyes-lab")
    _sh("ip", "-n", "eyes-lab", "link", "add", "br0", "type", "bridge")
    _sh("ip", "-n", "eyes-lab", "link", "set", "br0", "up")
    for host, addr in HOSTS.items():
        ns = f"eyes-{host}"
        _sh("ip", "netns", "add", ns)
        _sh("ip", "link", "add", f"v-{host}", "type", "veth", "peer", "name", f"b-{host}")
        _sh("ip", "link", "set", f"v-{host}", "netns", ns)
        _sh("ip", "link", "set", f"b-{host}", "netns", "eyes-lab")
        _sh("ip", "-n", "eyes-lab", "link", "set", f"b-{host}", "master", "br0")
        _sh("ip", "-n", "eyes-lab", "link", "set", f"b-{host}", "up")
        _sh("ip", "-n", ns, "addr", "add", f"{addr}/24", "dev", f"v-{host}")
        _sh("ip", "-n", ns, "link", "set", f"v-{host}", "up")
        _sh("ip", "-n", ns, "link", "set", "lo", "up")
        # Token-bucket shaping to the link rate (netem, for added delay, is not in every kernel).
        _sh(
            "tc",
            "-n",
            ns,
            "qdisc",
            "add",
            "dev",
            f"v-{host}",
            "root",
            "tbf",
            "rate",
            rate,
            "burst",
            "128kb",
            "latency",
            "5ms",
        )


def teardown_three_hosts() -> None:
    for ns in ("eyes-lab", *(f"eyes-{h}" for h in HOSTS)):
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def run_three_hosts(count: int, rate_hz: float | None) -> dict:
    """B-scans from the OCT host to a subscriber on the GPU host through the router on the GPU host."""
    ep = f"tcp/{HOSTS['gpu']}:7447"
    router = subprocess.Popen(
        ["ip", "netns", "exec", "eyes-gpu", sys.executable, "-m", "eyesurg.cli", "router", "--listen", ep],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    time.sleep(1.5)
    try:
        sub = subprocess.Popen(
            [
                "ip",
                "netns",
                "exec",
                "eyes-gpu",
                sys.executable,
                "-c",
                SUBSCRIBER.format(root=str(ROOT), ep=ep, shm=False, topic="BSCAN"),
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert sub.stdout.readline().strip() == "ready"
        pub = subprocess.run(
            [
                "ip",
                "netns",
                "exec",
                "eyes-oct",
                sys.executable,
                "-c",
                PUBLISHER.format(root=str(ROOT), ep=ep, count=count, rate=rate_hz or 0),
            ],
            capture_output=True,
            text=True,
            timeout=300,
        )
        send_s = float(pub.stdout.strip().splitlines()[-1])
        out, _ = sub.communicate("done\n", timeout=60)
        res = json.loads(out.strip().splitlines()[-1])
    finally:
        router.terminate()
        router.wait(10)
    return {
        "topic": "oct/bscan",
        "transport": "tcp over veth shaped to 1 Gb/s (tbf)",
        "path": "oct host -> gpu host",
        "sent": count,
        "received": res["n"],
        "offered_hz": rate_hz or "max",
        "send_rate_hz": count / send_s,
        "receive_rate_hz": (res["n"] - 1) / res["span"] if res["span"] else 0.0,
        "latency_ms": pct(res["lat"], 1e3),
    }


def netns_available() -> tuple[bool, str]:
    if shutil.which("ip") is None:
        return False, "iproute2 (`ip`) is not installed"
    r = subprocess.run(["ip", "netns", "add", "eyesurg-probe"], capture_output=True, text=True)
    if r.returncode != 0:
        return False, f"cannot create network namespaces here: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", "eyesurg-probe"], capture_output=True)
    return True, ""


def main() -> int:
    cases = []
    for shm in (False, True):
        cases.append(run_case("BSCAN", (1024, 512), 2000, shm, None))
        cases.append(run_case("BSCAN", (1024, 512), 500, shm, 100.0))
        cases.append(run_case("CAMERA_FRAME", (480, 640, 3), 600, shm, 30.0))
    ok, why = netns_available()
    netns: dict = {"skipped": why}
    if ok:
        try:
            setup_three_hosts()
            netns = {
                "cases": [run_three_hosts(1000, None), run_three_hosts(500, 100.0)],
                "link": "veth pairs shaped with tbf to 1 Gb/s, bridged between robot/oct/gpu namespaces",
            }
        except (subprocess.CalledProcessError, OSError, AssertionError) as exc:
            netns = {"skipped": f"three-host set-up failed: {exc}"}
        finally:
            teardown_three_hosts()
    emit("transport", {"cases": cases, "three_hosts": netns, "paper": {"bscan_hz_at_gpu_workstation": 11}})
    return 0


if __name__ == "__main__":
    sys.exit(main())
