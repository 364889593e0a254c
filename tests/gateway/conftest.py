"""Gateway test fixtures: the app on an in-process LocalBus, with test-side publishers."""

from __future__ import annotations

import pytest
from gw_support import Rig, make_client

from shared.bus import LocalHub


@pytest.fixture()
def hub() -> LocalHub:
    return LocalHub()


@pytest.fixture()
def rig(hub) -> Rig:
    return Rig(hub)


@pytest.fixture()
def client(hub):
    with make_client(hub) as c:
        yield c
