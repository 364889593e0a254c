"""``eyesurg gallery``: PNGs of representative twin images, for a person to look at.

Microscope frames (start pose, near the retina, indenting, other eyes, higher magnification,
closed-eye optics, laser viewing card with the aiming spot), B-scans (tool aligned, misaligned,
during indentation, after puncture, with ground-truth overlay) and a C-scan slice plus its en-face
projection.  Everything goes through the simulated drivers on a simulated clock.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import cast

import cv2
import numpy as np

from shared.clock import SimClock
from shared.devices import ScanCommand
from shared.twin.drivers import SimCamera, SimOCTScanner, SimRobot, acquire_volume
from shared.twin.rig import Rig
from shared.twin.tool import ToolTruth
from shared.twin.truth import bscan_label, microscope_label


def _q_at(rig: Rig, height_m: float, t: float = 0.0, dx: float = 0.0, dy: float = 0.0) -> np.ndarray:
    q = rig.cfg.start_q_array().copy()
    q[0] += dx
    q[1] += dy
    for _ in range(4):
        pen, _, _ = rig.eye.tip_depth(rig.model.tip(q), t)
        q[2] += pen + height_m
    return q


def _aligned(rig: Rig, truth, half_px: float = 100.0, lateral_m: float = 0.0, angle_deg: float = 0.0):
    pose = rig.camera_pose()
    X0 = pose.project(truth.tip_array)
    Xb = pose.project(truth.tip_array - 3e-4 * truth.direction_array)
    a = (Xb - X0) / np.linalg.norm(Xb - X0)
    side = np.array([-a[1], a[0]])
    c, s = np.cos(np.deg2rad(angle_deg)), np.sin(np.deg2rad(angle_deg))
    d = np.array([c * a[0] - s * a[1], s * a[0] + c * a[1]])
    px = rig.cfg.camera.pixel_size_m / pose.mag
    R, T = rig.galvo_RT()
    return np.linalg.solve(R, X0 + side * lateral_m / px - T), np.linalg.solve(R, d * half_px)


def _save_rgb(path: Path, img: np.ndarray) -> None:
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))


def _overlay_bscan(img: np.ndarray, lab) -> np.ndarray:
    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    for c in range(0, img.shape[1], 3):
        for r, col in ((lab.ilm_row[c], (0, 0, 255)), (lab.rpe_row[c], (255, 120, 0))):
            if np.isfinite(r):
                out[int(round(r)), c] = col
    if lab.visible:
        t = tuple(int(round(v)) for v in lab.tip_px)
        cv2.circle(out, t, 7, (0, 255, 0), 1)
        if np.all(np.isfinite(lab.base_px)):
            cv2.circle(out, tuple(int(round(v)) for v in lab.base_px), 7, (255, 0, 255), 1)
    return out


class _Gallery:
    """The simulated rig on a simulated clock, and the PNGs written so far."""

    def __init__(self, out: Path, eye: str, seed: int) -> None:
        self.out = out
        self.seed = seed
        self.written: list[Path] = []
        self.clk = SimClock(0.0)
        self.rig = Rig(eye=eye)
        self.robot = SimRobot(clock=self.clk, rig=self.rig)
        self.cam = SimCamera(clock=self.clk, rig=self.rig, seed=seed, truth=self.robot.truth_at)
        self.sc = SimOCTScanner(clock=self.clk, rig=self.rig, seed=seed, truth=self.robot.truth_at)

    def frame(self, name: str, label: bool = False) -> None:
        f = self.cam.read()
        img = f.image
        if label:
            img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
            lab = microscope_label(self.rig, cast(ToolTruth, self.cam.last_truth))  # set by read()
            cv2.circle(img, tuple(int(round(v)) for v in lab.tip_px), 6, (0, 255, 0), 1)
            cv2.circle(img, tuple(int(round(v)) for v in lab.base_px), 6, (255, 0, 255), 1)
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        p = self.out / f"{name}.png"
        _save_rgb(p, img)
        self.written.append(p)

    def bscan(self, name: str, lateral_m: float = 0.0, angle_deg: float = 0.0) -> None:
        rig, sc = self.rig, self.sc
        tr = self.robot.truth_at(self.clk.now())
        v0, dv = _aligned(rig, tr, lateral_m=lateral_m, angle_deg=angle_deg)
        sc.set_scan(ScanCommand(v0=v0, dv=dv))
        sc.acquire()
        b = sc.acquire()
        p = self.out / f"{name}.png"
        cv2.imwrite(str(p), b.image)
        lab = bscan_label(
            rig,
            cast(ToolTruth, sc.last_truth),
            b.v0,
            b.dv,
            b.image.shape[1],
            0.5 * (b.start_time + b.end_time),
            geometry=sc.last_geometry,
        )  # acquire() set both
        q = self.out / f"{name}_labels.png"
        cv2.imwrite(str(q), _overlay_bscan(b.image, lab))
        self.written.extend([p, q])

    def approach(self) -> None:
        """The start pose, 300 and 20 µm above the retina, then indenting just short of puncture."""
        rig, robot, clk = self.rig, self.robot, self.clk
        self.frame("microscope_start")
        self.frame("microscope_start_labels", label=True)
        robot.reset(_q_at(rig, 0.3e-3, clk.now()))
        self.frame("microscope_300um")
        self.bscan("bscan_aligned_300um")
        self.bscan("bscan_misaligned_lateral150um", lateral_m=150e-6)
        self.bscan("bscan_misaligned_angle35deg", angle_deg=35.0)
        robot.reset(_q_at(rig, 0.02e-3, clk.now()))
        self.frame("microscope_20um")
        self.bscan("bscan_aligned_20um")
        thr = rig.eye.params.puncture_threshold_m
        robot.reset(_q_at(rig, -0.8 * thr, clk.now()))
        self.frame("microscope_indenting")
        self.bscan("bscan_indenting")

    def puncture(self) -> None:
        """Through the ILM along the needle, then inserted half way to the RPE."""
        rig, robot, clk = self.rig, self.robot, self.clk
        q = robot.sim.q.copy()
        robot.enable()
        d = rig.model.needle_direction(q)
        while not robot.truth_at(clk.now()).punctured:
            robot.servo_jv(rig.model.joint_velocities(0.2e-3 * d, np.zeros(3), robot.measured_js().position))
            clk.advance(0.005)
        tr = robot.truth_at(clk.now())
        while tr.depth_in_tissue < 0.5 * tr.retina_thickness:
            robot.servo_jv(rig.model.joint_velocities(0.1e-3 * d, np.zeros(3), robot.measured_js().position))
            clk.advance(0.005)
            tr = robot.truth_at(clk.now())
        robot.hold()
        clk.advance(0.05)
        self.frame("microscope_punctured")
        self.bscan("bscan_punctured")

    def cscan(self) -> None:
        """A C-scan around the tip: one slice and the en-face projection."""
        rig = self.rig
        v0, dv = _aligned(rig, self.robot.truth_at(self.clk.now()))
        vol = acquire_volume(self.sc, v0, dv, 41, rig.cfg.oct.cscan_spacing_m)
        p = self.out / "cscan_slice.png"
        cv2.imwrite(str(p), vol[28].image)
        self.written.append(p)
        stack = np.stack([b.image for b in vol]).astype(np.float32)  # (slices, depth, alines)
        enface = stack[:, 500:900, :].mean(axis=1)
        enface = cv2.resize(enface, (512, int(round(41 * 13.6 / 5.3))), interpolation=cv2.INTER_LINEAR)
        enface = cv2.normalize(enface, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        p = self.out / "cscan_enface.png"
        cv2.imwrite(str(p), enface)
        self.written.append(p)

    def optics(self) -> None:
        """Magnification, microscope offset, closed eye, and the laser viewing card."""
        cam, sc = self.cam, self.sc
        self.robot.reset(_q_at(self.rig, 0.3e-3, self.clk.now()))
        cam.set_magnification(1.6)
        self.frame("microscope_mag1.6")
        cam.set_magnification(1.0)
        cam.set_microscope_offset(1.0e-3, 0.5e-3)
        self.frame("microscope_moved")
        cam.set_microscope_offset(0.0, 0.0)
        cam.set_closed_eye(True)
        self.frame("microscope_closed_eye")
        cam.set_closed_eye(False)
        sc.set_viewing_card(True)
        sc.point_beam(np.array([1.0, -0.5]))
        self.frame("viewing_card_spot")
        sc.set_scan(ScanCommand(v0=np.array([0.0, 0.0]), dv=np.array([1.3, 0.4])))
        self.frame("viewing_card_scanline")
        b = sc.acquire()
        p = self.out / "bscan_viewing_card.png"
        cv2.imwrite(str(p), b.image)
        self.written.append(p)
        sc.set_viewing_card(False)

    def other_eyes(self) -> None:
        clk = self.clk
        for other in ("eye2", "eye3"):
            r2 = Rig(eye=other)
            rob2 = SimRobot(clock=clk, rig=r2, q0=_q_at(r2, 0.2e-3, clk.now()))
            cam2 = SimCamera(clock=clk, rig=r2, seed=self.seed, truth=rob2.truth_at)
            p = self.out / f"microscope_{other}.png"
            _save_rgb(p, cam2.read().image)
            self.written.append(p)


def write_gallery(out: Path, eye: str = "eye1", seed: int = 0) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    g = _Gallery(out, eye, seed)
    g.approach()
    g.puncture()
    g.cscan()
    g.robot.disable()
    g.optics()
    g.other_eyes()
    return g.written


def main_gallery(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="eyesurg gallery", description="write representative twin images as PNGs")
    ap.add_argument("--out", type=Path, default=Path("out/gallery"))
    ap.add_argument("--eye", default="eye1")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    paths = write_gallery(args.out, args.eye, args.seed)
    for p in paths:
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main_gallery())
