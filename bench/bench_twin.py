"""Benchmark of the twin's renderers on one core (not a test): median ms per B-scan and per microscope frame.

Prints JSON.  Targets: a B-scan in <= 5 ms, a microscope frame in <= 10 ms.  Each figure covers what a
driver does per image (geometry + image formation), for a needle near the retina in an aligned scan.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench.common import emit  # noqa: E402


def _median_ms(fn, n: int) -> tuple[float, float, float]:
    """(wall median, wall p90, CPU-time median) in ms; CPU time excludes waiting on a shared machine."""
    for _ in range(3):
        fn()
    ts, cs = [], []
    for _ in range(n):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    a = np.array(ts) * 1e3
    return float(np.median(a)), float(np.percentile(a, 90)), float(np.median(cs) * 1e3)


def main() -> int:
    cv2.setNumThreads(1)
    from shared.twin.bscan import BScanRenderer
    from shared.twin.microscope import MicroscopeRenderer
    from shared.twin.rig import Rig
    from shared.twin.truth import microscope_label

    rig = Rig(eye="eye1")
    q = rig.cfg.start_q_array().copy()
    pen, _, _ = rig.eye.tip_depth(rig.model.tip(q), 0.0)
    q[2] += pen + 0.2e-3  # 200 um above the retina
    truth = rig.static_truth(q)
    pose = rig.camera_pose()
    X0 = pose.project(truth.tip_array)
    Xb = pose.project(truth.tip_array - 3e-4 * truth.direction_array)
    R, T = rig.galvo_RT()
    v0 = np.linalg.solve(R, X0 - T)
    dv = np.linalg.solve(R, (Xb - X0) / np.linalg.norm(Xb - X0) * 100.0)
    rng = np.random.default_rng(0)
    b = BScanRenderer(rig)
    m = MicroscopeRenderer(rig)
    _ = rig.textures  # built once per eye, outside the timing
    n = int(os.environ.get("BENCH_N", "60"))
    start = rig.static_truth()  # 1.5 mm above the retina: the most defocused needle
    bscan = _median_ms(lambda: b.render(b.geometry(v0, dv, 512, 0.0, truth), rng), n)
    micro = _median_ms(lambda: m.render(truth, 0.0, rng), n)
    micro_start = _median_ms(lambda: m.render(start, 0.0, rng), n)
    label = _median_ms(lambda: microscope_label(rig, truth), n)
    r = lambda v: round(v, 3)  # noqa: E731
    emit(
        "twin",
        {
            "bscan_ms_median": r(bscan[0]),
            "bscan_ms_p90": r(bscan[1]),
            "bscan_cpu_ms_median": r(bscan[2]),
            "bscan_target_ms": 5.0,
            "microscope_ms_median": r(micro[0]),
            "microscope_ms_p90": r(micro[1]),
            "microscope_cpu_ms_median": r(micro[2]),
            "microscope_start_pose_ms_median": r(micro_start[0]),
            "microscope_start_pose_cpu_ms_median": r(micro_start[2]),
            "microscope_target_ms": 10.0,
            "microscope_label_ms_median": r(label[0]),
            "n": n,
            "threads": 1,
            "load_average_1min": round(os.getloadavg()[0], 2),
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
