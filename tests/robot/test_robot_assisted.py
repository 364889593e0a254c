"""Robot-assisted baseline: tremor model, steady-hand control, and the simulated operator through the supervisor."""

from __future__ import annotations

import numpy as np
import pytest

from eyesurg.sim.plant import KinematicPlant, PlanarRetina, SyntheticCamera
from eyesurg.sim.surgeon import PhysiologicalTremor, simulated_surgeon
from services.robot.logic.assisted import CooperativeController
from services.robot.logic.kinematics import Kinematics
from services.robot.logic.loop import AssistedLoop
from services.robot.logic.settings import AssistSettings, RobotSettings
from services.robot.logic.types import RobotState

KIN = Kinematics()
Q0 = np.zeros(5)
P0, D0 = KIN.tip(Q0), KIN.needle_direction(Q0)
RCM = P0 - 0.012 * D0
DT = 0.02


def test_freehand_tremor_amplitude_and_band():
    s = AssistSettings()
    tremor = PhysiologicalTremor(s, seed=4)
    t = np.arange(0, 20.0, 0.002)
    x = np.array([tremor.displacement(ti, drift=False) for ti in t])
    amplitude = np.sqrt(2) * x.std(axis=0)
    np.testing.assert_allclose(amplitude, 180e-6, rtol=0.08)
    spec = np.abs(np.fft.rfft(x[:, 0]))
    f = np.fft.rfftfreq(len(t), 0.002)
    assert 7.5 < f[np.argmax(spec)] < 12.5
    # Deterministic for a seed, different across seeds.
    np.testing.assert_array_equal(tremor.displacement(1.234), PhysiologicalTremor(s, seed=4).displacement(1.234))
    assert not np.allclose(tremor.displacement(1.234), PhysiologicalTremor(s, seed=5).displacement(1.234))


def _held_still(pedal: float, seconds: float = 4.0) -> float:
    """Tool tremor amplitude when the hand means to hold still (tremor only, no drift)."""
    s = AssistSettings(pedal_gain=pedal, drift_amplitude_m=0.0)
    tremor = PhysiologicalTremor(s, seed=1)
    coop = CooperativeController(s, KIN, DT)
    plant = KinematicPlant(Q0, DT, delay_steps=0, q_noise=(0.0, 0.0))
    tips = []
    for _ in range(int(seconds / DT)):
        x_hand = P0 + tremor.displacement(plant.t)
        force = s.contact_stiffness_n_m * (x_hand - plant.tip)
        plant.apply(coop.step(plant.t, plant.q, force, RCM).qdot)
        tips.append(plant.tip.copy())
    tips = np.array(tips[len(tips) // 4 :])
    return float(np.sqrt(2) * np.linalg.norm((tips - tips.mean(axis=0)).std(axis=0)) / np.sqrt(3))


def test_steady_hand_scales_the_tremor_with_the_gain():
    full, half = _held_still(1.0), _held_still(0.5)
    assert full < 0.2 * 180e-6  # the robot filters most of the freehand tremor
    assert half == pytest.approx(0.5 * full, rel=0.2)


def test_cooperative_motion_pivots_about_the_sclera_point():
    s = AssistSettings()
    coop = CooperativeController(s, KIN, DT)
    plant = KinematicPlant(Q0, DT, delay_steps=0, q_noise=(0.0, 0.0))
    errs = []
    for _ in range(100):  # a steady lateral push: ~1 mm of tip motion
        plant.apply(coop.step(plant.t, plant.q, np.array([0.025, 0.02, -0.01]), RCM).qdot)
        errs.append(KIN.rcm_error(plant.q, RCM))
    assert np.linalg.norm(plant.tip - P0) > 0.5e-3
    assert max(errs) < 5e-6


def _world(seed=0):
    settings = RobotSettings()
    plant = KinematicPlant(Q0, DT, seed=seed)
    cam = SyntheticCamera(centre_m=P0[:2].copy())
    retina = PlanarRetina(z_ilm0=P0[2] - 0.6e-3, slope=np.zeros(2))
    goal = (372.0, 205.0)
    return (
        settings,
        plant,
        cam,
        retina,
        goal,
        AssistedLoop(simulated_surgeon(settings, KIN, goal), RCM, settings, KIN),
        np.random.default_rng(seed),
    )


def test_simulated_operator_navigates_and_inserts_through_the_supervisor():
    settings, plant, cam, retina, goal, loop, rng = _world()
    phases, stops = [], []
    max_rcm, deepest_below_goal, goal_z = 0.0, -1.0, None
    for k in range(1200):
        t = plant.t
        det = cam.detect(plant.tip, t, 0.2, rng) if k % 2 == 0 else None
        b = retina.perceive(plant.tip, KIN.needle_direction(plant.q), t, 0.3, rng) if k % 4 == 0 else None
        out = loop.step(t, plant.measure(), det, b)
        plant.apply(out.command.qdot)
        max_rcm = max(max_rcm, KIN.rcm_error(plant.q, RCM))
        if out.stop is not None:
            stops.append(out.stop.code.value)
        phase = out.operator.phase.value
        if not phases or phases[-1] != phase:
            phases.append(phase)
            if phase == "wait_bscan_goal":
                nav_err_px = float(np.linalg.norm(cam.project(plant.tip) - goal))
                bb = retina.perceive(plant.tip, KIN.needle_direction(plant.q), t)
                goal_row = bb.ilm_at(bb.tip_px[0]) + 80e-6 / bb.geometry.depth_spacing_m
                goal_z = retina.z_top - goal_row * bb.geometry.depth_spacing_m
                loop.set_bscan_goal((bb.tip_px[0], goal_row))
        if goal_z is not None:
            deepest_below_goal = max(deepest_below_goal, goal_z - plant.tip[2])
    assert phases[:3] == ["navigate", "wait_bscan_goal", "insert"]
    assert "hold" in phases  # the operator stopped at what they saw as the goal
    assert 1.0 < nav_err_px < 10.0  # less precise than the autonomous servo, not lost
    assert max_rcm < 10e-6
    # Tremor pushes past the goal; the supervisor's goal margin holds it.
    assert deepest_below_goal < settings.supervisor.goal_margin_m + 10e-6
    assert set(stops) <= {"DEPTH_ILM", "DEPTH_GOAL"}


def test_assisted_commands_pass_the_supervisor_estop():
    settings, plant, cam, retina, goal, loop, rng = _world()
    loop.supervisor.estop(0.0, "test")
    out = loop.step(0.0, RobotState(0.0, Q0.copy()), cam.detect(P0, 0.0), retina.perceive(P0, D0, 0.0))
    assert out.stop is not None and out.stop.code.value == "ESTOP"
    assert np.all(out.command.qdot == 0)
