"""One trial of the paper's experiment, run against any runtime through a ``TrialRig``.

The operator script does what a person at the UI would: confirms sclera entry, clicks a
microscope goal, presses start, clicks a subretinal goal on the needle axis in the B-scan, waits
for the insertion, and retracts.  It reads the twin's ground truth only to stand in for a
person's eyes (choosing a sensible goal, as a person looking at the image would) and to score the
trial; it never feeds truth to the system.  The same script runs on the lockstep runtime (one
process, simulated clock) and the live runtime (the real services over Zenoh).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, cast

import cv2
import numpy as np

from eyesurg.trials import metrics as mt
from shared import messages as m
from shared.twin.tool import ToolTruth
from shared.twin.truth import BScanLabel, bscan_label, microscope_label

NAV_STANDOFF_UM = 30.0
TIMELINE_MAX = 400  # entries of a trial's timeline
VOLUME_WAIT_S = 10.0  # for a volume acquired with the needle at rest, after the insertion
VOLUME_REST_M = 5e-6  # a volume's tip this close to where the insertion ended: acquired at rest
_NUMBER = re.compile(r"-?\d+(\.\d+)?")


class TrialRig(Protocol):
    """What the operator script needs from a runtime (see ``eyesurg.runtime.lockstep`` and ``live``)."""

    rig: Any  # the twin's Rig, for labels

    def now(self) -> float: ...

    def advance(self, dt: float) -> None: ...

    def task(self) -> m.TaskState | None: ...

    def robot_state(self) -> m.RobotState | None: ...

    def detection(self) -> m.ToolDetection | None: ...

    def perception(self) -> m.BScanPerception | None: ...

    def last_bscan_geometry(self) -> m.ScanGeometry | None: ...

    def truth(self) -> ToolTruth | None: ...

    def truth_at(self, t: float) -> ToolTruth | None: ...

    def goal(self, view: str, px: np.ndarray) -> m.GoalReply: ...

    def command(self, action: str) -> None: ...

    def volume(self, after: float) -> m.CScan | None: ...

    def samples(self) -> list[tuple[float, str, m.RobotState]]: ...


@dataclass
class OperatorConfig:
    goal_offset_px: tuple[float, float] = (40.0, 110.0)  # microscope goal this far from the tip
    margin_px: float = 70.0
    goal_above_rpe_um: tuple[float, float] = (15.0, 35.0)  # subretinal goal height above the RPE
    think_s: float = 1.0  # time "thinking" before a click (excluded from task durations)
    max_interventions: int = 3
    avoid_hazards: bool = True  # goals as a surgeon clicks them: not across the optic disc or a glare
    nav_timeout_s: float = 150.0
    insert_timeout_s: float = 60.0
    retract_timeout_s: float = 30.0


class TrialFailed(Exception):
    pass


@dataclass
class TrialOutcome:
    success: bool
    failure: str = ""
    interventions: int = 0
    metrics: dict[str, float] = field(default_factory=dict)
    goals: dict[str, list[float]] = field(default_factory=dict)
    trajectory: dict[str, list[list[float]]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)  # what the operator saw at each intervention
    timeline: list[tuple[float, str, str]] = field(default_factory=list)  # what the screen showed, over time


def _wait(rig: TrialRig, cond, timeout: float, step: float = 0.05) -> bool:
    t_end = rig.now() + timeout
    while rig.now() < t_end:
        if cond():
            return True
        rig.advance(step)
    return bool(cond())


def _state(rig: TrialRig) -> str:
    t = rig.task()
    return t.state if t is not None else ""


def choose_microscope_goal(
    rng: np.random.Generator,
    tip_px: np.ndarray,
    cfg: OperatorConfig,
    size: tuple[int, int] = (640, 480),
    avoid: Callable[[np.ndarray, np.ndarray], bool] | None = None,
) -> np.ndarray:
    """A goal ``goal_offset_px`` from the tip, inside the margins and, as a surgeon would choose it, not
    where ``avoid(tip, goal)`` says the way there crosses the optic disc or a glare."""
    w, h = size
    fallback = None
    for _ in range(200):
        r = rng.uniform(*cfg.goal_offset_px)
        a = rng.uniform(0, 2 * np.pi)
        g = tip_px + r * np.array([np.cos(a), np.sin(a)])
        if cfg.margin_px <= g[0] <= w - cfg.margin_px and cfg.margin_px <= g[1] <= h - cfg.margin_px:
            if avoid is None or not avoid(tip_px, g):
                return g
            fallback = g if fallback is None else fallback
    if fallback is not None:
        return fallback
    return np.clip(tip_px, cfg.margin_px, [w - cfg.margin_px, h - cfg.margin_px])


def surgeon_avoids(
    twin: Any, glare: np.ndarray | None, margin_px: float = 25.0
) -> Callable[[np.ndarray, np.ndarray], bool]:
    """Whether the way from the tip to a goal passes within ``margin_px`` of what a surgeon steers clear of:
    the optic disc (with its pale ring) and specular glare.  Reads the twin, standing in for the surgeon's eyes."""
    pose = twin.camera_pose()
    p = twin.eye_params
    a = np.deg2rad(p.disc_angle_deg)
    disc_xy = twin.eye.origin0[:2] + p.disc_dist_m * np.array([np.cos(a), np.sin(a)])
    disc_px = pose.project(np.array([disc_xy[0], disc_xy[1], twin.eye.origin0[2]]))
    disc_r_px = 1.4 * p.disc_radius_m * pose.f_px / pose.wd + margin_px

    near_glare = None
    if glare is not None:  # a surgeon keeps the needle's way and goal a margin away from a glare, too
        k = 2 * int(margin_px) + 1
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
        near_glare = cv2.dilate((np.asarray(glare) > 30.0).astype(np.uint8), kernel) > 0

    def avoid(tip: np.ndarray, goal: np.ndarray) -> bool:
        pts = np.asarray(tip, float)[None, :] + np.linspace(0.0, 1.0, 24)[:, None] * (goal - tip)[None, :]
        if float(np.min(np.linalg.norm(pts - disc_px, axis=1))) < disc_r_px:
            return True
        if near_glare is not None:
            h, w = near_glare.shape[:2]
            u = np.clip(np.round(pts[:, 0]).astype(int), 0, w - 1)
            v = np.clip(np.round(pts[:, 1]).astype(int), 0, h - 1)
            if bool(near_glare[v, u].any()):
                return True
        return False

    return avoid


def choose_bscan_goal(
    rng: np.random.Generator,
    tip: np.ndarray,
    base: np.ndarray,
    rpe_row: np.ndarray,
    depth_spacing_m: float,
    cfg: OperatorConfig,
    raise_um: float = 0.0,
) -> np.ndarray | None:
    """A point on the needle's axis (extended beyond the tip) a little above the RPE (``raise_um`` higher
    after the workflow said a click was too close to it)."""
    u = tip - base
    if not np.all(np.isfinite(u)) or np.linalg.norm(u) < 1e-6:
        return None
    u = u / np.linalg.norm(u)
    above_px = (rng.uniform(*cfg.goal_above_rpe_um) + raise_um) * 1e-6 / depth_spacing_m
    n = len(rpe_row)
    for s in np.arange(1.0, 600.0, 0.5):
        p = tip + s * u
        c = int(round(p[0]))
        if not (0 <= c < n) or not np.isfinite(rpe_row[c]):
            return None
        if p[1] >= rpe_row[c] - above_px:
            return p
    return None


@dataclass(frozen=True)
class ModeStates:
    """Workflow state names that the operator script waits for, per mode."""

    navigate: str = "navigate"
    nav_done: tuple[str, ...] = ("wait_bscan_goal",)
    insert: str = "insert"
    insert_done: tuple[str, ...] = ("inject", "done")
    needs_start: bool = True  # the operator presses start after each goal


AUTONOMOUS = ModeStates()
ASSISTED = ModeStates("assist_navigate", ("wait_bscan_goal",), "assist_insert", ("assist_hold", "done"), False)


class TrialProcedure:
    def __init__(
        self, rig: TrialRig, seed: int, cfg: OperatorConfig | None = None, states: ModeStates = AUTONOMOUS
    ) -> None:
        self.states = states
        self.rig = rig
        self.rng = np.random.default_rng(seed)
        self.cfg = cfg or OperatorConfig()
        self.interventions = 0
        self.notes: list[str] = []
        self.timeline: list[tuple[float, str, str]] = []
        self._shown: tuple[str, str] | None = None
        self._planned_insertion_m = math.nan
        self._goal_geometry: m.ScanGeometry | None = None
        self._click_mag = 1.0
        self._t0 = rig.now()  # notes give times since the trial started (the live clock is the wall clock)

    # -- helpers ---------------------------------------------------------------------------------
    def _run_phase(self, done_states: tuple[str, ...], timeout: float, waiting_state: str | None = None) -> None:
        """Advance until the workflow reaches one of ``done_states``; handle perception pauses.  While it
        still sits in ``waiting_state`` (the start was refused, e.g. on an untrusted B-scan), press start
        again once a second, as a person would."""
        t_end = self.rig.now() + timeout
        last_press = self.rig.now()
        while self.rig.now() < t_end:
            st = _state(self.rig)
            self._note_screen()
            if st in done_states:
                return
            if waiting_state is not None and st == waiting_state and self.rig.now() - last_press >= 1.0:
                self.rig.command("start")
                last_press = self.rig.now()
            if st in ("aborted", "estopped"):
                t = self.rig.task()
                raise TrialFailed(f"workflow {st}: {t.message if t else ''} {t.last_stop if t else ''}".strip())
            if st == "paused":
                self.interventions += 1
                t = self.rig.task()
                self.notes.append(f"t={self.rig.now() - self._t0:.1f}s paused: {t.message if t else ''}")
                if self.interventions > self.cfg.max_interventions:
                    raise TrialFailed(f"paused {self.interventions} times; last: {t.message if t else ''}")
                self.rig.advance(self.cfg.think_s)
                self.rig.command("resume")
                self.rig.advance(0.2)
                continue
            self.rig.advance(0.05)
        t = self.rig.task()
        raise TrialFailed(f"timeout in state {_state(self.rig)!r} after {timeout:.0f} s: {t.message if t else ''}")

    def _note_screen(self) -> None:
        """Add the task's state and message to the timeline when they changed (numbers aside: a hold's
        growing age is one entry), up to ``TIMELINE_MAX`` entries."""
        t = self.rig.task()
        if t is None or len(self.timeline) >= TIMELINE_MAX:
            return
        shown = (t.state, _NUMBER.sub("#", t.message))
        if shown != self._shown:
            self._shown = shown
            self.timeline.append((round(self.rig.now() - self._t0, 2), t.state, t.message))

    # -- the trial --------------------------------------------------------------------------------
    def run(self) -> TrialOutcome:
        metrics: dict[str, float] = {}
        goals: dict[str, list[float]] = {}
        traj: dict[str, list[list[float]]] = {}
        try:
            if not _wait(
                self.rig,
                lambda: (
                    self.rig.robot_state() is not None
                    and self.rig.task() is not None  # else a latched robot would not be seen to need a reset
                    and self.rig.perception() is not None
                    and self.rig.detection() is not None
                ),
                20.0,
            ):
                raise TrialFailed("no perception, robot state or task state within 20 s")
            if _state(self.rig) == "estopped":  # a (re)started robot service comes up latched
                self.rig.command("reset")
                if not _wait(self.rig, lambda: _state(self.rig) == "wait_entry", 5.0):
                    raise TrialFailed(f"e-stop reset not accepted (state {_state(self.rig)!r})")
            self.rig.command("confirm_entry")
            if not _wait(self.rig, lambda: _state(self.rig) == "wait_microscope_goal", 5.0):
                raise TrialFailed(f"sclera entry not accepted (state {_state(self.rig)!r})")
            self.rig.advance(self.cfg.think_s)
            truth = cast(ToolTruth, self.rig.truth())  # trials run on the twin, whose truth is known
            lab = microscope_label(self.rig.rig, truth)
            glare = getattr(self.rig, "glare_map", lambda: None)()
            avoid = surgeon_avoids(self.rig.rig, glare) if self.cfg.avoid_hazards else None
            for _ in range(5):
                g = choose_microscope_goal(self.rng, lab.tip_px, self.cfg, avoid=avoid)
                reply = self.rig.goal("microscope", g)
                if reply.accepted:
                    break
            else:
                raise TrialFailed(f"microscope goal refused: {reply.message}")
            goals["microscope_px"] = [float(g[0]), float(g[1])]
            self._click_mag = float(getattr(self.rig.rig, "magnification", 1.0))
            if self.states.needs_start:
                self.rig.command("start")
            self._run_phase(
                self.states.nav_done,
                self.cfg.nav_timeout_s,
                "wait_microscope_goal" if self.states.needs_start else None,
            )
            self.rig.advance(0.3)  # let the latest B-scan come through
            metrics.update(self._navigation_metrics(g))
            self.rig.advance(self.cfg.think_s)
            bgoal = self._click_bscan_goal()
            goals["bscan_px"] = [float(bgoal[0]), float(bgoal[1])]
            if self.states.needs_start:
                self.rig.command("start")
            insert_t0 = self.rig.now()
            self._run_phase(
                self.states.insert_done,
                self.cfg.insert_timeout_s,
                self.states.nav_done[0] if self.states.needs_start else None,
            )
            metrics.update(self._insertion_metrics(bgoal, insert_t0, traj))
            t = self.rig.task()
            if t is not None:
                metrics["navigation_s"] = float(t.durations_s.get(self.states.navigate, math.nan))
                metrics["insertion_s"] = float(t.durations_s.get(self.states.insert, math.nan))
                metrics["total_s"] = metrics["navigation_s"] + metrics["insertion_s"]
            metrics.update(self._recovery_metrics())
            self.rig.command("retract")
            self._run_phase(("done",), self.cfg.retract_timeout_s)
            metrics.update(self._rcm_metrics())
            return TrialOutcome(True, "", self.interventions, metrics, goals, traj, self.notes, self.timeline)
        except TrialFailed as exc:
            metrics.update(self._rcm_metrics())
            metrics.update(self._recovery_metrics())
            return TrialOutcome(False, str(exc), self.interventions, metrics, goals, traj, self.notes, self.timeline)

    def _navigation_metrics(self, goal_px: np.ndarray) -> dict[str, float]:
        truth = cast(ToolTruth, self.rig.truth())
        lab = microscope_label(self.rig.rig, truth)
        # After a zoom the clicked pixel names its retinal point where the zoom (about the true principal
        # point) moved it, and a pixel is magnification times smaller.
        mag = float(getattr(self.rig.rig, "magnification", 1.0))
        r = mag / self._click_mag
        if r != 1.0:
            pp = self.rig.rig.camera_pose().pp
            goal_px = pp + r * (np.asarray(goal_px, float) - pp)
        nav2d = mt.nav_error_2d_um(goal_px, lab.tip_px) / mag
        geo = self.rig.last_bscan_geometry()
        out = {"nav_2d_um": nav2d}
        if geo is not None:
            bl = bscan_label(self.rig.rig, truth, geo.v0, geo.dv, geo.n_alines)
            c = int(round(bl.tip_px[0]))
            if 0 <= c < len(bl.ilm_row) and np.isfinite(bl.ilm_row[c]):
                depth = mt.depth_error_um(float(bl.ilm_row[c]), float(bl.tip_px[1]), NAV_STANDOFF_UM)
                out["nav_depth_um"] = depth
                out["nav_l2_um"] = mt.l2_nav_error_um(nav2d, depth)
                out["tip_above_ilm_um"] = (float(bl.ilm_row[c]) - float(bl.tip_px[1])) * mt.BSCAN_HEIGHT_UM_PER_PX
        return out

    def _click_bscan_goal(self) -> np.ndarray:
        raise_um = 0.0
        for _ in range(5):
            truth = cast(ToolTruth, self.rig.truth())
            geo = self.rig.last_bscan_geometry()
            if geo is None:
                raise TrialFailed("no B-scan to click in")
            bl = bscan_label(self.rig.rig, truth, geo.v0, geo.dv, geo.n_alines)
            if not bl.visible:
                self.rig.advance(0.2)
                continue
            g = choose_bscan_goal(self.rng, bl.tip_px, bl.base_px, bl.rpe_row, geo.depth_spacing_m, self.cfg, raise_um)
            if g is None:
                self.rig.advance(0.2)
                continue
            reply = self.rig.goal("bscan", g)
            if not reply.accepted and "too close to the RPE" in reply.message:
                raise_um += 8.0  # as a person reading the refusal: click a little higher
            if reply.accepted:
                self._goal_geometry = geo
                self.rig.advance(0.05)
                t = self.rig.task()
                self._planned_insertion_m = (
                    float(t.tip_to_goal_m) if t is not None and math.isfinite(t.tip_to_goal_m) else math.nan
                )
                return g
            self.rig.advance(0.3)
        raise TrialFailed(
            f"no acceptable subretinal goal: {reply.message if 'reply' in dir() else 'needle not in B-scan'}"
        )

    def _volume_at_rest(self, since: float, timeout_s: float, rest_tip_m: np.ndarray) -> m.CScan | None:
        """The first volume received since ``since`` acquired with the needle tip where it came to rest at the
        end of the insertion (``rest_tip_m``), as the injection site is judged: the robot scans one on reaching
        the goal and again each time it comes back after backing off from rising tissue, and one acquired
        meanwhile shows the needle short of the goal.  The last one received if none within ``timeout_s``."""
        t_end = self.rig.now() + timeout_s
        last: m.CScan | None = None
        while self.rig.now() < t_end:
            v = self.rig.volume(after=since)
            if v is not None and v is not last:
                last = v
                if v.geometries and _tip_offset_m(self.rig, v, rest_tip_m) <= VOLUME_REST_M:
                    return v
            self.rig.advance(0.1)
        return last

    def _insertion_metrics(self, goal: np.ndarray, insert_t0: float, traj: dict) -> dict[str, float]:
        out: dict[str, float] = {}
        samples = [(t, st, s) for t, st, s in self.rig.samples() if t >= insert_t0 and st == self.states.insert]
        if len(samples) >= 2:
            tips = np.array([s.tip_m for _, _, s in samples])
            d0 = samples[0][2].needle_dir
            # The intended insertion: along the needle's axis by the planned distance (|goal - tip| in the B-scan).
            t = self.rig.task()
            planned = float(t.tip_to_goal_m) if t is not None and math.isfinite(t.tip_to_goal_m) else math.nan
            dist = self._planned_insertion_m if math.isfinite(self._planned_insertion_m) else planned
            if not math.isfinite(dist):
                dist = float(np.dot(tips[-1] - tips[0], d0 / np.linalg.norm(d0)))
            ade, fde = mt.ade_fde_um(tips, tips[0], d0, max(dist, 0.0))
            out["ade_um"], out["fde_um"] = ade, fde
            traj["tip_m"] = tips[:: max(1, len(tips) // 200)].tolist()
        truth = self.rig.truth()
        rest = np.asarray(truth.tip, float) if truth is not None else np.full(3, np.nan)
        vol = self._volume_at_rest(insert_t0, VOLUME_WAIT_S, rest)
        if vol is None or not vol.geometries:
            out["volume_missing"] = 1.0
            return out
        # Each slice is labelled with the truth of when it was acquired: the needle may move (back off from
        # rising tissue) while the volume is acquired and sent, and the volume shows it where it was.
        best = None
        for i, g in enumerate(vol.geometries):
            truth = self.rig.truth_at(0.5 * (g.start_time + g.end_time)) or cast(ToolTruth, self.rig.truth())
            bl = bscan_label(self.rig.rig, truth, g.v0, g.dv, g.n_alines)
            if best is None or bl.plane_distance_m < best[1].plane_distance_m:
                best = (i, bl, truth)
        i_act, bl, truth = cast(tuple[int, BScanLabel, ToolTruth], best)  # vol.geometries is not empty
        gg = self._goal_geometry
        if gg is not None:
            goal_v, gt_slice = mt.goal_in_volume(
                goal, gg.x0_px, gg.dx_px, gg.n_alines, [(g.x0_px, g.dx_px, g.n_alines) for g in vol.geometries]
            )
        else:
            goal_v, gt_slice = np.asarray(goal, float), (len(vol.geometries) - 1) / 2.0
        out["insertion_um"] = mt.insertion_error_um(goal_v, gt_slice, bl.tip_px, i_act)
        out["insertion_depth_um"] = mt.insertion_depth_error_um(goal_v[1], bl.tip_px[1])
        out["below_rpe"] = float(truth.below_rpe)
        out["punctured"] = float(truth.punctured)
        return out

    def _recovery_metrics(self) -> dict[str, float]:
        """What the workflow recovered from by itself (backing off, refusing a jump, following a zoom)."""
        t = self.rig.task()
        return {f"recoveries_{k}": float(v) for k, v in (t.recoveries if t is not None else {}).items()}

    def _rcm_metrics(self) -> dict[str, float]:
        errs = [s.rcm_error_m for _, _, s in self.rig.samples() if math.isfinite(s.rcm_error_m)]
        if not errs:
            return {}
        e = np.asarray(errs) * 1e6
        return {"rcm_mean_um": float(e.mean()), "rcm_max_um": float(e.max())}


def _tip_offset_m(rig: TrialRig, vol: m.CScan, rest_tip_m: np.ndarray) -> float:
    """How far from ``rest_tip_m`` the needle tip was while ``vol`` was acquired (the twin's truth at each
    slice's start and end)."""
    tips = [
        np.asarray(tr.tip, float)
        for g in vol.geometries
        for t in (g.start_time, g.end_time)
        if (tr := rig.truth_at(t)) is not None
    ]
    return float(np.linalg.norm(np.asarray(tips) - rest_tip_m, axis=1).max()) if tips else 0.0
