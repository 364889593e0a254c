"""The process shell every service shares: settings, Zenoh session, bus, status, clean shutdown.

A service module provides a class with ``__init__(bus, settings)``, ``run(stop: threading.Event)``
and optionally ``close()``; ``run_service`` does the rest: loads settings (exits 2 naming the bad
field), opens the session described by ``settings.zenoh``, declares liveliness, publishes status
every ``status_period_s`` and turns SIGINT/SIGTERM into ``stop``.  A stop that comes while the service is
still being built (loading weights, exporting a graph: tens of seconds on a busy machine) ends the process
at once: nothing has been published or commanded yet, and a launcher must not leave it running orphaned.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
from collections.abc import Callable
from typing import Any, Protocol

from shared.bus import ZenohBus, open_session, zenoh_config
from shared.settings import ServiceSettings, SettingsError, load_settings
from shared.signals import stop_on_signals
from shared.threads import configure

log = logging.getLogger(__name__)


class Service(Protocol):
    def run(self, stop: threading.Event) -> None: ...


def session_for(settings: ServiceSettings) -> Any:
    z = settings.zenoh
    return open_session(
        zenoh_config(
            z.mode, z.connect, z.listen, shared_memory=z.shared_memory, multicast=z.multicast, config_file=z.config_file
        )
    )


def run_service(
    name: str,
    settings_cls: type[ServiceSettings],
    factory: Callable[[ZenohBus, Any], Service],
    argv: list[str] | None = None,
) -> int:
    configure()
    ap = argparse.ArgumentParser(prog=f"eyesurg-{name}", description=f"the {name} service")
    ap.add_argument("--config", help="YAML settings file (default: $EYESURG_CONFIG, then built-in defaults)")
    args = ap.parse_args(argv)
    try:
        settings = load_settings(settings_cls, args.config)
    except SettingsError as exc:
        print(f"eyesurg-{name}: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(level=settings.log_level.upper(), format=f"%(asctime)s {name} %(levelname)s %(message)s")
    stop = threading.Event()
    stop_on_signals(stop)
    starting = _Starting(stop)
    session = session_for(settings)
    bus = ZenohBus(session, name, rig=settings.rig, prefix=settings.prefix)
    try:
        svc = factory(bus, settings)
        starting.started()  # from now on a stop goes through ``run`` and ``close``
    except Exception as exc:
        log.error("could not start: %s", exc)
        print(f"eyesurg-{name}: could not start: {exc}", file=sys.stderr)
        bus.close()
        session.close()
        return 3
    bus.start_status(settings.status_period_s)
    try:
        svc.run(stop)
    finally:
        close = getattr(svc, "close", None)
        if close is not None:
            try:
                close()
            except Exception:
                log.exception("close failed")
        bus.close()
        session.close()
    return 0


class _Starting:
    """Until ``started()``, a stop exits the process (status 0); the lock keeps the two from crossing."""

    def __init__(self, stop: threading.Event) -> None:
        self._lock = threading.Lock()
        self._started = False
        self._stop = stop
        threading.Thread(target=self._watch, name="stop-while-starting", daemon=True).start()

    def started(self) -> None:
        with self._lock:
            self._started = True

    def _watch(self) -> None:
        self._stop.wait()
        with self._lock:
            if not self._started:
                log.info("stopped while starting")
                os._exit(0)
