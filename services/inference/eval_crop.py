"""Held-out accuracy of the microscope network inside the crop against the whole frame, on the same images.

    python -m services.inference.eval_crop --val data/microscope_test [--size student] [--jitter 24]

For every held-out frame the network first looks at the whole frame; that result places the crop exactly
as the inference node would for the next frame (``FrameCrop``), then the crop is shifted by up to
``--jitter`` px in each direction (the needle moved since, within the crop's margin) and the same frame is
looked at again inside it.  Both results are compared with the twin's labels on the frames that got a crop,
in full-resolution pixels, with the metrics and thresholds of the model cards: tip and base errors over
visible tips, failures (tip > 10 px off) and those the confidence does not flag, and how often a visible tip
is rejected (confidence below the trust threshold).  The JSON printed says how many frames got a crop.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys

import numpy as np
import torch

from shared.trust import MIN_CONFIDENCE

from .backend import select_backend
from .crop import CropConfig, FrameCrop
from .engine import DEFAULT_MODELS_DIR, KeypointResult, MicroscopeDetector

FAIL_PX = 10.0


def summary(rows: list[tuple[float, float, float, bool]]) -> dict[str, float]:
    """Metrics over (tip error, base error, tip confidence, visible) rows."""
    if not rows:
        return {}
    a = np.array([r[:3] for r in rows], float)
    vis = np.array([r[3] for r in rows], bool)
    tip, base, conf = a[vis, 0], a[vis, 1], a[vis, 2]
    return {
        "n_visible": int(vis.sum()),
        "tip_median_px": float(np.median(tip)),
        "tip_p95_px": float(np.percentile(tip, 95)),
        "base_median_px": float(np.median(base)),
        "base_p95_px": float(np.percentile(base, 95)),
        "tip_fail_rate": float(np.mean(tip > FAIL_PX)),
        "tip_unflagged_fail_rate": float(np.mean((tip > FAIL_PX) & (conf >= MIN_CONFIDENCE))),
        "good_rejected_rate": float(np.mean((tip <= FAIL_PX) & (conf < MIN_CONFIDENCE))),
        "not_visible_false_alarm": float(np.mean(a[~vis, 2] >= MIN_CONFIDENCE)) if (~vis).any() else float("nan"),
    }


def _row(kp: KeypointResult, tip: np.ndarray, base: np.ndarray, visible: bool) -> tuple[float, float, float, bool]:
    return (
        float(np.hypot(kp.tip_px[0] - tip[0], kp.tip_px[1] - tip[1])),
        float(np.hypot(kp.base_px[0] - base[0], kp.base_px[1] - base[1])),
        float(kp.tip_confidence),
        bool(visible),
    )


def _jittered(
    corner: tuple[int, int], jitter: int, crop: tuple[int, int], frame: tuple[int, int], rng
) -> tuple[int, int]:
    d = rng.integers(-jitter, jitter + 1, 2) if jitter else np.zeros(2, int)
    r0 = int(np.clip(corner[0] + d[0], 0, frame[0] - crop[0])) // 2 * 2
    c0 = int(np.clip(corner[1] + d[1], 0, frame[1] - crop[1])) // 2 * 2
    return r0, c0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="eval_crop", description=__doc__.split("\n")[0])
    p.add_argument("--val", required=True, help="held-out microscope shards (eyesurg dataset --split test)")
    p.add_argument("--models", default=DEFAULT_MODELS_DIR)
    p.add_argument("--size", default="paper", help="network size: paper or student")
    p.add_argument("--crop", type=int, nargs=2, default=list(CropConfig.size), metavar=("ROWS", "COLS"))
    p.add_argument("--jitter", type=int, default=24, help="px the crop is shifted by, at most, each way")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--limit", type=int, default=None)
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    be = select_backend("auto", "auto", a.threads, size=a.size)
    det = MicroscopeDetector(a.models, be, a.size, crop=tuple(a.crop))
    rng = np.random.default_rng(0)
    whole, cropped, n = [], [], 0
    for path in sorted(glob.glob(os.path.join(a.val, "*.npz"))):
        z = np.load(path, allow_pickle=True)
        for i in range(len(z["images"])):
            if a.limit is not None and n >= a.limit:
                break
            n += 1
            img, tip, base, vis = z["images"][i], z["tip_px"][i], z["base_px"][i], bool(z["visible"][i])
            kp = det.detect(img)
            fc = FrameCrop(CropConfig(size=tuple(a.crop), full_every=10**9), img.shape[:2])
            fc.update(kp.tip_px, kp.base_px, kp.tip_confidence, kp.base_confidence)
            corner = fc.choose(img.shape[:2])
            if corner is None:
                continue
            corner = _jittered(corner, a.jitter, tuple(a.crop), img.shape[:2], rng)
            whole.append(_row(kp, tip, base, vis))
            cropped.append(_row(det.detect(img, corner), tip, base, vis))
    out = {
        "val": a.val,
        "n": n,
        "n_cropped": len(cropped),
        "crop": a.crop,
        "jitter_px": a.jitter,
        "size": a.size,
        "backend": be.path,
        "whole": summary(whole),
        "crop_result": summary(cropped),
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
