"""Simulated device backends (registered as ``"sim"``): robot, microscope camera, OCT scanner.

They implement ``shared.devices`` exactly, so steering code cannot tell them from lab drivers except
by image content and timing.  Time comes from the ``clock`` they are given: with ``RealClock`` they
block in real time, with ``SimClock`` (lockstep) ``read()`` / ``acquire()`` advance it.

Built through the registry (``make_camera("sim", context, **options)``) they take what they need from
the ``DeviceContext``: its clock and seed, and the twin's world of that context (``_World``): one
``Rig`` that the camera and scanner of one process share (the viewing card and the aiming beam), and
the true tool state.  In one process the context's ``links`` give them the simulated robot's
``truth`` (its ``truth_at``) and the ``rig``; across processes the world subscribes to the sim-only
truth topic on the context's bus (``SimTruthFeed``), which the simulated robot publishes after every
command when its context has a bus.  ``on_truth`` (optional) receives the labels of every frame /
B-scan, for evaluation.

Options and keywords (all optional): ``eye`` (name), ``config`` (a ``TwinConfig`` or a rig YAML
path), and, for in-process use without a context, ``clock``, ``seed``, ``rig``, ``truth``; the robot
also takes ``q0`` and ``enabled``, the scanner ``max_rate_hz``, camera and scanner ``extrapolate``
(carry the latest truth forward to the render time).
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

from shared import topics as tp
from shared.clock import Clock, RealClock
from shared.devices import (
    CameraDriver,
    DeviceContext,
    Frame,
    JointState,
    OCTScanner,
    OperatingState,
    RawBScan,
    RobotDriver,
    ScanCommand,
    register_camera,
    register_robot,
    register_scanner,
)
from shared.twin.bscan import BScanGeometry, BScanRenderer
from shared.twin.config import TwinConfig
from shared.twin.feed import SimTruthFeed, truth_message
from shared.twin.microscope import MicroscopeRenderer
from shared.twin.rig import Rig
from shared.twin.robot_sim import RobotSim
from shared.twin.tool import ToolTruth
from shared.twin.truth import bscan_label, microscope_label

TruthSource = Callable[[float], ToolTruth]


def _rig(rig: Rig | None, config: TwinConfig | str | Path | None, eye: str) -> Rig:
    if rig is not None:
        return rig
    return Rig(config, eye)


@dataclass(eq=False)
class _World:
    """The twin as the backends of one ``DeviceContext`` see it: one rig, one source of truth."""

    rig: Rig
    truth: TruthSource | None
    feed: SimTruthFeed | None
    users: int = 0


_WORLDS: weakref.WeakKeyDictionary[DeviceContext, _World] = weakref.WeakKeyDictionary()


def _world(
    context: DeviceContext,
    eye: str,
    config: TwinConfig | str | Path | None,
    extrapolate: bool = True,
    wants_truth: bool = True,
) -> _World:
    w = _WORLDS.get(context)
    if w is None:
        w = _World(context.links.get("rig") or Rig(config, eye), context.links.get("truth"), None)
        _WORLDS[context] = w
    if wants_truth and w.truth is None and context.bus is not None:
        rig = w.rig
        w.feed = SimTruthFeed(context.bus, extrapolate=extrapolate, fallback=lambda t: rig.static_truth(None, t))
        w.truth = cast(TruthSource, w.feed.truth)  # with a fallback it always has a truth
    w.users += 1
    return w


def _release(context: DeviceContext | None) -> None:
    w = _WORLDS.get(context) if context is not None else None
    if w is None:
        return
    w.users -= 1
    if w.users <= 0:
        if w.feed is not None:
            w.feed.close()
        del _WORLDS[context]  # type: ignore[arg-type]


class _Wired:
    """Clock, seed, rig and truth of one simulated backend: given explicitly or taken from its context."""

    def __init__(
        self,
        context: DeviceContext | None,
        clock: Clock | None,
        seed: int | None,
        rig: Rig | None,
        config: TwinConfig | str | Path | None,
        eye: str | None,
        truth: TruthSource | None,
        extrapolate: bool = True,
        wants_truth: bool = True,
    ) -> None:
        self.context = context
        if context is not None and eye is None:
            eye = context.eye
        eye = eye or "eye1"
        world = _world(context, eye, config, extrapolate, wants_truth) if context is not None else None
        self.clock = clock or (context.clock if context is not None and context.clock is not None else RealClock())
        self.seed = int(seed if seed is not None else (context.seed if context is not None else 0))
        self.rig = rig or (world.rig if world is not None else Rig(config, eye))
        self.truth = truth if truth is not None else (world.truth if world is not None and wants_truth else None)


@register_robot("sim")
class SimRobot(RobotDriver):
    """The Steady-Hand Eye Robot holding the pipette, with latency, servo lag, limits and encoders."""

    def __init__(
        self,
        *,
        clock: Clock | None = None,
        seed: int | None = None,
        eye: str | None = None,
        rig: Rig | None = None,
        config: TwinConfig | str | Path | None = None,
        q0: np.ndarray | None = None,
        enabled: bool = False,
        truth: Any = None,
        on_truth: Callable[[dict], None] | None = None,
        context: DeviceContext | None = None,
    ) -> None:
        w = _Wired(context, clock, seed, rig, config, eye, None, wants_truth=False)
        self.context = context
        self.clock = w.clock
        self.rig = w.rig
        self.seed = w.seed
        # Across processes the twin's camera and OCT see the needle where this robot puts it.
        bus = context.bus if context is not None else None
        self._truth_pub = bus.publisher(tp.SIM_TRUTH) if bus is not None else None
        cfg = self.rig.cfg
        q_start = cfg.start_q_array() if q0 is None else np.asarray(q0, dtype=float)
        self.sim = RobotSim(self.rig.model, cfg.robot, self.rig.eye, q_start, t0=self.clock.now())
        self.sim.enabled = bool(enabled)
        self._fault = False
        self._on_truth = on_truth

    # ---- sim-only ----
    @property
    def model(self):
        return self.rig.model

    @property
    def start_q(self) -> np.ndarray:
        return self.rig.cfg.start_q_array()

    @property
    def p_rcm(self) -> np.ndarray:
        """Sclera entry point (robot frame, m) fixed by the start configuration."""
        return self.rig.cfg.p_rcm()

    def step_to(self, t: float) -> None:
        self.sim.step_to(t)

    def truth_at(self, t: float) -> ToolTruth:
        return self.sim.truth(t)

    def truth_now(self) -> ToolTruth:
        return self.sim.truth(self.clock.now())

    def reset(self, q: np.ndarray | None = None) -> None:
        self.sim.reset(self.start_q if q is None else q, self.clock.now())

    @property
    def max_indentation(self) -> float:
        return self.sim.max_indentation

    # ---- RobotDriver ----
    def enable(self) -> None:
        self._fault = False
        self.sim.set_enabled(True, self.clock.now())

    def disable(self) -> None:
        self.sim.set_enabled(False, self.clock.now())

    def operating_state(self) -> OperatingState:
        if self._fault:
            return OperatingState.FAULT
        return OperatingState.ENABLED if self.sim.enabled else OperatingState.DISABLED

    def measured_js(self) -> JointState:
        t = self.clock.now()
        self.sim.step_to(t)
        return JointState(position=self.sim.measured_q(), velocity=self.sim.v.copy(), time=t)

    def servo_jv(self, qdot: np.ndarray) -> None:
        self.sim.command(np.asarray(qdot, dtype=float), self.clock.now())
        self._publish_truth()

    def hold(self) -> None:
        self.sim.halt(self.clock.now())
        self._publish_truth()

    def _publish_truth(self) -> None:
        if self._truth_pub is not None:
            self._truth_pub.put(truth_message(self.truth_now()))

    def close(self) -> None:
        _release(self.context)


@register_camera("sim")
class SimCamera(CameraDriver):
    """The microscope camera: 640x480 RGB at 30 Hz, exposure midpoint stamps."""

    def __init__(
        self,
        *,
        clock: Clock | None = None,
        seed: int | None = None,
        eye: str | None = None,
        rig: Rig | None = None,
        config: TwinConfig | str | Path | None = None,
        truth: TruthSource | None = None,
        on_truth: Callable[[dict], None] | None = None,
        extrapolate: bool = True,
        context: DeviceContext | None = None,
    ) -> None:
        w = _Wired(context, clock, seed, rig, config, eye, truth, extrapolate)
        self.context = context
        self.clock = w.clock
        self.rig = w.rig
        truth, seed = w.truth, w.seed
        c = self.rig.cfg.camera
        self.width, self.height, self.rate_hz = int(c.width), int(c.height), float(c.rate_hz)
        self.truth = truth
        self.on_truth = on_truth
        self.renderer = MicroscopeRenderer(self.rig, seed)
        self.rng = np.random.default_rng([int(seed), 11])
        self._last_end: float | None = None
        self.last_truth: ToolTruth | None = None

    # sim-only controls
    def set_magnification(self, f: float) -> None:
        self.rig.set_magnification(f)

    def set_microscope_offset(self, dx: float, dy: float) -> None:
        self.rig.set_microscope_offset(dx, dy)

    def set_closed_eye(self, on: bool) -> None:
        self.rig.set_closed_eye(on)

    def _truth(self, t: float) -> ToolTruth:
        if self.truth is None:
            return self.rig.static_truth(None, t)
        return self.truth(t)

    def read(self) -> Frame:
        period = 1.0 / self.rate_hz
        t_end = (math.floor(self.clock.now() / period + 1e-9) + 1) * period
        if self._last_end is not None and t_end <= self._last_end + 1e-9:
            t_end = self._last_end + period
        self.clock.sleep_until(t_end)
        exp = float(self.rig.cfg.camera.exposure_s)
        t_cap = t_end - exp / 2
        truth = self._truth(t_cap)
        img = self.renderer.render(truth, t_cap, self.rng)
        self._last_end = t_end
        self.last_truth = truth
        if self.on_truth is not None:
            lab = microscope_label(self.rig, truth)
            self.on_truth(
                {
                    "kind": "microscope",
                    "capture_time": t_cap,
                    "tip_px": lab.tip_px.tolist(),
                    "base_px": lab.base_px.tolist(),
                    "visible": lab.visible,
                    "truth": truth.to_dict(),
                }
            )
        cam = self.rig.cfg.camera
        mag = self.rig.magnification if cam.report_magnification else None
        return Frame(image=img, capture_time=t_cap, exposure_s=exp, magnification=mag)

    def close(self) -> None:
        _release(self.context)


@register_scanner("sim")
class SimOCTScanner(OCTScanner):
    """Galvo-steered 100 kHz OCT: B-scans of 512 A-lines x 1024 depth pixels along the commanded line."""

    simulated = True

    def __init__(
        self,
        *,
        clock: Clock | None = None,
        seed: int | None = None,
        eye: str | None = None,
        rig: Rig | None = None,
        config: TwinConfig | str | Path | None = None,
        truth: TruthSource | None = None,
        on_truth: Callable[[dict], None] | None = None,
        max_rate_hz: float | None = None,
        extrapolate: bool = True,
        context: DeviceContext | None = None,
    ) -> None:
        """``max_rate_hz`` caps the B-scan rate below what the A-line rate allows (a slower OCT, or a twin that
        leaves CPU to inference on a small machine); None: one B-scan after another, as fast as rendering allows."""
        if max_rate_hz is not None and not (math.isfinite(max_rate_hz) and max_rate_hz > 0):
            raise ValueError(f"max_rate_hz must be a positive number of B-scans per second, not {max_rate_hz!r}")
        w = _Wired(context, clock, seed, rig, config, eye, truth, extrapolate)
        self.context = context
        self.clock = w.clock
        self.rig = w.rig
        self.truth = w.truth
        seed = w.seed
        self.on_truth = on_truth
        self.min_period_s = 0.0 if max_rate_hz is None else 1.0 / float(max_rate_hz)
        self.renderer = BScanRenderer(self.rig)
        self.rng = np.random.default_rng([int(seed), 22])
        o = self.rig.cfg.oct
        half = o.default_scan_length_m / 2 / self.rig.galvo.scale
        self._v0, self._dv = self.rig.galvo.clamp_scan(np.zeros(2), np.array([half, 0.0]))
        self._n = int(o.n_alines)
        self._parked: np.ndarray | None = None
        self._next_start = -math.inf
        self._last_end: float | None = None
        self._v_last: np.ndarray | None = None
        self.last_geometry: BScanGeometry | None = None
        self.last_truth: ToolTruth | None = None
        self.rig.scan_line = (self._v0.copy(), self._dv.copy())

    def galvo_matrix(self) -> np.ndarray:
        """The OCT's own lateral calibration (focal-plane m per V, in its mirror frame)."""
        return self.rig.galvo.G.copy()

    def _truth(self, t: float) -> ToolTruth:
        if self.truth is None:
            return self.rig.static_truth(None, t)
        return self.truth(t)

    # ---- OCTScanner ----
    def set_scan(self, scan: ScanCommand) -> None:
        v0, dv = self.rig.galvo.clamp_scan(np.asarray(scan.v0, float), np.asarray(scan.dv, float))
        n = int(scan.n_alines)
        if n < 2:
            raise ValueError("a B-scan needs at least 2 A-lines")
        self._v0, self._dv, self._n = v0, dv, n
        self._parked = None
        self.rig.beam_parked = None
        self.rig.scan_line = (v0.copy(), dv.copy())

    def voltage_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self.rig.galvo.v_min.copy(), self.rig.galvo.v_max.copy()

    def point_beam(self, v: np.ndarray) -> None:
        g = self.rig.galvo
        self._parked = np.clip(np.asarray(v, float), g.v_min, g.v_max)
        self.rig.beam_parked = self._parked.copy()

    def set_viewing_card(self, enabled: bool) -> None:
        self.rig.viewing_card = bool(enabled)

    def acquire(self) -> RawBScan:
        o = self.rig.cfg.oct
        rate = float(o.aline_rate_hz)
        if self._parked is not None:
            v0, dv = self._parked.copy(), np.zeros(2)
        else:
            v0, dv = self._v0.copy(), self._dv.copy()
        n = self._n
        start = max(self.clock.now(), self._next_start)
        end = start + (n - 1) / rate
        t_mid = 0.5 * (start + end)
        # The scene is sampled at mid-scan and rendered while the second half of the sweep "acquires", as a
        # real OCT's A-lines stream in during the sweep; only what rendering overruns delays the B-scan.
        self.clock.sleep_until(t_mid)
        truth = self._truth(t_mid)
        fly = (start - self._last_end) if self._last_end is not None else 1.0
        geo = self.renderer.geometry(v0, dv, n, t_mid, truth, v_prev=self._v_last, flyback_s=fly)
        img = self.renderer.render(geo, self.rng)
        self.clock.sleep_until(end)
        self._v_last = v0 + (1.0 - 1.0 / n) * dv
        self._last_end = end
        self._next_start = max(end + 1.0 / rate + self.rig.cfg.galvo.flyback_s, start + self.min_period_s)
        self.last_geometry = geo
        self.last_truth = truth
        spacing = float(np.linalg.norm(self.rig.galvo.G @ dv)) * 2.0 / n
        raw = RawBScan(
            image=img,
            start_time=start,
            end_time=end,
            v0=v0,
            dv=dv,
            aline_spacing=spacing,
            depth_spacing=float(o.depth_spacing_m),
            extras={"n_alines": n},
        )
        if self.on_truth is not None:
            lab = bscan_label(self.rig, truth, v0, dv, n, t_mid, geometry=geo)
            self.on_truth(
                {
                    "kind": "bscan",
                    "start_time": start,
                    "tip_px": lab.tip_px.tolist(),
                    "base_px": lab.base_px.tolist(),
                    "visible": lab.visible,
                    "ilm_row": lab.ilm_row.tolist(),
                    "rpe_row": lab.rpe_row.tolist(),
                    "truth": truth.to_dict(),
                }
            )
        return raw

    def close(self) -> None:
        _release(self.context)


def acquire_volume(
    scanner: OCTScanner, v0: np.ndarray, dv: np.ndarray, n_slices: int, spacing_m: float = 13.6e-6, n_alines: int = 512
) -> list[RawBScan]:
    """A C-scan: ``n_slices`` B-scans parallel to ``(v0, dv)``, ``spacing_m`` apart in the focal plane, centred.

    The perpendicular is taken in physical space using the scanner's own lateral calibration
    (``galvo_matrix()`` when it has one, otherwise an isotropic scale from the first B-scan's
    ``aline_spacing``).  The scanner is left on the central line.
    """
    v0 = np.asarray(v0, float)
    dv = np.asarray(dv, float)
    G = scanner.galvo_matrix() if hasattr(scanner, "galvo_matrix") else None
    if G is None:
        scanner.set_scan(ScanCommand(v0=v0, dv=dv, n_alines=n_alines))
        probe = scanner.acquire()
        scale = probe.aline_spacing * n_alines / 2.0 / max(float(np.linalg.norm(dv)), 1e-12)
        G = scale * np.eye(2)
    d = G @ dv
    perp = np.array([-d[1], d[0]]) / max(float(np.linalg.norm(d)), 1e-12)
    dV = np.linalg.solve(G, perp * spacing_m)
    out = []
    for k in range(n_slices):
        off = k - (n_slices - 1) / 2.0
        scanner.set_scan(ScanCommand(v0=v0 + off * dV, dv=dv, n_alines=n_alines))
        out.append(scanner.acquire())
    scanner.set_scan(ScanCommand(v0=v0, dv=dv, n_alines=n_alines))
    return out
