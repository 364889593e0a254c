"""The paper's evaluation metrics, as it defines them (Section "Experiments"), with its factors.

Pixel errors are converted with the paper's Table I: 13.6 µm/px in the microscope image,
2.6 µm/px along the B-scan height, 5.3 µm/px along its width, 13.6 µm between B-scan slices.
Every function is pure and takes pixel quantities as the paper does; outputs are in µm (named so).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

MICROSCOPE_UM_PER_PX = 13.6
BSCAN_HEIGHT_UM_PER_PX = 2.6
BSCAN_WIDTH_UM_PER_PX = 5.3
SLICE_UM = 13.6


def nav_error_2d_um(goal_px: np.ndarray, true_tip_px: np.ndarray) -> float:
    """||i_g_ILM - i*_tt_RGB||_2 in the microscope view."""
    return float(np.linalg.norm(np.asarray(goal_px, float) - np.asarray(true_tip_px, float)) * MICROSCOPE_UM_PER_PX)


def depth_error_um(ilm_row_below_tip: float, true_tip_row: float, standoff_um: float = 0.0) -> float:
    """|S i_ILM - S i*_tt_OCT| along the B-scan height.

    ``standoff_um`` is the safety offset above the ILM that the navigation targets (30 µm in the
    paper's workflow); with 0 this is exactly the paper's formula against the ILM itself.
    """
    target_row = ilm_row_below_tip - standoff_um / BSCAN_HEIGHT_UM_PER_PX
    return float(abs(target_row - true_tip_row) * BSCAN_HEIGHT_UM_PER_PX)


def l2_nav_error_um(nav_2d_um: float, depth_um: float) -> float:
    return float(np.hypot(nav_2d_um, depth_um))


def insertion_error_um(goal_px: np.ndarray, gt_slice: float, true_tip_px: np.ndarray, actual_slice: float) -> float:
    """||[i_g_subretina, gt_slice] - [i*_tt_OCT, actual_slice]||_2 over (width, height, slice) voxels."""
    d = np.array(
        [
            (goal_px[0] - true_tip_px[0]) * BSCAN_WIDTH_UM_PER_PX,
            (goal_px[1] - true_tip_px[1]) * BSCAN_HEIGHT_UM_PER_PX,
            (gt_slice - actual_slice) * SLICE_UM,
        ]
    )
    return float(np.linalg.norm(d))


def goal_in_volume(
    goal_px: np.ndarray,
    goal_x0_px: np.ndarray,
    goal_dx_px: np.ndarray,
    goal_n_alines: int,
    slices: list[tuple[np.ndarray, np.ndarray, int]],
) -> tuple[np.ndarray, float]:
    """The clicked B-scan goal in the C-scan's frame: (its [column, row] in the slices, the expected slice).

    The paper acquired the volume where the goal was clicked; the tracking OCT re-centres its scans on
    the tip as the needle advances, so the goal's column must be carried over.  A B-scan column c lies
    at ``x0 + t dx`` in the microscope image with ``t = -1 + (2c + 1) / n`` (``ScanGeometry``); each
    slice is given as (x0_px, dx_px, n_alines).  Depth rows share the OCT's zero-delay plane.  The
    expected slice is where the goal's point lies across the (parallel) slices, fractional.
    """
    goal_px = np.asarray(goal_px, float)
    x0g, dxg = np.asarray(goal_x0_px, float), np.asarray(goal_dx_px, float)
    p = x0g + (-1.0 + (2.0 * goal_px[0] + 1.0) / goal_n_alines) * dxg
    offsets, cols = [], []
    for x0, dx, n in slices:
        x0, dx = np.asarray(x0, float), np.asarray(dx, float)
        d2 = float(dx @ dx)
        t = float((p - x0) @ dx) / d2
        cols.append(((t + 1.0) * n - 1.0) / 2.0)
        u = dx / np.sqrt(d2)
        offsets.append(float(u[0] * (p - x0)[1] - u[1] * (p - x0)[0]))  # signed distance across the slice
    idx = np.arange(len(slices), dtype=float)
    if len(slices) >= 2 and np.ptp(offsets) > 1e-9:
        b, a = np.polyfit(idx, offsets, 1)
        expected = float(-a / b)
    else:
        expected = (len(slices) - 1) / 2.0
    k = int(np.clip(round(expected), 0, len(slices) - 1))
    return np.array([cols[k], goal_px[1]]), expected


def insertion_depth_error_um(goal_row: float, true_tip_row: float) -> float:
    return float(abs(goal_row - true_tip_row) * BSCAN_HEIGHT_UM_PER_PX)


def rcm_errors_um(tips_m: np.ndarray, needle_dirs: np.ndarray, p_rcm_m: np.ndarray) -> np.ndarray:
    """Distance (µm) from the sclera entry point to the needle axis at each sample."""
    tips = np.asarray(tips_m, float).reshape(-1, 3)
    d = np.asarray(needle_dirs, float).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    r = np.asarray(p_rcm_m, float)[None, :] - tips
    perp = r - np.sum(r * d, axis=1, keepdims=True) * d
    return np.linalg.norm(perp, axis=1) * 1e6


def ade_fde_um(executed_m: np.ndarray, start_m: np.ndarray, axis: np.ndarray, distance_m: float) -> tuple[float, float]:
    """Average and final displacement of an executed insertion from the intended straight one.

    The intended trajectory runs from ``start_m`` along ``axis`` for ``distance_m``.  ADE averages
    each executed sample's distance from that segment (so speed along the axis does not count,
    only leaving it); FDE is the distance between the executed and the intended end points.
    """
    ex = np.asarray(executed_m, float).reshape(-1, 3)
    if len(ex) < 2:
        raise ValueError("an insertion trajectory needs at least two samples")
    a = np.asarray(axis, float)
    a = a / np.linalg.norm(a)
    start = np.asarray(start_m, float)
    s = np.clip((ex - start[None, :]) @ a, 0.0, max(distance_m, 0.0))
    nearest = start[None, :] + s[:, None] * a[None, :]
    err = np.linalg.norm(ex - nearest, axis=1) * 1e6
    fde = float(np.linalg.norm(ex[-1] - (start + distance_m * a)) * 1e6)
    return float(err.mean()), fde


@dataclass
class TTest:
    t: float
    p: float
    n_a: int
    n_b: int


def two_sided_ttest(a: list[float] | np.ndarray, b: list[float] | np.ndarray) -> TTest:
    """Two-sided t-test of two independent samples (Welch's, not assuming equal variances)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 2 or len(b) < 2:
        return TTest(float("nan"), float("nan"), len(a), len(b))
    r = stats.ttest_ind(a, b, equal_var=False)
    return TTest(float(r.statistic), float(r.pvalue), len(a), len(b))


def mean_std(x: list[float] | np.ndarray) -> tuple[float, float]:
    x = np.asarray([v for v in x if np.isfinite(v)], float)
    if len(x) == 0:
        return float("nan"), float("nan")
    return float(x.mean()), float(x.std(ddof=1)) if len(x) > 1 else 0.0
