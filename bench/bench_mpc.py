"""Benchmark of the RCM MPC: Clarabel solve time and whole-cycle time, printed as JSON.

Closed loop on the kinematic plant (noise, one step of delay) for a 2 mm move and a 200 µm
insertion, at each horizon, with the shipped settings (no iterative refinement) and, in the same run,
with Clarabel's iterative refinement on (``refined``, and the ratio of the medians).  ``solve`` is
the Clarabel solve call as the controller times it (``perf_counter``; Clarabel's own ``solve_time`` also
counts its construction's setup); ``cycle`` is the whole ``MPCController.step`` (matrix assembly, solve,
joint mapping) measured with ``perf_counter``.

    python bench/bench_mpc.py [--horizons 15 20] [--steps 250]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import emit  # noqa: E402
from eyesurg.sim.plant import KinematicPlant  # noqa: E402
from services.robot.logic.kinematics import Kinematics  # noqa: E402
from services.robot.logic.mpc import MPCController  # noqa: E402
from services.robot.logic.settings import MPCSettings  # noqa: E402
from services.robot.logic.types import HalfSpace, MotionMode, MotionTarget  # noqa: E402


def _stats(x: list[float]) -> dict[str, float]:
    a = np.asarray(x) * 1e3
    return {
        "median_ms": round(float(np.median(a)), 3),
        "p99_ms": round(float(np.percentile(a, 99)), 3),
        "max_ms": round(float(a.max()), 3),
    }


def run(horizon: int, scenario: str, steps: int, refine: bool = False) -> dict:
    kin = Kinematics()
    s = MPCSettings(horizon=horizon, iterative_refinement=refine)
    q0 = np.array([0.001, -0.002, 0.001, 0.05, -0.08])
    p0, d0 = kin.tip(q0), kin.needle_direction(q0)
    rcm = p0 - 0.015 * d0
    if scenario == "move_2mm":
        target = MotionTarget(MotionMode.MOVE, p0 + np.array([1.8e-3, 0.8e-3, 0.4e-3]), rcm)
    else:
        target = MotionTarget.along_line(MotionMode.INSERT, p0, d0, 200e-6, rcm, HalfSpace(d0, float(d0 @ p0) + 203e-6))
    mpc = MPCController(s, kin)
    plant = KinematicPlant(q0, s.dt, delay_steps=1, seed=1)
    solve, cycle, iters, max_rcm, failures = [], [], [], 0.0, 0
    for _ in range(steps):
        st = plant.measure()
        t0 = time.perf_counter()
        out = mpc.step(st.t, st.q, target)
        cycle.append(time.perf_counter() - t0)
        solve.append(out.solve_time_s)
        iters.append(out.iterations)
        failures += out.command.source != "mpc"
        plant.apply(out.command.qdot)
        max_rcm = max(max_rcm, kin.rcm_error(plant.q, rcm))
    return {
        "horizon": horizon,
        "scenario": scenario,
        "steps": steps,
        "solve": _stats(solve[1:]),
        "cycle": _stats(cycle[1:]),
        "iterations_median": float(np.median(iters)),
        "failures": int(failures),
        "max_rcm_error_um": round(max_rcm * 1e6, 3),
        "final_error_um": round(float(np.linalg.norm(plant.tip - target.position)) * 1e6, 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizons", type=int, nargs="+", default=[15, 20])
    ap.add_argument("--steps", type=int, default=250)
    args = ap.parse_args()
    results = []
    for n in args.horizons:
        for sc in ("move_2mm", "insert_200um"):
            shipped, refined = run(n, sc, args.steps), run(n, sc, args.steps, refine=True)
            shipped["refined"] = {k: refined[k] for k in ("solve", "cycle", "iterations_median", "failures")}
            shipped["refined_over_shipped_cycle"] = round(
                refined["cycle"]["median_ms"] / shipped["cycle"]["median_ms"], 2
            )
            results.append(shipped)
    emit("mpc", {"rate_hz": MPCSettings().rate_hz, "results": results})


if __name__ == "__main__":
    main()
