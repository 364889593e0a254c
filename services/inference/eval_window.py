"""Held-out accuracy of the B-scan networks inside the row window against the whole B-scan.

    python -m services.inference.eval_window --val data/bscan_test [--fused] [--graph] [--limit N]

For every held-out B-scan the networks first look at the whole B-scan; that result places the window
exactly as the inference node would for the next B-scan (``RowWindow``, same plane, so this is the best
case of a still needle); where a window is placed the same B-scan is looked at again inside it.  Both
results are compared with the twin's labels on the B-scans that got a window, in full-resolution pixels
(tip and base errors over visible tips only), and the JSON printed says how many got one.  This is how
the engine's choice was made: the layers are as accurate in the window, the keypoint net's tip too, but
not its base, so only the layer net runs in the window.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from .engine import (
    DEFAULT_MODELS_DIR,
    DEFAULT_WINDOW_ROWS,
    BScanDetector,
    FusedBScanDetector,
    LayerSegmenter,
    select_backend,
)
from .window import RowWindow, WindowConfig


def _summary(rows: list[tuple[float, ...]]) -> dict[str, float]:
    if not rows:
        return {}
    a = np.array([r[:5] for r in rows], float)
    vis = np.array([r[5] for r in rows], bool)
    tip, depth, base = (a[vis, k] if vis.any() else np.full(1, np.nan) for k in (0, 1, 2))
    return {
        "tip_median_px": float(np.median(tip)),
        "tip_p95_px": float(np.percentile(tip, 95)),
        "tip_depth_median_px": float(np.median(depth)),
        "tip_fail_rate": float(np.mean(tip > 10.0)),
        "base_median_px": float(np.median(base)),
        "base_p95_px": float(np.percentile(base, 95)),
        "base_fail_rate": float(np.mean(base > 20.0)),
        "ilm_mae_px": float(np.nanmean(a[:, 3])),
        "rpe_mae_px": float(np.nanmean(a[:, 4])),
    }


def _errors(
    kp: Any, layers: Any, tip: np.ndarray, base: np.ndarray, ilm: np.ndarray, rpe: np.ndarray, visible: bool
) -> tuple[float, ...]:
    def mae(pred: np.ndarray, valid: np.ndarray, gt: np.ndarray) -> float:
        ok = valid & np.isfinite(gt) & np.isfinite(pred)
        return float(np.mean(np.abs(pred[ok] - gt[ok]))) if ok.any() else float("nan")

    return (
        float(np.hypot(kp.tip_px[0] - tip[0], kp.tip_px[1] - tip[1])),
        float(abs(kp.tip_px[1] - tip[1])),
        float(np.hypot(kp.base_px[0] - base[0], kp.base_px[1] - base[1])),
        mae(layers.ilm_row, layers.ilm_valid, ilm),
        mae(layers.rpe_row, layers.rpe_valid, rpe),
        float(visible),
    )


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
    be = select_backend("auto", "auto", a.threads, a.graph)
    run: Callable[..., tuple[Any, Any]]  # (image, rows=None) -> (keypoints, layers)
    if a.fused:
        fused = FusedBScanDetector(a.models, be, window_rows=a.rows)
        run = fused.process
    else:
        kp_net, layer_net = (
            BScanDetector(a.models, be, window_rows=a.rows),
            LayerSegmenter(a.models, be, window_rows=a.rows),
        )

        def run(img: np.ndarray, rows: tuple[int, int] | None = None) -> tuple[Any, Any]:
            return kp_net.detect(img, rows), layer_net.segment(img, rows)

    whole, windowed = [], []
    n = 0
    for path in sorted(glob.glob(os.path.join(a.val, "*.npz"))):
        z = np.load(path, allow_pickle=True)
        for i in range(len(z["images"])):
            if a.limit is not None and n >= a.limit:
                break
            n += 1
            img = z["images"][i]
            gt = (z["tip_px"][i], z["base_px"][i], z["ilm_row"][i], z["rpe_row"][i], bool(z["visible"][i]))
            kp, layers = run(img)
            win = RowWindow(WindowConfig(height=a.rows, full_every=10**9), n_rows=img.shape[0])
            win.update(kp.tip_px, kp.base_px, kp.tip_confidence, layers.ilm_row, layers.rpe_row, layers.valid)
            rows = win.choose(img.shape[0])
            if rows is None:
                continue
            whole.append(_errors(kp, layers, *gt))
            windowed.append(_errors(*run(img, rows), *gt))  # type: ignore[call-arg]  # mypy misplaces a second *tuple
    out = {
        "val": a.val,
        "n": n,
        "n_windowed": len(windowed),
        "rows": a.rows,
        "fused": a.fused,
        "graph": a.graph,
        "backend": be.precision,
        "whole": _summary(whole),
        "window": _summary(windowed),
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
