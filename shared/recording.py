"""Record every topic of a rig to an MCAP file, and play a recording back onto the bus.

The recording keeps the exact bytes that crossed the bus (msgpack messages, ``message_encoding``
"msgpack", one channel per key) with the receive time as ``log_time`` and the message's header
capture time as ``publish_time``, so a trial can be inspected, re-analysed or fed back through
perception later.  ``eyesurg record`` / ``eyesurg replay`` are the commands.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from shared import messages as m
from shared import topics as tp
from shared.settings import SettingsError
from shared.signals import stop_on_signals

PROFILE = "eyesurg"
ENCODING = "msgpack"


class Recorder:
    """Writes (key, bytes, receive time) triples to an MCAP file; thread safe."""

    def __init__(self, path: str | Path, metadata: dict[str, Any] | None = None) -> None:  # values kept as str()
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")
        self._w = Writer(self._f, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library="eyesurg")
        if metadata:
            self._w.add_metadata("eyesurg", {k: str(v) for k, v in metadata.items()})
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._lock = threading.Lock()
        self.count = 0

    def _channel(self, key: str) -> int:
        ch = self._channels.get(key)
        if ch is None:
            topic = tp.topic_for_key(key)
            kind = topic.msg.KIND if topic else "raw"
            sid = self._schemas.get(kind)
            if sid is None:
                sid = self._w.register_schema(name=kind, encoding="", data=b"")
                self._schemas[kind] = sid
            ch = self._w.register_channel(topic=key, message_encoding=ENCODING, schema_id=sid, metadata={"kind": kind})
            self._channels[key] = ch
        return ch

    def write(self, key: str, data: bytes, log_time_s: float, publish_time_s: float | None = None) -> None:
        """Add one message; after ``close`` (a sample still in flight when recording stopped), nothing."""
        with self._lock:
            if self._f.closed:
                return
            ch = self._channel(key)
            self._w.add_message(
                ch,
                log_time=int(log_time_s * 1e9),
                data=bytes(data),
                publish_time=int((publish_time_s or log_time_s) * 1e9),
                sequence=self.count,
            )
            self.count += 1

    def close(self) -> None:
        with self._lock:
            self._w.finish()
            self._f.close()


@dataclass
class Recorded:
    key: str
    data: bytes
    log_time_s: float
    publish_time_s: float

    def decode(self) -> m.Message:
        topic = tp.topic_for_key(self.key)
        return m.decode(self.data, topic.msg if topic else None)


def read_recording(path: str | Path, keys: Callable[[str], bool] | None = None) -> Iterator[Recorded]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            if keys is None or keys(channel.topic):
                yield Recorded(channel.topic, message.data, message.log_time / 1e9, message.publish_time / 1e9)


def recording_metadata(path: str | Path) -> dict[str, str]:
    with open(path, "rb") as f:
        for rec in make_reader(f).iter_metadata():
            if rec.name == "eyesurg":
                return dict(rec.metadata)
    return {}


#: The image topics: what a recording without images leaves out (most of the bytes, and of the recorder's work).
IMAGE_TOPICS = (tp.CAMERA_FRAME, tp.CAMERA_PREVIEW, tp.BSCAN, tp.BSCAN_PREVIEW, tp.CSCAN)


def record_session(
    session: Any,
    path: str | Path,
    prefix: str,
    rig: str,
    stop: threading.Event,
    metadata: dict[str, Any] | None = None,
    leave_out: tuple[tp.Topic, ...] = (),
) -> Recorder:
    """Record every key under ``<prefix>/<rig>/**`` but the ``leave_out`` topics until ``stop`` is set."""
    rec = Recorder(path, metadata)
    skip = {t.id for t in leave_out}

    def on_sample(sample: Any) -> None:
        key = str(sample.key_expr)
        topic = tp.topic_for_key(key) if skip else None
        if topic is not None and topic.id in skip:
            return
        data = sample.payload.to_bytes()
        now = time.time()
        cap: float
        try:
            cap = m.decode(data).header.capture_time
        except m.DecodeError:
            cap = now
        rec.write(key, data, now, cap)

    sub = session.declare_subscriber(f"{prefix}/{rig}/**", on_sample)
    stop.wait()
    sub.undeclare()
    rec.close()
    return rec


@contextlib.contextmanager
def recording(session: Any, path: Path | None, leave_out: tuple[tp.Topic, ...] = ()) -> Iterator[None]:
    """Record the default rig's keys (but ``leave_out``) to ``path`` while the block runs; None: nothing."""
    if path is None:
        yield
        return
    stop = threading.Event()
    th = threading.Thread(
        target=record_session,
        args=(session, path, tp.DEFAULT_PREFIX, tp.DEFAULT_RIG, stop),
        kwargs={"leave_out": leave_out},
        daemon=True,
    )
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join(10)


def _session_from_settings(connect: list[str] | None) -> tuple[Any, Any]:
    from shared.bus import open_session, zenoh_config
    from shared.settings import ServiceSettings, load_settings

    s = load_settings(ServiceSettings)
    return open_session(zenoh_config("peer", connect or s.zenoh.connect)), s


def record_main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="eyesurg record", description="record all topics of a rig to MCAP")
    ap.add_argument("file", type=Path)
    ap.add_argument("--seconds", type=float, default=None, help="stop after this long (default: Ctrl-C)")
    ap.add_argument("--connect", action="append", default=None)
    args = ap.parse_args(argv)
    session, s = _session_from_settings(args.connect)
    stop = threading.Event()
    stop_on_signals(stop)
    if args.seconds:
        threading.Timer(args.seconds, stop.set).start()
    rec = record_session(session, args.file, s.prefix, s.rig, stop, {"rig": s.rig, "started": time.time()})
    session.close()
    print(f"recorded {rec.count} messages to {args.file}")
    return 0


def _read_errors() -> tuple[type[BaseException], ...]:
    errs: list[type[BaseException]] = [
        McapError,
        struct.error,
        EOFError,
        ValueError,
        KeyError,
        IndexError,
        OSError,
        StopIteration,
    ]
    try:
        import zstandard

        errs.append(zstandard.ZstdError)
    except ImportError:
        pass
    return tuple(errs)


#: What the mcap reader (and its decompressor) raises for bytes that are not, or no longer, MCAP.
_READ_ERRORS = _read_errors()


def check_recording(path: str | Path) -> str | None:
    """Why ``path`` cannot be replayed (not readable, not an MCAP file), or None when its header reads."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            header = make_reader(f).get_header()
    except _READ_ERRORS as exc:
        return f"{p} is not an MCAP recording ({type(exc).__name__}: {str(exc) or 'empty or cut short'})"
    if header.profile not in (PROFILE, ""):
        return f"{p} is an MCAP file of profile {header.profile!r}, not an eyesurg recording ({PROFILE!r})"
    return None


def replay_main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="eyesurg replay", description="play an MCAP recording back onto the bus")
    ap.add_argument("file", type=Path)
    ap.add_argument("--speed", type=float, default=1.0, help="playback speed factor (0: as fast as possible)")
    ap.add_argument("--only", action="append", default=None, help="topic id to replay (e.g. oct/bscan); repeatable")
    ap.add_argument("--connect", action="append", default=None)
    args = ap.parse_args(argv)
    if not args.file.is_file():
        print(f"eyesurg replay: {args.file} does not exist", file=sys.stderr)
        return 2
    if not (math.isfinite(args.speed) and args.speed >= 0):
        print("eyesurg replay: --speed must be a number >= 0", file=sys.stderr)
        return 2
    problem = check_recording(args.file)
    if problem:  # before any session: a wrong file must not touch the bus
        print(f"eyesurg replay: {problem}", file=sys.stderr)
        return 2
    try:
        session, _s = _session_from_settings(args.connect)
    except SettingsError as exc:
        print(f"eyesurg replay: {exc}", file=sys.stderr)
        return 2
    try:
        n = replay(session, args.file, args.speed, args.only)
    except _READ_ERRORS as exc:
        print(
            f"eyesurg replay: {args.file} is damaged part-way ({type(exc).__name__}: {exc}); "
            "the messages before the damage were replayed",
            file=sys.stderr,
        )
        return 1
    finally:
        session.close()
    print(f"replayed {n} messages from {args.file}")
    return 0


def replay(
    session: Any, path: str | Path, speed: float = 1.0, only: list[str] | None = None, match_wait_s: float = 1.0
) -> int:
    def wanted(key: str) -> bool:
        if not only:
            return True
        t = tp.topic_for_key(key)
        return t is not None and t.id in only

    pubs: dict[str, Any] = {}
    t0_rec = t0_wall = None
    n = 0
    for r in read_recording(path, wanted):
        if t0_rec is None:
            t0_rec, t0_wall = r.log_time_s, time.monotonic()
        if speed > 0:
            due = cast(float, t0_wall) + (r.log_time_s - t0_rec) / speed  # set with t0_rec
            dt = due - time.monotonic()
            if dt > 0:
                time.sleep(dt)
        pub = pubs.get(r.key)
        if pub is None:
            pub = pubs[r.key] = session.declare_publisher(r.key)
            # Puts before the route to a subscriber exists are lost: give it a moment.
            deadline = time.monotonic() + match_wait_s
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)
        pub.put(r.data)
        n += 1
    return n


def summary(path: str | Path) -> dict[str, Any]:
    counts: dict[str, int] = {}
    first = last = None
    for r in read_recording(path):
        counts[r.key] = counts.get(r.key, 0) + 1
        first = r.log_time_s if first is None else first
        last = r.log_time_s
    return {
        "messages": counts,
        "duration_s": (cast(float, last) - first) if first is not None else 0.0,
        "metadata": recording_metadata(path),
    }


if __name__ == "__main__":
    print(json.dumps(summary(sys.argv[1]), indent=2))
