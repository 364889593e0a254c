"""Where a subretinal goal clicked in a B-scan may lie: one set of rules for gateway and robot.

The needle is inserted along its own axis from where its tip is, so a goal it can reach lies

* inside the B-scan;
* where the retinal layers are known at its column: segmented there or, in the needle's shadow,
  fitted across from the segmented A-lines nearby (``shared.layers``);
* under the ILM and above the RPE, at least ``GOAL_MIN_ABOVE_RPE_M`` above it: the supervisor keeps
  the tip ``rpe_margin_m`` (10 µm) above the RPE, looking ahead by the motion since the B-scan, and
  tip and RPE rows each err by up to ~2 px (5 µm) near the RPE, so a goal any closer is stopped short
  by the depth guard;
* ahead of the tip and at most ``GOAL_AXIS_TOL_M`` off the needle's axis (through base and tip).
  B-scan pixels are anisotropic, so distances are taken in metres.

The robot's workflow decides with these rules on the newest B-scan it trusts; the gateway checks the
same rules on the B-scan the operator clicked, on the robot's view of that perception
(``usable_layers``, ``tool_points``), so a goal the gateway passes on is one the robot accepts on
the same data.  Pure functions of numbers and arrays, no I/O.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from shared.layers import LAYER_MIN_SUPPORT, LAYER_REACH_COLS, layer_row_at

GOAL_AXIS_TOL_M = 30e-6  # a B-scan goal must lie this close to the needle's axis
GOAL_MIN_ABOVE_RPE_M = 18e-6  # ... and at least this far above the segmented RPE


@dataclass(frozen=True)
class BScanGoalCheck:
    """The verdict on one B-scan goal, with the quantities it was decided on (None: not reached)."""

    code: str  # "ok" or why not: outside_image, no_layers, above_ilm, below_rpe, near_rpe, no_tool, no_axis,
    # behind_tip, off_axis
    message: str  # the reason in words ("" when ok)
    ilm_row: float | None = None  # layer rows at the goal's column
    rpe_row: float | None = None
    above_rpe_m: float | None = None
    off_axis_m: float | None = None  # distance from the needle axis
    ahead_m: float | None = None  # distance ahead of the tip along the axis
    distance_m: float | None = None  # tip-goal distance: how far the needle is inserted (when ok)

    @property
    def ok(self) -> bool:
        return self.code == "ok"


def usable_layers(
    ilm_row, rpe_row, layer_valid, n_alines: int, n_depth: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ILM rows, RPE rows (float) and the A-lines where both are usable: 0 <= ILM < RPE < ``n_depth``.

    Rows that do not come one per A-line are all unusable."""
    ilm = np.asarray(ilm_row, float)
    rpe = np.asarray(rpe_row, float)
    valid = np.asarray(layer_valid, bool)
    if not (len(ilm) == len(rpe) == len(valid) == n_alines):
        ilm = np.full(n_alines, np.nan)
        rpe = np.full(n_alines, np.nan)
        valid = np.zeros(n_alines, bool)
    with np.errstate(invalid="ignore"):
        valid = valid & np.isfinite(ilm) & np.isfinite(rpe) & (ilm >= 0) & (ilm < rpe) & (rpe < n_depth)
    return ilm, rpe, valid


def tool_points(
    tip_px, base_px, visible: bool, confidence: float, n_alines: int, n_depth: int
) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """(tip, base) as (column, row) where the needle is seen: reported visible with a confidence in
    [0, 1], the tip inside the B-scan and the base finite; None otherwise."""
    sane = 0.0 <= confidence <= 1.0
    tip_inside = bool(np.isfinite(tip_px).all() and 0.0 <= tip_px[0] < n_alines and 0.0 <= tip_px[1] < n_depth)
    if not bool(visible and sane and tip_inside and np.isfinite(base_px).all()):
        return None
    return (float(tip_px[0]), float(tip_px[1])), (float(base_px[0]), float(base_px[1]))


def axis_offset(
    tip_px: Sequence[float],
    base_px: Sequence[float],
    px: Sequence[float],
    aline_spacing_m: float,
    depth_spacing_m: float,
) -> tuple[float, float, float] | None:
    """(distance from the needle axis, distance ahead of the tip along it, tip-goal distance) in metres
    for the B-scan pixel ``px``; None when tip and base coincide (the axis is unknown)."""
    tip = np.array([tip_px[0] * aline_spacing_m, tip_px[1] * depth_spacing_m])
    base = np.array([base_px[0] * aline_spacing_m, base_px[1] * depth_spacing_m])
    goal = np.array([px[0] * aline_spacing_m, px[1] * depth_spacing_m])
    axis = tip - base
    if np.linalg.norm(axis) < 1e-9:
        return None
    axis /= np.linalg.norm(axis)
    rel = goal - tip
    along = float(rel @ axis)
    off = float(abs(rel[0] * axis[1] - rel[1] * axis[0]))
    return off, along, float(np.linalg.norm(rel))


def check_bscan_goal(
    col: float,
    row: float,
    *,
    tip_px: Sequence[float] | None,
    base_px: Sequence[float] | None,
    ilm_row,
    rpe_row,
    layer_valid,
    aline_spacing_m: float,
    depth_spacing_m: float,
    n_alines: int,
    n_depth: int,
    axis_tol_m: float = GOAL_AXIS_TOL_M,
    min_above_rpe_m: float = GOAL_MIN_ABOVE_RPE_M,
    reach_cols: int = LAYER_REACH_COLS,
    min_support: int = LAYER_MIN_SUPPORT,
) -> BScanGoalCheck:
    """The goal at B-scan pixel (``col``, ``row``) against the needle (``tip_px``/``base_px``, None where
    not seen) and the layers of one B-scan; the rules in the module docstring, in that order."""
    if not (0.0 <= col < n_alines and 0.0 <= row < n_depth):
        return BScanGoalCheck(
            "outside_image", f"B-scan goal ({col:.1f}, {row:.1f}) is outside the {n_alines}x{n_depth} B-scan"
        )
    ilm = layer_row_at(ilm_row, layer_valid, col, reach_cols, min_support)
    rpe = layer_row_at(rpe_row, layer_valid, col, reach_cols, min_support)
    if ilm is None or rpe is None:
        return BScanGoalCheck("no_layers", f"no ILM/RPE segmentation at column {col:.0f}", ilm_row=ilm, rpe_row=rpe)
    known = {"ilm_row": ilm, "rpe_row": rpe}
    if row <= ilm:
        return BScanGoalCheck(
            "above_ilm", f"B-scan goal is above the ILM (row {row:.1f} <= ILM row {ilm:.1f})", **known
        )
    if row >= rpe:
        return BScanGoalCheck(
            "below_rpe", f"B-scan goal is below the RPE (row {row:.1f} >= RPE row {rpe:.1f})", **known
        )
    above_rpe = (rpe - row) * depth_spacing_m
    known["above_rpe_m"] = above_rpe
    if above_rpe < min_above_rpe_m:
        return BScanGoalCheck(
            "near_rpe",
            f"B-scan goal is too close to the RPE ({above_rpe * 1e6:.0f} µm above it; "
            f"the depth guard needs at least {min_above_rpe_m * 1e6:.0f} µm)",
            **known,
        )
    if tip_px is None or base_px is None:
        return BScanGoalCheck(
            "no_tool", "the needle's base is not detected in the B-scan, so its axis is unknown", **known
        )
    offset = axis_offset(tip_px, base_px, (col, row), aline_spacing_m, depth_spacing_m)
    if offset is None:
        return BScanGoalCheck("no_axis", "needle tip and base coincide in the B-scan; axis unknown", **known)
    off, along, distance = offset
    known.update(off_axis_m=off, ahead_m=along)
    if along <= 0.0:
        return BScanGoalCheck(
            "behind_tip", "B-scan goal is behind the needle tip (insertion only moves forward)", **known
        )
    if off > axis_tol_m:
        return BScanGoalCheck(
            "off_axis",
            f"B-scan goal is {off * 1e6:.0f} µm off the needle axis (tolerance {axis_tol_m * 1e6:.0f} µm)",
            **known,
        )
    return BScanGoalCheck("ok", "", distance_m=distance, **known)
