"""The lockstep runtime: the whole system in one process on a simulated clock, deterministic by seed.

The same node classes the services run (``CameraNode``, ``OctService``, ``InferenceNode``,
``RobotNode``; ``AssistedNode`` with the simulated surgeon for the robot-assisted baseline) are wired
to one in-process ``LocalHub`` and driven by a ``Scheduler`` at their
configured rates; the twin's simulated drivers share one ``Rig`` and read the simulated robot's
true state directly.  Only rates stand in for the live system's compute latency: inference runs at
``infer_*_hz`` on the latest input, as a real service that keeps up at that rate would.

``LockstepRig`` also implements ``eyesurg.trials.harness.TrialRig`` so the operator script can run
trials on it.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from shared import messages as m
from shared import topics as tp
from shared.bus import LocalBus, LocalHub
from shared.clock import SimClock
from shared.scheduler import Scheduler

if TYPE_CHECKING:
    from services.robot.assisted_node import AssistedNode
    from services.robot.node import RobotNode
    from shared.twin.drivers import SimRobot


@dataclass
class LockstepConfig:
    eye: str = "eye1"
    seed: int = 0
    camera_hz: float = 30.0
    bscan_hz: float = 30.0  # tracking B-scans acquired per simulated second (the live OCT does ~170)
    infer_microscope_hz: float = 15.0
    infer_bscan_hz: float = 15.0
    control_hz: float = 50.0
    calibration_dir: str | None = None
    models_dir: str | None = None
    # Network size (services.inference.nets.SIZES): pinned, never "auto", so a campaign's perception does not
    # depend on which weights happen to ship; its path is the faster eager torch one on this CPU.
    networks: str = "paper"
    engine: Any = None  # a PerceptionEngine to reuse across trials (loading weights once)
    auto_start: bool = False
    # A DeploymentProfile (eyesurg.runtime.latency): its rates replace the ones above, and each perception
    # stage delivers after a drawn compute time plus a hop, busy meanwhile.  None: rates only.
    profile: Any = None
    mode: str = "autonomous"  # or "robot-assisted": the simulated surgeon drives the robot
    # Conditions of a robustness trial (shared.twin.conditions.Conditions): its rig overrides and its
    # mid-trial events; None: the shipped rig.
    conditions: Any = None


def default_engine(models_dir: str | None = None, networks: str = "paper") -> Any:
    from services.inference.engine import DEFAULT_MODELS_DIR, PerceptionEngine

    return PerceptionEngine(models_dir or DEFAULT_MODELS_DIR, precision="auto-eager", size=networks)


#: A simulated rig does not drift, so a campaign's galvo calibration is pinned by the campaign, not by
#: the wall clock: a rerun from a clone years later loads the committed calibration as it was.
PINNED_CALIBRATION_AGE_S = 100 * 365 * 24 * 3600.0


def oct_settings_for(cfg: LockstepConfig, cal_dir: Path) -> Any:
    from services.oct.settings import OctSettings
    from shared.settings import explicit_settings

    return explicit_settings(
        OctSettings,
        seed=cfg.seed,
        eye=cfg.eye,
        calibration={"path": str(cal_dir / "galvo_rig0.json"), "max_age_s": PINNED_CALIBRATION_AGE_S},
    )


def robot_settings_for(cfg: LockstepConfig) -> Any:
    from dataclasses import replace

    from services.robot.logic.settings import RobotSettings

    rs = RobotSettings()
    return replace(
        rs, workflow=replace(rs.workflow, auto_start=cfg.auto_start), mpc=replace(rs.mpc, rate_hz=cfg.control_hz)
    )


def with_profile_rates(cfg: LockstepConfig) -> LockstepConfig:
    """``cfg`` with its deployment profile's camera, OCT and control rates, if it has a profile."""
    if cfg.profile is None:
        return cfg
    from dataclasses import replace

    p = cfg.profile
    return replace(cfg, camera_hz=p.camera_hz, bscan_hz=p.bscan_hz, control_hz=p.control_hz)


def resolved_settings(cfg: LockstepConfig) -> dict[str, Any]:
    """Every setting a lockstep trial with ``cfg`` runs with, as plain data (for a campaign's records)."""
    from dataclasses import asdict, fields

    from services.camera.settings import CameraSettings

    cfg = with_profile_rates(cfg)
    run = {f.name: getattr(cfg, f.name) for f in fields(cfg) if f.name not in ("engine", "seed", "eye", "profile")}
    run["profile"] = cfg.profile.to_dict() if cfg.profile is not None else None
    return {
        "lockstep": run,
        "oct": oct_settings_for(cfg, Path(cfg.calibration_dir or "calibration")).model_dump(mode="json"),
        "camera": CameraSettings().model_dump(mode="json"),
        "robot": asdict(robot_settings_for(cfg)),
    }


class LockstepRig:
    def __init__(self, cfg: LockstepConfig) -> None:
        from services.camera.node import CameraNode
        from services.camera.settings import CameraSettings
        from services.inference.node import InferenceNode
        from services.oct.service import OctService
        from services.robot.node import RobotNode
        from shared.devices import DeviceContext, make_camera, make_robot, make_scanner
        from shared.twin.rig import Rig

        cfg = with_profile_rates(cfg)
        self.cfg = cfg
        self.clock = SimClock(0.0)
        self.hub = LocalHub()
        self.sched = Scheduler(self.clock)
        cond = cfg.conditions
        self.rig = Rig(cond.twin_config() if cond is not None else None, eye=cfg.eye)
        self._events = list(cond.events) if cond is not None else []
        self._nav_start: float | None = None
        self.events_fired: list[str] = []
        self.robot_driver = cast(
            "SimRobot", make_robot("sim", clock=self.clock, seed=cfg.seed, eye=cfg.eye, rig=self.rig)
        )
        truth = self.robot_driver.truth_at
        self.camera_driver = make_camera("sim", clock=self.clock, seed=cfg.seed, eye=cfg.eye, rig=self.rig, truth=truth)
        self.scanner = make_scanner("sim", clock=self.clock, seed=cfg.seed + 1, eye=cfg.eye, rig=self.rig, truth=truth)

        def bus(name: str) -> LocalBus:
            return LocalBus(name, self.hub, clock=self.clock)

        cal_dir = Path(cfg.calibration_dir or tempfile.mkdtemp(prefix="eyesurg-cal-"))
        oct_settings = oct_settings_for(cfg, cal_dir)
        cal_path = oct_settings.calibration.file_for(oct_settings.rig)
        if not cal_path.is_file():
            self._calibrate(oct_settings, cal_path)
        self.camera = CameraNode(bus("camera"), CameraSettings(), self.camera_driver, clock=self.clock)
        links = {"rig": self.rig, "truth": truth}
        self.oct = OctService(
            bus("oct"),
            oct_settings,
            clock=self.clock,
            scanner=self.scanner,
            context=DeviceContext(clock=self.clock, seed=cfg.seed, eye=cfg.eye, links=links),
        )
        self.engine = cfg.engine or default_engine(cfg.models_dir, cfg.networks)
        self.inference = InferenceNode(bus("inference"), self.engine)
        rs = robot_settings_for(cfg)
        if cfg.mode == "robot-assisted":
            from eyesurg.sim.surgeon import simulated_surgeon
            from services.robot.assisted_node import AssistedNode

            self.robot: AssistedNode | RobotNode = AssistedNode(
                bus("robot"), self.robot_driver, rs, hand=simulated_surgeon
            )
        else:
            self.robot = RobotNode(bus("robot"), self.robot_driver, rs)

        # The operator's / evaluator's view of the bus, like the gateway's.
        self.obs = bus("trials")
        self._task = self.obs.subscribe(tp.TASK_STATE)
        self._state_sub = self.obs.subscribe(tp.ROBOT_STATE, self._on_state)
        self._det = self.obs.subscribe(tp.TOOL_DETECTION)
        self._perc = self.obs.subscribe(tp.BSCAN_PERCEPTION)
        self._bscan_geo: m.ScanGeometry | None = None
        self.obs.subscribe(tp.BSCAN, lambda b: setattr(self, "_bscan_geo", b.geometry))
        self._volumes: list[tuple[float, m.CScan]] = []
        self.obs.subscribe(tp.CSCAN, lambda v: self._volumes.append((self.clock.now(), v)))
        self._op = self.obs.publisher(tp.OPERATOR)
        self._last: dict[str, Any] = {}
        self._samples: list[tuple[float, str, m.RobotState]] = []

        self.sched.every("camera", 1.0 / cfg.camera_hz, lambda t: self.camera.step())
        self.sched.every("oct", 1.0 / cfg.bscan_hz, lambda t: self._oct_step(), phase=0.001)
        if cfg.profile is None:
            self.sched.every(
                "infer_microscope",
                1.0 / cfg.infer_microscope_hz,
                lambda t: self.inference.process_frame(timeout=None),
                phase=0.002,
            )
            self.sched.every(
                "infer_bscan",
                1.0 / cfg.infer_bscan_hz,
                lambda t: self.inference.process_bscan(timeout=None),
                phase=0.003,
            )
        else:
            self._latency_stages(cfg.profile)
        self.sched.every("control", 1.0 / cfg.control_hz, lambda t: self.robot.control_step(), phase=0.004)
        if self._events:
            self.sched.every("events", 0.05, lambda t: self._fire_events(), phase=0.005)

    def _fire_events(self) -> None:
        """Mid-trial events of the trial's conditions, timed from when navigation first started."""
        now = self.clock.now()
        if self._nav_start is None:
            t = self._task_latest()
            if t is None or t.state != "navigate":
                return
            self._nav_start = now
        for e in [e for e in self._events if now >= self._nav_start + e.after_start_s]:
            self._events.remove(e)
            if e.kind == "magnification":
                lo, hi = self.rig.cfg.camera.mag_range
                mag = float(np.clip(self.rig.magnification * e.values["factor"], lo, hi))
                self.rig.set_magnification(mag)
                self.events_fired.append(f"t={now:.2f}s zoom to {mag:.3f}")
            elif e.kind == "breathing":
                self.rig.eye.set_breathing(now, e.values["amp_m"], e.values["hz"])
                self.events_fired.append(
                    f"t={now:.2f}s breathing {e.values['amp_m'] * 1e6:.0f} um at {e.values['hz']:.2f} Hz"
                )

    def _calibrate(self, settings: Any, path: Path) -> None:
        """The galvo calibration a lab runs once per rig set-up (``eyesurg calibrate galvo``), with the
        viewing card in the field and the needle not yet in the eye."""
        import time

        from services.oct.calibrate import DeviceGrab, sweep_and_fit
        from shared.devices import make_camera

        q_out = self.rig.cfg.start_q_array() + np.array([0.0, 0.0, 0.02, 0.0, 0.0])  # tool 20 mm up
        out_of_view = self.rig.static_truth(q_out)
        cam = make_camera(
            "sim", clock=self.clock, seed=self.cfg.seed, eye=self.cfg.eye, rig=self.rig, truth=lambda t: out_of_view
        )
        cal = sweep_and_fit(self.scanner, DeviceGrab(cam), settings.calibration, settings.rig, clock=self.clock.now)
        cal.created_unix = time.time()
        cal.save(path)

    def _latency_stages(self, profile: Any) -> None:
        """Perception as the deployment runs it: each network busy for its drawn compute time."""
        from eyesurg.runtime.latency import DeferredPublisher, LatencyStage

        rng = np.random.default_rng([int(self.cfg.seed), 77])
        node = self.inference
        micro = LatencyStage(
            "infer_microscope",
            self.sched,
            rng,
            profile.microscope,
            profile.link,
            lambda: node.process_frame(timeout=None),
        )
        bscan = LatencyStage(
            "infer_bscan", self.sched, rng, profile.bscan, profile.link, lambda: node.process_bscan(timeout=None)
        )
        node.tool_pub = DeferredPublisher(node.tool_pub, micro)  # type: ignore[assignment]
        node.bscan_pub = DeferredPublisher(node.bscan_pub, bscan)  # type: ignore[assignment]
        self.latency_stages = (micro, bscan)

    def _oct_step(self) -> None:
        self.oct.step()
        self.oct.publish_pending()
        # Volumes are acquired at the OCT's own rate while tracking continues.
        while self.oct.scheduler.busy:
            self.oct.step()
            self.oct.publish_pending()

    def _on_state(self, s: m.RobotState) -> None:
        t = self._task_latest()
        self._samples.append((self.clock.now(), t.state if t is not None else "", s))

    def _latest(self, name: str, sub: Any) -> Any:
        msg = sub.latest()
        if msg is not None:
            self._last[name] = msg
        return self._last.get(name)

    def _task_latest(self) -> m.TaskState | None:
        return self._latest("task", self._task)

    # ---- TrialRig --------------------------------------------------------------------------
    def now(self) -> float:
        return self.clock.now()

    def advance(self, dt: float) -> None:
        self.sched.run(self.clock.now() + dt)

    def task(self) -> m.TaskState | None:
        return self._task_latest()

    def robot_state(self) -> m.RobotState | None:
        return self._samples[-1][2] if self._samples else None

    def detection(self) -> m.ToolDetection | None:
        return self._latest("det", self._det)

    def perception(self) -> m.BScanPerception | None:
        return self._latest("perc", self._perc)

    def last_bscan_geometry(self) -> m.ScanGeometry | None:
        return self._bscan_geo

    def truth(self) -> Any:
        return self.robot_driver.truth_now()

    def truth_at(self, t: float) -> Any:
        return self.robot_driver.truth_at(t)

    def goal(self, view: str, px: np.ndarray) -> m.GoalReply:
        reply = self.obs.query(tp.GOAL, m.Goal(view=view, px=np.asarray(px, float)), m.GoalReply)
        return reply or m.GoalReply(accepted=False, message="robot not reachable")

    def command(self, action: str) -> None:
        self._op.put(m.OperatorCommand(action=action))

    def volume(self, after: float) -> m.CScan | None:
        for t, v in reversed(self._volumes):
            if t >= after:
                return v
        return None

    def samples(self) -> list[tuple[float, str, m.RobotState]]:
        return self._samples

    def glare_map(self) -> np.ndarray | None:
        """The twin's specular reflections in the image (what the operator sees as glare)."""
        renderer = getattr(self.camera_driver, "renderer", None)
        return None if renderer is None else renderer.specular_map

    def close(self) -> None:
        self.oct.close()
