"""Held-out accuracy of the B-scan networks inside the row window against the whole B-scan.

    python -m services.inference.eval_window --val data/bscan_test [--fused] [--graph] [--limit N]

For every held-out B-scan the engine first looks at the whole B-scan; its result places the window
exactly as the inference node would for the next B-scan (``RowWindow``, same plane, so this is the
best case of a still needle); where a window is placed the same B-scan is looked at again inside it.
Both results are compared with the twin's labels on the B-scans that got a window, in full-resolution
pixels, and the JSON printed says how many got one.  Tip errors count visible tips only.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys

import numpy as np
import torch

from .engine import DEFAULT_MODELS_DIR, DEFAULT_WINDOW_ROWS, PerceptionEngine
from .window import RowWindow, WindowConfig


def _metrics(rows: list[tuple[float, float, float, float, bool]]) -> dict[str, float]:
    if not rows:
        return {}
    a = np.array([r[:4] for r in rows], float)
    vis = np.array([r[4] for r in rows], bool)
    tip, depth = a[vis, 0], a[vis, 1]
    if not vis.any():
        tip = depth = np.full(1, np.nan)
    return {"tip_median_px": float(np.median(tip)), "tip_p95_px": float(np.percentile(tip, 95)),
            "tip_depth_median_px": float(np.median(depth)), "tip_fail_rate": float(np.mean(tip > 10.0)),
            "ilm_mae_px": float(np.nanmean(a[:, 2])), "rpe_mae_px": float(np.nanmean(a[:, 3]))}


def _errors(kp, layers, tip, ilm, rpe, visible) -> tuple[float, float, float, float, bool]:
    te = float(np.hypot(kp.tip_px[0] - tip[0], kp.tip_px[1] - tip[1]))
    de = float(abs(kp.tip_px[1] - tip[1]))

    def mae(pred, valid, gt):
        ok = valid & np.isfinite(gt) & np.isfinite(pred)
        return float(np.mean(np.abs(pred[ok] - gt[ok]))) if ok.any() else float("nan")
    return te, de, mae(layers.ilm_row, layers.ilm_valid, ilm), mae(layers.rpe_row, layers.rpe_valid, rpe), bool(visible)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="eval_window", description=__doc__.split("\n")[0])
    p.add_argument("--val", required=True, help="held-out B-scan shards (eyesurg dataset --kind bscan --split test)")
    p.add_argument("--models", default=DEFAULT_MODELS_DIR)
    p.add_argument("--rows", type=int, default=DEFAULT_WINDOW_ROWS)
    p.add_argument("--fused", action="store_true")
    p.add_argument("--graph", action="store_true")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--limit", type=int, default=None)
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    engine = PerceptionEngine(a.models, threads=a.threads, fused=a.fused, graph=a.graph, bscan_window_rows=a.rows)
    whole, windowed = [], []
    n = 0
    for path in sorted(glob.glob(os.path.join(a.val, "*.npz"))):
        z = np.load(path, allow_pickle=True)
        for i in range(len(z["images"])):
            if a.limit is not None and n >= a.limit:
                break
            n += 1
            img = z["images"][i]
            gt = (z["tip_px"][i], z["ilm_row"][i], z["rpe_row"][i], bool(z["visible"][i]))
            kp, layers = engine.process_bscan(img)
            win = RowWindow(WindowConfig(height=a.rows, full_every=10 ** 9), n_rows=img.shape[0])
            win.update(kp.tip_px, kp.base_px, kp.tip_confidence, layers.ilm_row, layers.rpe_row, layers.valid)
            rows = win.choose(img.shape[0])
            if rows is None:
                continue
            whole.append(_errors(kp, layers, *gt))
            windowed.append(_errors(*engine.process_bscan(img, rows), *gt))
    out = {"val": a.val, "n": n, "n_windowed": len(windowed), "rows": a.rows, "fused": a.fused, "graph": a.graph,
           "backend": engine.backend.precision, "whole": _metrics(whole), "window": _metrics(windowed)}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
