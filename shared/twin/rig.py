"""``Rig``: the simulated world one camera and one OCT scanner share (eye, optics state, galvo state).

In one process the camera and the scanner are built on the same ``Rig`` so the camera sees the
laser viewing card and the aiming beam the scanner points; each can also be built alone (it then
makes its own ``Rig``).  Run-time changes (magnification, microscope position, closed-eye optics)
are sim-only controls on this object, reached through the camera driver.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shared.twin.config import EyeParams, TwinConfig, load_eye_params, load_twin_config
from shared.twin.eye import EyeGeometry, EyeTextures, eye_textures
from shared.twin.optics import CameraPose, Galvo, camera_rotation
from shared.twin.tool import Needle, ToolTruth


class Rig:
    def __init__(self, config: TwinConfig | str | Path | None = None, eye: str | EyeParams = "eye1") -> None:
        if config is None or isinstance(config, (str, Path)):
            config = load_twin_config(config)
        self.cfg: TwinConfig = config
        self.eye_params: EyeParams = load_eye_params(eye) if isinstance(eye, str) else eye
        self.eye = EyeGeometry(self.eye_params, self.cfg)
        self.galvo = Galvo.from_config(self.cfg)
        self.needle = Needle(self.cfg.needle)
        self.model = self.cfg.robot_model()
        c = self.cfg.camera
        self.magnification: float = float(c.magnification)
        self.microscope_offset = np.zeros(2)
        self.closed_eye = False
        self.yaw_deg: float = float(c.yaw_deg)
        self.viewing_card = False
        self.beam_parked: np.ndarray | None = None  # V, when point_beam parked the beam
        self.scan_line: tuple[np.ndarray, np.ndarray] | None = None  # (v0, dv) being scanned
        tip0 = self.cfg.start_tip()
        z_focus = tip0[2] - self.cfg.start_height_m
        self._F0 = np.array([tip0[0] + c.offset_m[0], tip0[1] + c.offset_m[1], z_focus])
        self._textures: EyeTextures | None = None

    # ---- state ----
    def set_magnification(self, m: float) -> None:
        lo, hi = self.cfg.camera.mag_range
        if not lo <= m <= hi:
            raise ValueError(f"magnification {m} outside [{lo}, {hi}]")
        self.magnification = float(m)

    def set_microscope_offset(self, dx: float, dy: float) -> None:
        """Move the microscope head (camera and OCT together) by (dx, dy) m in the robot's XY plane."""
        self.microscope_offset = np.array([float(dx), float(dy)])

    def set_closed_eye(self, on: bool) -> None:
        self.closed_eye = bool(on)

    @property
    def textures(self) -> EyeTextures:
        if self._textures is None:
            self._textures = eye_textures(self.eye_params)
        return self._textures

    def camera_pose(self) -> CameraPose:
        c = self.cfg.camera
        mag = self.magnification * (c.closed_eye_mag if self.closed_eye else 1.0)
        F = self._F0 + np.array([self.microscope_offset[0], self.microscope_offset[1], 0.0])
        pp = np.array([c.width / 2.0 - 0.5 + c.principal_offset_px[0], c.height / 2.0 - 0.5 + c.principal_offset_px[1]])
        k1 = c.k1 + (c.closed_eye_k1 if self.closed_eye else 0.0)
        k2 = c.k2 + (c.closed_eye_k2 if self.closed_eye else 0.0)
        f_px = c.working_distance_m * mag / c.pixel_size_m
        return CameraPose(
            F=F,
            Rwc=camera_rotation(self.cfg, self.yaw_deg),
            f_px=f_px,
            pp=pp,
            k1=k1,
            k2=k2,
            dist_r=c.distortion_radius_px,
            wd=c.working_distance_m,
            mag=mag,
        )

    def galvo_RT(self) -> tuple[np.ndarray, np.ndarray]:
        """The true linear galvo-to-image mapping ``X = R V + T`` (px) at the current magnification."""
        pose = self.camera_pose()
        k = pose.f_px / pose.wd
        return k * self.galvo.G, k * self.galvo.g0 + pose.pp

    def static_truth(self, q: np.ndarray | None = None, t: float = 0.0) -> ToolTruth:
        """Tool state with the robot still at ``q`` (default start_q), tissue state computed quasi-statically."""
        from shared.twin.robot_sim import tool_truth_static

        return tool_truth_static(self, self.cfg.start_q_array() if q is None else np.asarray(q, float), t)
