"""Shared fixtures: real Zenoh sessions on loopback (multicast off, explicit endpoints, free ports)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
from hypothesis import settings as hypothesis_settings

from shared.threads import configure

configure()  # the test process and every service it spawns: passive OpenMP waits, capped pools

# Property tests are derandomized in the suite so CI is reproducible; set EYESURG_FUZZ_RANDOM=1 to
# explore new examples locally.
hypothesis_settings.register_profile("suite", derandomize=not os.environ.get("EYESURG_FUZZ_RANDOM"), deadline=None)
hypothesis_settings.load_profile("suite")

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@pytest.fixture()
def zenoh_port() -> int:
    from eyesurg.launcher import free_port

    return free_port()


@pytest.fixture()
def zenoh_router(zenoh_port):
    """A router-mode session on a free loopback port; yields its endpoint."""
    from shared.bus import open_session, zenoh_config

    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    session = open_session(zenoh_config("router", listen=[endpoint]))
    yield endpoint
    session.close()


@pytest.fixture()
def peer_factory(zenoh_router):
    """Open peer sessions connected to the router; all are closed at teardown."""
    from shared.bus import open_session, zenoh_config

    opened = []

    def make(shared_memory: bool = False):
        s = open_session(zenoh_config("peer", connect=[zenoh_router], shared_memory=shared_memory))
        opened.append(s)
        return s

    yield make
    for s in opened:
        s.close()


@pytest.fixture()
def stack_env(zenoh_router):
    """Environment for service processes connected to the test router."""
    from eyesurg.launcher import stack_env as make_env

    port = int(zenoh_router.rsplit(":", 1)[1])
    return make_env(port, {"EYESURG_LOG_LEVEL": "WARNING"})
