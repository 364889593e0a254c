"""Cost of what keeps the loop robust, on the paths it runs on: the camera's zoom estimate per frame it
looks at, and the control cycle's workflow step with the motion check and the retina prediction.

* ``zoom_estimate``: ``ZoomEstimator.update`` on twin frames (one estimate per call), median and p99 ms;
  it runs every 0.2 s on the camera thread, only for cameras that do not report their zoom.
* ``workflow_step``: ``Workflow.step`` on the kinematic plant's synthetic perception while navigating and
  inserting (the motion check on each detection, the retina prediction each insertion cycle), median
  and p99 µs, against the 20 ms control period.

    python bench/bench_robustness.py [--frames 60] [--cycles 2000]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from bench.common import emit, pct  # noqa: E402


def zoom_estimate(n: int) -> dict:
    from services.camera.zoom_estimate import ZoomEstimator
    from shared.twin.microscope import MicroscopeRenderer
    from shared.twin.rig import Rig

    rig = Rig(eye="eye2")
    ren = MicroscopeRenderer(rig, 0)
    rng = np.random.default_rng(0)
    frames = [ren.render(rig.static_truth(None, 0.1 * k), 0.1 * k, rng) for k in range(8)]
    est = ZoomEstimator()
    times = []
    for k in range(n):
        t0 = time.perf_counter()
        est.update(frames[k % len(frames)], 0.2 * k)
        times.append(time.perf_counter() - t0)
    return {"per_estimate_ms": pct(times[1:], 1e3), "period_s": est.c.period_s}


def workflow_step(cycles: int) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests" / "robot"))
    from test_robot_workflow import GOAL_PX, World, cmd

    from services.robot.logic.types import CommandKind as K

    w = World(seed=1)
    t = lambda: w.plant.t  # noqa: E731
    w.step([cmd(K.CONFIRM_ENTRY, t(), shaft_offset_m=0.012)])
    w.step([cmd(K.MICROSCOPE_GOAL, t(), GOAL_PX)])
    w.step([cmd(K.START, t())])
    wf = w.loop.workflow
    step = wf.step
    times: list[float] = []

    def timed(*a, **kw):
        t0 = time.perf_counter()
        out = step(*a, **kw)
        times.append(time.perf_counter() - t0)
        return out

    wf.step = timed  # type: ignore[method-assign]
    for _ in range(cycles):
        w.step()
    return {"per_step_us": pct(times, 1e6), "control_period_ms": 1e3 * w.dt, "cycles": len(times)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--cycles", type=int, default=2000)
    a = ap.parse_args()
    cv2.setNumThreads(1)
    emit("robustness", {"zoom_estimate": zoom_estimate(a.frames), "workflow_step": workflow_step(a.cycles)})


if __name__ == "__main__":
    main()
