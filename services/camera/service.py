"""The camera service: the microscope camera's driver behind a ``CameraNode``, on the bus.

The driver comes from the device registry (``device.type``: ``sim`` for the twin's camera, or a
lab's registered backend); the twin's camera sees the needle where the simulated robot, in the
robot service, puts it.
"""

from __future__ import annotations

import threading

from services.camera.node import CameraNode
from services.camera.settings import CameraServiceSettings
from shared.bus import ZenohBus
from shared.devices import DeviceContext, make_camera
from shared.service import run_service


class CameraService:
    def __init__(self, bus: ZenohBus, settings: CameraServiceSettings) -> None:
        context = DeviceContext(clock=bus.clock, bus=bus, seed=settings.seed, eye=settings.eye)
        driver = make_camera(settings.device.type, context, **settings.device.options)
        self.node = CameraNode(bus, settings, driver, clock=bus.clock)
        bus.info["driver"] = settings.device.type

    def run(self, stop: threading.Event) -> None:
        self.node.run(stop)


def main(argv: list[str] | None = None) -> int:
    return run_service("camera", CameraServiceSettings, CameraService, argv)
