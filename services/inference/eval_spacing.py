"""Held-out effect of the tip-base spacing check on the microscope network, on the same images.

    python -m services.inference.eval_spacing --val data/microscope_test [--val data/microscope_test_glint]

For every held-out frame the network looks at the whole frame; each result is scored twice with the metrics
and thresholds of the model cards (``eval_crop.summary``): as the network's confidence alone trusts it, and
as the inference node reports it, where a confident base at the wrong distance from the tip
(``shared.keypoints``) makes the tip not visible.  The check pays off where it flags failures the confidence
missed (``tip_unflagged_fail_rate`` falls) without rejecting many good tips (``good_rejected_rate``).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys

import numpy as np
import torch

from shared.keypoints import MICRO_BASE_PX, MICRO_LABEL_WIDTH_PX, MICRO_SPACING_TOL_PX, spacing_error_px
from shared.trust import MIN_CONFIDENCE

from .backend import select_backend
from .engine import DEFAULT_MODELS_DIR, MicroscopeDetector
from .eval_crop import summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="eval_spacing", description=__doc__.split("\n")[0])
    p.add_argument("--val", required=True, action="append", help="held-out microscope shards (repeatable)")
    p.add_argument("--models", default=DEFAULT_MODELS_DIR)
    p.add_argument("--size", default="paper", help="network size: paper or student")
    p.add_argument("--tol", type=float, default=MICRO_SPACING_TOL_PX, help="spacing tolerance (px)")
    p.add_argument("--threads", type=int, default=None)
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    be = select_backend("auto", "auto", a.threads, size=a.size)
    det = MicroscopeDetector(a.models, be, a.size)
    out: dict[str, object] = {"size": a.size, "backend": be.path, "tol_px": a.tol}
    for val in a.val:
        plain, checked = [], []
        for path in sorted(glob.glob(os.path.join(val, "*.npz"))):
            z = np.load(path, allow_pickle=True)
            for i in range(len(z["images"])):
                img, tip, base, vis = z["images"][i], z["tip_px"][i], z["base_px"][i], bool(z["visible"][i])
                kp = det.detect(img)
                row = (
                    float(np.hypot(*(np.asarray(kp.tip_px) - tip))),
                    float(np.hypot(*(np.asarray(kp.base_px) - base))),
                    float(kp.tip_confidence),
                    vis,
                )
                spacing = MICRO_BASE_PX * img.shape[1] / MICRO_LABEL_WIDTH_PX
                one = kp.base_confidence < MIN_CONFIDENCE or spacing_error_px(kp.tip_px, kp.base_px, spacing) <= a.tol
                plain.append(row)
                checked.append(row if one else (row[0], row[1], 0.0, row[3]))
        out[val] = {"n": len(plain), "confidence_only": summary(plain), "with_spacing_check": summary(checked)}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
