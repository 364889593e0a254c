"""Device interfaces: one per device kind, each with a registry of backends chosen by configuration.

A lab adds its real driver by subclassing the interface and registering it under a name
(``@register_robot("sher2")``) in a module named by an ``eyesurg.devices`` entry point of its
package; the twin's simulated backends register themselves under ``"sim"`` exactly the same way
(``shared.twin.drivers``, named by this project's own entry point), so every script runs end to end
against either.  ``make_robot(name, context, **options)`` builds one: ``options`` are the backend's
own settings (the ``options`` mapping of a device's settings), ``context`` what the process gives
every backend (its clock, its bus, a seed; see ``DeviceContext``).

Method names follow the CRTK convention used by surgical robot stacks (``measured_js``,
``measured_cp``, ``setpoint_js``, ``servo_jv``, ``move_jp``, ``operating_state``).
All quantities are SI (m, s, rad, V).
"""

from __future__ import annotations

import abc
import enum
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any, TypeVar

import numpy as np


class OperatingState(str, enum.Enum):
    DISABLED = "DISABLED"
    ENABLED = "ENABLED"
    PAUSED = "PAUSED"
    FAULT = "FAULT"


@dataclass
class JointState:
    position: np.ndarray  # (5,) joint positions [m, m, m, rad, rad]
    velocity: np.ndarray  # (5,) joint velocities
    time: float  # s, driver clock when measured


@dataclass
class Frame:
    """One microscope camera image as the driver produced it."""

    image: np.ndarray  # (H, W, 3) uint8 RGB
    capture_time: float  # s, exposure midpoint on the driver's clock
    exposure_s: float = 0.0
    # The microscope's zoom at capture, relative to its nominal setting (None: the driver cannot tell).
    magnification: float | None = None


@dataclass
class ScanCommand:
    """A linear galvo scan V(t) = v0 + t * dv, t in (-1, 1)."""

    v0: np.ndarray  # (2,) V
    dv: np.ndarray  # (2,) V
    n_alines: int = 512


@dataclass
class RawBScan:
    image: np.ndarray  # (depth, n_alines) float32 or uint8, depth along rows
    start_time: float  # s, first A-line
    end_time: float  # s, last A-line
    v0: np.ndarray  # (2,) V actually applied (after clamping)
    dv: np.ndarray  # (2,) V
    aline_spacing: float  # m between A-lines along the scan
    depth_spacing: float  # m per depth pixel
    extras: dict[str, Any] = field(default_factory=dict)


@dataclass(eq=False)
class DeviceContext:
    """What a process hands every device backend it builds, beside the backend's own options.

    ``clock``: the process's clock (a ``RealClock`` live, the ``SimClock`` in lockstep).  ``bus``: the
    process's bus, for backends that exchange data with other processes (the twin's devices receive
    the simulated robot's pose over it).  ``seed`` and ``eye``: for simulated backends (the twin's
    noise, and which of its eyes it simulates); real drivers ignore them.  ``links``:
    in-process connections between backends of one process, by name (the lockstep runtime gives the
    twin's camera and scanner the simulated robot's ``truth`` and one shared ``rig``).  Backends built
    with the same context belong to one process and may share state through it.
    """

    clock: Any = None
    bus: Any = None
    seed: int = 0
    eye: str = "eye1"
    links: dict[str, Any] = field(default_factory=dict)


class RobotDriver(abc.ABC):
    """A 5-DOF robot that holds the needle (the Steady-Hand Eye Robot or a lab's own)."""

    @abc.abstractmethod
    def enable(self) -> None: ...

    @abc.abstractmethod
    def disable(self) -> None: ...

    @abc.abstractmethod
    def operating_state(self) -> OperatingState: ...

    @abc.abstractmethod
    def measured_js(self) -> JointState: ...

    @abc.abstractmethod
    def servo_jv(self, qdot: np.ndarray) -> None:
        """Command joint velocities; a driver holds still if no command arrives for a while."""

    @abc.abstractmethod
    def hold(self) -> None:
        """Stop all motion now (zero velocity)."""

    def close(self) -> None:  # noqa: B027 - optional
        pass


class CameraDriver(abc.ABC):
    """The microscope camera."""

    width: int = 640
    height: int = 480
    rate_hz: float = 30.0

    @abc.abstractmethod
    def read(self) -> Frame:
        """Block until the next frame is available and return it."""

    def close(self) -> None:  # noqa: B027
        pass


class OCTScanner(abc.ABC):
    """A galvo-steered OCT engine producing B-scans along the commanded line."""

    #: A simulated scanner (the twin's): the OCT service may calibrate it by itself at start.
    simulated: bool = False

    @abc.abstractmethod
    def set_scan(self, scan: ScanCommand) -> None:
        """Scan used from the next B-scan on."""

    @abc.abstractmethod
    def acquire(self) -> RawBScan:
        """Block until the next B-scan along the current scan line is complete."""

    @abc.abstractmethod
    def voltage_limits(self) -> tuple[np.ndarray, np.ndarray]: ...

    @abc.abstractmethod
    def point_beam(self, v: np.ndarray) -> None:
        """Park the beam at voltages ``v`` (for calibration with the laser viewing card)."""

    @abc.abstractmethod
    def set_viewing_card(self, enabled: bool) -> None:
        """Laser viewing card in/out of the field: the aiming spot shows in the camera image."""

    def close(self) -> None:  # noqa: B027
        pass


T = TypeVar("T")
_ROBOTS: dict[str, Callable[..., RobotDriver]] = {}
_CAMERAS: dict[str, Callable[..., CameraDriver]] = {}
_SCANNERS: dict[str, Callable[..., OCTScanner]] = {}


def _register(table: dict[str, Callable[..., Any]], name: str) -> Callable[[T], T]:
    def deco(factory: T) -> T:
        table[name] = factory  # type: ignore[assignment]
        return factory

    return deco


def register_robot(name: str):
    return _register(_ROBOTS, name)


def register_camera(name: str):
    return _register(_CAMERAS, name)


def register_scanner(name: str):
    return _register(_SCANNERS, name)


ENTRY_POINT_GROUP = "eyesurg.devices"
_loaded_plugins = False


def load_backends() -> None:
    """Import every module named by an ``eyesurg.devices`` entry point (each registers its backends)."""
    global _loaded_plugins
    if _loaded_plugins:
        return
    _loaded_plugins = True
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        ep.load()


def _make(
    table: dict[str, Callable[..., Any]], kind: str, name: str, context: DeviceContext | None, options: dict[str, Any]
) -> Any:
    if name not in table:
        load_backends()
    if name not in table:
        known = ", ".join(sorted(table)) or "none"
        raise KeyError(
            f"no {kind} backend named {name!r} (known: {known}; a backend registers itself in a module "
            f"named by an {ENTRY_POINT_GROUP!r} entry point: is its package installed?)"
        )
    if context is not None:
        options = {**options, "context": context}
    return table[name](**options)


def make_robot(name: str, context: DeviceContext | None = None, **options: Any) -> RobotDriver:
    return _make(_ROBOTS, "robot", name, context, options)


def make_camera(name: str, context: DeviceContext | None = None, **options: Any) -> CameraDriver:
    return _make(_CAMERAS, "camera", name, context, options)


def make_scanner(name: str, context: DeviceContext | None = None, **options: Any) -> OCTScanner:
    return _make(_SCANNERS, "OCT scanner", name, context, options)
