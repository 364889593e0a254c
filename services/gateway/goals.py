"""What the gateway can check about an operator's goal click before asking the robot (no I/O).

Microscope goal: inside the image.  Subretinal goal in the B-scan: inside the image, below the ILM
and at least ``min_above_rpe_m`` above the RPE at its column (the robot's depth guard keeps a margin
above the RPE, so a goal closer than the workflow's floor would only stop short) (from the B-scan perception the operator was looking at), and on
the needle axis ahead of the tip: the needle is inserted along its own axis, so a goal off that
line cannot be reached.  The robot's workflow still has the final word (e.g. whether it is
waiting for that goal at all).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from shared import messages as m


@dataclass(frozen=True)
class GoalVerdict:
    ok: bool
    code: str  # "ok" or why not: outside_image, no_perception, no_layers, above_ilm, below_rpe, near_rpe, no_tool,
    # off_axis
    message: str


OK = GoalVerdict(True, "ok", "")


def _finite_pair(px: Sequence[float]) -> bool:
    return len(px) == 2 and all(isinstance(v, (int, float)) and math.isfinite(v) for v in px)


def check_inside(px: Sequence[float], width: int, height: int, what: str) -> GoalVerdict:
    if not _finite_pair(px):
        return GoalVerdict(False, "outside_image", f"{what} goal must be two finite pixel coordinates")
    if width <= 0 or height <= 0:
        return GoalVerdict(False, "outside_image", f"no {what} image yet: cannot place a goal")
    u, v = float(px[0]), float(px[1])
    if not (0.0 <= u < width and 0.0 <= v < height):
        return GoalVerdict(False, "outside_image",
                           f"{what} goal ({u:.0f}, {v:.0f}) px is outside the {width}x{height} image")
    return OK


def check_microscope_goal(px: Sequence[float], width: int, height: int) -> GoalVerdict:
    return check_inside(px, width, height, "microscope")


def layer_rows(perception: m.BScanPerception, col: float) -> tuple[float, float] | None:
    """(ILM row, RPE row) at a B-scan column, or None where the layers were not found."""
    n = len(perception.ilm_row)
    if n == 0 or len(perception.rpe_row) != n:
        return None
    c = int(min(max(math.floor(col), 0), n - 1))
    if len(perception.layer_valid) == n and not bool(perception.layer_valid[c]):
        return None
    ilm, rpe = float(perception.ilm_row[c]), float(perception.rpe_row[c])
    if not (math.isfinite(ilm) and math.isfinite(rpe)):
        return None
    return ilm, rpe


def axis_offset_m(perception: m.BScanPerception, px: Sequence[float]) -> tuple[float, float] | None:
    """(distance from the needle axis, distance ahead of the tip along it) in metres, or None
    if the needle is not seen.  B-scan pixels are anisotropic, so both are computed in metres."""
    if not perception.tool_visible:
        return None
    g = perception.geometry
    scale = np.array([g.aline_spacing_m, g.depth_spacing_m])
    tip = np.asarray(perception.tip_px, float) * scale
    base = np.asarray(perception.base_px, float) * scale
    axis = tip - base
    length = float(np.hypot(*axis))
    if not math.isfinite(length) or length < 1e-9:
        return None
    u = axis / length
    d = np.asarray(px, float) * scale - tip
    along = float(d @ u)
    perp = abs(float(d[0] * u[1] - d[1] * u[0]))
    return perp, along


def check_bscan_goal(px: Sequence[float], perception: m.BScanPerception | None, width: int, height: int,
                     axis_tolerance_m: float, min_above_rpe_m: float = 0.0) -> GoalVerdict:
    inside = check_inside(px, width, height, "B-scan")
    if not inside.ok:
        return inside
    if perception is None:
        return GoalVerdict(False, "no_perception", "no B-scan perception yet: cannot check the goal against the retina")
    col, row = float(px[0]), float(px[1])
    layers = layer_rows(perception, col)
    if layers is None:
        return GoalVerdict(False, "no_layers", f"retinal layers were not found at column {col:.0f}: choose another point")
    ilm, rpe = layers
    if row <= ilm:
        return GoalVerdict(False, "above_ilm",
                           f"goal is above the ILM (row {row:.0f} vs ILM at {ilm:.0f}): it must be under the retinal surface")
    if row >= rpe:
        return GoalVerdict(False, "below_rpe",
                           f"goal is below the RPE (row {row:.0f} vs RPE at {rpe:.0f}): it must be above the RPE")
    above_rpe = (rpe - row) * perception.geometry.depth_spacing_m
    if above_rpe < min_above_rpe_m:
        return GoalVerdict(False, "near_rpe",
                           f"goal is {above_rpe * 1e6:.0f} µm above the RPE: too close to the RPE (the depth guard "
                           f"needs at least {min_above_rpe_m * 1e6:.0f} µm)")
    off = axis_offset_m(perception, px)
    if off is None:
        return GoalVerdict(False, "no_tool", "the needle is not detected in this B-scan: cannot check its axis")
    perp, along = off
    if along <= 0:
        return GoalVerdict(False, "off_axis", "goal is behind the needle tip: it must lie ahead of the tip on the needle axis")
    if perp > axis_tolerance_m:
        return GoalVerdict(False, "off_axis", f"goal is {perp * 1e6:.0f} µm off the needle axis "
                                              f"(at most {axis_tolerance_m * 1e6:.0f} µm)")
    return OK
