"""``eyesurg train NET``: train one perception network on a dataset rendered by the twin.

NET is ``microscope``, ``bscan``, ``layers`` or ``fused`` (B-scan keypoints + layers in one net).  The run is
reproducible from ``--seed`` (weights init, shuffling, augmentation), shows a progress bar, evaluates on the
held-out set (``--val``: the twin's test eyes) every epoch, keeps a checkpoint in ``--ckpt-dir`` after each
epoch (``--resume`` continues from it), and at the end writes the best epoch's weights as an fp16 state dict
to ``<out>/<net>.pt`` with a model card ``<out>/<net>.json`` (+ ``.md``) carrying the held-out metrics, the
dataset it saw, the training time on this machine and the sha256 the engine checks.

Precision: bfloat16 autocast with channels_last on a CPU with AMX, fp16 autocast on CUDA, fp32 elsewhere.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import torch
from tqdm import tqdm

from shared.trust import MIN_CONFIDENCE

from .backend import measured_cpu_path
from .data import Dataset, concat_datasets, layer_mask, load_dataset
from .engine import INT8_SCALE_SUFFIX, PIXEL_MEAN, PIXEL_STD, load_state_into, load_weights, sha256_file
from .losses import TIP_BASE_SPACING_PX, keypoint_loss, layer_loss
from .nets import MODEL_NAMES, SIZES, build_net, count_params, model_name
from .postprocess import clean_layers, decode_keypoints, extract_layers, layers_to_full, net_to_full

DATA_KIND = {"microscope": "microscope", "bscan": "bscan", "layers": "bscan", "fused": "bscan"}
FAIL_PX = 10.0
CONF_THRESHOLD = MIN_CONFIDENCE  # below this the detection is reported as not trustworthy


def _augment(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Photometric jitter on a uint8 batch (B, C, H, W) -> float32 in [0, 255]."""
    b = x.shape[0]
    x = x.astype(np.float32)
    gain = rng.uniform(0.75, 1.3, size=(b, 1, 1, 1)).astype(np.float32)
    bias = rng.uniform(-20, 20, size=(b, 1, 1, 1)).astype(np.float32)
    if x.shape[1] == 3:
        gain = gain * rng.uniform(0.9, 1.1, size=(b, 3, 1, 1)).astype(np.float32)
    x = x * gain + bias
    sigma = rng.uniform(0, 6, size=(b, 1, 1, 1)).astype(np.float32)
    x = x + rng.standard_normal(x.shape, dtype=np.float32) * sigma
    return np.clip(x, 0, 255)


def _flip(ds: Dataset, idx: np.ndarray, flip: np.ndarray) -> dict[str, np.ndarray]:
    """Batch arrays with a horizontal flip applied where ``flip`` is set (labels follow)."""
    w = ds.images.shape[-1]
    imgs = ds.images[idx].copy()
    imgs[flip] = imgs[flip][..., ::-1]
    tip, base = ds.tip[idx].copy(), ds.base[idx].copy()
    tip[flip, 0] = w - 1 - tip[flip, 0]
    base[flip, 0] = w - 1 - base[flip, 0]
    out = {"images": imgs, "tip": tip, "base": base, "visible": ds.visible[idx]}
    if ds.ilm_row is not None and ds.rpe_row is not None:
        ilm, rpe = ds.ilm_row[idx].copy(), ds.rpe_row[idx].copy()
        ilm[flip] = ilm[flip][:, ::-1]
        rpe[flip] = rpe[flip][:, ::-1]
        out["ilm"], out["rpe"] = ilm, rpe
    return out


def _inside(xy: np.ndarray, h: int, w: int) -> np.ndarray:
    return (xy[:, 0] >= -0.5) & (xy[:, 0] <= w - 0.5) & (xy[:, 1] >= -0.5) & (xy[:, 1] <= h - 0.5)


def _crop(batch: dict[str, np.ndarray], crop: tuple[int, int], rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Random (crop_h, crop_w) windows, three in four placed to contain the tip when it is visible.

    Fully convolutional nets train on crops at a fraction of the cost; a keypoint that falls outside its
    window becomes "no keypoint" for that map, as it would at the image border.
    """
    imgs = batch["images"]
    n, c, h, w = imgs.shape
    ch, cw = min(crop[0], h), min(crop[1], w)
    out_img = np.empty((n, c, ch, cw), imgs.dtype)
    tip, base = batch["tip"].copy(), batch["base"].copy()
    ilm = batch.get("ilm")
    rpe = batch.get("rpe")
    new_ilm = np.empty((n, cw), np.float32) if ilm is not None else None
    new_rpe = np.empty((n, cw), np.float32) if rpe is not None else None
    for i in range(n):
        if batch["visible"][i] and rng.random() < 0.75:
            r0 = int(np.clip(tip[i, 1] - rng.uniform(0.1, 0.9) * ch, 0, h - ch))
            c0 = int(np.clip(tip[i, 0] - rng.uniform(0.1, 0.9) * cw, 0, w - cw))
        else:
            r0, c0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        out_img[i] = imgs[i, :, r0 : r0 + ch, c0 : c0 + cw]
        tip[i] -= (c0, r0)
        base[i] -= (c0, r0)
        for src, dst in ((ilm, new_ilm), (rpe, new_rpe)):
            if src is not None and dst is not None:
                r = src[i, c0 : c0 + cw] - r0
                dst[i] = np.where((r >= -0.5) & (r <= ch - 0.5), r, np.nan)
    out = dict(batch, images=out_img, tip=tip, base=base)
    if new_ilm is not None:
        out["ilm"], out["rpe"] = new_ilm, cast(np.ndarray, new_rpe)  # the layer labels come as a pair
    return out


def hide_shadowed_layers(ds: Dataset) -> int:
    """Mark the layer labels of A-lines under the needle's shadow as absent (in place); returns how many
    network-resolution columns were hidden.  A merged column counts as shadowed if any of its A-lines is."""
    if ds.shadow_full is None or ds.ilm_row is None or ds.rpe_row is None:
        return 0
    n, w_full = ds.shadow_full.shape
    w = ds.ilm_row.shape[1]
    k = w_full // w
    shadow = ds.shadow_full[:, : w * k].reshape(n, w, k).any(axis=2)
    ds.ilm_row[shadow] = np.nan
    ds.rpe_row[shadow] = np.nan
    return int(shadow.sum())


def _keypoint_visibility(batch: dict[str, np.ndarray]) -> np.ndarray:
    """(B, 2) visibility of tip and base: the sample's flag and the keypoint inside the image."""
    h, w = batch["images"].shape[-2:]
    v = batch["visible"].astype(bool)
    return np.stack([v & _inside(batch["tip"], h, w), v & _inside(batch["base"], h, w)], axis=1)


def _to_input(x: np.ndarray, device: str, channels_last: bool) -> torch.Tensor:
    t = (torch.from_numpy(np.ascontiguousarray(x)).float() - PIXEL_MEAN) / PIXEL_STD
    t = t.to(device)
    return t.contiguous(memory_format=torch.channels_last) if channels_last else t


def compute_loss(
    net: str,
    out: torch.Tensor,
    batch: dict[str, np.ndarray],
    scale: float,
    sigma: float,
    spacing_weight: float,
    hard_weight: float = 0.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    total = torch.zeros((), device=out.device)
    parts: dict[str, float] = {}
    if net in ("microscope", "bscan", "fused"):
        xy = torch.from_numpy(np.stack([batch["tip"], batch["base"]], axis=1)).float().to(out.device)
        vis = torch.from_numpy(_keypoint_visibility(batch)).to(out.device)
        spacing = TIP_BASE_SPACING_PX[DATA_KIND[net]] / scale
        l, p = keypoint_loss(out[:, :2], xy, vis, sigma, spacing, spacing_weight, hard_weight)
        total = total + l
        parts.update({f"kp_{k}": v for k, v in p.items()})
    if net in ("layers", "fused"):
        h = out.shape[-2]
        mask = torch.from_numpy(layer_mask(batch["ilm"], batch["rpe"], h, scale)).to(out.device)
        l, p = layer_loss(out[:, -3:], mask)
        total = total + l
        parts.update({f"layer_{k}": v for k, v in p.items()})
    return total, parts


def _percentile(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if x.size else float("nan")


def _count_layer_errors(
    rows: Any,
    gts: tuple[np.ndarray, np.ndarray],
    lit: np.ndarray,
    errs: tuple[list[float], list[float], list[float], list[float]],
    layer_counts: dict[str, int],
) -> None:
    """One B-scan's layer errors (all and unshadowed A-lines, ILM and RPE) and column counts, accumulated."""
    ilm_err, rpe_err, ilm_err_lit, rpe_err_lit = errs
    for pr, pv, gt, acc, acc_lit in (
        (rows.ilm_row, rows.ilm_valid, gts[0], ilm_err, ilm_err_lit),
        (rows.rpe_row, rows.rpe_valid, gts[1], rpe_err, rpe_err_lit),
    ):
        g_ok = np.isfinite(gt)
        both = g_ok & pv
        e = np.abs(pr[both] - gt[both])
        acc.extend(e.tolist())
        acc_lit.extend(e[lit[both]].tolist())
        layer_counts["gt_cols"] += int(g_ok.sum())
        layer_counts["pred_cols"] += int(both.sum())
        layer_counts["missed"] += int((g_ok & ~pv).sum())
        layer_counts["false_valid"] += int((~g_ok & pv).sum())
        layer_counts["outlier"] += int((e > FAIL_PX).sum())
        layer_counts["lit_cols"] += int((g_ok & lit).sum())
        layer_counts["lit_missed"] += int((g_ok & lit & ~pv).sum())
        layer_counts["shadow_cols"] += int((g_ok & ~lit).sum())
        layer_counts["shadow_valid"] += int((g_ok & ~lit & pv).sum())


def _keypoint_metrics(
    tip_err: list[float],
    base_err: list[float],
    tip_depth_err: list[float],
    conf_tip: list[float],
    conf_min: list[float],
    vis: list[bool],
) -> dict[str, float]:
    """Held-out keypoint metrics: errors on visible tips, failures and how confidence flags them."""
    m: dict[str, float] = {}
    if tip_err:
        te, be, de = np.array(tip_err), np.array(base_err), np.array(tip_depth_err)
        c, cm, v = np.array(conf_tip), np.array(conf_min), np.array(vis)
        tv, bv, dv, cv = te[v], be[v], de[v], c[v]
        failed = tv > FAIL_PX
        m.update(
            {
                "n_visible": int(v.sum()),
                "n_not_visible": int((~v).sum()),
                "tip_median_px": _percentile(tv, 50),
                "tip_p95_px": _percentile(tv, 95),
                "base_median_px": _percentile(bv, 50),
                "base_p95_px": _percentile(bv, 95),
                "tip_depth_median_px": _percentile(dv, 50),
                "tip_depth_p95_px": _percentile(dv, 95),
                "tip_fail_rate": float(failed.mean()) if failed.size else float("nan"),
                "tip_fail_flagged": float((cv[failed] < CONF_THRESHOLD).mean()) if failed.any() else float("nan"),
                "tip_unflagged_fail_rate": float((failed & (cv >= CONF_THRESHOLD)).mean())
                if failed.size
                else float("nan"),
                "good_rejected_rate": float(((~failed) & (cv < CONF_THRESHOLD)).mean())
                if failed.size
                else float("nan"),
                "not_visible_false_alarm": float((c[~v] >= CONF_THRESHOLD).mean()) if (~v).any() else float("nan"),
                # the same with the engine's overall confidence, min(tip, base)
                "tip_fail_flagged_min_conf": float((cm[v][failed] < CONF_THRESHOLD).mean())
                if failed.any()
                else float("nan"),
                "good_rejected_rate_min_conf": float(((~failed) & (cm[v] < CONF_THRESHOLD)).mean())
                if failed.size
                else float("nan"),
            }
        )
    return m


def _layer_metrics(
    ilm_err: list[float],
    rpe_err: list[float],
    ilm_err_lit: list[float],
    rpe_err_lit: list[float],
    layer_counts: dict[str, int],
) -> dict[str, float]:
    """Held-out layer metrics: errors on valid A-lines, lit and shadowed columns, missed and false columns."""
    m: dict[str, float] = {}
    if ilm_err or rpe_err or layer_counts["gt_cols"]:
        ie, re_ = np.array(ilm_err), np.array(rpe_err)
        g = max(layer_counts["gt_cols"], 1)
        m.update(
            {
                "ilm_mae_px": float(ie.mean()) if ie.size else float("nan"),
                "rpe_mae_px": float(re_.mean()) if re_.size else float("nan"),
                "ilm_median_px": _percentile(ie, 50),
                "rpe_median_px": _percentile(re_, 50),
                "ilm_p95_px": _percentile(ie, 95),
                "rpe_p95_px": _percentile(re_, 95),
                "ilm_mae_unshadowed_px": float(np.mean(ilm_err_lit)) if ilm_err_lit else float("nan"),
                "rpe_mae_unshadowed_px": float(np.mean(rpe_err_lit)) if rpe_err_lit else float("nan"),
                "layer_missed_rate": layer_counts["missed"] / g,
                "layer_outlier_rate": layer_counts["outlier"] / max(layer_counts["pred_cols"], 1),
                "layer_false_valid_cols": layer_counts["false_valid"],
                "layer_missed_rate_unshadowed": layer_counts["lit_missed"] / max(layer_counts["lit_cols"], 1),
                "layer_shadow_claimed_valid_rate": layer_counts["shadow_valid"] / max(layer_counts["shadow_cols"], 1),
            }
        )
    return m


def evaluate(
    net: str,
    model: torch.nn.Module,
    ds: Dataset,
    device: str,
    channels_last: bool,
    amp_dtype: torch.dtype | None,
    batch_size: int = 8,
) -> dict[str, float]:
    """Held-out metrics in full-resolution pixels, decoded exactly as the engine decodes them."""
    model.eval()
    tip_err, base_err, tip_depth_err, conf_tip, conf_min, vis = [], [], [], [], [], []
    ilm_err: list[float] = []
    rpe_err: list[float] = []
    ilm_err_lit: list[float] = []  # A-lines not under the needle's shadow
    rpe_err_lit: list[float] = []
    layer_counts = {
        "gt_cols": 0,
        "missed": 0,
        "false_valid": 0,
        "outlier": 0,
        "pred_cols": 0,
        "lit_cols": 0,
        "lit_missed": 0,
        "shadow_cols": 0,
        "shadow_valid": 0,
    }
    s = ds.scale
    with torch.inference_mode():
        for i0 in range(0, len(ds), batch_size):
            x = _to_input(ds.images[i0 : i0 + batch_size], device, channels_last)
            with torch.autocast(device, dtype=amp_dtype, enabled=amp_dtype is not None):
                y = model(x).float().cpu().numpy()
            for j in range(y.shape[0]):
                k = i0 + j
                if net in ("microscope", "bscan", "fused"):
                    kp = decode_keypoints(y[j, :2])
                    pred = net_to_full(kp.xy, s)
                    gt_t, gt_b = net_to_full(ds.tip[k], s), net_to_full(ds.base[k], s)
                    tip_err.append(float(np.linalg.norm(pred[0] - gt_t)))
                    base_err.append(float(np.linalg.norm(pred[1] - gt_b)))
                    tip_depth_err.append(float(abs(pred[0, 1] - gt_t[1])))
                    conf_tip.append(float(kp.confidence[0]))
                    conf_min.append(float(kp.confidence.min()))
                    vis.append(bool(ds.visible[k]))
                if net in ("layers", "fused"):
                    rows = clean_layers(extract_layers(y[j, -3:]), ds.images[k, 0])
                    if ds.ilm_full is not None and ds.rpe_full is not None:
                        rows = layers_to_full(rows, s, ds.ilm_full.shape[1])
                        gts = (ds.ilm_full[k], ds.rpe_full[k])
                        lit = ~ds.shadow_full[k] if ds.shadow_full is not None else np.ones(len(gts[0]), bool)
                    else:  # toy data without full-resolution labels: compare at network resolution
                        gts = (ds.ilm_row[k], ds.rpe_row[k])  # type: ignore[index]
                        lit = np.ones(len(gts[0]), bool)
                    _count_layer_errors(rows, gts, lit, (ilm_err, rpe_err, ilm_err_lit, rpe_err_lit), layer_counts)
    m: dict[str, float] = {}
    if tip_err:
        m.update(_keypoint_metrics(tip_err, base_err, tip_depth_err, conf_tip, conf_min, vis))
    if ilm_err or rpe_err or layer_counts["gt_cols"]:
        m.update(_layer_metrics(ilm_err, rpe_err, ilm_err_lit, rpe_err_lit, layer_counts))
    model.train()
    return m


def score(net: str, m: dict[str, float]) -> float:
    """Lower is better: what picks the best epoch.

    Keypoints: the median error plus the failure rates (any failure, and those the confidence does not flag,
    which are the dangerous ones).  The p95 is left out: with a few percent of failures it measures only how
    far away the wrong peaks land, and would make the picker prefer epochs that fail more often.
    The visibility verdict counts too: visible tips rejected and confident tips on planes that miss the tip
    (grazing planes show a needle ending short of it, so such a tip is too shallow); without it, fine-tuning
    on tracking B-scans can pick an epoch that vouches for many of those planes.
    """

    def rate(k: str) -> float:
        v = m.get(k, float("nan"))
        return float(v) if v is not None and np.isfinite(v) else 0.0

    def g(k: str) -> float:
        v = m.get(k, float("nan"))
        return 1e3 if not np.isfinite(v) else float(v)

    s = 0.0
    if "tip_median_px" in m:
        s += g("tip_median_px") + 100.0 * g("tip_fail_rate") + 300.0 * g("tip_unflagged_fail_rate")
        s += 5.0 * (rate("good_rejected_rate") + rate("not_visible_false_alarm"))
    if "ilm_mae_px" in m:
        # Coverage counts only where the layers can be seen: under the needle's shadow "no layer" is right.
        missed = m.get("layer_missed_rate_unshadowed", m.get("layer_missed_rate", float("nan")))
        s += g("ilm_mae_px") + g("rpe_mae_px") + 20.0 * (1e3 if not np.isfinite(missed) else float(missed))
    return s


def _storage_line(card: dict[str, Any]) -> str:
    if card.get("weight_storage", "fp16") == "fp16":
        return "fp16 state dict"
    return "state dict with int8 convolution weights (one fp16 scale per output channel), the rest fp16"


def save_weights(model: torch.nn.Module, path: str, int8: bool = False) -> None:
    """fp16 state dict; with ``int8`` the convolution weights are stored as int8 with one fp16 scale per
    output channel (half the size; ``engine.load_weights`` restores them), everything else as fp16."""
    state: dict[str, torch.Tensor] = {}
    for k, v in model.state_dict().items():
        if int8 and v.is_floating_point() and v.ndim >= 2:
            scale = v.abs().amax(dim=tuple(range(1, v.ndim)), keepdim=True).clamp_min(1e-12) / 127.0
            state[k] = torch.round(v / scale).clamp(-127, 127).to(torch.int8)
            state[k + INT8_SCALE_SUFFIX] = scale.half()
        else:
            state[k] = v.half() if v.is_floating_point() else v
    torch.save(state, path)


def _finite(x: Any) -> Any:
    """NaN/inf -> None, recursively, so cards are strict JSON."""
    if isinstance(x, float) and not np.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite(v) for v in x]
    return x


# The accuracy targets on held-out twin eyes: (metric, bound, lower is better).
TARGETS: dict[str, list[tuple[str, float]]] = {
    "microscope": [
        ("tip_median_px", 1.0),
        ("tip_p95_px", 3.0),
        ("tip_fail_rate", 0.01),
        ("tip_unflagged_fail_rate", 0.01),
    ],
    "bscan": [("tip_depth_median_px", 2.0), ("tip_fail_rate", 0.01), ("tip_unflagged_fail_rate", 0.01)],
    "layers": [
        ("ilm_mae_px", 1.0),
        ("rpe_mae_px", 1.0),
        ("ilm_mae_unshadowed_px", 1.0),
        ("rpe_mae_unshadowed_px", 1.0),
        ("layer_missed_rate_unshadowed", 0.02),
    ],
}


def _data_line(d: dict[str, Any]) -> str:
    return (
        f"`{d.get('dir')}`: {d.get('n')} images ({d.get('n_visible')} with the tip visible), twin seed "
        f"{d.get('seed')}, eyes {', '.join(d.get('eyes') or [])}"
    )


def _target_lines(card: dict[str, Any]) -> list[str]:
    m = card.get("heldout_metrics_engine") or card["heldout_metrics"]
    rows = []
    for key, bound in TARGETS.get(card["net"], []):
        v = m.get(key)
        met = "yes" if v is not None and v <= bound else "no"
        rows.append(f"| {key} | <= {bound:g} | {v if v is None else f'{v:.4g}'} | {met} |")
    if not rows:
        return []
    return ["", "## Against the targets", "", "| metric | target | measured | met |", "|---|---|---|---|"] + rows


def write_card(out_dir: str, net: str, card: dict[str, Any]) -> None:
    card = _finite(card)
    with open(os.path.join(out_dir, f"{net}.json"), "w") as f:
        json.dump(card, f, indent=2, sort_keys=True, allow_nan=False)
    lines = [
        f"# Model card: `{net}`",
        "",
        f"- Architecture: {card['architecture']}",
        f"- Parameters: {card['params']:,}",
        f"- Input: {card['input_size']} (network), full image {card['full_size']}, scale {card['scale']}; "
        f"outputs mapped back to full-resolution pixels",
        f"- Weights: `{net}.pt`, {_storage_line(card)}, {card['size_bytes'] / 1e6:.1f} MB, sha256 `{card['sha256']}`",
        f"- Training data: {_data_line(card['train_data'])}",
        f"- Held-out data: {_data_line(card['val_data'])}",
        f"- Training: {card['epochs_run']} epochs, {card['steps']} steps, batch {card['batch_size']}, "
        f"Adam lr {card['lr']}, seed {card['seed']}, precision {card['train_precision']}, "
        f"best epoch {card['best_epoch']}"
        + (f", hard-example weight {card['hard_weight']}" if card.get("hard_weight") else "")
        + (_warm_line(net, card["init_from"]) if card.get("init_from") else ""),
        f"- Training time: {card['train_seconds'] / 60:.1f} min on {card['machine']}",
        f"- Retrain: `{card['retrain']}`",
        "",
        "## Held-out metrics (best epoch, full-resolution px)",
        "",
    ]
    lines += [
        f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |"
        for k, v in sorted(card["heldout_metrics"].items())
    ]
    lines.insert(len(lines) - len(card["heldout_metrics"]), "| metric | value |")
    lines.insert(len(lines) - len(card["heldout_metrics"]), "|---|---|")
    lines += _target_lines(card)
    if "heldout_metrics_engine" in card:
        em = card["heldout_metrics_engine"]
        lines += [
            "",
            "## Held-out metrics re-measured through the engine's current decoding",
            "",
            "| metric | value |",
            "|---|---|",
        ]
        lines += [f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |" for k, v in sorted(em.items())]
    if card.get("gate"):
        from .gate import gate_lines  # noqa: PLC0415  (gate.py evaluates through this module)

        lines += gate_lines(card["gate"])
    if card.get("notes"):
        lines += ["", "## Notes", ""] + [f"- {n}" for n in card["notes"]]
    lines += ["", "## Per-epoch history", "", "```", json.dumps(card["history"], indent=None)[:4000], "```", ""]
    with open(os.path.join(out_dir, f"{net}.md"), "w") as f:
        f.write("\n".join(lines))


def _describe(ds: Dataset, path: str) -> dict[str, Any]:
    meta = ds.meta or {}
    parts = [m or {} for m in meta.get("parts", [meta])]
    seeds = [m.get("seed") for m in parts]
    eyes = sorted({e for m in parts for e in (m.get("eyes") or [])}) or None
    return {
        "dir": path,
        "n": len(ds),
        "n_visible": int(ds.visible.sum()),
        "seed": seeds[0] if len(seeds) == 1 else seeds,
        "eyes": eyes,
        "meta": meta,
    }


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="eyesurg train", description=__doc__.split("\n")[0])
    p.add_argument("net", choices=["microscope", "bscan", "layers", "fused"])
    p.add_argument(
        "--size",
        choices=list(SIZES),
        default="paper",
        help="network size: the paper's, or the student (a quarter of the channels) stored as <net>-student",
    )
    p.add_argument(
        "--data", required=True, nargs="+", help="training shards directories (twin's training eyes), concatenated"
    )
    p.add_argument(
        "--val", default=None, help="held-out shards directory (twin's test eyes); default: last 10%% of --data"
    )
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument(
        "--max-minutes",
        type=float,
        default=None,
        help="training time budget: stop (and evaluate) once it is spent, even mid-epoch",
    )
    p.add_argument(
        "--schedule",
        choices=["cosine", "constant"],
        default="cosine",
        help="learning rate: cosine from --lr down to 5%% over the run (epochs or time budget), or constant",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="models", help="where <net>.pt and its card go")
    p.add_argument("--ckpt-dir", default=None, help="default runs/<net>")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--scale", type=float, default=2.0, help="full-res px per network px (2 = half resolution)")
    p.add_argument("--sigma", type=float, default=1.0, help="Gaussian target sigma, network px")
    p.add_argument("--spacing-weight", type=float, default=0.1)
    p.add_argument(
        "--hard-weight",
        type=float,
        default=0.0,
        help="keypoints: add this multiple of the loss of each batch's hardest quarter of images (0: off)",
    )
    p.add_argument(
        "--crop",
        type=int,
        nargs=2,
        default=None,
        metavar=("H", "W"),
        help="train on random crops of this size (network px); evaluation uses whole images",
    )
    p.add_argument("--limit", type=int, default=None, help="use at most this many training images")
    p.add_argument("--val-limit", type=int, default=None)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto")
    p.add_argument(
        "--layers-in-shadow",
        choices=["absent", "learn"],
        default="absent",
        help="layer labels on A-lines under the needle's shadow: 'absent' teaches the net to "
        "report no layer where nothing can be seen (the controller then uses the lit "
        "A-lines around it); 'learn' keeps the twin's true rows there",
    )
    p.add_argument(
        "--init-from",
        default=None,
        metavar="MODELS_DIR",
        help="start from shipped weights in this folder instead of random ones: the same net's "
        "(fine-tuning), or for the fused net the B-scan keypoint net (encoder, keypoint decoders) "
        "and the layer net (layer decoder)",
    )
    p.add_argument(
        "--int8-weights",
        action="store_true",
        help="store convolution weights as int8 with a per-channel scale (half the file; the card's "
        "held-out metrics are re-measured on the stored weights)",
    )
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if not 0.0 <= a.hard_weight <= 100.0:
        p.error("--hard-weight must be in [0, 100]")
    return a


def _warm_line(net: str, init_from: str) -> str:
    if net == "fused":
        return f"; warm start from the `bscan` and `layers` nets in `{init_from}`"
    return f"; fine-tuned from the previous `{net}` weights in `{init_from}`"


def warm_start_fused(model: torch.nn.Module, models_dir: str) -> dict[str, int]:
    """Copy the shipped ``bscan`` net's encoder and keypoint decoders and the ``layers`` net's decoder into a
    ``FusedBScanNet``; the layer decoder then only has to learn to read the keypoint encoder's features.
    Returns how many tensors came from each net."""
    kp, _ = load_weights("bscan", models_dir)
    layers, _ = load_weights("layers", models_dir)
    state = {}
    for k, v in kp.state_dict().items():
        state[k.replace("decoders.", "kp_decoders.", 1) if k.startswith("decoders.") else k] = v
    n_kp = len(state)
    for k, v in layers.state_dict().items():
        if k.startswith("decoder."):
            state["layer_decoder." + k[len("decoder.") :]] = v
    model.load_state_dict(state, strict=True)
    return {"bscan": n_kp, "layers": len(state) - n_kp}


def warm_start(net: str, model: torch.nn.Module, models_dir: str, size: str = "paper") -> dict[str, int]:
    """Load shipped weights into ``model`` before training: the same net's at the same size (fine-tuning or
    training on keeps what it learned), or for the paper's ``fused`` the two nets it merges
    (``warm_start_fused``)."""
    if net == "fused" and size == "paper":
        return warm_start_fused(model, models_dir)
    name = model_name(net, size)
    shipped, _ = load_weights(name, models_dir)
    state = shipped.state_dict()
    model.load_state_dict(state, strict=True)
    return {name: len(state)}


@dataclass
class _Run:
    """One training run: the model and optimizer on their device, where it writes, and how far it got."""

    a: argparse.Namespace
    device: str
    amp: torch.dtype | None  # autocast dtype, None for fp32
    model: torch.nn.Module
    opt: torch.optim.Optimizer
    scaler: Any
    rng: np.random.Generator
    ckpt_dir: str
    start_epoch: int = 0
    steps: int = 0
    history: list[dict[str, Any]] = field(default_factory=list)
    best: dict[str, Any] | None = None
    elapsed0: float = 0.0

    @property
    def channels_last(self) -> bool:
        return self.amp is not None

    @property
    def ckpt_path(self) -> str:
        return os.path.join(self.ckpt_dir, "ckpt.pt")

    @property
    def best_path(self) -> str:
        return os.path.join(self.ckpt_dir, "best.pt")


def _precision(a: argparse.Namespace, device: str) -> torch.dtype | None:
    """The autocast dtype: fp16 on CUDA; on CPU bf16 where asked for (``auto``: where bf16 inference measured
    fastest on this machine, ``backend.measured_cpu_path``), else None (fp32)."""
    if device == "cuda":
        return torch.float16
    auto = "bf16" if measured_cpu_path(a.threads, a.size).startswith("bf16") else "fp32"
    prec = a.precision if a.precision != "auto" else auto
    return torch.bfloat16 if prec == "bf16" else None


def _load_data(a: argparse.Namespace, kind: str, device: str, amp: torch.dtype | None) -> tuple[Dataset, Dataset]:
    """(training, held-out) sets; without ``--val`` the last 10% of the training data is held out."""
    t_load = time.perf_counter()
    train = concat_datasets([load_dataset(d, kind, a.scale, a.limit) for d in a.data])
    if a.val:
        val = load_dataset(a.val, kind, a.scale, a.val_limit)
    else:
        n_val = max(1, len(train) // 10)
        idx = np.arange(len(train))
        val = _subset(train, idx[-n_val:])
        train = _subset(train, idx[:-n_val])
    if a.net in ("layers", "fused") and a.layers_in_shadow == "absent":
        hide_shadowed_layers(train)
    print(
        f"loaded {len(train)} training / {len(val)} held-out {kind} images at 1/{a.scale:g} resolution "
        f"in {time.perf_counter() - t_load:.0f} s; device {device}, precision {amp or 'fp32'}",
        flush=True,
    )
    return train, val


def _start_run(a: argparse.Namespace, device: str, amp: torch.dtype | None, rng: np.random.Generator) -> _Run:
    """The network (warm-started with ``--init-from``), its optimizer, and the output folders."""
    model = build_net(a.net, a.size)
    if a.init_from:
        print(f"warm start from {a.init_from}: {warm_start(a.net, model, a.init_from, a.size)} tensors", flush=True)
    model = model.to(device)
    if amp is not None:
        model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # Module.to takes memory_format; torch's overloads omit it
    opt = torch.optim.Adam(model.parameters(), lr=a.lr)
    scaler = torch.amp.GradScaler("cuda") if device == "cuda" else None
    ckpt_dir = a.ckpt_dir or os.path.join("runs", model_name(a.net, a.size))
    os.makedirs(ckpt_dir, exist_ok=True)
    os.makedirs(a.out, exist_ok=True)
    return _Run(a, device, amp, model, opt, scaler, rng, ckpt_dir)


def _resume(run: _Run) -> None:
    """Continue from the checkpoint (``--resume``), rescoring its best epoch under the current ``score``."""
    a = run.a
    if not (a.resume and os.path.exists(run.ckpt_path)):
        return
    ck = torch.load(run.ckpt_path, map_location=run.device, weights_only=False)
    run.model.load_state_dict(ck["model"])
    run.opt.load_state_dict(ck["opt"])
    run.start_epoch, run.steps, run.history, run.best, run.elapsed0 = (
        ck["epoch"],
        ck["steps"],
        ck["history"],
        ck["best"],
        ck["elapsed"],
    )
    run.rng = np.random.default_rng([a.seed, run.start_epoch])
    best, history = run.best, run.history
    if best is not None:  # the score may have changed since the checkpoint was written
        best["score"] = score(a.net, best["metrics"])
        last = history[-1] if history else None
        metrics = {
            k: v for k, v in (last or {}).items() if k not in ("epoch", "steps", "minutes", "train_loss", "score")
        }
        if last is not None and last["epoch"] != best["epoch"] and score(a.net, metrics) < best["score"]:
            # Under the current score the checkpoint's own (last) epoch is the best one: its weights are at hand.
            run.best = {
                "score": score(a.net, metrics),
                "epoch": last["epoch"],
                "metrics": metrics,
                "steps": last["steps"],
            }
            torch.save(run.model.state_dict(), run.best_path)
            print(f"rescored: epoch {last['epoch']} is now the best", flush=True)
    print(f"resumed from {run.ckpt_path} at epoch {run.start_epoch}", flush=True)


def _train_step(run: _Run, train: Dataset, idx: np.ndarray) -> tuple[float, dict[str, float]]:
    """One optimizer step on the batch ``idx`` (flipped, cropped, augmented): (loss, its parts)."""
    a, rng = run.a, run.rng
    batch = _flip(train, idx, rng.random(len(idx)) < 0.5)
    if a.crop:
        batch = _crop(batch, (a.crop[0], a.crop[1]), rng)
    x = _to_input(_augment(batch["images"], rng), run.device, run.channels_last)
    with torch.autocast(run.device, dtype=run.amp, enabled=run.amp is not None):
        out = run.model(x)
    loss, parts = compute_loss(a.net, out, batch, a.scale, a.sigma, a.spacing_weight, a.hard_weight)
    run.opt.zero_grad(set_to_none=True)
    if run.scaler is not None:
        run.scaler.scale(loss).backward()
        run.scaler.step(run.opt)
        run.scaler.update()
    else:
        loss.backward()
        run.opt.step()
    run.steps += 1
    return float(loss.detach()), parts


def _train_epoch(run: _Run, train: Dataset, epoch: int, t0: float) -> tuple[float, bool]:
    """One pass over the shuffled training set: (smoothed training loss, whether the time budget ran out)."""
    a = run.a
    order = run.rng.permutation(len(train))
    n_batches = len(order) // a.batch_size
    bar = tqdm(
        range(n_batches),
        desc=f"{a.net} epoch {epoch + 1}/{a.epochs}",
        disable=a.no_progress,
        file=sys.stdout,
        mininterval=5.0,
    )
    run_loss = 0.0
    out_of_time = False
    for bi in bar:
        progress = (epoch * n_batches + bi) / max(a.epochs * n_batches, 1)
        if a.max_minutes is not None:
            t_frac = (time.perf_counter() - t0) / (60 * a.max_minutes)
            if t_frac >= 1.0:
                out_of_time = True
                break
            progress = max(progress, t_frac)
        if a.schedule == "cosine":
            for group in run.opt.param_groups:
                group["lr"] = a.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0))))
        idx = np.sort(order[bi * a.batch_size : (bi + 1) * a.batch_size])
        lv, parts = _train_step(run, train, idx)
        run_loss = 0.9 * run_loss + 0.1 * lv if bi else lv
        bar.set_postfix(loss=f"{run_loss:.4f}", **{k: f"{v:.3f}" for k, v in parts.items()})
    bar.close()
    return run_loss, out_of_time


def _end_epoch(run: _Run, val: Dataset, epoch: int, t0: float, run_loss: float) -> None:
    """Evaluate on the held-out set, log the epoch, keep the best weights and write the checkpoint."""
    a = run.a
    m = evaluate(a.net, run.model, val, run.device, run.channels_last, run.amp)
    elapsed = time.perf_counter() - t0
    sc = score(a.net, m)
    run.history.append(
        {
            "epoch": epoch + 1,
            "steps": run.steps,
            "minutes": round(elapsed / 60, 2),
            "train_loss": round(run_loss, 5),
            "score": round(sc, 4),
            **{k: (round(v, 4) if isinstance(v, float) else v) for k, v in m.items()},
        }
    )
    print(json.dumps(run.history[-1]), flush=True)
    if run.best is None or sc < run.best["score"]:
        run.best = {"score": sc, "epoch": epoch + 1, "metrics": m, "steps": run.steps}
        torch.save(run.model.state_dict(), run.best_path)
    torch.save(
        {
            "model": run.model.state_dict(),
            "opt": run.opt.state_dict(),
            "epoch": epoch + 1,
            "steps": run.steps,
            "history": run.history,
            "best": run.best,
            "elapsed": elapsed,
        },
        run.ckpt_path,
    )


def _write_best_weights(run: _Run, val: Dataset) -> str:
    """Store the best epoch's weights as ``<out>/<net>.pt``; with int8 storage its held-out metrics are
    re-measured on the weights as stored.  Returns the path."""
    a, best = run.a, run.best
    assert best is not None
    run.model.load_state_dict(torch.load(run.best_path, map_location=run.device, weights_only=True))
    w_path = os.path.join(a.out, f"{model_name(a.net, a.size)}.pt")
    save_weights(run.model.cpu().to(memory_format=torch.contiguous_format), w_path, int8=a.int8_weights)  # type: ignore[call-overload]  # Module.to takes memory_format; torch's overloads omit it
    if a.int8_weights:
        model, _ = load_state_into(build_net(a.net, a.size), w_path)
        model = model.to(run.device)
        if run.channels_last:
            model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # Module.to takes memory_format; torch's overloads omit it
        run.model = model
        best["metrics"] = evaluate(a.net, model, val, run.device, run.channels_last, run.amp)
    return w_path


def _model_card(run: _Run, train: Dataset, val: Dataset, kind: str, w_path: str, total: float) -> dict[str, Any]:
    from .engine import retrain_command  # noqa: PLC0415  (engine imports nets only)

    a, best, model, amp = run.a, run.best, run.model, run.amp
    assert best is not None
    c_in = 3 if kind == "microscope" else 1
    h, w = train.images.shape[-2:]
    full = [int(round(h * a.scale)), int(round(w * a.scale))]
    size = SIZES[a.size]
    widths = "-".join(str(c) for c in size.encoder_channels[1:])
    return {
        "net": model_name(a.net, a.size),
        "arch_kind": a.net,
        "arch_size": a.size,
        "teacher": a.net if a.size != "paper" else None,
        "architecture": f"ResNet-18 encoder (BasicBlock [2,2,2,2], {widths} channels) + U-Net decoder(s) "
        f"{list(size.decoder_widths)} ({type(model).__name__}, in_ch={c_in})",
        "params": count_params(model),
        "input_size": [c_in, int(h), int(w)],
        "full_size": full,
        "scale": a.scale,
        "sha256": sha256_file(w_path),
        "size_bytes": os.path.getsize(w_path),
        "train_data": _describe(train, ",".join(a.data)),
        "val_data": _describe(val, a.val or f"{','.join(a.data)} (last 10%)"),
        "epochs_run": len(run.history),
        "steps": run.steps,
        "best_epoch": best["epoch"],
        "batch_size": a.batch_size,
        "lr": a.lr,
        "lr_schedule": a.schedule,
        "max_minutes": a.max_minutes,
        "seed": a.seed,
        "layers_in_shadow": a.layers_in_shadow if a.net in ("layers", "fused") else None,
        "init_from": a.init_from,
        "weight_storage": "int8 per output channel" if a.int8_weights else "fp16",
        "sigma_net_px": a.sigma,
        "spacing_weight": a.spacing_weight,
        "hard_weight": a.hard_weight,
        "train_crop_net_px": a.crop,
        "train_precision": str(amp or "fp32"),
        "train_seconds": round(total, 1),
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, {run.device}",
        "conf_threshold": CONF_THRESHOLD,
        "heldout_metrics": best["metrics"],
        "history": run.history,
        "retrain": retrain_command(model_name(a.net, a.size)),
    }


def main_train(argv: list[str]) -> int:
    a = parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    amp = _precision(a, device)
    kind = DATA_KIND[a.net]
    train, val = _load_data(a, kind, device, amp)
    run = _start_run(a, device, amp, rng)
    _resume(run)
    t0 = time.perf_counter() - run.elapsed0
    run.model.train()
    for epoch in range(run.start_epoch, a.epochs):
        run_loss, out_of_time = _train_epoch(run, train, epoch, t0)
        _end_epoch(run, val, epoch, t0, run_loss)
        if out_of_time:
            print(f"stopping in epoch {epoch + 1}: the --max-minutes {a.max_minutes} budget is spent", flush=True)
            break
    total = time.perf_counter() - t0
    assert run.best is not None
    w_path = _write_best_weights(run, val)
    name = model_name(a.net, a.size)
    write_card(a.out, name, _model_card(run, train, val, kind, w_path, total))
    best, steps = run.best, run.steps
    print(
        f"trained {name} in {total / 60:.1f} min on this machine ({steps} steps); best epoch {best['epoch']}: "
        f"{json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in best['metrics'].items()})}"
    )
    print(f"wrote {w_path} ({os.path.getsize(w_path) / 1e6:.1f} MB) and its card {a.out}/{name}.json/.md")
    return 0


def main_eval(argv: list[str]) -> int:
    """``python -m services.inference.train --eval NET --val DIR``: held-out metrics of the shipped weights."""
    p = argparse.ArgumentParser(prog="eval")
    p.add_argument("net", choices=MODEL_NAMES)
    p.add_argument("--val", required=True)
    p.add_argument("--models", default="models")
    p.add_argument(
        "--crop",
        type=int,
        nargs=2,
        default=None,
        metavar=("H", "W"),
        help="train on random crops of this size (network px); evaluation uses whole images",
    )
    p.add_argument("--limit", type=int, default=None)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument(
        "--graph",
        action="store_true",
        help="evaluate the frozen TorchScript graph the inference service runs (batch 1)",
    )
    p.add_argument(
        "--update-card",
        action="store_true",
        help="store the result in the card as heldout_metrics_engine (weights unchanged)",
    )
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    from .backend import select_backend  # noqa: PLC0415
    from .engine import load_weights  # noqa: PLC0415

    model, card = load_weights(a.net, a.models)
    be = select_backend("auto", "auto", a.threads)
    kind = str(card.get("arch_kind", a.net))
    ds = load_dataset(a.val, DATA_KIND[kind], float(card.get("scale", 2.0)), a.limit)
    model = model.to(be.device)
    if be.channels_last:
        model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # Module.to takes memory_format; torch's overloads omit it
    batch = 8
    if a.graph:
        from .backend import freeze_for_inference  # noqa: PLC0415

        be.graph, batch = True, 1
        model = freeze_for_inference(model, _to_input(ds.images[:1], be.device, be.channels_last), be)
    m = evaluate(kind, model, ds, be.device, be.channels_last, be.autocast_dtype, batch_size=batch)
    path = "graph" if a.graph else "eager"
    print(
        json.dumps(
            _finite({"net": a.net, "val": a.val, "n": len(ds), "backend": be.precision, "path": path, **m}), indent=2
        )
    )
    if a.update_card:
        key = "heldout_metrics_graph" if a.graph else "heldout_metrics_engine"
        card[key] = {
            "val": a.val,
            "n": len(ds),
            "backend": be.precision,
            "path": path,
            "postprocess": "current engine decoding",
            **m,
        }
        write_card(a.models, a.net, card)
    return 0


def _subset(ds: Dataset, idx: np.ndarray) -> Dataset:
    def pick(x: np.ndarray | None) -> np.ndarray | None:
        return None if x is None else x[idx]

    return Dataset(
        kind=ds.kind,
        scale=ds.scale,
        images=ds.images[idx],
        tip=ds.tip[idx],
        base=ds.base[idx],
        visible=ds.visible[idx],
        ilm_row=pick(ds.ilm_row),
        rpe_row=pick(ds.rpe_row),
        ilm_full=pick(ds.ilm_full),
        rpe_full=pick(ds.rpe_full),
        meta=ds.meta,
    )


if __name__ == "__main__":
    if sys.argv[1:2] == ["--eval"]:
        sys.exit(main_eval(sys.argv[2:]))
    sys.exit(main_train(sys.argv[1:]))
