"""The paper-11hz profile: Zenoh downsampling limits the B-scan link to ~11 Hz on loopback, and the
gateway's latency monitor shows the drop along the chain."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
from fastapi.testclient import TestClient

from services.gateway.app import create_app
from services.gateway.settings import GatewaySettings
from shared import messages as m
from shared import topics as tp
from shared.bus import ZenohBus
from shared.service import session_for
from shared.settings import ServiceSettings

PROFILE = Path(__file__).resolve().parents[2] / "deploy" / "profiles" / "paper-11hz.json5"
PUBLISH_HZ = 50.0


def _profiled_session(endpoint: str):
    s = ServiceSettings(zenoh={"mode": "peer", "connect": [endpoint], "config_file": str(PROFILE)})
    return session_for(s)


def _publish(bus: ZenohBus, seconds: float, stop: threading.Event | None = None) -> int:
    pub = bus.publisher(tp.BSCAN)
    img = np.zeros((256, 128), np.uint8)
    n, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < seconds and not (stop and stop.is_set()):
        pub.put(m.BScan(image=img))
        n += 1
        time.sleep(1.0 / PUBLISH_HZ)
    return n


def test_profile_is_a_valid_zenoh_config():
    import zenoh

    conf = zenoh.Config.from_file(str(PROFILE))
    ds = conf.get_json("downsampling")
    assert '"freq":11.0' in ds and "oct/bscan" in ds and "ingress" in ds


def test_bscans_arrive_at_11_hz_with_the_profile(zenoh_router, peer_factory):
    oct_bus = ZenohBus(peer_factory(), "oct")
    limited_session = _profiled_session(zenoh_router)
    limited = ZenohBus(limited_session, "inference")
    plain = ZenohBus(peer_factory(), "recorder")
    got_limited: list[float] = []
    got_plain: list[int] = []
    limited.subscribe(tp.BSCAN, lambda msg: got_limited.append(time.monotonic()))
    plain.subscribe(tp.BSCAN, lambda msg: got_plain.append(msg.header.seq))
    # Other topics are not limited by the profile.
    previews: list[int] = []
    limited.subscribe(tp.BSCAN_PREVIEW, lambda msg: previews.append(msg.header.seq))
    assert oct_bus.publisher(tp.BSCAN).wait_for_subscribers(5.0)
    time.sleep(0.5)
    seconds = 3.0
    sent = _publish(oct_bus, seconds)
    for _i in range(20):
        oct_bus.publish(tp.BSCAN_PREVIEW, m.JpegImage(view="bscan", jpeg=b"\xff\xd8x"))
    deadline = time.monotonic() + 5.0  # what is in flight arrives; the previews were published last
    while (len(got_plain) < sent or len(previews) < 20) and time.monotonic() < deadline:
        time.sleep(0.02)
    try:
        assert len(got_plain) == sent  # without the profile: every B-scan
        n = len(got_limited)
        assert n <= 11.0 * seconds * 1.1 + 2, (n, sent)
        assert n >= 0.4 * 11.0 * seconds, (n, sent)  # the link still carries B-scans
        gaps = np.diff(got_limited)
        assert float(np.median(gaps)) >= 0.085  # 1/11 s = 0.091 s between delivered B-scans
        assert len(previews) == 20
    finally:
        for b in (oct_bus, limited, plain):
            b.close()
        limited_session.close()


def test_monitor_shows_the_11_hz_link_as_the_bottleneck(zenoh_router, peer_factory):
    oct_bus = ZenohBus(peer_factory(), "oct")
    inf_session = _profiled_session(zenoh_router)
    inference = ZenohBus(inf_session, "inference")
    inference.subscribe(tp.BSCAN)  # what the inference service does (latest-only slot)
    gw_bus = ZenohBus(peer_factory(), "gateway")
    oct_bus.start_status(0.3)
    inference.start_status(0.3)
    stop = threading.Event()
    t = threading.Thread(target=_publish, args=(oct_bus, 8.0, stop), daemon=True)
    app = create_app(GatewaySettings(), bus=gw_bus)
    try:
        with TestClient(app, base_url="http://127.0.0.1:8000") as client:
            t.start()
            time.sleep(3.0)  # rates are measured over 2 s windows
            chain = None
            for _ in range(20):
                j = client.get("/api/metrics").json()
                chain = {e["stage"]: e for e in j["chain"]}
                if chain["delivered"]["hz"] and chain["acquired"]["source"] == "oct status":
                    break
                time.sleep(0.3)
            assert chain["acquired"]["source"] == "oct status" and chain["delivered"]["source"] == "inference status"
            assert chain["acquired"]["hz"] > 20.0
            assert 4.0 <= chain["delivered"]["hz"] <= 12.5
            assert j["bottleneck"] == "delivered"
            assert j["topics"]["oct/bscan"]["publishers"]["oct"] > 20.0
            assert 4.0 <= j["topics"]["oct/bscan"]["subscribers"]["inference"] <= 12.5
            assert "eyesurg_bscan_chain_rate_hz{stage=\"delivered\"}" in client.get("/metrics").text
    finally:
        stop.set()
        t.join(5.0)
        for b in (oct_bus, inference, gw_bus):
            b.close()
        inf_session.close()
