"""The robot service (the paper's robot computer): thin Zenoh shell around ``RobotNode``.

Runs the control cycle at the configured rate on the wall clock.  It starts in a safe state and
a restarted service never resumes a motion by itself: by default (``start_latched``) it comes up
with the e-stop latched and the task state says so; the operator checks the robot and presses
reset, which (no sclera point being recorded yet) returns the workflow to ``wait_entry``.  This is
also how ``make run`` starts on the twin.  ``start_latched: false`` (or
``EYESURG_START_LATCHED=0``) starts directly in ``wait_entry``, for unattended simulation.  The twin's
simulated robot publishes its true tool state on the sim-only truth key itself, for the simulated
camera and OCT in the other services.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from dataclasses import replace

from pydantic import Field

from services.robot.logic.settings import RobotSettings as LogicSettings
from services.robot.logic.types import CommandKind, OperatorCommand
from services.robot.node import RobotNode
from shared.bus import ZenohBus
from shared.devices import DeviceContext, make_robot
from shared.service import run_service
from shared.settings import DeviceSettings, ServiceSettings

log = logging.getLogger(__name__)

#: How long the control thread may keep the interpreter before a waiting thread (the e-stop's transport
#: callback) gets it: Python's default is 5 ms, a quarter of a 50 Hz cycle.  The solver itself runs
#: without holding it.
SWITCH_INTERVAL_S = 0.001


class RobotServiceSettings(ServiceSettings):
    """The robot service: its driver, its safe start, and every tunable of the robot logic (``logic``:
    workflow, MPC, supervisor; e.g. ``EYESURG_LOGIC__MPC__RATE_HZ=100`` or ``logic: {workflow:
    {auto_start: true}}`` in the host YAML)."""

    robot: DeviceSettings = Field(default_factory=DeviceSettings)
    start_latched: bool = True  # come up with the e-stop engaged: a restart never moves by itself
    logic: LogicSettings = Field(default_factory=LogicSettings)
    #: The real-time FIFO priority the service asks for its threads at start, where the host permits it (Linux,
    #: root or CAP_SYS_NICE: a container needs ``cap_add: [SYS_NICE]``); 0 leaves its scheduling as started.
    #: ``eyesurg up`` and the live trials set it from ``eyesurg.hosts.REALTIME_PRIORITY``.
    realtime_priority: int = Field(default=0, ge=0, le=99)


class RobotService:
    def __init__(self, bus: ZenohBus, settings: RobotServiceSettings) -> None:
        context = DeviceContext(clock=bus.clock, bus=bus, seed=settings.seed, eye=settings.eye)
        self.driver = make_robot(settings.robot.type, context, **settings.robot.options)
        logic = settings.logic
        if logic.mpc.solve_time_limit_s is None:  # a solve may take most of a cycle, never more
            logic = replace(logic, mpc=replace(logic.mpc, solve_time_limit_s=0.8 / logic.mpc.rate_hz))
        self.node = RobotNode(bus, self.driver, logic)
        self.period = 1.0 / logic.mpc.rate_hz
        if settings.start_latched:
            self.driver.hold()
            self.node.loop.handle(
                OperatorCommand(
                    CommandKind.ESTOP,
                    bus.clock.now(),
                    note="robot service started or restarted; nothing moves until reset",
                )
            )
        bus.info["driver"] = settings.robot.type
        if settings.realtime_priority > 0:
            _request_fifo(settings.realtime_priority)
        bus.info["scheduling"] = _scheduling()

    def run(self, stop: threading.Event) -> None:
        sys.setswitchinterval(SWITCH_INTERVAL_S)  # this process is the robot service's own
        next_t = time.monotonic()
        overruns = 0
        while not stop.is_set():
            try:
                self.node.control_step()
            except Exception:
                log.exception("control step failed: holding")
                self.driver.hold()
            next_t += self.period
            delay = next_t - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            else:
                overruns += 1
                next_t = time.monotonic()
                self.node.bus.info["control_overruns"] = str(overruns)

    def close(self) -> None:
        self.node.close()


def _request_fifo(priority: int) -> None:
    """Every thread of this process (the bus's included) under the FIFO policy at ``priority``; threads started
    later inherit it.  Where the host refuses, scheduling stays as it was and the log says so."""
    if not hasattr(os, "sched_setscheduler") or os.sched_getscheduler(0) == os.SCHED_FIFO:
        return
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(priority))
        except ProcessLookupError:  # that thread ended meanwhile
            continue
        except OSError as exc:
            log.warning("real-time priority %d refused (%s): running under normal scheduling", priority, exc)
            return


def _scheduling() -> str:
    """This process's CPU scheduling, for ``eyesurg status``: the real-time FIFO policy where the host granted it."""
    if not hasattr(os, "sched_getscheduler"):
        return "default"
    if os.sched_getscheduler(0) == os.SCHED_FIFO:
        return f"fifo, priority {os.sched_getparam(0).sched_priority}"
    return f"normal, nice {os.nice(0)}"


def main(argv: list[str] | None = None) -> int:
    return run_service("robot", RobotServiceSettings, RobotService, argv)
