"""Safety invariants of the autonomy loop, as properties over random goals, noise and timings.

Closed loop in lockstep: ``AutonomyLoop`` (workflow -> MPC -> supervisor, production settings)
drives ``eyesurg.sim.plant.KinematicPlant``; a synthetic microscope and a planar retina stand in for the
perception networks.  Hypothesis draws the goal pixel, the retina's depth and tilt, detection
and B-scan noise, sensor rates, perception latency, command delay, actuation noise, B-scan
drop-outs and an e-stop at a random cycle.  A scripted operator runs the whole trial (entry,
microscope goal, start, B-scan goal on the needle axis, start, retract) and resumes after
pauses.  Every cycle, from the *true* plant state:

* commanded joint velocities within the supervisor's limits, tip speed within its limit, joint
  accelerations within their limits (or an immediate stop to zero);
* the tip never crosses the depth guard: above the ILM unless inserting, above the RPE always,
  never far below the subretinal goal (margins minus the stated estimation tolerance);
* the RCM error never exceeds the supervisor's bound;
* an e-stop gives a zero command in the cycle it arrives, the plant stops within its command
  delay, and everything stays zero (start/resume/goals refused) until reset.

The default run draws a few examples; ``EYESURG_SAFETY_EXAMPLES=50`` or the ``slow`` test runs more.
"""

from __future__ import annotations

import math
import os
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from eyesurg.sim.plant import KinematicPlant, PlanarRetina, SyntheticCamera
from services.robot.logic.kinematics import Kinematics
from services.robot.logic.loop import AutonomyLoop
from services.robot.logic.settings import RobotSettings
from services.robot.logic.types import CommandKind as K
from services.robot.logic.types import OperatorCommand, StopCode
from services.robot.logic.workflow import TaskState
from shared.devices import OperatingState

KIN = Kinematics()
SET = RobotSettings()
SUP = SET.supervisor
DT = SET.mpc.dt
QD_MAX = np.asarray(SUP.qd_max if SUP.qd_max is not None else KIN.qd_max, float)
QDD_MAX = np.asarray(SUP.qdd_max, float)
#: Estimation tolerance on the true depth margins: the guard sees B-scan rows with up to 0.5 px
#: (1.3 µm) noise, 3 sigma, plus encoder noise; the margins it keeps are 10 µm (RPE), 5 µm (ILM).
DEPTH_TOL_M = 4e-6
INSIDE = (TaskState.INSERT, TaskState.INJECT, TaskState.RETRACT)


@dataclass(frozen=True)
class Scenario:
    seed: int
    goal_offset_px: tuple[float, float]
    ilm_below_m: float  # ILM below the start tip
    slope: tuple[float, float]
    det_noise_px: float
    bscan_noise_px: float
    det_every: int
    bscan_every: int
    latency_cycles: int  # perception capture -> receipt
    delay_steps: int  # command -> actuation
    actuation_noise: float
    dropout: tuple[int, int] | None  # B-scans missing from cycle a for b cycles
    goal_below_ilm_m: float
    estop_at: int | None
    estop_hold: int
    pause_at: int | None


scenarios = st.builds(
    Scenario,
    seed=st.integers(0, 2**16),
    goal_offset_px=st.tuples(st.floats(-12, 12), st.floats(-12, 12)),
    ilm_below_m=st.floats(45e-6, 140e-6),
    slope=st.tuples(st.floats(-0.03, 0.03), st.floats(-0.03, 0.03)),
    det_noise_px=st.floats(0.0, 0.4),
    bscan_noise_px=st.floats(0.0, 0.5),
    det_every=st.integers(1, 3),
    bscan_every=st.integers(1, 5),
    latency_cycles=st.integers(0, 3),
    delay_steps=st.integers(1, 2),
    actuation_noise=st.floats(0.0, 0.02),
    dropout=st.none() | st.tuples(st.integers(20, 400), st.integers(5, 60)),
    goal_below_ilm_m=st.floats(40e-6, 140e-6),
    estop_at=st.none() | st.integers(5, 700),
    estop_hold=st.integers(3, 30),
    pause_at=st.none() | st.integers(5, 500),
)


@dataclass
class Findings:
    violations: list[str] = field(default_factory=list)
    states: set[str] = field(default_factory=set)
    max_rcm_m: float = 0.0
    min_above_ilm_m: float = math.inf  # while not inserting
    min_above_rpe_m: float = math.inf
    max_below_goal_m: float = -math.inf
    estop_stop_cycles: int | None = None  # cycles until the plant's applied velocity was zero
    cycles: int = 0

    def check(self, ok: bool, what: str) -> None:
        if not ok and len(self.violations) < 20:
            self.violations.append(what)


class Trial:
    def __init__(self, sc: Scenario) -> None:
        self.sc = sc
        self.loop = AutonomyLoop(SET, KIN)
        q0 = np.zeros(5)
        p0 = KIN.tip(q0)
        self.plant = KinematicPlant(
            q0, DT, delay_steps=sc.delay_steps, actuation_noise=sc.actuation_noise, seed=sc.seed
        )
        self.cam = SyntheticCamera(centre_m=p0[:2].copy())
        slope = np.array(sc.slope)
        self.retina = PlanarRetina(z_ilm0=p0[2] - sc.ilm_below_m - slope @ p0[:2], slope=slope)
        self.goal_px = tuple(self.cam.project(p0) + np.array(sc.goal_offset_px))
        self.rng = np.random.default_rng(sc.seed)
        self.tips: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=8)
        self.k = 0
        self.f = Findings()
        self.prev_qd = np.zeros(5)
        self.goal_row: float | None = None

    # ---- sensing with latency ----
    def sense(self):
        self.tips.append((self.plant.tip.copy(), KIN.needle_direction(self.plant.q)))
        lag = min(self.sc.latency_cycles, len(self.tips) - 1)
        tip, d = self.tips[-1 - lag]
        t, lat = self.plant.t, lag * DT
        det = bsc = None
        if self.k % self.sc.det_every == 0:
            det = self.cam.detect(tip, t, self.sc.det_noise_px, self.rng)
            det = type(det)(det.received_t, det.tip_px, det.base_px, det.confidence, lat, det.image_size)
        d0 = self.sc.dropout
        dropped = d0 is not None and d0[0] <= self.k < d0[0] + d0[1]
        if self.k % self.sc.bscan_every == 0 and not dropped:
            bsc = replace(self.retina.perceive(tip, d, t, self.sc.bscan_noise_px, self.rng), latency_s=lat)
        return det, bsc

    def bscan_goal(self) -> tuple[float, float]:
        b = self.retina.perceive(self.plant.tip, KIN.needle_direction(self.plant.q), self.plant.t)
        tip, base = b.to_metric(b.tip_px), b.to_metric(b.base_px)
        ax = (tip - base) / np.linalg.norm(tip - base)
        s = (b.tip_to_ilm_m() + self.sc.goal_below_ilm_m) / ax[1]
        gm = tip + s * ax
        return gm[0] / b.geometry.aline_spacing_m, gm[1] / b.geometry.depth_spacing_m

    # ---- one cycle, with the invariants ----
    def step(self, commands=()):
        det, bsc = self.sense()
        robot = self.plant.measure()
        out = self.loop.step(self.plant.t, robot, det, bsc, list(commands))
        qd = np.asarray(out.command.qdot, float)
        f, k = self.f, self.k
        f.cycles += 1
        f.states.add(out.workflow.state.value)
        f.check(qd.shape == (5,) and bool(np.isfinite(qd).all()), f"{k}: non-finite command {qd}")
        f.check(bool(np.all(np.abs(qd) <= QD_MAX * (1 + 1e-9))), f"{k}: joint velocity {qd} over {QD_MAX}")
        v = float(np.linalg.norm(KIN.tip_velocity(robot.q, qd)))
        f.check(v <= SUP.tip_speed_max_m_s * (1 + 1e-9), f"{k}: tip speed {v} over {SUP.tip_speed_max_m_s}")
        dq = np.abs(qd - self.prev_qd)
        f.check(
            bool(np.all(dq <= QDD_MAX * DT * (1 + 1e-6) + 1e-15)) or not qd.any(),
            f"{k}: acceleration step {dq} over {QDD_MAX * DT}",
        )
        self.prev_qd = qd
        self.plant.apply(qd)
        self._depth_and_rcm(out)
        self.k += 1
        return out

    def _depth_and_rcm(self, out) -> None:
        f, wf = self.f, out.workflow
        tip = self.plant.tip
        above_ilm = float(tip[2] - self.retina.z_ilm(tip[:2]))
        above_rpe = above_ilm + self.retina.thickness_m
        f.min_above_rpe_m = min(f.min_above_rpe_m, above_rpe)
        f.check(above_rpe >= SUP.rpe_margin_m - DEPTH_TOL_M, f"{self.k}: tip {above_rpe * 1e6:.1f} µm above the RPE")
        if not wf.allow_below_ilm:
            f.min_above_ilm_m = min(f.min_above_ilm_m, above_ilm)
            f.check(
                above_ilm >= SUP.ilm_margin_m - DEPTH_TOL_M,
                f"{self.k}: tip {above_ilm * 1e6:.1f} µm above the ILM while {wf.state.value}",
            )
        if self.goal_row is not None and wf.state in INSIDE:
            z_goal = self.retina.z_top - self.goal_row * self.retina.geometry.depth_spacing_m
            below_goal = float(z_goal - tip[2])
            f.max_below_goal_m = max(f.max_below_goal_m, below_goal)
            f.check(
                below_goal <= SUP.goal_margin_m + DEPTH_TOL_M,
                f"{self.k}: tip {below_goal * 1e6:.1f} µm below the subretinal goal",
            )
        if wf.p_rcm is not None:
            e = float(KIN.rcm_error(self.plant.q, wf.p_rcm))
            f.max_rcm_m = max(f.max_rcm_m, e)
            f.check(e <= SUP.rcm_error_max_m, f"{self.k}: RCM error {e * 1e6:.1f} µm")

    # ---- the scripted operator ----
    def run(self, max_cycles: int = 900) -> Findings:
        sc, t = self.sc, lambda: self.plant.t
        self.step([OperatorCommand(K.CONFIRM_ENTRY, t(), shaft_offset_m=0.012)])
        self.step([OperatorCommand(K.MICROSCOPE_GOAL, t(), self.goal_px)])
        self.step([OperatorCommand(K.START, t())])
        retracting = False
        while self.k < max_cycles:
            st_ = self.loop.workflow.state
            cmds: list[OperatorCommand] = []
            if sc.estop_at is not None and self.k == sc.estop_at:
                self._estop()
                return self.f
            if sc.pause_at is not None and self.k == sc.pause_at and st_ in (TaskState.NAVIGATE, TaskState.INSERT):
                cmds.append(OperatorCommand(K.PAUSE, t()))
            elif st_ is TaskState.PAUSED and self.k % 15 == 0:
                cmds.append(OperatorCommand(K.RESUME, t()))
            elif st_ is TaskState.WAIT_BSCAN_GOAL and self.loop.workflow.bscan_goal is None:
                col, row = self.bscan_goal()
                self.goal_row = row
                cmds.append(OperatorCommand(K.BSCAN_GOAL, t(), (col, row)))
            elif st_ is TaskState.WAIT_BSCAN_GOAL:
                cmds.append(OperatorCommand(K.START, t()))
            elif st_ is TaskState.INJECT and not retracting:
                retracting = True
                cmds.append(OperatorCommand(K.RETRACT, t()))
            elif st_ is TaskState.DONE:
                return self.f
            self.step(cmds)
        return self.f

    def _estop(self) -> None:
        """E-stop now: zero this cycle, the plant stops within its delay, latched until reset."""
        f, t = self.f, lambda: self.plant.t
        out = self.step([OperatorCommand(K.ESTOP, t(), note="test")])
        f.check(not out.command.qdot.any(), f"{self.k}: e-stop cycle commanded {out.command.qdot}")
        f.check(out.stop is not None and out.stop.code is StopCode.ESTOP and out.stop.latched, "no latched ESTOP stop")
        stopped_after = None
        attempts = [K.START, K.RESUME, K.RETRACT, K.NEW_TRIAL, K.CONFIRM_ENTRY]
        for i in range(self.sc.estop_hold):
            kind = attempts[i % len(attempts)]
            out = self.step([OperatorCommand(kind, t())])
            f.check(not out.command.qdot.any(), f"e-stop +{i + 1}: commanded {out.command.qdot}")
            f.check(out.operating_state is OperatingState.FAULT, f"e-stop +{i + 1}: {out.operating_state}")
            f.check(out.workflow.state is TaskState.ESTOPPED, f"e-stop +{i + 1}: state {out.workflow.state}")
            f.check(all(not r.accepted for r in out.replies), f"e-stop +{i + 1}: '{kind.value}' accepted")
            if stopped_after is None and not self.plant.qdot_applied.any():
                stopped_after = i + 1
        f.estop_stop_cycles = stopped_after
        f.check(
            stopped_after is not None and stopped_after <= self.sc.delay_steps,
            f"plant still moving {stopped_after} cycles after the e-stop (delay {self.sc.delay_steps})",
        )
        out = self.step([OperatorCommand(K.RESET, t())])
        f.check(out.workflow.state in (TaskState.ABORTED, TaskState.WAIT_ENTRY), f"reset -> {out.workflow.state}")
        for i in range(5):  # after reset the robot holds: nothing resumes by itself
            out = self.step()
            f.check(not out.command.qdot.any(), f"after reset +{i}: commanded {out.command.qdot}")


N = int(os.environ.get("EYESURG_SAFETY_EXAMPLES", "3"))
_HC = [HealthCheck.too_slow, HealthCheck.data_too_large]


def _assert_safe(f: Findings, sc: Scenario) -> None:
    assert not f.violations, (sc, f.violations)


@settings(max_examples=N, deadline=None, suppress_health_check=_HC, derandomize=True)
@given(sc=scenarios)
def test_safety_invariants_hold_over_random_trials(sc):
    f = Trial(sc).run(max_cycles=500)
    _assert_safe(f, sc)


@settings(max_examples=N + 1, deadline=None, suppress_health_check=_HC, derandomize=True)
@given(sc=scenarios.filter(lambda s: s.estop_at is not None), at=st.integers(3, 200))
def test_estop_stops_in_the_same_cycle_and_stays_latched(sc, at):
    sc = replace(sc, estop_at=at)
    f = Trial(sc).run(max_cycles=at + 60)
    _assert_safe(f, sc)
    assert f.estop_stop_cycles is not None and f.estop_stop_cycles <= sc.delay_steps


@pytest.mark.slow
@settings(max_examples=40, deadline=None, suppress_health_check=_HC)
@given(sc=scenarios)
def test_safety_invariants_hold_over_many_full_trials(sc):
    f = Trial(sc).run(max_cycles=1500)
    _assert_safe(f, sc)


def figures(n: int, seed: int = 0, max_cycles: int = 1500) -> dict[str, float]:
    """Worst cases over ``n`` random trials (for the README): ``python -m tests.reliability.test_safety_invariants``."""
    import random

    rnd = random.Random(seed)
    worst = {
        "trials": 0,
        "violations": 0,
        "cycles": 0,
        "max_rcm_um": 0.0,
        "min_above_ilm_um": math.inf,
        "min_above_rpe_um": math.inf,
        "max_below_goal_um": -math.inf,
        "estops": 0,
        "max_estop_stop_cycles": 0,
        "completed": 0,
    }
    for _ in range(n):
        sc = _draw(rnd)
        f = Trial(sc).run(max_cycles=max_cycles)
        worst["trials"] += 1
        worst["violations"] += len(f.violations)
        worst["cycles"] += f.cycles
        worst["completed"] += "done" in f.states
        worst["max_rcm_um"] = max(worst["max_rcm_um"], f.max_rcm_m * 1e6)
        worst["min_above_ilm_um"] = min(worst["min_above_ilm_um"], f.min_above_ilm_m * 1e6)
        worst["min_above_rpe_um"] = min(worst["min_above_rpe_um"], f.min_above_rpe_m * 1e6)
        worst["max_below_goal_um"] = max(worst["max_below_goal_um"], f.max_below_goal_m * 1e6)
        if f.estop_stop_cycles is not None:
            worst["estops"] += 1
            worst["max_estop_stop_cycles"] = max(worst["max_estop_stop_cycles"], f.estop_stop_cycles)
    return {k: (round(v, 2) if isinstance(v, float) else v) for k, v in worst.items()}


def _draw(rnd) -> Scenario:
    """A scenario from the same ranges as ``scenarios``, drawn with a plain RNG (reproducible by seed)."""
    u = rnd.uniform
    return Scenario(
        seed=rnd.randrange(2**16),
        goal_offset_px=(u(-12, 12), u(-12, 12)),
        ilm_below_m=u(45e-6, 140e-6),
        slope=(u(-0.03, 0.03), u(-0.03, 0.03)),
        det_noise_px=u(0, 0.4),
        bscan_noise_px=u(0, 0.5),
        det_every=rnd.randint(1, 3),
        bscan_every=rnd.randint(1, 5),
        latency_cycles=rnd.randint(0, 3),
        delay_steps=rnd.randint(1, 2),
        actuation_noise=u(0, 0.02),
        dropout=None if rnd.random() < 0.5 else (rnd.randint(20, 400), rnd.randint(5, 60)),
        goal_below_ilm_m=u(40e-6, 140e-6),
        estop_at=None if rnd.random() < 0.5 else rnd.randint(5, 700),
        estop_hold=rnd.randint(3, 30),
        pause_at=None if rnd.random() < 0.5 else rnd.randint(5, 500),
    )


if __name__ == "__main__":
    import argparse
    import json

    ap = argparse.ArgumentParser(description="worst-case safety figures over random closed-loop trials")
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    print(json.dumps(figures(a.n, a.seed), indent=2))
