"""The process shell every service shares: settings, Zenoh session, bus, status, clean shutdown.

A service module provides a class with ``__init__(bus, settings)``, ``run(stop: threading.Event)``
and optionally ``close()``; ``run_service`` does the rest: loads settings (exits 2 naming the bad
field), opens the session described by ``settings.zenoh``, declares liveliness, publishes status
every ``status_period_s`` and turns SIGINT/SIGTERM into ``stop``.
"""

from __future__ import annotations

import argparse
import logging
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
    session = session_for(settings)
    bus = ZenohBus(session, name, rig=settings.rig, prefix=settings.prefix)
    try:
        svc = factory(bus, settings)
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
