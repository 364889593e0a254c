"""Ground truth, for the simulated backends and for evaluation only (nothing that steers may import it).

Label conventions (also those of the datasets):

* microscope: ``tip_px = [u, v]`` (column, row) of the true tip's projection, through the same camera
  model that draws the needle; ``base_px = tip_px + 50 px`` (``shared.keypoints``) along the projected shaft towards the
  handle; ``visible`` when the tip projects inside the image (and inside the pupil in closed-eye mode).
* B-scan: ``tip_px = [col, row]`` of the tip in the scan geometry (column from the scan parameter
  ``t = -1 + (2 col + 1)/n``, row = depth below the zero-delay plane / depth spacing); ``base_px =
  tip_px + 100 px`` along the needle's image line towards the handle, in pixel units (pixels are
  anisotropic); ``visible`` when the tip is within ``in_plane_tol_m`` of the scan plane, inside
  the image, and the needle as drawn reaches within ``tip_visible_gap_m`` of the tip's column
  (``tip_gap_m``): a plane that grazes the tapered tip shows a needle ending short of it, and nobody,
  annotator or network, can place the tip there; ``needle_alines`` counts the A-lines that hit the
  needle at all.  ``ilm_row`` /
  ``rpe_row`` per A-line are the true (indented) ILM and RPE-top rows, including under the
  needle's shadow (``shadow`` marks those A-lines); NaN where the layer is outside the image or
  there is no retina (viewing card).
* galvo: ``X = R V + T`` with the true linear ``R``, ``T`` at the current magnification (the
  residual is the galvo's cubic term and the lens distortion, a few px at the field edge).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from shared.devices import RawBScan
from shared.keypoints import BSCAN_BASE_PX, MICRO_BASE_PX
from shared.twin.bscan import BScanGeometry, bscan_geometry
from shared.twin.rig import Rig
from shared.twin.tool import ToolTruth


@dataclass
class MicroscopeLabel:
    tip_px: np.ndarray  # (2,) [u, v]
    base_px: np.ndarray  # (2,)
    visible: bool


@dataclass
class BScanLabel:
    tip_px: np.ndarray  # (2,) [col, row]
    base_px: np.ndarray  # (2,)
    visible: bool
    plane_distance_m: float  # tip distance from the scan plane
    ilm_row: np.ndarray  # (n,) float32
    rpe_row: np.ndarray  # (n,) float32
    shadow: np.ndarray  # (n,) bool, A-lines under the needle
    needle_alines: int = 0  # A-lines whose beam hits the needle (0: the scan misses the tool)
    tip_gap_m: float = float("inf")  # lateral distance from the tip's column to the nearest needle A-line


def microscope_label(rig: Rig, truth: ToolTruth) -> MicroscopeLabel:
    pose = rig.camera_pose()
    tip = truth.tip_array
    uv = pose.project(tip)
    uvb = pose.project(tip - 1e-4 * truth.direction_array)
    d = uvb - uv
    nd = float(np.linalg.norm(d))
    base = uv + MICRO_BASE_PX * d / nd if nd > 1e-9 else np.full(2, np.nan)
    c = rig.cfg.camera
    vis = bool(0.0 <= uv[0] <= c.width - 1 and 0.0 <= uv[1] <= c.height - 1)
    if rig.closed_eye:
        vis &= bool(np.hypot(uv[0] - c.width / 2, uv[1] - c.height / 2) < c.closed_eye_pupil_px)
    return MicroscopeLabel(tip_px=uv.astype(np.float64), base_px=base, visible=vis)


def scan_coordinates(rig: Rig, v0: np.ndarray, dv: np.ndarray, n: int, P: np.ndarray) -> tuple[float, float, float]:
    """(col, row, distance from the scan plane in m) of robot-frame point ``P`` in the B-scan ``(v0, dv, n)``."""
    pose = rig.camera_pose()
    o = rig.cfg.oct
    rel = np.asarray(P, float) - pose.F
    ab_p = np.array([rel @ pose.Rwc[:, 0], rel @ pose.Rwc[:, 1]])
    row = (rel @ pose.Rwc[:, 2] + o.zero_delay_above_focus_m) / o.depth_spacing_m
    v0 = np.asarray(v0, float)
    dv = np.asarray(dv, float)
    g = rig.galvo
    a0 = g.G @ v0 + g.g0
    a1 = g.G @ dv
    if float(a1 @ a1) < 1e-18:  # parked beam
        return float("nan"), float(row), float(np.linalg.norm(ab_p - g.beam(v0)))
    t = float((ab_p - a0) @ a1 / (a1 @ a1))
    for _ in range(4):  # Newton on the nonlinear galvo
        h = 1e-4
        p = g.beam(v0 + t * dv)
        dp = (g.beam(v0 + (t + h) * dv) - g.beam(v0 + (t - h) * dv)) / (2 * h)
        t += float((ab_p - p) @ dp / (dp @ dp))
    p = g.beam(v0 + t * dv)
    col = (t + 1.0) * n / 2.0 - 0.5
    return float(col), float(row), float(np.linalg.norm(ab_p - p))


def bscan_label(
    rig: Rig,
    truth: ToolTruth,
    v0: np.ndarray,
    dv: np.ndarray,
    n: int = 512,
    t: float | None = None,
    geometry: BScanGeometry | None = None,
) -> BScanLabel:
    o = rig.cfg.oct
    tip = truth.tip_array
    col, row, dist = scan_coordinates(rig, v0, dv, n, tip)
    cb, rb, _ = scan_coordinates(rig, v0, dv, n, tip - 3e-4 * truth.direction_array)
    d = np.array([cb - col, rb - row])
    nd = float(np.linalg.norm(d)) if np.all(np.isfinite(d)) else 0.0
    tip_px = np.array([col, row])
    base_px = tip_px + BSCAN_BASE_PX * d / nd if nd > 1e-6 else np.full(2, np.nan)
    geo = geometry or bscan_geometry(rig, v0, dv, n, truth.time if t is None else t, truth, with_vessels=False)
    hits = np.flatnonzero(np.isfinite(geo.needle_row))
    gap = float("inf")
    if hits.size and np.isfinite(col) and n > 1:
        spacing = float(np.linalg.norm(geo.origins[-1] - geo.origins[0])) / (n - 1)
        gap = float(np.min(np.abs(hits - col))) * spacing
    vis = bool(
        dist <= o.in_plane_tol_m
        and np.isfinite(col)
        and -0.5 <= col <= n - 0.5
        and 0 <= row <= o.n_depth - 1
        and gap <= o.tip_visible_gap_m
    )
    ilm = geo.ilm_row.astype(np.float32).copy()
    rpe = geo.rpe_row.astype(np.float32).copy()
    shadow = np.isfinite(geo.needle_row) & (geo.needle_row < geo.rpe_row)
    if geo.card:
        ilm[:] = np.nan
        rpe[:] = np.nan
    for r in (ilm, rpe):
        r[(r < 0) | (r > o.n_depth - 1)] = np.nan
    return BScanLabel(
        tip_px=tip_px,
        base_px=base_px,
        visible=vis,
        plane_distance_m=dist,
        ilm_row=ilm,
        rpe_row=rpe,
        shadow=shadow,
        needle_alines=int(hits.size),
        tip_gap_m=gap,
    )


def galvo_RT(rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    return rig.galvo_RT()


class GroundTruth:
    """Evaluation's view of the twin: true tool state, labels for any frame or B-scan, true calibration."""

    def __init__(self, rig: Rig, truth: Callable[[float], ToolTruth]) -> None:
        self.rig = rig
        self.truth = truth

    def tool(self, t: float) -> ToolTruth:
        return self.truth(t)

    def microscope(self, t: float) -> MicroscopeLabel:
        return microscope_label(self.rig, self.truth(t))

    def bscan(self, raw: RawBScan) -> BScanLabel:
        """Labels of a B-scan from its own geometry (without the galvo's settling transient)."""
        t = 0.5 * (raw.start_time + raw.end_time)
        return bscan_label(self.rig, self.truth(t), raw.v0, raw.dv, raw.image.shape[1], t)

    def galvo(self) -> tuple[np.ndarray, np.ndarray]:
        return self.rig.galvo_RT()

    def ilm_z(self, xy: np.ndarray, t: float) -> float:
        """Robot-frame height of the undeformed ILM under robot-frame ``xy`` at time t."""
        o = self.rig.eye.origin(t)
        return float(o[2] + self.rig.eye.ilm_height(xy[0] - o[0], xy[1] - o[1]))

    def rpe_z(self, xy: np.ndarray, t: float) -> float:
        o = self.rig.eye.origin(t)
        return float(o[2] + self.rig.eye.rpe_height(xy[0] - o[0], xy[1] - o[1]))
