"""Every perception network alone on one core, along every CPU path, in both sizes; JSON plus Markdown.

For each network (microscope, bscan, layers, fused) and size (the paper's, the student) it times the whole
engine call (resize, forward pass, decoding to full-resolution pixels) along each CPU path of
``services/inference/backend.py`` (fp32 / bf16, eager / frozen graph, ONNX Runtime), and the two partial
views the service uses: the microscope net inside its crop (``crop.py``) and the layer net inside its row
window (``window.py``).  All in one run on one thread, so the ratios are this machine's, now.  It also
records the path the engine chooses here (``backend.measured_cpu_path``) and the target: each deployment
network alone on one core at 60 Hz or more.  Trained weights are used where present (speed does not depend
on them; ``weights`` says which).

    python bench/bench_cpu_paths.py [--iters 15] [--nets microscope,bscan,layers] [--sizes paper,student]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from typing import Any

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.common import RESULTS, emit  # noqa: E402
from services.inference import engine as eng  # noqa: E402
from services.inference.backend import CPU_PATHS, cpu_backend_record, cpu_path_backend  # noqa: E402
from services.inference.crop import CropConfig  # noqa: E402
from services.inference.nets import build_net, model_name  # noqa: E402

TARGET_HZ = 60.0
FULL = {"microscope": (480, 640, 3), "bscan": (1024, 512), "layers": (1024, 512), "fused": (1024, 512)}
CLASSES: dict[str, Any] = {
    "microscope": eng.MicroscopeDetector,
    "bscan": eng.BScanDetector,
    "layers": eng.LayerSegmenter,
    "fused": eng.FusedBScanDetector,
}
WINDOW = (256, 256 + eng.DEFAULT_WINDOW_ROWS)
CROP_CORNER = (80, 96)


def _median_ms(fn: Callable[[], Any], iters: int) -> float:
    fn()
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
        if ts[0] > 2.0 and len(ts) >= 3:  # seconds per call (bf16 without bf16 hardware): three are enough
            break
    return round(float(np.median(ts)) * 1e3, 2)


def _runner(net: str, size: str, path: str) -> tuple[Any, str]:
    be = cpu_path_backend(path, 1)
    kw: dict[str, Any] = {}
    if net == "microscope":
        kw["crop"] = CropConfig.size
    elif net == "layers":
        kw["window_rows"] = eng.DEFAULT_WINDOW_ROWS
    try:
        return CLASSES[net](eng.DEFAULT_MODELS_DIR, be, size, **kw), "trained"
    except eng.WeightsError:
        card = {"scale": 2.0, "full_size": list(FULL[net][:2])}
        model = build_net(net, size)
        return CLASSES[net](eng.DEFAULT_MODELS_DIR, be, size, model=model, card=card, **kw), "random-init"


def _calls(net: str, r: Any, img: np.ndarray) -> dict[str, Callable[[], Any]]:
    if net == "microscope":
        return {"whole": lambda: r.detect(img), "crop": lambda: r.detect(img, CROP_CORNER)}
    if net == "bscan":
        return {"whole": lambda: r.detect(img)}
    if net == "layers":
        return {"whole": lambda: r.segment(img), "window": lambda: r.segment(img, WINDOW)}
    return {"whole": lambda: r.process(img)}


def bench_net(net: str, size: str, iters: int) -> dict[str, Any]:
    img = np.random.default_rng(0).integers(0, 255, size=FULL[net], dtype=np.uint8)
    out: dict[str, Any] = {"paths": {}}
    for path in CPU_PATHS:
        try:
            r, weights = _runner(net, size, path)
        except Exception as e:  # a path this machine cannot run
            out["paths"][path] = {"error": str(e)[:200]}
            continue
        out["weights"] = weights
        out["paths"][path] = {view: _median_ms(fn, iters) for view, fn in _calls(net, r, img).items()}
    timed = {p: v for p, v in out["paths"].items() if "whole" in v}
    best = min(timed, key=lambda p: timed[p]["whole"])
    out["fastest_path"] = best
    out["fastest_hz"] = {view: round(1e3 / ms, 1) for view, ms in timed[best].items()}
    out["meets_60hz_whole"] = out["fastest_hz"]["whole"] >= TARGET_HZ
    return out


def markdown(result: dict[str, Any]) -> str:
    m = result["machine"]
    lines = [
        "# Perception networks on one CPU core",
        "",
        f"{m['cpu']}, {m['cores']} cores; 1 thread, OMP_WAIT_POLICY=PASSIVE; torch {torch.__version__}. "
        f"Median ms per engine call (resize, forward, decoding). Target: {TARGET_HZ:g} Hz per network alone.",
        "Reproduce: `python bench/bench_cpu_paths.py`.",
        "",
        "| network | size | weights | " + " | ".join(CPU_PATHS) + " | fastest | Hz | crop/window Hz |",
        "|---|---|---|" + "---|" * len(CPU_PATHS) + "---|---|---|",
    ]
    for key, r in result["nets"].items():
        net, size = key.split("/")
        cells = []
        for p in CPU_PATHS:
            v = r["paths"].get(p, {})
            cells.append(f"{v['whole']:.1f}" if "whole" in v else "-")
        part = {k: hz for k, hz in r["fastest_hz"].items() if k != "whole"}
        part_s = ", ".join(f"{k} {hz:g}" for k, hz in part.items()) or "-"
        lines.append(
            f"| {net} | {size} | {r['weights']} | " + " | ".join(cells) + f" | {r['fastest_path']} | "
            f"{r['fastest_hz']['whole']:g} | {part_s} |"
        )
    lines += ["", "Path the engine chooses on this machine (measured at first start, cached):", ""]
    lines += [f"- {size}: `{rec['path']}` ({rec['forward_ms']})" for size, rec in result["chosen"].items()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--iters", type=int, default=15)
    ap.add_argument("--nets", default="microscope,bscan,layers,fused")
    ap.add_argument("--sizes", default="paper,student")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    sizes = a.sizes.split(",")
    result: dict[str, Any] = {
        "threads": 1,
        "target_hz": TARGET_HZ,
        "chosen": {s: cpu_backend_record(1, s) for s in sizes},
        "nets": {},
    }
    for size in sizes:
        for net in a.nets.split(","):
            print(f"{model_name(net, size)} ...", file=sys.stderr, flush=True)
            result["nets"][f"{net}/{size}"] = bench_net(net, size, a.iters)
    result = emit("cpu_paths", result)
    (RESULTS / "cpu_paths.md").write_text(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
