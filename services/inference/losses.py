"""Training losses of the paper (Network Detail), in the form this project trains them.

* Keypoints: cross-entropy of each keypoint map read as one spatial softmax (plus a "no keypoint" bin of fixed
  logit ``NULL_LOGIT``) against a Gaussian soft target of ``sigma`` pixels; a sample without a visible needle
  targets the null bin, which is what teaches the confidence to drop.
* Tip-base spacing: MSE between the soft-argmax tip-base distance and the spacing the paper fixes (50 px in
  the microscope image, 100 px in the B-scan, full-resolution pixels), relative to that spacing so the term
  is dimensionless.
* Layers: per-pixel cross-entropy with class weights 0.001 / 0.4995 / 0.4995 (background / ILM / RPE).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .nets import NULL_LOGIT

LAYER_CLASS_WEIGHTS = (0.001, 0.4995, 0.4995)
TIP_BASE_SPACING_PX = {"microscope": 50.0, "bscan": 100.0}


def gaussian_targets(xy: torch.Tensor, h: int, w: int, sigma: float) -> torch.Tensor:
    """(B, K, H*W) normalised Gaussian targets centred at ``xy`` (B, K, 2) as (x, y), separable and cheap."""
    xs = torch.arange(w, dtype=torch.float32, device=xy.device)
    ys = torch.arange(h, dtype=torch.float32, device=xy.device)
    gx = torch.exp(-((xs[None, None, :] - xy[..., 0:1]) ** 2) / (2 * sigma**2))  # (B, K, W)
    gy = torch.exp(-((ys[None, None, :] - xy[..., 1:2]) ** 2) / (2 * sigma**2))  # (B, K, H)
    g = gy[..., :, None] * gx[..., None, :]
    g = g.flatten(2)
    return g / g.sum(-1, keepdim=True).clamp_min(1e-12)


def _with_null(logits: torch.Tensor) -> torch.Tensor:
    flat = logits.float().flatten(2)
    null = torch.full(flat.shape[:2] + (1,), NULL_LOGIT, dtype=flat.dtype, device=flat.device)
    return torch.cat([flat, null], dim=-1)


def soft_argmax(logits: torch.Tensor) -> torch.Tensor:
    """(B, K, H, W) logits -> (B, K, 2) expected (x, y) under each map's spatial softmax (null bin excluded)."""
    b, k, h, w = logits.shape
    p = torch.softmax(logits.float().flatten(2), dim=-1).view(b, k, h, w)
    xs = torch.arange(w, dtype=torch.float32, device=logits.device)
    ys = torch.arange(h, dtype=torch.float32, device=logits.device)
    return torch.stack([(p.sum(2) * xs).sum(-1), (p.sum(3) * ys).sum(-1)], dim=-1)


def keypoint_loss(
    logits: torch.Tensor,
    xy: torch.Tensor,
    visible: torch.Tensor,
    sigma: float = 1.0,
    spacing_net_px: float | None = None,
    spacing_weight: float = 0.1,
    hard_weight: float = 0.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Cross-entropy (+ spacing MSE) for (B, 2, H, W) logits, targets ``xy`` (B, 2, 2) and ``visible``.

    ``visible`` is (B,) for the whole sample or (B, K) per keypoint (a base outside the image is "no keypoint"
    for that map only); the spacing term uses samples where both keypoints are visible.  ``hard_weight`` adds
    that multiple of the mean cross-entropy of the batch's hardest quarter of samples: the few frames a
    network misses or claims a tip on are what its failure rates count, and the mean alone dilutes them.
    """
    b, k, h, w = logits.shape
    vis_k = visible[:, None].expand(b, k) if visible.ndim == 1 else visible
    lp = torch.log_softmax(_with_null(logits), dim=-1)  # (B, K, HW+1)
    target = torch.zeros_like(lp)
    target[..., :-1] = gaussian_targets(xy, h, w, sigma) * vis_k[..., None].float()
    target[..., -1] = (~vis_k).float()
    visible = vis_k.all(dim=1)
    ce_sample = -(target * lp).sum(-1).mean(-1)  # (B,)
    ce = ce_sample.mean()
    total = ce
    parts = {"ce": float(ce.detach())}
    if hard_weight > 0:
        hard = torch.topk(ce_sample, max(1, b // 4)).values.mean()
        total = total + hard_weight * hard
        parts["hard"] = float(hard.detach())
    if spacing_net_px is not None and spacing_weight > 0 and bool(visible.any()):
        pts = soft_argmax(logits[visible])
        d = torch.linalg.norm(pts[:, 0] - pts[:, 1], dim=-1)
        mse = (((d - spacing_net_px) / spacing_net_px) ** 2).mean()
        total = total + spacing_weight * mse
        parts["spacing"] = float(mse.detach())
    return total, parts


def layer_loss(logits: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """Weighted per-pixel cross-entropy for (B, 3, H, W) logits and (B, H, W) class mask."""
    weight = torch.tensor(LAYER_CLASS_WEIGHTS, dtype=torch.float32, device=logits.device)
    ce = F.cross_entropy(logits.float(), mask, weight=weight)
    return ce, {"ce": float(ce.detach())}
