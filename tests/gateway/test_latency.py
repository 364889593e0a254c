"""The latency monitor on hand-built headers: rates, stage percentiles, drops, end to end, chain."""

from __future__ import annotations

import pytest

from services.gateway.latency import LatencyMonitor, prometheus_text, stage_pairs
from shared import messages as m
from shared import topics as tp


def H(seq, capture, *stamps, source="oct"):
    return m.Header(source, seq, capture, list(stamps))


def test_stage_pairs_are_consecutive_hops():
    h = H(1, 10.0, ("oct:acquired", 10.001), ("oct:bscan:pub", 10.004), ("inference:bscan:recv", 10.010))
    pairs, skipped = stage_pairs(h)
    assert skipped == 0
    assert [p[0] for p in pairs] == [
        "capture -> oct:acquired",
        "oct:acquired -> oct:bscan:pub",
        "oct:bscan:pub -> inference:bscan:recv",
    ]
    assert [round(p[1], 6) for p in pairs] == [0.001, 0.003, 0.006]
    assert stage_pairs(H(1, 0.0)) == ([], 0)


def test_stamps_of_earlier_events_are_skipped_not_negative():
    # The OCT copies the detection's stamps, then records the detection's capture time (earlier).
    h = H(
        1,
        5.0,
        ("camera:captured", 4.9),
        ("inference:tool:pub", 4.92),
        ("oct:detection_capture", 4.9),
        ("oct:scan_from_detection", 4.93),
        ("oct:acquired", 5.01),
    )
    pairs, skipped = stage_pairs(h)
    assert skipped == 1
    assert [p[0] for p in pairs] == [
        "camera:captured -> inference:tool:pub",
        "inference:tool:pub -> oct:scan_from_detection",
        "oct:scan_from_detection -> oct:acquired",
    ]
    assert all(p[1] >= 0 for p in pairs)
    mon = LatencyMonitor()
    mon.observe(tp.BSCAN.id, h, 5.02)
    snap = mon.snapshot(5.02)
    assert snap["topics"]["oct/bscan"]["out_of_order_stamps"] == 1
    assert snap["e2e"]["camera_to_scan"]["p50_s"] == pytest.approx(0.03)


def test_percentiles_over_a_sliding_window():
    mon = LatencyMonitor(window_s=10.0)
    for i in range(100):  # hop latency i ms, received at t = i * 0.1 s
        t = 100.0 + i * 0.1
        mon.observe(tp.BSCAN.id, H(i + 1, 0.0, ("a", t), ("b", t + i * 1e-3)), t)
    s = mon.snapshot(110.0)["topics"][tp.BSCAN.id]["stages"][0]
    assert s["stage"] == "a -> b" and s["n"] == 100
    assert s["p50_s"] == pytest.approx(0.0495, abs=1e-4)
    assert s["p95_s"] == pytest.approx(0.09405, abs=1e-4)
    assert s["p99_s"] == pytest.approx(0.09801, abs=1e-4)
    # Five seconds later the first half has left the window.
    s = mon.snapshot(115.0)["topics"][tp.BSCAN.id]["stages"][0]
    assert s["n"] == 50 and s["p50_s"] == pytest.approx(0.0745, abs=1e-4)
    assert mon.snapshot(200.0)["topics"][tp.BSCAN.id]["stages"][0]["n"] == 0


def test_rate_at_the_gateway():
    mon = LatencyMonitor(rate_window_s=2.0)
    for i in range(100):
        mon.observe(tp.CAMERA_PREVIEW.id, H(i + 1, 0.0, source="camera"), 50.0 + i / 30.0)
    assert mon.gateway_hz(tp.CAMERA_PREVIEW.id, 50.0 + 99 / 30.0) == pytest.approx(30.0, rel=0.03)
    assert mon.gateway_hz("nope/none", 60.0) is None


def test_drops_are_gaps_in_seq_per_source_and_restarts_are_not_drops():
    mon = LatencyMonitor()
    for seq in (1, 2, 3, 7, 8, 10):
        mon.observe(tp.BSCAN.id, H(seq, 0.0, source="oct"), 1.0)
    for seq in (1, 2, 3):  # another source, no gaps
        mon.observe(tp.BSCAN.id, H(seq, 0.0, source="oct2"), 1.0)
    for seq in (1, 2):  # "oct" restarted
        mon.observe(tp.BSCAN.id, H(seq, 0.0, source="oct"), 1.0)
    t = mon.snapshot(1.0)["topics"][tp.BSCAN.id]
    assert t["drops_by_source"] == {"oct": 4, "oct2": 0} and t["drops"] == 4 and t["restarts"] == 1


def test_bscan_to_command_counts_the_first_command_per_bscan():
    mon = LatencyMonitor()
    for k in range(5):  # B-scan k acquired at 10 + k/10; three commands each use it
        acq = 10.0 + k / 10
        for j in range(3):
            h = H(
                3 * k + j + 1,
                acq,
                ("oct:acquired", acq),
                ("oct:bscan:pub", acq + 0.002),
                ("robot:command:pub", acq + 0.030 + 0.01 * j),
                source="robot",
            )
            mon.observe(tp.ROBOT_COMMAND.id, h, acq + 0.035 + 0.01 * j, bscan_seq=k + 1)
    mon.observe(tp.ROBOT_COMMAND.id, H(99, 11.0, source="robot"), 11.0, bscan_seq=-1)  # a command without a B-scan
    e = mon.snapshot(11.0)["e2e"]["bscan_to_command"]
    assert e["n"] == 5 and e["p50_s"] == pytest.approx(0.030) and e["max_s"] == pytest.approx(0.030)


def test_bscan_acquisition_falls_back_to_capture_time():
    mon = LatencyMonitor()
    h = H(
        1, 5.0, ("oct:bscan:pub", 5.003), ("inference:bscan:pub", 5.020), ("robot:command:pub", 5.040), source="robot"
    )
    mon.observe(tp.ROBOT_COMMAND.id, h, 5.05, bscan_seq=1)
    assert mon.snapshot(5.1)["e2e"]["bscan_to_command"]["p50_s"] == pytest.approx(0.040)
    # A command computed from a camera frame only (no B-scan in its path) is no B-scan latency.
    h = H(2, 6.0, ("camera:frame:pub", 6.001), ("robot:command:pub", 6.03), source="robot")
    mon.observe(tp.ROBOT_COMMAND.id, h, 6.05, bscan_seq=2)
    assert mon.snapshot(6.1)["e2e"]["bscan_to_command"]["n"] == 1


def test_camera_to_scan_update_once_per_update():
    mon = LatencyMonitor()
    for i in range(6):  # B-scans at 100 Hz, scan updated from a new camera frame every 3rd B-scan
        u = i // 3
        cam = 1.0 + u / 30
        h = H(
            i + 1,
            2.0 + i / 100,
            ("camera:frame:pub", cam),
            ("inference:tool:pub", cam + 0.015),
            ("oct:scan_from_detection", cam + 0.020),
            ("oct:acquired", 2.0 + i / 100),
        )
        mon.observe(tp.BSCAN.id, h, 2.01 + i / 100)
    e = mon.snapshot(2.1)["e2e"]["camera_to_scan"]
    assert e["n"] == 2 and e["p50_s"] == pytest.approx(0.020)


def test_rates_at_publisher_and_each_subscriber_from_status():
    mon = LatencyMonitor(status_max_age_s=5.0)
    mon.observe_status(m.ServiceStatus(service="oct", pub_hz={"oct/bscan": 100.0}), 1.0)
    mon.observe_status(
        m.ServiceStatus(
            service="inference", sub_hz={"oct/bscan": 11.0}, pub_hz={"inference/bscan": 10.8}, drops={"oct/bscan": 3}
        ),
        1.0,
    )
    mon.observe_status(m.ServiceStatus(service="gateway", sub_hz={"oct/bscan": 11.0}), 1.0)
    t = mon.snapshot(2.0)["topics"]["oct/bscan"]
    assert t["publishers"] == {"oct": 100.0}
    assert t["subscribers"] == {"gateway": 11.0, "inference": 11.0}
    assert t["slot_drops"] == {"inference": 3}
    assert mon.snapshot(7.0)["topics"] == {}  # stale status is forgotten


def test_chain_and_bottleneck():
    mon = LatencyMonitor(rate_window_s=1.0)
    mon.observe_status(m.ServiceStatus(service="oct", pub_hz={"oct/bscan": 100.0}), 1.0)
    mon.observe_status(
        m.ServiceStatus(service="inference", sub_hz={"oct/bscan": 11.0}, pub_hz={"inference/bscan": 11.0}), 1.0
    )
    for i in range(11):  # commands using 11 distinct B-scans in the last second (and repeats)
        for j in range(3):
            mon.observe(
                tp.ROBOT_COMMAND.id, H(3 * i + j + 1, 0.0, source="robot"), 1.0 + i / 11 + j * 0.01, bscan_seq=i + 1
            )
    snap = mon.snapshot(2.0)
    hz = {e["stage"]: e["hz"] for e in snap["chain"]}
    assert hz["acquired"] == 100.0 and hz["delivered"] == 11.0 and hz["processed"] == 11.0
    assert hz["used"] == pytest.approx(11.0, abs=0.01)
    assert snap["bottleneck"] == "delivered"
    # Without commands that use B-scans (e.g. visual servoing on the camera) "used" is not a rate.
    assert {e["stage"]: e["hz"] for e in mon.chain(10.0)}["used"] is None
    assert LatencyMonitor.bottleneck([{"stage": "a", "hz": 30.0}, {"stage": "b", "hz": 29.0}]) is None
    assert (
        LatencyMonitor.bottleneck([{"stage": "a", "hz": 30.0}, {"stage": "b", "hz": None}, {"stage": "c", "hz": 10.0}])
        == "c"
    )


def test_chain_without_status_uses_what_the_gateway_sees():
    mon = LatencyMonitor(rate_window_s=1.0)
    for i in range(20):
        mon.observe(tp.BSCAN.id, H(i + 1, 0.0), 1.0 + i / 20)
    chain = {e["stage"]: e for e in mon.chain(2.0)}
    assert chain["acquired"]["source"] == "gateway receive" and chain["acquired"]["hz"] == pytest.approx(20.0)
    assert chain["delivered"]["hz"] is None


def test_prometheus_text_format():
    mon = LatencyMonitor()
    mon.observe_status(m.ServiceStatus(service="oct", pub_hz={"oct/bscan": 100.0}), 1.0)
    mon.observe(tp.BSCAN.id, H(1, 0.0, ("oct:acquired", 1.0), ('we"ird\\', 1.002)), 1.0)
    text = prometheus_text(mon.snapshot(1.0), [("x_up", "gauge", "help", [({"service": "oct"}, 1.0)])])
    lines = text.splitlines()
    assert 'eyesurg_topic_rate_hz{topic="oct/bscan",service="oct",role="pub"} 100.0' in lines
    assert '# TYPE eyesurg_stage_latency_seconds summary' in lines
    q = [ln for ln in lines if ln.startswith("eyesurg_stage_latency_seconds{") and 'quantile="0.5"' in ln]
    assert q == [
        'eyesurg_stage_latency_seconds{topic="oct/bscan",stage="oct:acquired -> we\\"ird\\\\",quantile="0.5"} '
        + repr(1.002 - 1.0)
    ]
    assert 'eyesurg_e2e_latency_seconds{path="bscan_to_command",quantile="0.99"} NaN' in lines
    assert 'x_up{service="oct"} 1.0' in lines
    # Every sample line is "name{labels} value" or "name value".
    for ln in lines:
        if not ln.startswith("#"):
            name_labels, value = ln.rsplit(" ", 1)
            float(value)
