"""Tool-tracking scan planning: from a microscope tool detection to the galvo scan V(t) = V0 + t ΔV.

The paper (Microscope-OCT Calibration, eqs. 7-10) centres a B-scan of a predefined length on the
needle tip X0, along the needle axis ΔX:  V0 = R⁻¹ (X0 - T),  ΔV = R⁻¹ ΔX.  This planner adds what
makes that usable on a live stream:

* the scan centre may sit ahead of (or behind) the tip by a fraction of the scan length, so the
  tip and the retina it is heading for are both in view;
* the axis angle is low-pass filtered (time constant ``angle_tau_s``) against detection jitter,
  and the filter restarts when tracking is re-acquired;
* the tip is predicted forward to the middle of the B-scan about to be acquired, from a linear
  fit over the last ``predict_window_s`` of detections (their capture times), so the camera ->
  inference -> OCT latency does not leave a moving needle behind the scan plane; the horizon is
  bounded by ``max_predict_s`` and prediction is off for a held scan;
* low-confidence / invisible detections and a gap longer than ``detection_timeout_s`` (judged on
  the receiver's clock) hold the last good scan, flagged stale;
* the scan segment is clipped to the galvo voltage limits along its own line, so the line still
  passes through the tip whenever the tip is within reach;
* parallax: the OCT beam is telecentric, the camera is not, so a tip ``h`` above the focal plane
  (where the galvo calibration was fitted) appears at ``pp + (X - pp) D / (D - h)``, pushed away from
  the principal point ``pp`` (D: the camera's centre of projection above the focal plane).  A tip
  1.5 mm above focus and 1.3 mm off-axis appears ~13 µm off the beam position below it.  With
  ``camera_distance_m`` set, the scan is centred on ``pp + (X - pp)(1 - h / D)``, ``h`` being the
  tip's height above the ILM in the latest B-scan that showed it (``observe``); on the twin this
  leaves < 1 µm (the ILM lies within ~0.1 mm of focus, which moves the point by < 0.1 µm);
* plane search: the line through the detected tip still misses the needle by ten or twenty µm (tip
  detection error, the linear calibration's residual).  A plane that far off the tapered tip shows a
  needle ending short of the tip, which a B-scan net rightly calls "no tip" (or reports as a tip
  further back along the line than the scan put it: no hit either, ``plane_max_behind_m``).
  ``observe`` takes each B-scan's verdict back: misses (``plane_misses_to_step`` in a row, since a net
  also misses a well-placed needle now and then) step the line sideways (perpendicular to the axis), and a hit keeps the offset and locks the search on
  it.  The offsets lie on a grid beside the detected tip (``0, +-s, +-2s``, never further), visited
  nearest the locked offset first (from ``0``: ``+s, -s, +2s, -2s``; from ``+s``: ``0, +2s, -s, -2s``),
  so a tip that drifts off the plane (the parallax shrinks as the needle is lowered) is found again at
  the neighbouring offset within one or two steps.  A whole sweep without a hit widens the grid by two
  steps (up to ``plane_search_max_steps``); the wider grid is swept whole (its new offsets first, then
  the inner ones again) before it widens further.  The search goes back to the first ring on a new
  track, a dropped lock, or once the detected tip has moved since the sweep began (a plane lagging a
  moving needle misses wherever it sits).  The grid bounds the offset, so a moving needle and false hits
  cannot walk the plane away; the lock is dropped once the detected tip has moved from where the plane last
  hit (the error it absorbed belonged to that place), and a new track starts at 0.  "Moved" is
  ``plane_lock_move_px`` across the needle's axis, or the longer ``plane_lock_along_px`` along it: a needle
  sliding along its own axis (an insertion) stays in the plane that showed it.  Only B-scans acquired after the last step count, so the search waits for the
  evidence of its own move.
* cross-scans: a defocused microscope estimate can sit 100 µm or more beside the needle, beyond the
  grid.  After ``cross_scan_after_misses`` B-scans in a row missed the tip, ``cross_plan`` asks for B-scans
  across the axis (through the detected tip, then ``cross_scan_behind_m`` behind and ahead of it: a steep
  needle leaves the B-scan's top a few hundred µm behind its tip, and an estimate ahead of the true tip
  has no shaft under it); ``observe_cross`` takes where one met the needle (``cross_scan.needle_aline``:
  its shadow), and the grid then centres on that offset until the detected tip moves on.  Once the
  detected tip stands still, one cross-scan also refines a lock (``cross_refine``): a plane 10 µm beside
  the needle still shows the tip, and a goal clicked on it lies that far off the needle's path.  A base the net
  reports on the other side of the tip is the same line: the axis keeps its sign.
* held line: while the robot moves the needle only along its own axis (``hold_line``: inserting,
  holding for the injection, retracting; the OCT service follows the robot's task state), the scan
  line stays where the needle was and each detection only slides the tip along it.  The microscope's
  tip estimate wanders by about a pixel across the axis as the tip enters the tissue; a plane that
  followed it would sit 15-20 µm off a tip that is nearing the RPE.

``ScanPlan`` carries both the image-frame line (x0_px, dx_px) and the voltages; ``geometry_for``
turns the voltages a scanner actually applied back into a ``ScanGeometry`` for publishing.
Plain Python and numpy; no I/O, no clocks of its own.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field, replace
from typing import cast

import numpy as np

from services.oct.calibration import GalvoCalibration
from services.oct.cross_scan import CrossScans, tip_still
from shared.messages import ScanGeometry
from shared.trust import MIN_CONFIDENCE

DEFAULT_SCAN_LENGTH_M = 512 * 5.3e-6  # 512 A-lines at the paper's 5.3 µm A-line spacing
MICROSCOPE_PX_M = 13.6e-6  # the paper's microscope conversion factor (µm/px, Table I), in m/px
MAX_TIP_HEIGHT_M = 5e-3  # heights from a B-scan are clipped to this (it is 2.7 mm deep)


@dataclass(frozen=True)
class PlannerConfig:
    scan_length_m: float = DEFAULT_SCAN_LENGTH_M
    microscope_px_m: float = MICROSCOPE_PX_M
    # Scan centre = tip + center_offset * length along the axis (tip -> ahead).  0 centres the B-scan on the
    # tip, as the paper does and as the B-scan net was trained: with the tip a quarter of the way along
    # (0.25) its confidence on a clear, in-plane tip dropped below the 0.3 threshold 1 time in 5 live.
    center_offset: float = 0.0
    angle_tau_s: float = 0.08  # axis-angle smoothing time constant; 0 disables smoothing
    # Steer on any detection the microscope net vouches for (its 'visible' threshold, as the workflow): at a
    # defocused start pose its confidence sits at 0.3-0.4, and a stricter planner kept the scan off the
    # needle there while the workflow navigated, so no B-scan could ever license a step deeper.
    min_confidence: float = MIN_CONFIDENCE
    detection_timeout_s: float = 0.3
    min_axis_px: float = 3.0  # tip-base distances below this give no usable direction
    mode: str = "track"  # "track": follow detections; "fixed": never move after the first placement
    fixed_center_px: tuple[float, float] | None = None  # "fixed" mode: where; None = first good detection
    fixed_angle_rad: float = 0.0  # "fixed" mode with a fixed centre: axis angle in the image
    default_center_px: tuple[float, float] = (320.0, 240.0)  # before the first detection
    default_angle_rad: float = 0.0
    predict: bool = True  # extrapolate the tip to the B-scan's time (latency compensation)
    predict_window_s: float = 0.25
    max_predict_s: float = 0.15
    plane_search: bool = True
    plane_step_m: float = 12e-6  # sideways step of the plane search (about half the visible band)
    plane_search_steps: int = 2  # search out to +- this many steps beside the detected tip ...
    # ... and, after a whole sweep without a hit, two steps further each sweep, up to this many (the
    # microscope's tip may be biased further than the first ring reaches, e.g. at a defocused start)
    plane_search_max_steps: int = 8
    plane_max_offset_m: float = 96e-6  # the offset never leaves +- this
    plane_min_confidence: float = MIN_CONFIDENCE  # a B-scan tip at least this confident counts as a hit ...
    # ... unless it lies more than this behind where the scan put the tip: a plane beside the needle shows
    # a shaft ending short of the tip, which the B-scan net may still report.  On live twin trials real
    # hits lay within 2 A-lines behind (95 %), grazing planes' a median 7.8 A-lines (41 µm) behind.
    plane_max_behind_m: float = 26e-6
    plane_misses_to_step: int = 2  # consecutive misses at one offset before stepping (nets miss now and then)
    # The lock is dropped once the detected tip moves this far sideways (across the needle's axis) from its
    # last hit, or plane_lock_along_px along the axis: the needle sliding along its own axis (an insertion,
    # a back-off) stays in the plane that showed it, and that offset must stay.
    plane_lock_move_px: float = 10.0
    plane_lock_along_px: float = 40.0
    # Cross-scan: after this many B-scans in a row missed the tip, B-scans across the needle's axis (through
    # the detected tip, then cross_scan_behind_m behind and ahead of it: a steep needle leaves the top of the
    # B-scan a few hundred µm behind its tip) measure where the needle lies beside the line; the plane search
    # then centres there (within cross_scan_max_offset_m).  A defocused tip estimate can sit 100 µm or more
    # beside the needle, beyond the plane search's grid.
    cross_scan: bool = True
    cross_scan_after_misses: int = 6
    cross_scan_length_m: float = 0.8e-3
    cross_scan_behind_m: float = 0.1e-3
    cross_scan_max_offset_m: float = 0.3e-3
    # Refinement: a plane within the visible band (~25 µm) of the needle shows the tip and holds the lock, so
    # the grid's first hit may sit 10 µm beside the needle, and a B-scan goal clicked there lies that far
    # off the needle's path.  Once the detected tip has stood still (within cross_refine_still_px for
    # cross_refine_still_s), one cross-scan behind the tip measures the needle's offset and the plane moves
    # onto it, if that lies within cross_refine_max_m of the lock.
    cross_refine: bool = True
    cross_refine_still_px: float = 1.5
    cross_refine_still_s: float = 0.3
    cross_refine_max_m: float = 24e-6
    cross_refine_again_px: float = 4.0  # ... and again once the tip stands still this far from the last one,
    cross_refine_again_m: float = 0.1e-3  # or this far above or below it (the parallax changes the offset)
    # Parallax correction (see the module docstring): the camera's centre of projection above the focal
    # plane, and its principal point (None: the image centre).  None turns the correction off.
    camera_distance_m: float | None = None
    camera_principal_px: tuple[float, float] | None = None

    @property
    def scan_length_px(self) -> float:
        return self.scan_length_m / self.microscope_px_m


@dataclass(frozen=True)
class Detection:
    """The planner's view of a tool detection; ``time`` is when it was received (receiver clock)."""

    tip_px: np.ndarray
    base_px: np.ndarray
    confidence: float
    visible: bool
    time: float
    seq: int = 0
    capture_time: float = math.nan  # camera capture time of the frame (for prediction)


@dataclass(frozen=True)
class ScanPlan:
    x0_px: np.ndarray  # scan centre in the microscope image (px)
    dx_px: np.ndarray  # half-scan tangent: the line is x0_px + t dx_px, t in (-1, 1)
    v0: np.ndarray  # V, after clipping to the limits
    dv: np.ndarray
    tracking: bool  # follows a fresh detection
    stale: bool  # held from an older detection
    clamped: bool = False  # the voltage limits shortened or moved the scan
    detection_seq: int = -1
    detection_time: float = math.nan
    tip_px: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    reason: str = ""
    plane_offset_m: float = 0.0  # sideways offset of the line from the detected tip (plane search)

    def slice_offset(
        self,
        offset_m: float,
        cal: GalvoCalibration,
        limits: tuple[np.ndarray, np.ndarray],
        microscope_px_m: float = MICROSCOPE_PX_M,
    ) -> ScanPlan:
        """The same scan moved ``offset_m`` perpendicular to its axis (a C-scan slice)."""
        u = _unit_or(self.dx_px, np.array([1.0, 0.0]))
        n = np.array([-u[1], u[0]])
        x0 = self.x0_px + (offset_m / microscope_px_m) * n
        v0, dv, clamped = clip_scan(cal.voltage_for(x0), cal.delta_voltage_for(self.dx_px), *limits)
        return replace(self, x0_px=cal.pixel_for(v0), dx_px=cal.R @ dv, v0=v0, dv=dv, clamped=clamped)


def _unit_or(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 and math.isfinite(n) else fallback


def clip_scan(
    v0: np.ndarray, dv: np.ndarray, v_min: np.ndarray, v_max: np.ndarray
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Clip the segment v0 + t dv, t in [-1, 1], to the box [v_min, v_max] along its own line.

    Returns (v0', dv', clamped).  When the line misses the box entirely, the centre is clamped
    into the box and the half-length shrunk until both ends fit.
    """
    v0 = np.asarray(v0, dtype=float)
    dv = np.asarray(dv, dtype=float)
    lo = np.asarray(v_min, dtype=float)
    hi = np.asarray(v_max, dtype=float)
    t_lo, t_hi = -1.0, 1.0
    feasible = True
    for i in range(2):
        if abs(dv[i]) < 1e-15:
            if v0[i] < lo[i] or v0[i] > hi[i]:
                feasible = False
            continue
        a = (lo[i] - v0[i]) / dv[i]
        b = (hi[i] - v0[i]) / dv[i]
        t_lo = max(t_lo, min(a, b))
        t_hi = min(t_hi, max(a, b))
    if feasible and t_hi > t_lo:
        if t_lo == -1.0 and t_hi == 1.0:
            return v0, dv, False
        mid, half = 0.5 * (t_lo + t_hi), 0.5 * (t_hi - t_lo)
        return v0 + mid * dv, half * dv, True
    c = np.clip(v0, lo, hi)
    s = 1.0
    for i in range(2):
        if abs(dv[i]) > 1e-15:
            s = min(s, min(hi[i] - c[i], c[i] - lo[i]) / abs(dv[i]))
    return c, max(s, 0.0) * dv, True


def extrapolate(
    history: collections.deque[tuple[float, np.ndarray]], t_target: float, window_s: float, max_s: float
) -> np.ndarray | None:
    """The position in ``history`` ((time, px)) extrapolated to ``t_target`` (at most ``max_s`` past the newest)
    by a line through those of the last ``window_s``; None with fewer than three."""
    if not history:
        return None
    t_last = history[-1][0]
    pts = [(t, x) for t, x in history if t >= t_last - window_s]
    if len(pts) < 3:
        return None
    t = np.array([p[0] for p in pts]) - t_last
    X = np.array([p[1] for p in pts])
    if float(np.ptp(t)) < 1e-3:
        return None
    coef, *_ = np.linalg.lstsq(np.column_stack([np.ones_like(t), t]), X, rcond=None)
    return coef[0] + coef[1] * float(np.clip(t_target - t_last, 0.0, max_s))


class ScanPlanner:
    """Turns detections into scan plans; call ``update`` per detection and ``plan`` per B-scan."""

    def __init__(
        self, cal: GalvoCalibration, v_min: np.ndarray, v_max: np.ndarray, config: PlannerConfig = PlannerConfig()
    ) -> None:
        if config.mode not in ("track", "fixed"):
            raise ValueError(f"planner mode must be 'track' or 'fixed', not {config.mode!r}")
        self.cal = cal
        self.v_min = np.asarray(v_min, dtype=float)
        self.v_max = np.asarray(v_max, dtype=float)
        self.config = config
        self._axis: np.ndarray | None = None  # smoothed unit axis (base -> tip)
        self._last_good: Detection | None = None
        self._good: ScanPlan | None = None
        self._history: collections.deque[tuple[float, np.ndarray]] = collections.deque(maxlen=64)
        self.n_updates = 0
        self.n_rejected = 0
        self._offset_m = 0.0  # plane-search offset in use
        self._locked_m = 0.0  # the offset that last showed the tip: the search visits its neighbours first
        self._lock_tip: np.ndarray | None = None  # the detected tip when the lock was set
        self._search_i = 0  # index into _candidates() of the offset in use
        self._ring = config.plane_search_steps  # how many steps out the search reaches now
        self._swept = 1  # offsets of the current grid visited in this sweep (the one in use counts)
        self._sweep_tip: np.ndarray | None = None  # the detected tip when this sweep began
        self.n_widened = 0
        self._changed_at = -math.inf  # B-scans started before this used an older offset
        self._misses = 0  # consecutive misses at the current offset
        self.n_plane_steps = 0
        self._tip_height_m: float | None = None  # tip above the ILM, from the latest B-scan that showed it
        self._line: tuple[np.ndarray, np.ndarray] | None = None  # (point, unit axis) held while the needle slides
        self._base_m = 0.0  # where the search grid is centred: the detected tip, or the latest cross-scan's needle
        self.cross = CrossScans(config)
        self._cross: tuple[np.ndarray, np.ndarray] | None = None  # the cross-scan out: (centre px, unit normal)
        pp = config.camera_principal_px if config.camera_principal_px is not None else config.default_center_px
        self._pp = np.asarray(pp, dtype=float)
        if config.mode == "fixed" and config.fixed_center_px is not None:
            a = config.fixed_angle_rad
            self._good = self._make(
                np.asarray(config.fixed_center_px, float),
                np.array([math.cos(a), math.sin(a)]),
                tracking=False,
                stale=False,
                det=None,
                centre_is_tip=False,
                reason="fixed scan",
            )
        self._initial = self._make(
            np.asarray(config.default_center_px, float),
            np.array([math.cos(config.default_angle_rad), math.sin(config.default_angle_rad)]),
            tracking=False,
            stale=False,
            det=None,
            centre_is_tip=False,
            reason="no detection yet",
        )

    @property
    def limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self.v_min, self.v_max

    def _make(
        self,
        point_px: np.ndarray,
        axis: np.ndarray,
        *,
        tracking: bool,
        stale: bool,
        det: Detection | None,
        centre_is_tip: bool,
        reason: str,
    ) -> ScanPlan:
        half = 0.5 * self.config.scan_length_px
        if centre_is_tip:
            point_px = self.beam_point(point_px)
        centre = point_px + self.config.center_offset * 2.0 * half * axis if centre_is_tip else point_px
        offset_m = self._offset_m if centre_is_tip and self.config.mode == "track" else 0.0
        if offset_m:
            centre = centre + (offset_m / self.config.microscope_px_m) * np.array([-axis[1], axis[0]])
        dx = half * axis
        v0, dv, clamped = clip_scan(
            self.cal.voltage_for(centre), self.cal.delta_voltage_for(dx), self.v_min, self.v_max
        )
        if clamped:
            centre, dx = self.cal.pixel_for(v0), self.cal.R @ dv
        return ScanPlan(
            x0_px=centre,
            dx_px=dx,
            v0=v0,
            dv=dv,
            tracking=tracking,
            stale=stale,
            clamped=clamped,
            detection_seq=det.seq if det else -1,
            detection_time=det.time if det else math.nan,
            tip_px=np.asarray(det.tip_px, float) if det else np.full(2, np.nan),
            reason=reason,
            plane_offset_m=offset_m,
        )

    def beam_point(self, tip_px: np.ndarray) -> np.ndarray:
        """Where in the image the beam must land to pass through a tip seen at ``tip_px`` (parallax)."""
        D, h = self.config.camera_distance_m, self._tip_height_m
        if D is None or h is None:
            return np.asarray(tip_px, dtype=float)
        return self._pp + (np.asarray(tip_px, dtype=float) - self._pp) * (1.0 - h / D)

    def _usable(self, det: Detection) -> str:
        if not det.visible:
            return "tool not visible"
        if not (det.confidence >= self.config.min_confidence):
            return f"low confidence {det.confidence:.2f}"
        if not (np.isfinite(det.tip_px).all() and np.isfinite(det.base_px).all()):
            return "non-finite detection"
        return ""

    def hold_line(self, on: bool) -> None:
        """While the robot moves the needle only along its own axis (inserting, holding for the injection,
        retracting), the needle's line in the image does not move: hold the scan line where the needle was
        (the mean of the recent detections across the axis, the current axis) and take from each detection
        only how far along that line its tip lies.  The microscope's tip estimate wanders by a pixel across
        the axis as the tip enters the tissue, which moves a tracking plane off a tip it must not lose."""
        if not on:
            self._line = None
        elif self._line is None and self._axis is not None and self._history:
            t_last = self._history[-1][0]  # the newest is always among the recent ones
            recent = np.array([x for t, x in self._history if t >= t_last - self.config.predict_window_s])
            self._line = (recent.mean(axis=0), self._axis.copy())

    @property
    def holding_line(self) -> bool:
        return self._line is not None

    def update(self, det: Detection) -> ScanPlan:
        """Take a detection into account and return the plan to scan from now on."""
        why = self._usable(det)
        if why:
            self.n_rejected += 1
            return self._held(why)
        if self.config.mode == "fixed" and self._good is not None:
            return self._good
        tip = np.asarray(det.tip_px, dtype=float)
        if self._line is not None:
            return self._update_on_line(det, tip)
        d = tip - np.asarray(det.base_px, dtype=float)
        length = float(np.linalg.norm(d))
        fresh_start = self._last_good is None or (det.time - self._last_good.time) > self.config.detection_timeout_s
        if length >= self.config.min_axis_px:
            raw = d / length
            # A needle cannot turn round in the image: a base reported on the other side of the tip is the same
            # line (a net's base flips now and then at a defocused pose), not a reversed needle to blend with.
            if self._axis is not None and not fresh_start and float(raw @ self._axis) < 0.0:
                raw = -raw
            if self._axis is None or fresh_start or self.config.angle_tau_s <= 0.0:
                self._axis = raw
            else:
                dt = max(det.time - self._last_good.time, 0.0)  # type: ignore[union-attr]
                alpha = 1.0 - math.exp(-dt / self.config.angle_tau_s)
                blended = (1.0 - alpha) * self._axis + alpha * raw
                self._axis = _unit_or(blended, raw)
        elif self._axis is None:
            self.n_rejected += 1
            return self._held(f"tip and base only {length:.1f} px apart")
        if fresh_start:
            self._history.clear()
            self._offset_m, self._misses = 0.0, 0  # a new track: the old offset means nothing
            self._locked_m, self._lock_tip = 0.0, None
            self._base_m = 0.0
            self.cross.new_track()
            self._restart_sweep(tip)
            self._tip_height_m = None  # until a B-scan of this track shows the tip
        elif self._lock_tip is not None and self._moved(tip, self._lock_tip):
            self._locked_m, self._lock_tip = 0.0, None  # search around the detected tip again
            if self._base_m != 0.0:  # a cross-scan's offset, too, belonged to where it was measured
                self._base_m = 0.0
                self._offset_m, self._changed_at = 0.0, det.time
            self._restart_sweep(tip)
        elif self._sweep_tip is not None and self._moved(tip, self._sweep_tip):
            # The misses of this sweep were a moving needle's (the plane lags it): they say nothing of
            # where the plane must sit, so the search starts again beside the detected tip.
            self._restart_sweep(tip)
        t_cap = det.capture_time if math.isfinite(det.capture_time) else det.time
        self._history.append((t_cap, tip))
        self._last_good = det
        self.n_updates += 1
        fixed = self.config.mode == "fixed"
        self._good = self._make(
            tip,
            self._axis,
            tracking=not fixed,
            stale=False,
            det=det,
            centre_is_tip=True,
            reason="fixed scan" if fixed else "tracking",
        )
        return self._good

    def _update_on_line(self, det: Detection, tip: np.ndarray) -> ScanPlan:
        """``update`` while the line is held: the tip slides along it; the plane offset and its search stay."""
        point, axis = cast(tuple[np.ndarray, np.ndarray], self._line)
        tip = point + float((tip - point) @ axis) * axis
        det = replace(det, tip_px=tip)  # what the plane search and the prediction go on from
        t_cap = det.capture_time if math.isfinite(det.capture_time) else det.time
        self._history.append((t_cap, tip))
        self._last_good = det
        self.n_updates += 1
        self._good = self._make(
            tip, axis, tracking=True, stale=False, det=det, centre_is_tip=True, reason="tracking along the held line"
        )
        return self._good

    def _held(self, reason: str) -> ScanPlan:
        if self._good is None:
            return replace(self._initial, reason=f"{self._initial.reason} ({reason})")
        if self.config.mode == "fixed":
            return self._good
        self._good = replace(self._good, tracking=False, stale=True, reason=f"held: {reason}")
        return self._good

    def observe(
        self,
        scan_start: float,
        tip_found: bool,
        confidence: float,
        tracking: bool,
        now: float,
        tip_height_m: float | None = None,
        tip_along_m: float | None = None,
    ) -> None:
        """One B-scan's verdict (from its perception): did the scan acquired at ``scan_start`` show the tip?
        ``tip_height_m``: the tip's height above the ILM in it, if found (for the parallax correction);
        ``tip_along_m``: where along the line it found the tip, from the scan centre towards the tip's
        side (m), so a tip far behind where the scan put it (a grazing plane) is no hit."""
        c = self.config
        if (
            tip_found
            and confidence >= c.plane_min_confidence
            and tip_height_m is not None
            and math.isfinite(tip_height_m)
        ):
            # A grazing plane's tip may be ~0.1 mm off in height: < 1 µm of parallax, so any confident one does.
            self._tip_height_m = float(np.clip(tip_height_m, -MAX_TIP_HEIGHT_M, MAX_TIP_HEIGHT_M))
        if tip_found and tip_along_m is not None and math.isfinite(tip_along_m):
            placed_m = -c.center_offset * c.scan_length_m  # where the scan put the tip, from its centre
            tip_found = placed_m - tip_along_m <= c.plane_max_behind_m
        if not c.plane_search or c.mode != "track" or not tracking or scan_start < self._changed_at:
            return
        if self._good is None or not self._good.tracking:
            return  # no fresh microscope detection: a miss says nothing about the plane
        if tip_found and confidence >= c.plane_min_confidence:
            self.cross.hit(new_lock=self._lock_tip is None or self._offset_m != self._locked_m)
            self._misses = 0  # keep the offset that shows the tip, and search around it next time
            self._locked_m, self._search_i = self._offset_m, 0
            self._lock_tip = np.asarray(self._last_good.tip_px, float) if self._last_good is not None else None
            self._swept, self._sweep_tip = 1, self._lock_tip
            return
        self._misses += 1
        self.cross.miss()
        if self._misses < c.plane_misses_to_step:
            return
        self._misses = 0
        cands = self._candidates()
        self._search_i = (self._search_i + 1) % len(cands)
        self._swept += 1
        if self._swept > len(cands) and self._ring < c.plane_search_max_steps:  # a whole sweep without a hit: widen
            self._ring = min(self._ring + 2, c.plane_search_max_steps)
            self.n_widened += 1
            wider = self._candidates()
            # The new offsets first, then the inner ones again (the needle may have settled onto one of
            # them since): the wider grid is swept whole before it widens again.
            self._search_i = next((i for i, o in enumerate(wider) if o not in cands), 0)
            self._swept = 1
            cands = wider
        self._offset_m = cands[self._search_i]
        self._changed_at = now
        self.n_plane_steps += 1
        self._replan("tracking (plane search)")

    def _replan(self, reason: str) -> None:
        """The tracking plan again from the last detection, with the offset now in use."""
        if self._last_good is not None and self._axis is not None:
            self._good = self._make(
                np.asarray(self._last_good.tip_px, float),
                self._axis,
                tracking=True,
                stale=False,
                det=self._last_good,
                centre_is_tip=True,
                reason=reason,
            )

    def cross_plan(self) -> ScanPlan | None:
        """A B-scan across the needle's axis when ``cross`` asks for one; its result goes to ``observe_cross``."""
        c, det = self.config, self._last_good
        usable = c.cross_scan and c.plane_search and c.mode == "track" and self._line is None
        if not usable or det is None or self._axis is None or self._good is None or not self._good.tracking:
            self.cross.along = []
            return None
        still = tip_still(self._history, c.cross_refine_still_px, c.cross_refine_still_s)
        side = self.cross.next_along(self._lock_tip is not None, det.tip_px, self._tip_height_m, still)
        if side is None:
            return None
        axis = self._axis
        centre = (
            self.beam_point(np.asarray(det.tip_px, float)) - side * (c.cross_scan_behind_m / c.microscope_px_m) * axis
        )
        normal = np.array([-axis[1], axis[0]])
        dx = (0.5 * c.cross_scan_length_m / c.microscope_px_m) * normal
        v0, dv, clamped = clip_scan(
            self.cal.voltage_for(centre), self.cal.delta_voltage_for(dx), self.v_min, self.v_max
        )
        self._cross = (centre, normal)
        tip = np.asarray(det.tip_px, float)
        return ScanPlan(centre, dx, v0, dv, False, False, clamped, det.seq, det.time, tip, "cross-scan")

    def observe_cross(self, needle_v: np.ndarray | None, now: float) -> None:
        """The cross-scan's verdict: the galvo voltages at which its beam met the needle (None: it did not).
        The search then centres on the needle's offset beside the detected tip and starts there."""
        out, self._cross = self._cross, None
        if out is None or needle_v is None or self._line is not None:  # held meanwhile: the line stays
            return
        across_m = float((self.cal.pixel_for(needle_v) - out[0]) @ out[1]) * self.config.microscope_px_m
        if not self.cross.take(across_m, self._locked_m):
            return
        self._base_m = self._offset_m = self._locked_m = across_m
        self._lock_tip = np.asarray(self._last_good.tip_px, float) if self._last_good is not None else None
        self._misses = 0
        self._restart_sweep(self._lock_tip if self._lock_tip is not None else out[0])
        self._changed_at = now
        self._replan("tracking (cross-scan)")

    def _moved(self, tip: np.ndarray, ref: np.ndarray) -> bool:
        """Has the detected tip moved from ``ref`` far enough that the plane's offset means nothing there:
        ``plane_lock_move_px`` across the axis, or ``plane_lock_along_px`` along it."""
        c, d = self.config, np.asarray(tip, float) - np.asarray(ref, float)
        if self._axis is None:
            return float(np.linalg.norm(d)) > c.plane_lock_move_px
        along = float(d @ self._axis)
        across = float(abs(d[0] * self._axis[1] - d[1] * self._axis[0]))
        return across > c.plane_lock_move_px or abs(along) > c.plane_lock_along_px

    def _restart_sweep(self, tip: np.ndarray) -> None:
        """A new sweep on the first ring around the locked offset, from the offset in use."""
        self._ring = self.config.plane_search_steps
        cands = self._candidates()
        self._search_i = cands.index(self._offset_m) if self._offset_m in cands else 0
        self._swept, self._sweep_tip = 1, np.asarray(tip, float)

    def _candidates(self) -> list[float]:
        """The offsets the search visits, nearest the locked one first (ties: nearer the detected tip)."""
        c = self.config
        b = self._base_m
        grid = [
            float(np.clip(b + k * c.plane_step_m, b - c.plane_max_offset_m, b + c.plane_max_offset_m))
            for k in range(-self._ring, self._ring + 1)
        ]
        grid = list(dict.fromkeys(grid))  # the cap may merge grid points
        return sorted(grid, key=lambda o: (round(abs(o - self._locked_m), 12), round(abs(o - b), 12), -o))

    @property
    def plane_offset_m(self) -> float:
        return self._offset_m

    def predicted_tip(self, t_target: float) -> np.ndarray | None:
        """Tip position (px) extrapolated to ``t_target`` by a linear fit over recent detections."""
        return extrapolate(self._history, t_target, self.config.predict_window_s, self.config.max_predict_s)

    def plan(self, now: float, t_target: float | None = None) -> ScanPlan:
        """The scan to use for a B-scan starting at ``now`` (receiver clock) and centred in time on
        ``t_target`` (default ``now``): the tip is predicted to ``t_target`` when tracking."""
        if self._good is None:
            return self._initial
        if self.config.mode == "fixed":
            return self._good
        if (
            self._good.tracking
            and self._last_good is not None
            and now - self._last_good.time > self.config.detection_timeout_s
        ):
            self._good = replace(
                self._good,
                tracking=False,
                stale=True,
                reason=f"held: no detection for {now - self._last_good.time:.2f} s",
            )
        if self._good.tracking and self.config.predict and self._axis is not None:
            tip = self.predicted_tip(now if t_target is None else t_target)
            if tip is not None:
                plan = self._make(
                    tip,
                    self._axis,
                    tracking=True,
                    stale=False,
                    det=self._last_good,
                    centre_is_tip=True,
                    reason="tracking (predicted)",
                )
                return replace(plan, tip_px=tip)
        return self._good


def geometry_for(
    cal: GalvoCalibration | None,
    v0: np.ndarray,
    dv: np.ndarray,
    *,
    n_alines: int,
    n_depth: int,
    aline_spacing_m: float,
    depth_spacing_m: float,
    start_time: float,
    end_time: float,
    tracking: bool,
    stale: bool,
    slice_offset_m: float = 0.0,
) -> ScanGeometry:
    """ScanGeometry of a B-scan acquired with voltages (v0, dv); the image line follows from the
    calibration (X0 = R V0 + T, ΔX = R ΔV).  Without a calibration the image line is unknown and
    ``x0_px`` / ``dx_px`` are zero."""
    v0 = np.asarray(v0, dtype=float)
    dv = np.asarray(dv, dtype=float)
    if cal is None:
        x0, dx = np.zeros(2), np.zeros(2)
    else:
        x0, dx = cal.pixel_for(v0), cal.R @ dv
    return ScanGeometry(
        x0_px=x0,
        dx_px=dx,
        v0=v0.copy(),
        dv=dv.copy(),
        aline_spacing_m=float(aline_spacing_m),
        depth_spacing_m=float(depth_spacing_m),
        n_alines=int(n_alines),
        n_depth=int(n_depth),
        start_time=float(start_time),
        end_time=float(end_time),
        tracking=bool(tracking),
        stale=bool(stale),
        slice_offset_m=float(slice_offset_m),
    )
