"""The latency monitor: where time goes in the pipeline, from message headers alone (no I/O).

The gateway feeds ``observe`` every message it receives (topic id, header, receive time) and
``observe_status`` every ``ServiceStatus`` it hears.  From those the monitor computes

* per topic: the rate at the gateway, the rate at the publisher and at each subscriber (from the
  services' own status), drops (gaps in ``header.seq`` per source, and the services' slot drops);
* per consecutive pair of stamps in the header (``a -> b``): latency percentiles over a sliding
  time window;
* end to end: B-scan acquisition -> the first robot command that used that B-scan, and camera
  capture -> the scan update that used that frame (the ``oct:scan_from_detection`` stamp);
* the B-scan rate along the chain: acquired, delivered to inference, processed, used by control,
  and which link loses the most (the bottleneck).

Times are seconds on the wall clock of the hosts that stamped them; every method takes the
current time as an argument, so the class is deterministic and testable with hand-built headers.

What it keeps is bounded by construction, whatever the bus brings: at most ``MAX_TOPICS`` topics,
``MAX_SOURCES_PER_TOPIC`` sequence trackers and ``MAX_STAGES_PER_TOPIC`` stage windows per topic,
the services of the rig plus ``MAX_OTHER_SERVICES`` others (``admit_service``), and in the
snapshot only topics of the topic table; each name is bounded by the message schemas.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Collection, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shared import messages as m
from shared import topics as tp

MAX_STAGES_PER_TOPIC = 64
MAX_SOURCES_PER_TOPIC = 16
MAX_TOPICS = 64
MAX_OTHER_SERVICES = 8  # services beyond tp.COMPONENTS that get an entry (status, liveliness)
ACQUIRED_STAMP = "oct:acquired"
SCAN_UPDATE_STAMP = "oct:scan_from_detection"
COMMAND_PUB_STAMP = "robot:command:pub"
DETECTION_CAPTURE_STAMP = "oct:detection_capture"
OUT_OF_ORDER_S = 1e-3

# The B-scan chain: (name, label, where its rate comes from).
CHAIN = (
    ("acquired", "acquired (OCT publish)"),
    ("delivered", "delivered to inference"),
    ("processed", "processed (perception out)"),
    ("used", "used by control"),
)
BOTTLENECK_RATIO = 0.8  # a link that passes less than this fraction of its input is a bottleneck


class SlidingWindow:
    """(time, value) samples younger than ``window_s`` (at most ``maxlen``), with percentiles."""

    def __init__(self, window_s: float, maxlen: int = 4096) -> None:
        self.window_s = window_s
        self._d: collections.deque[tuple[float, float]] = collections.deque(maxlen=maxlen)
        self.total = 0

    def add(self, t: float, value: float) -> None:
        self._d.append((t, value))
        self.total += 1

    def _trim(self, now: float) -> None:
        while self._d and self._d[0][0] < now - self.window_s:
            self._d.popleft()

    def values(self, now: float) -> np.ndarray:
        self._trim(now)
        return np.fromiter((v for _, v in self._d), float, len(self._d))

    def summary(self, now: float) -> dict[str, float | int | None]:
        v = self.values(now)
        if v.size == 0:
            return {"n": 0, "p50_s": None, "p95_s": None, "p99_s": None, "mean_s": None, "max_s": None, "sum_s": 0.0}
        p50, p95, p99 = np.percentile(v, [50, 95, 99])
        return {
            "n": int(v.size),
            "p50_s": float(p50),
            "p95_s": float(p95),
            "p99_s": float(p99),
            "mean_s": float(v.mean()),
            "max_s": float(v.max()),
            "sum_s": float(v.sum()),
        }


class RateWindow:
    """Arrival rate (Hz) over the last ``window_s`` seconds, from explicit arrival times."""

    def __init__(self, window_s: float, maxlen: int = 8192) -> None:
        self.window_s = window_s
        self._t: collections.deque[float] = collections.deque(maxlen=maxlen)
        self._first: float | None = None

    def add(self, t: float) -> None:
        if self._first is None:
            self._first = t
        self._t.append(t)

    def hz(self, now: float) -> float:
        while self._t and self._t[0] < now - self.window_s:
            self._t.popleft()
        if self._first is None:
            return 0.0
        span = min(self.window_s, now - self._first)
        if span <= 0:
            return 0.0
        return len(self._t) / span


@dataclass
class _SourceSeq:
    last: int = 0
    drops: int = 0
    restarts: int = 0


@dataclass
class _TopicStats:
    rate: RateWindow
    count: int = 0
    sources: dict[str, _SourceSeq] = field(default_factory=dict)
    stages: dict[str, SlidingWindow] = field(default_factory=dict)
    stage_order: list[str] = field(default_factory=list)
    out_of_order: int = 0
    sampled: bool = False


def admit_service(entries: Collection[str], name: str) -> bool:
    """Whether service ``name`` may have an entry among ``entries``: it has one already, it is a
    component of the rig, or fewer than ``MAX_OTHER_SERVICES`` others have one."""
    if name in entries or name in tp.COMPONENTS:
        return True
    return sum(1 for k in entries if k not in tp.COMPONENTS) < MAX_OTHER_SERVICES


def keep_status(entries: dict[str, tuple[float, Any]], name: str, now: float, max_age_s: float) -> bool:
    """``admit_service`` for a map of (receive time, status): when it is full, the other service
    heard least recently makes room if it has been silent for more than ``max_age_s``."""
    if admit_service(entries, name):
        return True
    others = [k for k in entries if k not in tp.COMPONENTS]
    oldest = min(others, key=lambda k: entries[k][0])
    if now - entries[oldest][0] <= max_age_s:
        return False
    del entries[oldest]
    return True


def stage_pairs(header: m.Header, tolerance_s: float = OUT_OF_ORDER_S) -> tuple[list[tuple[str, float]], int]:
    """Latency of each hop in the header: ``[("capture -> s0", t0 - capture), ("s0 -> s1", t1 - t0), ...]``,
    and how many stamps were skipped because they lie in the past of the stamp before them (a stamp
    that records an earlier event, or clocks that disagree by more than ``tolerance_s``)."""
    out: list[tuple[str, float]] = []
    stamps = header.stamps
    if not stamps:
        return out, 0
    skipped = 0
    if header.capture_time > 0 and stamps[0][1] - header.capture_time >= -tolerance_s:
        out.append((f"capture -> {stamps[0][0]}", stamps[0][1] - header.capture_time))
    prev_name, prev_t = stamps[0]
    for name, t in stamps[1:]:
        if t - prev_t < -tolerance_s:
            skipped += 1
            continue
        out.append((f"{prev_name} -> {name}", t - prev_t))
        prev_name, prev_t = name, t
    return out, skipped


def camera_capture_time(header: m.Header) -> float | None:
    """When the camera frame behind this message was captured: its first ``camera:*`` stamp, else
    the OCT's record of the detection's capture time."""
    for stage, t in header.stamps:
        if stage.startswith("camera:"):
            return t
    return header.stamp_time(DETECTION_CAPTURE_STAMP)


def bscan_acquisition_time(header: m.Header) -> float | None:
    """When the B-scan behind this message was acquired (``oct:acquired``, else the capture time
    of a header that went through the OCT's B-scan publisher)."""
    t = header.stamp_time(ACQUIRED_STAMP)
    if t is not None:
        return t
    if header.capture_time > 0 and any(s == f"oct:{tp.BSCAN.name}:pub" for s, _ in header.stamps):
        return header.capture_time
    return None


class LatencyMonitor:
    """Rates, per-stage latency percentiles, drops and end-to-end figures; see the module doc."""

    def __init__(
        self, window_s: float = 10.0, rate_window_s: float = 2.0, status_max_age_s: float = 5.0, max_samples: int = 4096
    ) -> None:
        self.window_s = window_s
        self.rate_window_s = rate_window_s
        self.status_max_age_s = status_max_age_s
        self.max_samples = max_samples
        self._topics: dict[str, _TopicStats] = {}
        self._status: dict[str, tuple[float, m.ServiceStatus]] = {}
        self.e2e = {
            "bscan_to_command": SlidingWindow(window_s, max_samples),
            "camera_to_scan": SlidingWindow(window_s, max_samples),
        }
        self._used_bscans: collections.OrderedDict[tuple[str, int], float] = collections.OrderedDict()
        self._used_rate = RateWindow(rate_window_s)  # first command per B-scan
        self._bscan_commands = RateWindow(rate_window_s)  # every command that used a B-scan
        self._scan_updates: collections.OrderedDict[float, None] = collections.OrderedDict()

    # ---------------------------------------------------------------------------------- input

    def _topic(self, topic_id: str) -> _TopicStats | None:
        st = self._topics.get(topic_id)
        if st is None:
            if len(self._topics) >= MAX_TOPICS:
                return None
            st = _TopicStats(RateWindow(self.rate_window_s))
            self._topics[topic_id] = st
        return st

    def observe(
        self, topic_id: str, header: m.Header, recv_time: float, *, bscan_seq: int | None = None, sampled: bool = False
    ) -> None:
        """One message as received.  ``bscan_seq``: for robot commands, the B-scan they used.
        ``sampled``: the subscriber looks at only some messages (the latest when it polls), so
        they count for latencies but not for the rate or for sequence gaps."""
        st = self._topic(topic_id)
        if st is None:
            return
        st.sampled = st.sampled or sampled
        if not sampled:
            st.count += 1
            st.rate.add(recv_time)
            self._seq(st, header)
        pairs, skipped = stage_pairs(header)
        st.out_of_order += skipped
        for label, dt in pairs:
            w = st.stages.get(label)
            if w is None:
                if len(st.stages) >= MAX_STAGES_PER_TOPIC:
                    continue
                w = st.stages[label] = SlidingWindow(self.window_s, self.max_samples)
                st.stage_order.append(label)
            w.add(recv_time, dt)
        if topic_id == tp.ROBOT_COMMAND.id:
            self._observe_command(header, recv_time, bscan_seq)
        elif topic_id in (tp.BSCAN.id, tp.BSCAN_PERCEPTION.id):  # perceptions carry their B-scan's stamps
            self._observe_scan_update(header, recv_time)

    def _seq(self, st: _TopicStats, header: m.Header) -> None:
        src = st.sources.get(header.source)
        if src is None:
            if len(st.sources) < MAX_SOURCES_PER_TOPIC:
                st.sources[header.source] = _SourceSeq(last=header.seq)
            return
        if header.seq > src.last:
            src.drops += header.seq - src.last - 1
        elif header.seq < src.last:
            src.restarts += 1  # the publisher restarted (seq starts over)
        src.last = header.seq

    def _observe_command(self, header: m.Header, recv_time: float, bscan_seq: int | None) -> None:
        if bscan_seq is None or bscan_seq < 0:
            return
        self._bscan_commands.add(recv_time)
        key = (header.source, bscan_seq)
        if key in self._used_bscans:
            return  # only the first command that used a B-scan counts
        self._used_bscans[key] = recv_time
        while len(self._used_bscans) > 4096:
            self._used_bscans.popitem(last=False)
        self._used_rate.add(recv_time)
        acquired = bscan_acquisition_time(header)
        sent = header.stamp_time(COMMAND_PUB_STAMP)
        if acquired is not None:
            self.e2e["bscan_to_command"].add(recv_time, (sent if sent is not None else recv_time) - acquired)

    def _observe_scan_update(self, header: m.Header, recv_time: float) -> None:
        t_scan = header.stamp_time(SCAN_UPDATE_STAMP)
        t_cam = camera_capture_time(header)
        if t_scan is None or t_cam is None or t_scan in self._scan_updates:
            return  # many B-scans share one scan update; count each update once
        self._scan_updates[t_scan] = None
        while len(self._scan_updates) > 1024:
            self._scan_updates.popitem(last=False)
        self.e2e["camera_to_scan"].add(recv_time, t_scan - t_cam)

    def observe_status(self, status: m.ServiceStatus, recv_time: float) -> None:
        if keep_status(self._status, status.service, recv_time, self.status_max_age_s):
            self._status[status.service] = (recv_time, status)

    # --------------------------------------------------------------------------------- output

    def fresh_status(self, now: float) -> dict[str, m.ServiceStatus]:
        return {k: st for k, (t, st) in self._status.items() if now - t <= self.status_max_age_s}

    def gateway_hz(self, topic_id: str, now: float) -> float | None:
        """Rate at which the gateway receives a topic (from its own status for sampled topics)."""
        st = self._topics.get(topic_id)
        if st is not None and not st.sampled:
            return st.rate.hz(now)
        own = self.fresh_status(now).get("gateway")
        if own is not None and topic_id in own.sub_hz:
            return own.sub_hz[topic_id]
        return None

    def chain(self, now: float) -> list[dict[str, Any]]:
        """The B-scan rate along the chain, each with where the figure comes from."""
        status = self.fresh_status(now)
        oct_s, inf_s = status.get(tp.BSCAN.component), status.get("inference")
        out: list[dict[str, Any]] = []

        def entry(name: str, label: str, hz: float | None, source: str) -> None:
            out.append({"stage": name, "label": label, "hz": None if hz is None else round(hz, 3), "source": source})

        labels = dict(CHAIN)
        if oct_s is not None and tp.BSCAN.id in oct_s.pub_hz:
            entry("acquired", labels["acquired"], oct_s.pub_hz[tp.BSCAN.id], "oct status")
        else:
            entry("acquired", labels["acquired"], self.gateway_hz(tp.BSCAN.id, now) or None, "gateway receive")
        if inf_s is not None and tp.BSCAN.id in inf_s.sub_hz:
            entry("delivered", labels["delivered"], inf_s.sub_hz[tp.BSCAN.id], "inference status")
        else:
            entry("delivered", labels["delivered"], None, "inference status (none)")
        if inf_s is not None and tp.BSCAN_PERCEPTION.id in inf_s.pub_hz:
            entry("processed", labels["processed"], inf_s.pub_hz[tp.BSCAN_PERCEPTION.id], "inference status")
        else:
            hz = self.gateway_hz(tp.BSCAN_PERCEPTION.id, now)
            entry("processed", labels["processed"], hz or None, "gateway receive")
        # Only while control runs on B-scans (not, e.g., during visual servoing on the camera).
        used = self._used_rate.hz(now) if self._bscan_commands.hz(now) > 0 else None
        entry("used", labels["used"], used, "robot commands (distinct bscan_seq)")
        return out

    @staticmethod
    def bottleneck(chain: list[dict[str, Any]]) -> str | None:
        """The link that keeps the smallest fraction of its input rate, if below ``BOTTLENECK_RATIO``."""
        worst, worst_ratio = None, BOTTLENECK_RATIO
        prev = None
        for e in chain:
            hz = e["hz"]
            if hz is None:
                continue
            if prev is not None and prev > 0:
                ratio = hz / prev
                if ratio < worst_ratio:
                    worst, worst_ratio = e["stage"], ratio
            prev = hz
        return worst

    def snapshot(self, now: float) -> dict[str, Any]:
        """Everything, as JSON-ready data (latencies in seconds, rates in Hz)."""
        status = self.fresh_status(now)
        topic_ids = set(self._topics)
        for st in status.values():  # the services' own figures, for the topics of the table only
            topic_ids.update(t for t in st.pub_hz if t in tp.BY_ID)
            topic_ids.update(t for t in st.sub_hz if t in tp.BY_ID)
        topics: dict[str, Any] = {}
        for tid in sorted(topic_ids):
            ts = self._topics.get(tid)
            pubs = {svc: s.pub_hz[tid] for svc, s in sorted(status.items()) if tid in s.pub_hz}
            subs = {svc: s.sub_hz[tid] for svc, s in sorted(status.items()) if tid in s.sub_hz}
            slot_drops = {svc: s.drops[tid] for svc, s in sorted(status.items()) if s.drops.get(tid)}
            entry: dict[str, Any] = {
                "publishers": pubs,
                "subscribers": subs,
                "slot_drops": slot_drops,
                "gateway_hz": None if (hz := self.gateway_hz(tid, now)) is None else round(hz, 3),
                "sampled": ts.sampled if ts else False,
                "count": ts.count if ts else 0,
                "drops": sum(s.drops for s in ts.sources.values()) if ts else 0,
                "drops_by_source": {k: v.drops for k, v in ts.sources.items()} if ts else {},
                "restarts": sum(s.restarts for s in ts.sources.values()) if ts else 0,
                "out_of_order_stamps": ts.out_of_order if ts else 0,
                "stages": [],
            }
            if ts:
                for label in ts.stage_order:
                    entry["stages"].append({"stage": label, **ts.stages[label].summary(now)})
            topics[tid] = entry
        chain = self.chain(now)
        return {
            "t": now,
            "window_s": self.window_s,
            "rate_window_s": self.rate_window_s,
            "topics": topics,
            "e2e": {k: w.summary(now) for k, w in self.e2e.items()},
            "chain": chain,
            "bottleneck": self.bottleneck(chain),
            "services": {
                k: {"age_s": round(now - t, 3), "pid": st.pid, "decode_errors": st.decode_errors}
                for k, (t, st) in sorted(self._status.items())
            },
        }


# ------------------------------------------------------------------------------------------
# Prometheus text exposition (format 0.0.4)
# ------------------------------------------------------------------------------------------


def _esc(v: str) -> str:
    return str(v).replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _labels(**kw: Any) -> str:
    return "{" + ",".join(f'{k}="{_esc(v)}"' for k, v in kw.items()) + "}"


def _num(x: float | int | None) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "NaN"
    return repr(float(x)) if isinstance(x, float) else str(int(x))


def _summary(lines: list[str], name: str, labels: dict[str, str], s: dict[str, Any]) -> None:
    for q, key in (("0.5", "p50_s"), ("0.95", "p95_s"), ("0.99", "p99_s")):
        lines.append(f"{name}{_labels(**labels, quantile=q)} {_num(s[key])}")
    lines.append(f"{name}_sum{_labels(**labels)} {_num(s['sum_s'])}")
    lines.append(f"{name}_count{_labels(**labels)} {_num(s['n'])}")


def prometheus_text(
    snap: dict[str, Any], extra: Iterable[tuple[str, str, str, list[tuple[dict[str, str], float]]]] = ()
) -> str:
    """The snapshot in Prometheus text format.  Summaries are over the sliding window.

    ``extra``: more families as (name, type, help, [(labels, value), ...]).
    """
    lines: list[str] = []

    def family(name: str, kind: str, help_: str) -> None:
        lines.append(f"# HELP {name} {help_}")
        lines.append(f"# TYPE {name} {kind}")

    topics = snap["topics"]
    family("eyesurg_topic_rate_hz", "gauge", "Message rate of a topic at its publisher and at each subscriber.")
    for tid, t in topics.items():
        for svc, hz in t["publishers"].items():
            lines.append(f"eyesurg_topic_rate_hz{_labels(topic=tid, service=svc, role='pub')} {_num(float(hz))}")
        for svc, hz in t["subscribers"].items():
            lines.append(f"eyesurg_topic_rate_hz{_labels(topic=tid, service=svc, role='sub')} {_num(float(hz))}")
    family("eyesurg_gateway_receive_rate_hz", "gauge", "Rate at which the gateway receives a topic.")
    for tid, t in topics.items():
        if t["gateway_hz"] is not None:
            lines.append(f"eyesurg_gateway_receive_rate_hz{_labels(topic=tid)} {_num(float(t['gateway_hz']))}")
    family("eyesurg_topic_seq_gaps_total", "counter", "Messages missing from the sequence seen by the gateway.")
    for tid, t in topics.items():
        for src, n in t["drops_by_source"].items():
            lines.append(f"eyesurg_topic_seq_gaps_total{_labels(topic=tid, source=src)} {_num(n)}")
    family("eyesurg_topic_slot_drops_total", "counter", "Messages a subscriber's latest-only slot overwrote.")
    for tid, t in topics.items():
        for svc, n in t["slot_drops"].items():
            lines.append(f"eyesurg_topic_slot_drops_total{_labels(topic=tid, service=svc)} {_num(n)}")
    family("eyesurg_stage_latency_seconds", "summary", "Latency between consecutive header stamps (sliding window).")
    for tid, t in topics.items():
        for s in t["stages"]:
            _summary(lines, "eyesurg_stage_latency_seconds", {"topic": tid, "stage": s["stage"]}, s)
    family(
        "eyesurg_e2e_latency_seconds",
        "summary",
        "End to end: B-scan acquisition to robot command, camera capture to scan update.",
    )
    for path, s in snap["e2e"].items():
        _summary(lines, "eyesurg_e2e_latency_seconds", {"path": path}, s)
    family(
        "eyesurg_bscan_chain_rate_hz", "gauge", "B-scan rate along the chain (acquired, delivered, processed, used)."
    )
    for e in snap["chain"]:
        if e["hz"] is not None:
            lines.append(f"eyesurg_bscan_chain_rate_hz{_labels(stage=e['stage'])} {_num(float(e['hz']))}")
    for name, kind, help_, samples in extra:
        family(name, kind, help_)
        for labels, value in samples:
            lines.append(f"{name}{_labels(**labels) if labels else ''} {_num(value)}")
    return "\n".join(lines) + "\n"
