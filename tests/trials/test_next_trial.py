"""Between trials on one stack the operator script waits for each command to show in the task state.

A fake rig whose published task state follows a command a quarter second late (the robot publishes its
task state at about 10 Hz), on a simulated clock.
"""

from __future__ import annotations

from types import SimpleNamespace

from eyesurg.runtime.live import ready_for_next_trial

# What the workflow does with each command, from each state (None: refused); "retract" finishes later.
TRANSITIONS = {
    ("paused", "abort"): "aborted",
    ("aborted", "retract"): "retract",
    ("aborted", "new_trial"): None,  # the needle is still in: retract first
    ("done", "new_trial"): "wait_microscope_goal",
}


class LaggingRig:
    def __init__(self, state: str, lag_s: float = 0.25, retract_s: float = 1.0) -> None:
        self.t, self.lag_s, self.retract_s = 0.0, lag_s, retract_s
        self.true_state, self.history = state, [(0.0, state)]
        self.sent: list[tuple[float, str]] = []

    def now(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt
        if self.true_state == "retract" and self.t - self.history[-1][0] >= self.retract_s:
            self._go("done")

    def _go(self, state: str) -> None:
        self.true_state = state
        self.history.append((self.t, state))

    def command(self, action: str) -> None:
        self.sent.append((self.t, action))
        to = TRANSITIONS.get((self.true_state, action))
        if to is not None:
            self._go(to)

    def task(self):
        seen = [s for t, s in self.history if t <= self.t - self.lag_s] or [self.history[0][1]]
        return SimpleNamespace(state=seen[-1])


def test_a_paused_trial_is_aborted_retracted_and_a_new_one_started_despite_a_late_task_state():
    rig = LaggingRig("paused")
    ready_for_next_trial(rig, timeout_s=30.0)
    assert rig.true_state == "wait_microscope_goal"
    actions = [a for _, a in rig.sent]
    assert actions[:2] == ["abort", "retract"] and actions[-1] == "new_trial"
    assert rig.now() < 10.0


def test_a_finished_trial_only_needs_a_new_one():
    rig = LaggingRig("done")
    ready_for_next_trial(rig, timeout_s=30.0)
    assert rig.true_state == "wait_microscope_goal" and [a for _, a in rig.sent] == ["new_trial"]
