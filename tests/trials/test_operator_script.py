"""The scripted operator's B-scan click: on the needle axis, the drawn height above the RPE, and higher
by ``raise_um`` after the workflow refused a click as too close to the RPE."""

from __future__ import annotations

import numpy as np
import pytest

from eyesurg.trials.harness import OperatorConfig, choose_bscan_goal

SPACING_M = 2.6e-6


def _goal(raise_um: float) -> np.ndarray:
    tip, base = np.array([100.0, 300.0]), np.array([60.0, 200.0])  # needle heading down and right
    rpe = np.full(512, 700.0)
    g = choose_bscan_goal(np.random.default_rng(3), tip, base, rpe, SPACING_M, OperatorConfig(), raise_um)
    assert g is not None
    return g


def test_click_lies_on_the_axis_within_the_drawn_height_above_the_rpe():
    g = _goal(0.0)
    lo, hi = OperatorConfig().goal_above_rpe_um
    above_um = (700.0 - g[1]) * SPACING_M * 1e6
    assert lo - 1.5 <= above_um <= hi  # 0.5 px steps along the axis
    d = g - np.array([100.0, 300.0])
    assert abs(d[0] * 100.0 - d[1] * 40.0) < 1e-6  # collinear with the base -> tip direction


def test_a_refused_click_is_repeated_higher():
    above = [(700.0 - _goal(r)[1]) * SPACING_M * 1e6 for r in (0.0, 8.0)]
    assert above[1] - above[0] > 6.0  # same draw, 8 um higher (to the 0.5 px step along the axis)


class _StubbornRig:
    """Sits in 'wait_bscan_goal' until start has been pressed twice (the first start was refused)."""

    def __init__(self) -> None:
        self.t, self.presses, self.state = 0.0, 0, "wait_bscan_goal"

    def now(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt

    def task(self):
        from types import SimpleNamespace

        return SimpleNamespace(state=self.state, message="subretinal goal set; press start to insert")

    def command(self, action: str) -> None:
        if action == "start":
            self.presses += 1
            if self.presses >= 2:
                self.state = "inject"


def test_the_operator_presses_start_again_when_the_workflow_still_waits():
    from eyesurg.trials.harness import TrialProcedure

    rig = _StubbornRig()
    TrialProcedure(rig, 0)._run_phase(("inject", "done"), 10.0, "wait_bscan_goal")
    assert rig.presses == 2 and rig.t < 3.0 and rig.state == "inject"


def test_the_insertion_error_is_read_from_a_volume_acquired_with_the_needle_at_rest():
    """A volume acquired while the needle backed off from rising tissue shows it short of the goal; the
    evaluation waits for the one the robot scans once the needle is back (the last one if none comes)."""
    from types import SimpleNamespace

    from eyesurg.trials.harness import TrialProcedure
    from shared import messages as m

    def volume(t0: float) -> m.CScan:
        return m.CScan(
            geometries=[m.ScanGeometry(start_time=t0 + 0.1 * k, end_time=t0 + 0.1 * k + 0.08) for k in range(5)]
        )

    class Rig:
        def __init__(self, arrivals: list[tuple[float, m.CScan]]) -> None:
            self.t, self.arrivals = 0.0, arrivals

        def now(self) -> float:
            return self.t

        def advance(self, dt: float) -> None:
            self.t += dt

        def volume(self, after: float):
            got = [v for t, v in self.arrivals if after <= t <= self.t]
            return got[-1] if got else None

        def truth_at(self, t: float):
            backing_off = 1.2 <= t < 2.6  # 40 µm back along the axis, then at the goal again
            return SimpleNamespace(tip=[0.0, 0.0, 40e-6 if backing_off else 0.0])

    moved, still = volume(1.0), volume(3.0)
    rig = Rig([(2.0, moved), (4.0, still)])
    assert TrialProcedure(rig, 0)._volume_at_rest(0.0, 10.0, np.zeros(3)) is still
    assert rig.now() == pytest.approx(4.0, abs=0.15)
    rig = Rig([(2.0, moved)])
    assert TrialProcedure(rig, 0)._volume_at_rest(0.0, 5.0, np.zeros(3)) is moved  # none at rest: the last one
