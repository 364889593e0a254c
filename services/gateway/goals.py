"""What the gateway can check about an operator's goal click before asking the robot (no I/O).

Microscope goal: inside the image.  Subretinal goal in the B-scan: inside the image, then the
robot's own rules (``shared.goals``: layers known at its column, fitted across the needle's
shadow where unsegmented; under the ILM; at least ``GOAL_MIN_ABOVE_RPE_M`` above the RPE; ahead of
the tip within ``GOAL_AXIS_TOL_M`` of the needle axis) on the B-scan perception the operator was
looking at, read the way the robot reads it: only its usable layers, and the needle only where
it is seen with at least ``shared.trust.MIN_CONFIDENCE``.  So the gateway refuses exactly what the
robot would refuse on that B-scan, and says why in the operator's terms.  The robot's workflow still
has the final word (e.g. whether it is waiting for that goal at all, and on its newest trusted
B-scan).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, cast

from shared import messages as m
from shared.goals import GOAL_AXIS_TOL_M, GOAL_MIN_ABOVE_RPE_M, BScanGoalCheck, axis_offset, tool_points, usable_layers
from shared.goals import check_bscan_goal as check_goal_rules
from shared.layers import layer_row_at
from shared.trust import MIN_CONFIDENCE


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
        return GoalVerdict(
            False, "outside_image", f"{what} goal ({u:.0f}, {v:.0f}) px is outside the {width}x{height} image"
        )
    return OK


def check_microscope_goal(px: Sequence[float], width: int, height: int) -> GoalVerdict:
    return check_inside(px, width, height, "microscope")


def robot_view(perception: m.BScanPerception) -> dict[str, Any]:
    """A B-scan perception as the robot judges a goal on it: usable layers, and the needle's tip and
    base only where it is seen and trusted (None otherwise); the keywords of ``shared.goals.check_bscan_goal``."""
    g = perception.geometry
    n, depth = max(0, int(g.n_alines)), max(0, int(g.n_depth))
    ilm, rpe, valid = usable_layers(perception.ilm_row, perception.rpe_row, perception.layer_valid, n, depth)
    points = tool_points(
        perception.tip_px, perception.base_px, perception.tool_visible, perception.tool_confidence, n, depth
    )
    if points is not None and perception.tool_confidence < MIN_CONFIDENCE:
        points = None
    tip, base = points if points is not None else (None, None)
    return {
        "tip_px": tip,
        "base_px": base,
        "ilm_row": ilm,
        "rpe_row": rpe,
        "layer_valid": valid,
        "aline_spacing_m": g.aline_spacing_m,
        "depth_spacing_m": g.depth_spacing_m,
        "n_alines": n,
        "n_depth": depth,
    }


def layer_rows(perception: m.BScanPerception, col: float) -> tuple[float, float] | None:
    """(ILM row, RPE row) at a B-scan column as the robot reads them (segmented there, or fitted across
    the needle's shadow from segmented columns nearby), or None where neither is possible."""
    view = robot_view(perception)
    ilm = layer_row_at(view["ilm_row"], view["layer_valid"], col)
    rpe = layer_row_at(view["rpe_row"], view["layer_valid"], col)
    return None if ilm is None or rpe is None else (ilm, rpe)


def axis_offset_m(perception: m.BScanPerception, px: Sequence[float]) -> tuple[float, float] | None:
    """(distance from the needle axis, distance ahead of the tip along it) in metres, or None if the
    needle is not seen (or not trusted).  B-scan pixels are anisotropic, so both are computed in metres."""
    view = robot_view(perception)
    if view["tip_px"] is None:
        return None
    off = axis_offset(view["tip_px"], view["base_px"], px, view["aline_spacing_m"], view["depth_spacing_m"])
    return None if off is None else (off[0], off[1])


def _no_tool_message(perception: m.BScanPerception) -> str:
    c = perception.tool_confidence
    if perception.tool_visible and math.isfinite(c) and 0.0 <= c < MIN_CONFIDENCE:
        return (
            f"the needle detection in this B-scan is not trusted (confidence {c:.2f} < {MIN_CONFIDENCE:.2f}): "
            "cannot check its axis"
        )
    return "the needle is not detected in this B-scan: cannot check its axis"


def _operator_verdict(
    check: BScanGoalCheck,
    px: Sequence[float],
    perception: m.BScanPerception,
    axis_tolerance_m: float,
    min_above_rpe_m: float,
) -> GoalVerdict:
    """A refusal by the shared rules, in the gateway's codes and words."""
    col, row, g = float(px[0]), float(px[1]), perception.geometry
    c = check.code
    if c == "outside_image":
        return GoalVerdict(
            False, c, f"B-scan goal ({col:.0f}, {row:.0f}) px is outside the {g.n_alines}x{g.n_depth} B-scan"
        )
    if c == "no_layers":
        return GoalVerdict(False, c, f"retinal layers were not found at column {col:.0f}: choose another point")
    if c == "above_ilm":
        return GoalVerdict(
            False,
            c,
            f"goal is above the ILM (row {row:.0f} vs ILM at {check.ilm_row:.0f}): it must "
            "be under the retinal surface",
        )
    if c == "below_rpe":
        return GoalVerdict(
            False, c, f"goal is below the RPE (row {row:.0f} vs RPE at {check.rpe_row:.0f}): it must be above the RPE"
        )
    if c == "near_rpe":
        return GoalVerdict(
            False,
            c,
            f"goal is {cast(float, check.above_rpe_m) * 1e6:.0f} µm above the RPE: too close to the RPE "
            f"(the depth guard needs at least {min_above_rpe_m * 1e6:.0f} µm)",
        )
    if c in ("no_tool", "no_axis"):
        return GoalVerdict(False, "no_tool", _no_tool_message(perception))
    if c == "behind_tip":
        return GoalVerdict(
            False, "off_axis", "goal is behind the needle tip: it must lie ahead of the tip on the needle axis"
        )
    return GoalVerdict(
        False,
        "off_axis",
        f"goal is {cast(float, check.off_axis_m) * 1e6:.0f} µm off the needle axis "
        f"(at most {axis_tolerance_m * 1e6:.0f} µm)",
    )


def check_bscan_goal(
    px: Sequence[float],
    perception: m.BScanPerception | None,
    width: int,
    height: int,
    *,
    axis_tolerance_m: float = GOAL_AXIS_TOL_M,
    min_above_rpe_m: float = GOAL_MIN_ABOVE_RPE_M,
) -> GoalVerdict:
    """The goal ``px`` (column, row) in the ``width`` x ``height`` B-scan the operator sees, by the robot's
    rules and thresholds (``shared.goals``; the keywords exist for tests of the rules themselves)."""
    inside = check_inside(px, width, height, "B-scan")
    if not inside.ok:
        return inside
    if perception is None:
        return GoalVerdict(False, "no_perception", "no B-scan perception yet: cannot check the goal against the retina")
    check = check_goal_rules(
        float(px[0]),
        float(px[1]),
        **robot_view(perception),
        axis_tol_m=axis_tolerance_m,
        min_above_rpe_m=min_above_rpe_m,
    )
    if check.ok:
        return OK
    return _operator_verdict(check, px, perception, axis_tolerance_m, min_above_rpe_m)


#: The workflow states in which the robot takes a goal click in each view: the autonomous workflow
#: (``wait_microscope_goal``, ``navigate``: a new microscope goal replaces the old one;
#: ``wait_bscan_goal``) and the robot-assisted baseline (``assist_navigate``).
GOAL_STATES: dict[str, tuple[str, ...]] = {
    "microscope": ("wait_microscope_goal", "navigate", "assist_navigate"),
    "bscan": ("wait_bscan_goal", "assist_navigate"),
}
_VIEW_NAMES = {"microscope": "microscope", "bscan": "B-scan"}
_WHEN = {
    "microscope": "while the workflow waits for the microscope goal or navigates to it",
    "bscan": "while the workflow waits for the subretinal goal",
}
_HINT_WHEN = {"microscope": "when waiting for the goal or navigating", "bscan": "when waiting for the subretinal goal"}
#: Older than this (gateway receipt), a B-scan perception cannot be the trusted one a goal needs.
HINT_MAX_PERCEPTION_AGE_S = 1.0


def _states(view: str, now: str) -> str:
    """The states that take a goal in ``view``, of the workflow ``now`` belongs to (autonomous or assisted)."""
    assisted = now.startswith("assist_")
    return ", ".join(f"'{s}'" for s in GOAL_STATES[view] if s.startswith("assist_") == assisted)


def check_phase(view: str, state: str | None) -> GoalVerdict:
    """Whether the workflow in ``state`` takes a goal clicked in ``view`` (None: state unknown, the robot
    decides).  A refusal names the states that take one."""
    if state is None or view not in GOAL_STATES or state in GOAL_STATES[view]:
        return OK
    name = _VIEW_NAMES[view]
    now = "the e-stop is engaged (reset it first)" if state == "estopped" else f"it is now '{state}'"
    return GoalVerdict(
        False,
        "wrong_phase",
        f"{name} goals are taken only {_WHEN[view]} (state {_states(view, state)}); {now}",
    )


@dataclass(frozen=True)
class ClickHint:
    """What a view's hint says: whether a click there would be taken now, and in words."""

    accepts: bool
    text: str

    def body(self) -> dict[str, Any]:
        return {"accepts": self.accepts, "text": self.text}


def click_hints(state: str | None, perception_age_s: float | None) -> dict[str, ClickHint]:
    """The hint of each view for the workflow ``state`` (None: no task state yet) and the age of the
    newest B-scan perception (None: none yet): lit only where the click would be taken."""
    out: dict[str, ClickHint] = {}
    for view in GOAL_STATES:
        if state is None:
            out[view] = ClickHint(False, "goal clicks: waiting for the workflow state")
        elif state not in GOAL_STATES[view]:
            out[view] = ClickHint(False, f"goal clicks: {_HINT_WHEN[view]}")
        elif view == "microscope":
            move = state != "wait_microscope_goal"
            out[view] = ClickHint(
                True, "click to move the microscope goal" if move else "click to set the microscope goal"
            )
        elif perception_age_s is None:
            out[view] = ClickHint(False, "no B-scan perception yet: a subretinal goal needs one")
        elif perception_age_s > HINT_MAX_PERCEPTION_AGE_S:
            out[view] = ClickHint(False, f"B-scan perception is {perception_age_s:.1f} s old: wait for a fresh one")
        else:
            out[view] = ClickHint(True, "click the subretinal goal: below the ILM, on the needle axis")
    return out
