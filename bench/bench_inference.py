"""Benchmark of the perception networks at deployment resolution and precision; prints JSON.

For each network (microscope, bscan, layers, fused) it times the whole engine call (resize, forward pass,
decoding to full-resolution pixels) on the automatically chosen backend, eager (the lockstep runtime's path)
and frozen into a TorchScript graph (the inference service's path, with the largest logit difference between
the two), the B-scan nets also inside the 512-row window (the service runs the layer net in it near the retina;
``bscan_path`` sums one B-scan's cost as the engine runs it: the pair, whole or with the layers windowed,
against the fused net), and the bare forward pass in fp32 and in bf16 + channels_last, all in the same run, so the ratios
are measured on this machine now.  Trained
weights from models/ are used when present (speed does not depend on them; ``weights`` says which).

    python bench/bench_inference.py [--threads 2] [--iters 20] [--nets microscope,bscan,layers,fused]
                                    [--full-res]   # also time the nets at full input resolution
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.common import emit  # noqa: E402
from services.inference import engine as eng  # noqa: E402
from services.inference.backend import has_amx, select_backend  # noqa: E402
from services.inference.nets import build_net  # noqa: E402

FULL = {"microscope": (480, 640, 3), "bscan": (1024, 512), "layers": (1024, 512), "fused": (1024, 512)}
CLASSES = {
    "microscope": eng.MicroscopeDetector,
    "bscan": eng.BScanDetector,
    "layers": eng.LayerSegmenter,
    "fused": eng.FusedBScanDetector,
}


def _time(fn, iters: int, warmup: int = 3) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    med = float(np.median(ts))
    return {
        "median_ms": round(med * 1e3, 2),
        "p90_ms": round(float(np.percentile(ts, 90)) * 1e3, 2),
        "hz": round(1.0 / med, 1),
    }


def _runner(net: str, backend: eng.Backend) -> tuple[eng._Runner, str]:
    try:
        return CLASSES[net](eng.DEFAULT_MODELS_DIR, backend), "trained"
    except eng.WeightsError:
        card = {"scale": 2.0, "full_size": list(FULL[net][:2])}
        return CLASSES[net](eng.DEFAULT_MODELS_DIR, backend, model=build_net(net), card=card), "random-init"


def _call(r: eng._Runner, img: np.ndarray, rows: tuple[int, int] | None = None):
    if isinstance(r, eng.MicroscopeDetector):
        return lambda: r.detect(img)
    if isinstance(r, eng.BScanDetector):
        return lambda: r.detect(img, rows)
    if isinstance(r, eng.LayerSegmenter):
        return lambda: r.segment(img, rows)
    return lambda: r.process(img, rows)  # type: ignore[attr-defined]


WINDOW = (256, 256 + eng.DEFAULT_WINDOW_ROWS)  # the B-scan row window (services/inference/window.py)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--nets", default="microscope,bscan,layers,fused")
    ap.add_argument("--full-res", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    auto = select_backend("auto", "auto", a.threads)
    rng = np.random.default_rng(0)
    out: dict = {
        "threads": a.threads,
        "amx": has_amx(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "auto_backend": {"device": auto.device, "precision": auto.precision, "channels_last": auto.channels_last},
        "nets": {},
    }
    for net in a.nets.split(","):
        img = rng.integers(0, 255, size=FULL[net], dtype=np.uint8)
        r, weights = _runner(net, auto)
        res: dict = {
            "weights": weights,
            "input_px": list(r.preprocess(img).shape[-2:]),
            "full_px": list(FULL[net][:2]),
            "engine": _time(_call(r, img), a.iters),
        }
        # The inference service's path: the same network frozen into a TorchScript graph.
        windowed = net != "microscope"
        g = CLASSES[net](
            eng.DEFAULT_MODELS_DIR,
            dataclasses.replace(auto, graph=True),
            model=r.eager,
            card=r.card,
            window_rows=eng.DEFAULT_WINDOW_ROWS if windowed else 0,
        )
        res["engine_graph"] = _time(_call(g, img), a.iters)
        if windowed:  # the service's path inside a row window (half the B-scan)
            res["engine_graph_window"] = _time(_call(g, img, WINDOW), a.iters)
            res["window_speedup"] = round(res["engine_graph"]["median_ms"] / res["engine_graph_window"]["median_ms"], 2)
        res["graph_speedup"] = round(res["engine"]["median_ms"] / res["engine_graph"]["median_ms"], 2)
        ye, yg = r.forward(img), g.forward(img)
        res["graph_max_logit_diff"] = round(float(np.abs(ye - yg).max()), 4)
        res["graph_logit_range"] = round(float(np.abs(ye).max()), 2)
        x = r.preprocess(img)
        model = r.eager
        for prec in ("fp32", "bf16"):
            if auto.device != "cpu" and prec == "bf16":
                continue
            cl = prec != "fp32"
            m = model.to(memory_format=torch.channels_last if cl else torch.contiguous_format)
            xx = x.contiguous(memory_format=torch.channels_last if cl else torch.contiguous_format)

            def fwd(m=m, xx=xx, prec=prec) -> None:
                with torch.inference_mode(), torch.autocast(auto.device, dtype=torch.bfloat16, enabled=prec == "bf16"):
                    m(xx)

            res[f"forward_{prec}"] = _time(fwd, max(a.iters // 2, 5))
            if a.full_res:
                xf = torch.zeros((1, model.in_ch) + tuple(FULL[net][:2]), device=auto.device)
                xf = xf.contiguous(memory_format=torch.channels_last if cl else torch.contiguous_format)
                res[f"forward_{prec}_full_res"] = _time(
                    lambda m=m, xf=xf, prec=prec: _fwd(m, xf, prec, auto.device), 5, warmup=1
                )
        if "forward_bf16" in res:
            res["fp32_over_bf16"] = round(res["forward_fp32"]["median_ms"] / res["forward_bf16"]["median_ms"], 2)
        res["meets_20hz"] = max(res["engine"]["hz"], res["engine_graph"]["hz"]) >= 20.0
        out["nets"][net] = res
    out_path = bscan_path(out["nets"])
    if out_path:
        out["bscan_path"] = out_path
    emit("inference", out)
    return 0


def bscan_path(nets: dict) -> dict:
    """One B-scan through the service's B-scan loop (graph path): the keypoint net always on the whole
    B-scan, the layer net whole or in the row window (the engine's choice); the fused net whole."""
    path: dict = {}
    if "bscan" in nets and "layers" in nets:
        kp = nets["bscan"]["engine_graph"]["median_ms"]
        path["three_nets_whole_ms"] = round(kp + nets["layers"]["engine_graph"]["median_ms"], 2)
        if "engine_graph_window" in nets["layers"]:
            path["three_nets_layers_windowed_ms"] = round(kp + nets["layers"]["engine_graph_window"]["median_ms"], 2)
    if "fused" in nets:
        path["fused_whole_ms"] = nets["fused"]["engine_graph"]["median_ms"]
    return path


def _fwd(m: torch.nn.Module, x: torch.Tensor, prec: str, device: str) -> None:
    with torch.inference_mode(), torch.autocast(device, dtype=torch.bfloat16, enabled=prec == "bf16"):
        m(x)


if __name__ == "__main__":
    sys.exit(main())
