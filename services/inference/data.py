"""Datasets rendered by the twin, read from disk and brought to the networks' input resolution.

On-disk contract (written by ``shared.twin.dataset.render_dataset``): npz shards ``{dir}/{kind}_{i:03d}.npz``
plus ``meta.json``.

* kind ``microscope``: ``images`` uint8 (N, 480, 640, 3) RGB, ``tip_px``/``base_px`` float32 (N, 2) as (u, v),
  ``visible`` bool (N,).
* kind ``bscan``: ``images`` uint8 (N, 1024, 512) with rows = depth, ``tip_px``/``base_px`` (N, 2) as
  (col, row), ``visible`` (N,), ``ilm_row``/``rpe_row`` float32 (N, 512), NaN where there is no layer.

Images are reduced by ``scale`` (area averaging, so a reduced pixel centre sits at ``(i + 0.5) * scale - 0.5``
in the full image, matching ``postprocess.net_to_full``) when loaded, and labels are converted to the same
reduced pixel units.  Layer masks for the segmentation net are bands of half-thickness
``LAYER_BAND_HALF_PX`` full-resolution pixels around each labelled row (see ``layer_mask``).
"""

from __future__ import annotations

import glob
import json
import os
from dataclasses import dataclass

import cv2
import numpy as np

from .postprocess import full_to_net

# Half-thickness of the ILM / RPE label bands in full-resolution B-scan pixels (2.6 um each): a band of
# about 5 px (13 um) keeps the classes thin enough to locate to sub-pixel precision yet wide enough to learn.
LAYER_BAND_HALF_PX = 2.5

FULL_SIZE = {"microscope": (480, 640), "bscan": (1024, 512)}


@dataclass
class Dataset:
    """All samples of one kind at network resolution."""

    kind: str  # "microscope" or "bscan"
    scale: float  # full-res pixels per network pixel
    images: np.ndarray  # (N, C, H, W) uint8
    tip: np.ndarray  # (N, 2) float32, network pixels (x, y)
    base: np.ndarray  # (N, 2)
    visible: np.ndarray  # (N,) bool
    ilm_row: np.ndarray | None = None  # (N, W_net) float32 network-resolution rows, NaN where absent
    rpe_row: np.ndarray | None = None
    ilm_full: np.ndarray | None = None  # (N, W_full) the labels at full resolution, for evaluation
    rpe_full: np.ndarray | None = None
    shadow_full: np.ndarray | None = None  # (N, W_full) bool: A-lines under the needle's shadow, if given
    meta: dict | None = None

    def __len__(self) -> int:
        return int(self.images.shape[0])


def shard_paths(data_dir: str, kind: str) -> list[str]:
    paths = sorted(glob.glob(os.path.join(data_dir, f"{kind}_[0-9][0-9][0-9].npz")))
    if not paths:
        raise FileNotFoundError(f"no {kind}_NNN.npz shards in {data_dir!r}")
    return paths


def resize_image(img: np.ndarray, scale: float) -> np.ndarray:
    """Area-average an (H, W[, C]) uint8 image down by ``scale``."""
    if scale == 1:
        return img
    h, w = img.shape[:2]
    return cv2.resize(img, (int(round(w / scale)), int(round(h / scale))), interpolation=cv2.INTER_AREA)


def resample_columns(rows_full: np.ndarray, scale: float) -> np.ndarray:
    """(N, W_full) full-res layer rows -> (N, W_full/scale) network-res rows (mean of merged columns)."""
    n, w = rows_full.shape
    k = int(round(scale))
    if k == 1:
        r = rows_full
    else:
        with np.errstate(invalid="ignore"):
            blocks = rows_full[:, : (w // k) * k].reshape(n, w // k, k)
            r = blocks.mean(axis=2)  # NaN if any merged column lacks the layer
    return full_to_net(r, scale).astype(np.float32)


def load_dataset(data_dir: str, kind: str, scale: float = 2.0, limit: int | None = None) -> Dataset:
    """Read every shard of ``kind`` from ``data_dir`` and reduce it to network resolution."""
    imgs, tips, bases, vis, ilms, rpes, ilmf, rpef, shad = [], [], [], [], [], [], [], [], []
    count = 0
    for path in shard_paths(data_dir, kind):
        with np.load(path) as z:
            images = z["images"]
            for im in images:
                small = resize_image(im, scale)
                imgs.append(small.transpose(2, 0, 1) if small.ndim == 3 else small[None])
            tips.append(z["tip_px"].astype(np.float64))
            bases.append(z["base_px"].astype(np.float64))
            vis.append(z["visible"].astype(bool))
            if kind == "bscan":
                ilmf.append(z["ilm_row"].astype(np.float32))
                rpef.append(z["rpe_row"].astype(np.float32))
                shad.append(z["shadow"].astype(bool) if "shadow" in z.files else np.zeros(ilmf[-1].shape, bool))
                ilms.append(resample_columns(ilmf[-1].astype(np.float64), scale))
                rpes.append(resample_columns(rpef[-1].astype(np.float64), scale))
        count += len(images)
        if limit is not None and count >= limit:
            break
    meta = None
    meta_path = os.path.join(data_dir, "meta.json")
    if os.path.exists(meta_path):
        with open(meta_path) as f:
            meta = json.load(f)
    n = limit if limit is not None else count
    ds = Dataset(
        kind=kind,
        scale=scale,
        images=np.stack(imgs)[:n],
        tip=full_to_net(np.concatenate(tips), scale).astype(np.float32)[:n],
        base=full_to_net(np.concatenate(bases), scale).astype(np.float32)[:n],
        visible=np.concatenate(vis)[:n],
        meta=meta,
    )
    if kind == "bscan":
        ds.ilm_row = np.concatenate(ilms)[:n]
        ds.rpe_row = np.concatenate(rpes)[:n]
        ds.ilm_full = np.concatenate(ilmf)[:n]
        ds.rpe_full = np.concatenate(rpef)[:n]
        ds.shadow_full = np.concatenate(shad)[:n]
    return ds


def concat_datasets(parts: list[Dataset]) -> Dataset:
    """One dataset from several of the same kind and scale (e.g. the default mix plus an approach-pose set)."""
    if not parts:
        raise ValueError("no datasets to concatenate")
    if len({(d.kind, d.scale) for d in parts}) != 1:
        raise ValueError("datasets differ in kind or scale")
    if len(parts) == 1:
        return parts[0]

    def cat(name: str) -> np.ndarray | None:
        xs = [getattr(d, name) for d in parts]
        return None if any(x is None for x in xs) else np.concatenate(xs)

    return Dataset(
        kind=parts[0].kind,
        scale=parts[0].scale,
        images=np.concatenate([d.images for d in parts]),
        tip=np.concatenate([d.tip for d in parts]),
        base=np.concatenate([d.base for d in parts]),
        visible=np.concatenate([d.visible for d in parts]),
        ilm_row=cat("ilm_row"),
        rpe_row=cat("rpe_row"),
        ilm_full=cat("ilm_full"),
        rpe_full=cat("rpe_full"),
        shadow_full=cat("shadow_full"),
        meta={"parts": [d.meta for d in parts]},
    )


def layer_mask(ilm_row: np.ndarray, rpe_row: np.ndarray, height: int, scale: float) -> np.ndarray:
    """(N, H, W) int64 class mask (0 background, 1 ILM, 2 RPE) from per-column rows at network resolution.

    A pixel belongs to a layer when its centre is within ``LAYER_BAND_HALF_PX`` (full-res px) of the row;
    at least the nearest row is always labelled so the band never vanishes at coarse scales.
    """
    half = max(LAYER_BAND_HALF_PX / scale, 0.5)
    rows = np.arange(height, dtype=np.float32)[None, :, None]
    mask = np.zeros((ilm_row.shape[0], height, ilm_row.shape[1]), dtype=np.int64)
    for cls, r in ((1, ilm_row), (2, rpe_row)):
        with np.errstate(invalid="ignore"):
            band = np.abs(rows - r[:, None, :]) <= half
        mask[band] = cls  # NaN rows compare False: no band where the layer is absent
    return mask


def synthetic_dataset(kind: str, n: int, seed: int, scale: float = 2.0, size: tuple[int, int] | None = None) -> Dataset:
    """Small toy dataset (bright line = needle, two bright curves = layers) for tests, in network units."""
    rng = np.random.default_rng(seed)
    full_h, full_w = size if size is not None else FULL_SIZE[kind]
    h, w = int(round(full_h / scale)), int(round(full_w / scale))
    c = 3 if kind == "microscope" else 1
    dist = (50.0 if kind == "microscope" else 100.0) / scale
    images = (rng.normal(30, 8, size=(n, c, h, w))).clip(0, 255)
    tip = np.zeros((n, 2), np.float32)
    base = np.zeros((n, 2), np.float32)
    visible = rng.random(n) > 0.1
    ilm = np.full((n, w), np.nan, np.float32)
    rpe = np.full((n, w), np.nan, np.float32)
    yy, xx = np.mgrid[0:h, 0:w]
    for i in range(n):
        if kind == "bscan":
            cols = np.arange(w)
            ilm[i] = h * 0.4 + 3 * np.sin(cols / w * 6 + rng.uniform(0, 6)) + rng.uniform(-h * 0.1, h * 0.1)
            rpe[i] = ilm[i] + h * 0.15
            for r, amp in ((ilm[i], 140), (rpe[i], 200)):
                images[i] += amp * np.exp(-((yy - r[None, :]) ** 2) / 2.0)[None]
        t = np.array([rng.uniform(0.25 * w, 0.75 * w), rng.uniform(0.25 * h, 0.75 * h)])
        ang = rng.uniform(-np.pi, 0)
        b = t + dist * np.array([np.cos(ang), np.sin(ang)])
        tip[i], base[i] = t, b
        if visible[i]:
            d = b - t
            lam = np.clip(((xx - t[0]) * d[0] + (yy - t[1]) * d[1]) / (d @ d), 0, 2.5)
            dd = np.hypot(xx - (t[0] + lam * d[0]), yy - (t[1] + lam * d[1]))
            images[i] += 180 * np.exp(-(dd**2) / 2.0)[None]
    return Dataset(
        kind=kind,
        scale=scale,
        images=images.clip(0, 255).astype(np.uint8),
        tip=tip,
        base=base,
        visible=visible,
        ilm_row=ilm if kind == "bscan" else None,
        rpe_row=rpe if kind == "bscan" else None,
    )
