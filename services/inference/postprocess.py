"""Turning network outputs into what the controller needs: sub-pixel keypoints with a confidence, and one ILM
and one RPE depth per A-line with a validity flag.

Keypoints: each keypoint map is a spatial softmax over all pixels plus one "no keypoint" bin of fixed logit
(``nets.NULL_LOGIT``).  The location is the argmax refined by a soft-argmax over a small window around it
(a plain argmax is quantised to whole pixels; a global soft-argmax is pulled by far-away mass).  The
confidence is the probability mass inside that window, so it is low both for an empty map (mass in the
null bin) and for a map split between two places.

Layers: per A-line (image column) the ILM row is the argmax of the ILM class probability refined the same
way along the column; it is valid when that peak probability exceeds a threshold.  Likewise for the RPE.

Coordinates: networks may run at a reduced resolution; ``net_to_full`` maps pixel-centre coordinates back to
the full-resolution image (pixel centres at integers in both), so every value leaving this module is in
full-resolution pixels.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import cast

import numpy as np

from .nets import NULL_LOGIT


@dataclass
class Keypoints:
    """Keypoints at the resolution of the map they came from: ``xy`` (K, 2) as (x=col, y=row)."""

    xy: np.ndarray
    confidence: np.ndarray  # (K,) in [0, 1]


def _softmax_with_null(logits: np.ndarray, null_logit: float) -> tuple[np.ndarray, np.ndarray]:
    """Spatial softmax of (K, H, W) logits with one extra null bin each; returns (probs (K,H,W), p_null (K,))."""
    k = logits.shape[0]
    flat = logits.reshape(k, -1).astype(np.float32, copy=False)
    m = np.maximum(flat.max(axis=1), null_logit)[:, None]
    e = np.exp(flat - m)
    e_null = np.exp(null_logit - m[:, 0])
    z = e.sum(axis=1) + e_null
    return (e / z[:, None].astype(np.float32)).reshape(logits.shape), e_null / z


def decode_keypoints(logits: np.ndarray, window: int = 3, null_logit: float = NULL_LOGIT) -> Keypoints:
    """Sub-pixel location and confidence of each keypoint map in (K, H, W) logits.

    ``window`` is the half-size of the soft-argmax window in map pixels ((2*window+1)^2 pixels).
    """
    probs, _ = _softmax_with_null(logits, null_logit)
    k, h, w = probs.shape
    xy = np.zeros((k, 2))
    conf = np.zeros(k)
    for i in range(k):
        r, c = cast(tuple[int, int], np.unravel_index(int(np.argmax(probs[i])), (h, w)))  # np.intp indices
        r0, r1 = max(r - window, 0), min(r + window + 1, h)
        c0, c1 = max(c - window, 0), min(c + window + 1, w)
        patch = probs[i, r0:r1, c0:c1]
        mass = float(patch.sum())
        conf[i] = min(mass, 1.0)
        if mass <= 0.0:
            xy[i] = (c, r)
            continue
        rows = np.arange(r0, r1)[:, None]
        cols = np.arange(c0, c1)[None, :]
        xy[i] = ((patch * cols).sum() / mass, (patch * rows).sum() / mass)
    return Keypoints(xy=xy, confidence=conf)


def net_to_full(coord: np.ndarray | float, scale: float) -> np.ndarray:
    """Map pixel-centre coordinates at a map ``scale`` times smaller than the full image to full resolution."""
    return (np.asarray(coord, dtype=np.float64) + 0.5) * scale - 0.5


def full_to_net(coord: np.ndarray | float, scale: float) -> np.ndarray:
    """Inverse of ``net_to_full``."""
    return (np.asarray(coord, dtype=np.float64) + 0.5) / scale - 0.5


@dataclass
class LayerRows:
    """Per-A-line layer depth (row index, fractional) and validity, at the resolution of the map."""

    ilm_row: np.ndarray  # (W,) float, NaN where invalid
    rpe_row: np.ndarray
    ilm_valid: np.ndarray  # (W,) bool
    rpe_valid: np.ndarray


def _class_probs(logits: np.ndarray) -> np.ndarray:
    x = logits.astype(np.float32, copy=False)
    x = x - x.max(axis=0, keepdims=True)
    e = np.exp(x)
    return e / e.sum(axis=0, keepdims=True)


def _column_peaks(p: np.ndarray, window: int, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Refined row of the maximum of ``p`` (H, W) in each column, and whether that maximum beats ``threshold``.

    The refinement is the centroid of the half-maximum region within ``window`` rows of the argmax.
    """
    h, w = p.shape
    r = np.argmax(p, axis=0)
    offsets = np.arange(-window, window + 1)
    rows = np.clip(r[None, :] + offsets[:, None], 0, h - 1)  # (2w+1, W)
    inside = (r[None, :] + offsets[:, None] >= 0) & (r[None, :] + offsets[:, None] < h)
    peak = p[r, np.arange(w)]
    # centroid of the part above half the peak: class probabilities saturate into plateaus, and a plain
    # centroid over a window centred on an integer argmax is biased toward that integer
    vals = np.clip(np.take_along_axis(p, rows, axis=0) - 0.5 * peak[None, :], 0.0, None) * inside
    mass = vals.sum(axis=0)
    refined = np.where(mass > 0, (vals * rows).sum(axis=0) / np.maximum(mass, 1e-12), r)
    valid = peak > threshold
    return np.where(valid, refined, np.nan), valid


def reject_outliers(row: np.ndarray, valid: np.ndarray, half_window: int = 12, max_dev: float = 4.0) -> np.ndarray:
    """Validity after dropping columns whose row departs by more than ``max_dev`` from the running median of
    the valid rows within ``half_window`` columns (layers are continuous across A-lines; isolated jumps are
    the needle or its shadow taken for a layer)."""
    w = row.shape[0]
    r = np.where(valid, row, np.nan)
    padded = np.pad(r, half_window, constant_values=np.nan)
    win = np.lib.stride_tricks.sliding_window_view(padded, 2 * half_window + 1)
    counts = np.isfinite(win).sum(axis=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN windows
        med = np.nanmedian(win, axis=1)
    ok = valid & (counts >= half_window // 2) & (np.abs(r - med) <= max_dev)
    return ok[:w]


def extract_layers(logits: np.ndarray, window: int = 6, threshold: float = 0.5, clean: bool = True) -> LayerRows:
    """ILM and RPE rows per column from (3, H, W) segmentation logits (classes: background, ILM, RPE).

    With ``clean``, columns that break the layer's continuity (``reject_outliers``) are marked invalid.
    """
    p = _class_probs(logits)
    ilm, ilm_v = _column_peaks(p[1], window, threshold)
    rpe, rpe_v = _column_peaks(p[2], window, threshold)
    if clean:
        ilm_v = reject_outliers(ilm, ilm_v)
        rpe_v = reject_outliers(rpe, rpe_v)
        ilm, rpe = np.where(ilm_v, ilm, np.nan), np.where(rpe_v, rpe, np.nan)
    return LayerRows(ilm_row=ilm, rpe_row=rpe, ilm_valid=ilm_v, rpe_valid=rpe_v)


def mark_shadowed(rows: LayerRows, image: np.ndarray, ratio: float = 0.55) -> LayerRows:
    """Invalidate A-lines under the needle's shadow, where the layers cannot be seen.

    ``image`` (H, W) is the B-scan at the map's resolution.  A column is shadowed when the mean intensity
    of its retina (between its ILM and RPE rows) is below ``ratio`` times the median over the scan's
    columns: measured on held-out twin scans this caught ~90% of shadowed A-lines and ~2% of lit ones.
    """
    v = rows.ilm_valid & rows.rpe_valid
    if not v.any():
        return rows
    img = image.astype(np.float32)
    h = img.shape[0]
    band = np.full(img.shape[1], np.nan, np.float32)
    for c in np.flatnonzero(v):
        a, b = int(rows.ilm_row[c]) + 2, min(int(rows.rpe_row[c]) + 3, h)
        if b > a:
            band[c] = img[a:b, c].mean()
    med = np.nanmedian(band) if np.isfinite(band).any() else np.nan
    if not np.isfinite(med) or med <= 0:
        return rows
    dark = np.isfinite(band) & (band < ratio * med)
    ilm_v, rpe_v = rows.ilm_valid & ~dark, rows.rpe_valid & ~dark
    return LayerRows(
        ilm_row=np.where(ilm_v, rows.ilm_row, np.nan),
        rpe_row=np.where(rpe_v, rows.rpe_row, np.nan),
        ilm_valid=ilm_v,
        rpe_valid=rpe_v,
    )


def clean_layers(rows: LayerRows, image: np.ndarray, half_window: int = 24, max_dev: float = 20.0) -> LayerRows:
    """What the controller may use: layers outside the needle's shadow that follow the retina's course.

    Once the shadow is cut out, what the layer net placed inside it stands alone, and a second, wider
    continuity check (``reject_outliers`` over +-``half_window`` columns, needing half of them valid, ``max_dev``
    px = 104 µm at half resolution, far beyond the retina's slope) removes it.  On held-out twin scans these
    are short runs (5-15 columns) of ILM put on the needle, ~500 px above the retina, in 52 of 300 B-scans:
    left in, they make the ILM's mean error 3.2 px where the median is 0.2 px.
    """
    rows = mark_shadowed(rows, image)
    ilm_v = reject_outliers(rows.ilm_row, rows.ilm_valid, half_window, max_dev)
    rpe_v = reject_outliers(rows.rpe_row, rows.rpe_valid, half_window, max_dev)
    return LayerRows(
        ilm_row=np.where(ilm_v, rows.ilm_row, np.nan),
        rpe_row=np.where(rpe_v, rows.rpe_row, np.nan),
        ilm_valid=ilm_v,
        rpe_valid=rpe_v,
    )


def layers_to_full(rows: LayerRows, scale: float, full_width: int) -> LayerRows:
    """Layer rows at map resolution to full resolution: rows rescaled, columns linearly resampled.

    A full-resolution column is valid when the map columns it is interpolated from are both valid.
    """
    w = rows.ilm_row.shape[0]
    src = np.clip(full_to_net(np.arange(full_width), scale), 0, w - 1)
    lo = np.floor(src).astype(int)
    hi = np.minimum(lo + 1, w - 1)
    f = src - lo

    def resample(r: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        valid = v[lo] & v[hi]
        rr = np.where(v, r, 0.0)
        val = (1 - f) * rr[lo] + f * rr[hi]
        # where only one neighbour is valid but it is the one we sit on, keep it
        exact = (f == 0) & v[lo]
        valid = valid | exact
        val = np.where(exact, rr[lo], val)
        return np.where(valid, net_to_full(val, scale), np.nan), valid

    ilm, ilm_v = resample(rows.ilm_row, rows.ilm_valid)
    rpe, rpe_v = resample(rows.rpe_row, rows.rpe_valid)
    return LayerRows(ilm_row=ilm, rpe_row=rpe, ilm_valid=ilm_v, rpe_valid=rpe_v)


def gaussian_heatmap(h: int, w: int, xy: tuple[float, float], sigma: float) -> np.ndarray:
    """Normalised Gaussian (sums to 1) centred at ``xy`` = (x, y): the soft target used in training."""
    ys = np.arange(h)[:, None]
    xs = np.arange(w)[None, :]
    g = np.exp(-((xs - xy[0]) ** 2 + (ys - xy[1]) ** 2) / (2 * sigma**2))
    return g / g.sum()
