"""The message bus: Zenoh session factory, QoS per topic kind, typed publishers and subscribers.

Two implementations share one interface so logic and service shells can be tested without a
network and run in the lockstep runtime:

* ``ZenohBus`` wraps a real ``zenoh.Session`` (one per process).  It declares the service's
  liveliness token, stamps headers on publish and receipt, counts decode errors and drops, and
  measures the rate of every topic it publishes or receives.
* ``LocalBus`` delivers in-process, synchronously, through the same encode/decode path.

Every payload is held to the size of the largest valid message its topic carries
(``payload_limit``, from the bounds of the message's fields) before it is decoded: a bigger one is
counted as a decode error and never reaches a handler, a queue or the decoder.

Besides typed topics, a bus watches the rig as a whole: ``watch_status`` hears every service's
periodic ``ServiceStatus`` and ``watch_liveliness`` every liveliness token coming and going
(both Zenoh only: ``LocalBus`` endpoints have neither, so their watches stay silent).

QoS kinds (see ``shared.topics`` for which topic has which):

=========  ============  ==========  =======  ===========================================
kind       congestion    priority    express  consumers
=========  ============  ==========  =======  ===========================================
frame      DROP          DATA        yes      latest only (slot of depth 1)
bscan      BLOCK         DATA_HIGH   no       latest only; large fragmented messages must
                                              not be dropped whole, so never DROP
detection  DROP          INTERACT_H  yes      latest only
state      DROP          INTERACT_L  yes      latest only
command    BLOCK         REAL_TIME   yes      every message, in order
=========  ============  ==========  =======  ===========================================
"""

from __future__ import annotations

import collections
import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, TypeVar

from shared import messages as m
from shared import topics as tp
from shared.clock import Clock, RealClock

log = logging.getLogger(__name__)

M = TypeVar("M", bound=m.Message)


@dataclass(frozen=True)
class QoS:
    congestion: str  # "drop" | "block"
    priority: str  # zenoh.Priority member name
    express: bool
    latest_only: bool


QOS: dict[str, QoS] = {
    "frame": QoS("drop", "DATA", True, True),
    "bscan": QoS("block", "DATA_HIGH", False, True),
    "detection": QoS("drop", "INTERACTIVE_HIGH", True, True),
    "state": QoS("drop", "INTERACTIVE_LOW", True, True),
    "command": QoS("block", "REAL_TIME", True, False),
}


def payload_limit(msg_type: type[m.Message]) -> int:
    """The largest payload (bytes) a topic carrying ``msg_type`` accepts: an upper bound on the size
    of any valid message of that kind (C-scan volumes tens of MiB, commands tens of KiB)."""
    return m.max_encoded_bytes(msg_type)


#: Per topic id, the payload limit (see ``payload_limit``); docs/wire-format.md lists them.
PAYLOAD_LIMITS: dict[str, int] = {t.id: payload_limit(t.msg) for t in tp.ALL_TOPICS}
#: The transport's reassembly limit: the largest valid message of any kind plus room for framing
#: (Zenoh's own default is 1 GiB).
TRANSPORT_MAX_MESSAGE = max(PAYLOAD_LIMITS.values()) + (1 << 20)


DROP_LOG_INTERVAL_S = 1.0
_drop_log_state: dict[str, tuple[float, int]] = {}  # per topic: when it was last logged, drops since


def log_drop(what: str, text: str) -> None:
    """Log a dropped message at most once per ``DROP_LOG_INTERVAL_S`` per topic, with how many went unlogged:
    a flood of bad messages is counted in full (``decode_errors``) but cannot fill the log or cost its I/O."""
    now = time.monotonic()
    last, quiet = _drop_log_state.get(what, (-math.inf, 0))
    if now - last < DROP_LOG_INTERVAL_S:
        _drop_log_state[what] = (last, quiet + 1)
        return
    _drop_log_state[what] = (now, 0)
    more = f" ({quiet} more dropped since the last report)" if quiet else ""
    log.warning("dropped %s%s", text, more)


def _refuse_oversized(counter: Subscription[Any] | Watch, what: str, n: int, limit: int) -> bool:
    """True (and counted as a decode error, here and on the bus) when ``n`` bytes exceed ``limit``."""
    if n <= limit:
        return False
    counter.decode_errors += 1
    counter.bus.decode_errors += 1
    log_drop(what, f"a {n}-byte {what} payload: over the limit of {limit} bytes")
    return True


class RateMeter:
    """Events per second over a sliding window, thread safe."""

    def __init__(self, window_s: float = 2.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.window_s = window_s
        self._clock = clock
        self._t: collections.deque[float] = collections.deque()
        self._lock = threading.Lock()
        self.count = 0
        self._born = clock()

    def tick(self) -> None:
        now = self._clock()
        with self._lock:
            self.count += 1
            self._t.append(now)
            self._trim(now)

    def _trim(self, now: float) -> None:
        while self._t and self._t[0] < now - self.window_s:
            self._t.popleft()

    def hz(self) -> float:
        """Events in the last window divided by the window (or by the meter's age, if younger)."""
        now = self._clock()
        with self._lock:
            self._trim(now)
            span = min(self.window_s, now - self._born)
            return len(self._t) / span if span > 0 else 0.0


class Slot:
    """A ring buffer of depth 1 (latest-only) or a bounded FIFO, with blocking receive.

    Subscriptions queue into one; services also use it to hand the newest item from a fast producer
    thread to a slower consumer (``drops`` counts what was overwritten)."""

    def __init__(self, latest_only: bool, maxlen: int = 1024) -> None:
        self._q: collections.deque[Any] = collections.deque(maxlen=1 if latest_only else maxlen)
        self._cv = threading.Condition()
        self.drops = 0
        self.closed = False

    def push(self, item: Any) -> None:
        with self._cv:
            if len(self._q) == self._q.maxlen:
                self.drops += 1
            self._q.append(item)
            self._cv.notify()

    def pop(self, timeout: float | None) -> Any | None:
        with self._cv:
            if not self._q and timeout:
                self._cv.wait_for(lambda: self._q or self.closed, timeout=timeout)
            return self._q.popleft() if self._q else None

    def close(self) -> None:
        with self._cv:
            self.closed = True
            self._cv.notify_all()

    def __len__(self) -> int:
        return len(self._q)


class Subscription(Generic[M]):
    """A typed subscription.  With a callback, messages are delivered to it as they arrive;
    without one they are queued (latest only, or FIFO for commands) for ``recv``/``latest``."""

    def __init__(self, bus: BaseBus, topic: tp.Topic, callback: Callable[[M], None] | None, latest_only: bool) -> None:
        self.bus = bus
        self.topic = topic
        self.callback = callback
        self.slot = Slot(latest_only)
        self.rate = RateMeter()
        self.decode_errors = 0
        self.max_bytes = payload_limit(topic.msg)
        self.last_recv_time: float | None = None  # local clock, when the last decoded message arrived
        self._undeclare: Callable[[], None] | None = None

    @property
    def drops(self) -> int:
        return self.slot.drops

    def oversized(self, n: int) -> bool:
        """True, and counted as a decode error, for a payload of ``n`` bytes over this topic's limit."""
        return _refuse_oversized(self, self.topic.id, n, self.max_bytes)

    def _deliver(self, payload: bytes | memoryview) -> None:
        if self.oversized(len(payload)):
            return
        self.rate.tick()
        t_recv = self.bus.clock.now()
        if self.callback is None:
            self.slot.push((t_recv, bytes(payload) if isinstance(payload, memoryview) else payload))
            return
        msg = self._decode(payload, t_recv)
        if msg is not None:
            try:
                self.callback(msg)
            except Exception:  # a bad handler must not kill the transport thread
                log.exception("handler for %s failed", self.topic.id)

    def _decode(self, payload: bytes | memoryview, t_recv: float) -> M | None:
        try:
            msg = m.decode(payload, self.topic.msg)
        except m.DecodeError as exc:
            self.decode_errors += 1
            self.bus.decode_errors += 1
            log_drop(self.topic.id, f"a bad {self.topic.id} message: {exc}")
            return None
        msg.header.stamp(f"{self.bus.service}:{self.topic.name}:recv", t_recv)
        self.last_recv_time = t_recv
        return msg  # type: ignore[return-value]

    def recv(self, timeout: float | None = None) -> M | None:
        """Next message (the latest one for latest-only topics), or None after ``timeout`` s."""
        while True:
            item = self.slot.pop(timeout)
            if item is None:
                return None
            msg = self._decode(item[1], item[0])
            if msg is not None:
                return msg

    def latest(self) -> M | None:
        return self.recv(timeout=None)

    def close(self) -> None:
        self.slot.close()
        if self._undeclare is not None:
            self._undeclare()
            self._undeclare = None


class Watch:
    """A bus-wide watch (every service's status, or liveliness tokens) with a callback.

    Like a callback ``Subscription``: payloads that do not decode are counted (here and on the
    bus) and skipped, and a failing callback is logged without reaching the transport thread."""

    def __init__(self, bus: BaseBus, what: str) -> None:
        self.bus = bus
        self.what = what
        self.count = 0
        self.decode_errors = 0
        self._undeclare: Callable[[], None] | None = None

    def _call(self, callback: Callable[..., None], *args: Any) -> None:
        self.count += 1
        try:
            callback(*args)
        except Exception:  # a bad handler must not kill the transport thread
            log.exception("handler for %s failed", self.what)

    def oversized(self, n: int, msg_type: type[m.Message]) -> bool:
        """True, and counted as a decode error, for a payload of ``n`` bytes over ``msg_type``'s limit."""
        return _refuse_oversized(self, self.what, n, payload_limit(msg_type))

    def _deliver(self, payload: bytes | memoryview, msg_type: type[M], callback: Callable[[M], None]) -> None:
        if self.oversized(len(payload), msg_type):
            return
        try:
            msg = m.decode(payload, msg_type)
        except m.DecodeError as exc:
            self.decode_errors += 1
            self.bus.decode_errors += 1
            log_drop(self.what, f"a bad {self.what} message: {exc}")
            return
        self._call(callback, msg)

    def close(self) -> None:
        undeclare, self._undeclare = self._undeclare, None
        if undeclare is not None:
            try:
                undeclare()
            except Exception:
                pass


def service_of_key(key: Any) -> str | None:
    """The service chunk of a per-service key (``<prefix>/<rig>/<service>/<leaf>``), else None."""
    parts = str(key).split("/")
    return parts[2] if len(parts) == 4 else None


class Publisher(Generic[M]):
    def __init__(
        self,
        bus: BaseBus,
        topic: tp.Topic,
        send: Callable[[bytes], None],
        matching: Callable[[], bool],
        close: Callable[[], None] | None = None,
    ) -> None:
        self.bus = bus
        self._close = close
        self.topic = topic
        self._send = send
        self._matching = matching
        self._seq = 0
        self.rate = RateMeter()
        self._lock = threading.Lock()

    def put(self, msg: M) -> M:
        """Fill in the header (source, seq, capture time if unset, a publish stamp) and send."""
        if not isinstance(msg, self.topic.msg):
            raise TypeError(f"{self.topic.id} carries {self.topic.msg.__name__}, not {type(msg).__name__}")
        now = self.bus.clock.now()
        with self._lock:
            self._seq += 1
            h = msg.header
            if not h.source:
                h.source = self.bus.service
            h.seq = self._seq
            if h.capture_time == 0.0:
                h.capture_time = now
            h.stamp(f"{self.bus.service}:{self.topic.name}:pub", now)
            data = m.encode(msg)
            self._send(data)
        self.rate.tick()
        return msg

    def close(self) -> None:
        if self._close is not None:
            try:
                self._close()
            except Exception:
                pass
            self._close = None

    def has_subscribers(self) -> bool:
        return self._matching()

    def wait_for_subscribers(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self._matching():
                return True
            time.sleep(0.02)
        return self._matching()


class BaseBus:
    """What services and runtimes use; see ``ZenohBus`` and ``LocalBus``."""

    def __init__(self, service: str, rig: str, prefix: str, clock: Clock) -> None:
        self.service = tp.check_chunk(service, "service")
        self.rig = tp.check_chunk(rig, "rig")
        self.prefix = tp.check_chunk(prefix, "prefix")
        self.clock = clock
        self.decode_errors = 0
        self.publishers: dict[str, Publisher[Any]] = {}
        self.subscriptions: list[Subscription[Any]] = []
        self.watches: list[Watch] = []
        self.info: dict[str, str] = {}
        self.started_unix = time.time()
        self._status_pub: Any = None
        self._status_thread: threading.Thread | None = None
        self._stop = threading.Event()

    def key(self, topic: tp.Topic) -> str:
        return topic.key(self.prefix, self.rig)

    def publisher(self, topic: tp.Topic) -> Publisher[Any]:
        if topic.id not in self.publishers:
            self.publishers[topic.id] = self._make_publisher(topic)
        return self.publishers[topic.id]

    def publish(self, topic: tp.Topic, msg: M) -> M:
        return self.publisher(topic).put(msg)

    def subscribe(
        self, topic: tp.Topic, callback: Callable[[Any], None] | None = None, *, latest_only: bool | None = None
    ) -> Subscription[Any]:
        lo = QOS[topic.qos].latest_only if latest_only is None else latest_only
        sub: Subscription[Any] = Subscription(self, topic, callback, lo)
        self._attach(sub)
        self.subscriptions.append(sub)
        return sub

    def watch_status(self, callback: Callable[[m.ServiceStatus], None]) -> Watch:
        """Call ``callback`` with every service's periodic ``ServiceStatus`` on this rig."""
        w = Watch(self, "service status")
        self._watch_status(w, callback)
        self.watches.append(w)
        return w

    def watch_liveliness(self, callback: Callable[[str, bool], None], *, history: bool = True) -> Watch:
        """Call ``callback(service, alive)`` as liveliness tokens on this rig appear and go;
        with ``history`` the tokens already there are reported at once."""
        w = Watch(self, "liveliness")
        self._watch_liveliness(w, callback, history)
        self.watches.append(w)
        return w

    def status(self) -> m.ServiceStatus:
        return m.ServiceStatus(
            service=self.service,
            pid=os.getpid(),
            started_unix=self.started_unix,
            pub_hz={k: round(p.rate.hz(), 2) for k, p in self.publishers.items()},
            sub_hz={s.topic.id: round(s.rate.hz(), 2) for s in self.subscriptions},
            decode_errors=self.decode_errors,
            drops={s.topic.id: s.drops for s in self.subscriptions if s.drops},
            info=dict(self.info),
        )

    def start_status(self, period_s: float = 1.0) -> None:
        """Publish this service's ``ServiceStatus`` every ``period_s`` (Zenoh runtime only)."""
        if self._status_thread is not None:
            return

        def loop() -> None:
            while not self._stop.wait(period_s):
                try:
                    self._publish_status()
                except Exception:
                    log.exception("status publish failed")

        self._status_thread = threading.Thread(target=loop, name=f"{self.service}-status", daemon=True)
        self._status_thread.start()

    def _publish_status(self) -> None:
        raise NotImplementedError

    def _make_publisher(self, topic: tp.Topic) -> Publisher[Any]:
        raise NotImplementedError

    def _attach(self, sub: Subscription[Any]) -> None:
        raise NotImplementedError

    def _watch_status(self, watch: Watch, callback: Callable[[m.ServiceStatus], None]) -> None:
        raise NotImplementedError

    def _watch_liveliness(self, watch: Watch, callback: Callable[[str, bool], None], history: bool) -> None:
        raise NotImplementedError

    def queryable(self, topic: tp.Topic, handler: Callable[[Any], m.Message]) -> None:
        raise NotImplementedError

    def query(self, topic: tp.Topic, msg: m.Message, reply_type: type[M], timeout: float = 2.0) -> M | None:
        raise NotImplementedError

    def close(self) -> None:
        self._stop.set()
        for s in self.subscriptions:
            s.close()
        for w in self.watches:
            w.close()


# --------------------------------------------------------------------------------------------
# In-process bus
# --------------------------------------------------------------------------------------------


class LocalHub:
    """The shared 'network' of several ``LocalBus`` endpoints in one process."""

    def __init__(self) -> None:
        self.subs: dict[str, list[Subscription[Any]]] = collections.defaultdict(list)
        self.queryables: dict[str, Callable[[Any], m.Message]] = {}
        self.tap: list[Callable[[str, bytes], None]] = []


class LocalBus(BaseBus):
    def __init__(
        self,
        service: str,
        hub: LocalHub | None = None,
        *,
        rig: str = tp.DEFAULT_RIG,
        prefix: str = tp.DEFAULT_PREFIX,
        clock: Clock | None = None,
    ) -> None:
        super().__init__(service, rig, prefix, clock or RealClock())
        self.hub = hub or LocalHub()

    def _make_publisher(self, topic: tp.Topic) -> Publisher[Any]:
        key = self.key(topic)

        def send(data: bytes) -> None:
            for t in self.hub.tap:
                t(key, data)
            for s in list(self.hub.subs.get(key, ())):
                s._deliver(data)

        return Publisher(self, topic, send, lambda: bool(self.hub.subs.get(key)))

    def _attach(self, sub: Subscription[Any]) -> None:
        key = self.key(sub.topic)
        self.hub.subs[key].append(sub)
        sub._undeclare = lambda: self.hub.subs[key].remove(sub) if sub in self.hub.subs[key] else None

    def _watch_status(self, watch: Watch, callback: Callable[[m.ServiceStatus], None]) -> None:
        pass  # LocalBus endpoints publish no periodic status

    def _watch_liveliness(self, watch: Watch, callback: Callable[[str, bool], None], history: bool) -> None:
        pass  # nor declare liveliness tokens

    def queryable(self, topic: tp.Topic, handler: Callable[[Any], m.Message]) -> None:
        self.hub.queryables[self.key(topic)] = handler

    def query(self, topic: tp.Topic, msg: m.Message, reply_type: type[M], timeout: float = 2.0) -> M | None:
        handler = self.hub.queryables.get(self.key(topic))
        if handler is None:
            return None
        req = m.decode(m.encode(msg), topic.msg)
        return m.decode(m.encode(handler(req)), reply_type)

    def _publish_status(self) -> None:
        pass


# --------------------------------------------------------------------------------------------
# Zenoh
# --------------------------------------------------------------------------------------------


def zenoh_config(
    mode: str = "peer",
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
    *,
    shared_memory: bool | None = None,
    multicast: bool = False,
    config_file: str | Path | None = None,
    max_message_bytes: int | None = None,
) -> Any:
    """The one place a ``zenoh.Config`` is built.

    ``config_file`` (a deploy/ JSON5 file) is the base when given; explicit arguments override
    it.  Multicast scouting is off unless asked for, so tests and loopback stacks only talk to
    the endpoints they name.  The transport drops any message larger than ``max_message_bytes``
    (default ``TRANSPORT_MAX_MESSAGE``) before reassembling it, so an oversized message costs a
    receiver no memory before the per-topic limits apply.
    """
    import zenoh

    conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router, not {mode!r}")
    conf.insert_json5("mode", json.dumps(mode))
    connect, listen = list(connect), list(listen)
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    if shared_memory is not None:
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(bool(shared_memory)))
    cap = TRANSPORT_MAX_MESSAGE if max_message_bytes is None else int(max_message_bytes)
    conf.insert_json5("transport/link/rx/max_message_size", json.dumps(cap))
    # Keep retrying a router or peer that is not up yet (or restarts) instead of giving up.
    if mode != "router":
        conf.insert_json5("connect/timeout_ms", json.dumps(-1))
        conf.insert_json5("connect/exit_on_failure", json.dumps(False))
    return conf


def open_session(conf: Any) -> Any:
    import zenoh

    zenoh.init_log_from_env_or("error")
    return zenoh.open(conf)


def _priority(name: str) -> Any:
    import zenoh

    return getattr(zenoh.Priority, name)


class ZenohBus(BaseBus):
    def __init__(
        self,
        session: Any,
        service: str,
        *,
        rig: str = tp.DEFAULT_RIG,
        prefix: str = tp.DEFAULT_PREFIX,
        clock: Clock | None = None,
        alive: bool = True,
    ) -> None:
        super().__init__(service, rig, prefix, clock or RealClock())
        self.session = session
        self._token = session.liveliness().declare_token(tp.liveliness_key(service, prefix, rig)) if alive else None
        self._queryables: list[Any] = []

    def _make_publisher(self, topic: tp.Topic) -> Publisher[Any]:
        import zenoh

        q = QOS[topic.qos]
        zp = self.session.declare_publisher(
            self.key(topic),
            congestion_control=zenoh.CongestionControl.BLOCK
            if q.congestion == "block"
            else zenoh.CongestionControl.DROP,
            priority=_priority(q.priority),
            express=q.express,
        )
        return Publisher(self, topic, zp.put, lambda: bool(zp.matching_status.matching), zp.undeclare)

    def _attach(self, sub: Subscription[Any]) -> None:
        def on_sample(sample: Any) -> None:
            if not sub.oversized(len(sample.payload)):  # before copying it out of Zenoh
                sub._deliver(sample.payload.to_bytes())

        zs = self.session.declare_subscriber(self.key(sub.topic), on_sample)
        sub._undeclare = zs.undeclare

    def _watch_status(self, watch: Watch, callback: Callable[[m.ServiceStatus], None]) -> None:
        def on_sample(sample: Any) -> None:
            if not watch.oversized(len(sample.payload), m.ServiceStatus):
                watch._deliver(sample.payload.to_bytes(), m.ServiceStatus, callback)

        zs = self.session.declare_subscriber(tp.status_pattern(self.prefix, self.rig), on_sample)
        watch._undeclare = zs.undeclare

    def _watch_liveliness(self, watch: Watch, callback: Callable[[str, bool], None], history: bool) -> None:
        import zenoh

        def on_sample(sample: Any) -> None:
            name = service_of_key(sample.key_expr)
            if name is not None:
                watch._call(callback, name, sample.kind != zenoh.SampleKind.DELETE)

        zs = self.session.liveliness().declare_subscriber(
            tp.liveliness_pattern(self.prefix, self.rig), on_sample, history=history
        )
        watch._undeclare = zs.undeclare

    def queryable(self, topic: tp.Topic, handler: Callable[[Any], m.Message]) -> None:
        key = self.key(topic)

        def on_query(query: Any) -> None:
            try:
                n, limit = len(query.payload) if query.payload is not None else 0, payload_limit(topic.msg)
                if n > limit:
                    raise m.DecodeError(f"payload of {n} bytes exceeds the limit {limit}")
                payload = query.payload.to_bytes() if query.payload is not None else b""
                req = m.decode(payload, topic.msg)
            except m.DecodeError as exc:
                self.decode_errors += 1
                query.reply_err(str(exc).encode())
                return
            try:
                reply = handler(req)
                query.reply(key, m.encode(reply))
            except Exception as exc:
                log.exception("query handler for %s failed", topic.id)
                query.reply_err(str(exc).encode())

        self._queryables.append(self.session.declare_queryable(key, on_query))

    def query(self, topic: tp.Topic, msg: m.Message, reply_type: type[M], timeout: float = 2.0) -> M | None:
        msg.header.source = msg.header.source or self.service
        msg.header.stamp(f"{self.service}:{topic.name}:query", self.clock.now())
        for reply in self.session.get(self.key(topic), payload=m.encode(msg), timeout=timeout):
            if reply.ok is not None:
                try:
                    if len(reply.ok.payload) > payload_limit(reply_type):
                        raise m.DecodeError("reply over its size limit")
                    return m.decode(reply.ok.payload.to_bytes(), reply_type)
                except m.DecodeError:
                    self.decode_errors += 1
                    return None
        return None

    def _publish_status(self) -> None:
        if self._status_pub is None:
            self._status_pub = self.session.declare_publisher(tp.status_key(self.service, self.prefix, self.rig))
        st = self.status()
        st.header.source = self.service
        st.header.capture_time = self.clock.now()
        self._status_pub.put(m.encode(st))

    def close(self) -> None:
        super().close()
        for q in self._queryables:
            try:
                q.undeclare()
            except Exception:
                pass
        self._queryables.clear()
        for p in self.publishers.values():
            p.close()
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:
                pass
            self._token = None


def alive_services(
    session: Any, prefix: str = tp.DEFAULT_PREFIX, rig: str = tp.DEFAULT_RIG, timeout: float = 1.0
) -> list[str]:
    """Names of the services whose liveliness token is visible now."""
    names = set()
    for reply in session.liveliness().get(tp.liveliness_pattern(prefix, rig), timeout=timeout):
        if reply.ok is not None:
            parts = str(reply.ok.key_expr).split("/")
            if len(parts) == 4:
                names.add(parts[2])
    return sorted(names)


def collect_status(
    session: Any, seconds: float, prefix: str = tp.DEFAULT_PREFIX, rig: str = tp.DEFAULT_RIG
) -> dict[str, m.ServiceStatus]:
    """Listen for ``seconds`` and return the latest ServiceStatus of each service heard."""
    latest: dict[str, m.ServiceStatus] = {}
    lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        if len(sample.payload) > payload_limit(m.ServiceStatus):
            return
        try:
            st = m.decode(sample.payload.to_bytes(), m.ServiceStatus)
        except m.DecodeError:
            return
        with lock:
            latest[st.service] = st

    sub = session.declare_subscriber(tp.status_pattern(prefix, rig), on_sample)
    time.sleep(seconds)
    sub.undeclare()
    return latest
