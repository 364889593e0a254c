"""SIGTERM to a process polling its stop event ends it.  Setting the event from the signal handler
itself deadlocks such a process most of the time (the handler runs while the main thread holds the
event's lock); ``shared.signals`` must not."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

_WAITER = """
import threading
from shared.signals import stop_on_signals
stop = threading.Event()
stop_on_signals(stop)
print("ready", flush=True)
while not stop.wait(0):  # mostly inside the event's lock
    pass
print("stopped", flush=True)
"""


def test_sigterm_stops_a_process_polling_its_stop_event():
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    for _ in range(10):
        p = subprocess.Popen([sys.executable, "-c", _WAITER], stdout=subprocess.PIPE, text=True, env=env)
        try:
            assert p.stdout is not None and p.stdout.readline().strip() == "ready"
            time.sleep(0.01)
            p.send_signal(signal.SIGTERM)
            out, _ = p.communicate(timeout=10)
        finally:
            p.kill()
        assert p.returncode == 0 and "stopped" in out


_SLOW_START = """
import sys, time
from shared.service import run_service
from shared.settings import ServiceSettings

def build(bus, settings):
    print("building", flush=True)
    for _ in range(600):  # loading weights on a busy machine (Python code: signal handlers get to run)
        time.sleep(0.1)

sys.exit(run_service("slow", ServiceSettings, build, []))
"""


def test_a_service_stopped_while_it_is_still_being_built_exits_at_once():
    env = {
        **os.environ,
        "PYTHONPATH": os.getcwd(),
        "EYESURG_ZENOH__MODE": "peer",
        "EYESURG_ZENOH__CONNECT": "[]",
        "EYESURG_ZENOH__MULTICAST": "false",
    }
    p = subprocess.Popen([sys.executable, "-c", _SLOW_START], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == "building"
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=20)
        assert p.returncode == 0 and time.monotonic() - t0 < 10
    finally:
        p.kill()
