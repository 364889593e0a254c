"""Settings of the OCT service.

Environment examples: ``EYESURG_SCANNER__TYPE=mylab_oct``, ``EYESURG_CALIBRATION__PATH=/var/lib/eyesurg/galvo.json``,
``EYESURG_PLANNER__CENTER_OFFSET=0.3``.
"""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field, ValidationInfo, field_validator

from services.oct.calibration import FitLimits
from services.oct.scan_planner import DEFAULT_SCAN_LENGTH_M, MICROSCOPE_PX_M, PlannerConfig
from shared.settings import STRICT, DeviceSettings, ServiceSettings
from shared.trust import MIN_CONFIDENCE

REPO_ROOT = Path(__file__).resolve().parents[2]


class ScannerSettings(DeviceSettings):
    n_alines: int = Field(512, ge=16, le=8192)
    bscan_preview_hz: float = Field(12.0, gt=0, le=60)
    jpeg_quality: int = Field(75, ge=10, le=100)
    fixed_scan_dv: tuple[float, float] = (1.4, 0.0)  # V, the scan used while there is no calibration


class CalibrationSettings(BaseModel):
    model_config = STRICT
    path: str = ""  # default: calibration/galvo_<rig>.json under the repository
    camera: DeviceSettings = Field(default_factory=DeviceSettings)  # the camera that sees the aiming beam
    max_age_s: float = Field(7 * 24 * 3600.0, gt=0)
    publish_period_s: float = Field(1.0, gt=0, le=60)
    # "sim": calibrate at start when the scanner is the twin's and no usable calibration exists.
    auto_calibrate: Literal["never", "sim"] = "sim"
    grid_v_min: tuple[float, float] = (-2.0, -2.0)
    grid_v_max: tuple[float, float] = (2.0, 2.0)
    grid_n: int = Field(5, ge=3, le=25)
    settle_frames: int = Field(1, ge=0, le=30)  # frames discarded after moving the beam
    frames_per_point: int = Field(2, ge=1, le=30)  # frames averaged per grid point
    max_condition: float = Field(1e3, gt=1)
    max_rms_px: float = Field(1.5, gt=0)
    max_point_px: float = Field(4.0, gt=0)
    # Spots farther than this from the image centre are left out of the fit (the lens distortion grows with
    # the radius squared: at a high zoom the grid reaches the image corners), as long as 6 points remain.
    max_spot_radius_px: float = Field(240.0, gt=0)

    @field_validator("grid_v_max")
    @classmethod
    def _grid_span(cls, v: tuple[float, float], info: ValidationInfo) -> tuple[float, float]:
        lo = info.data.get("grid_v_min")
        if lo is not None and not all(b > a for a, b in zip(lo, v)):
            raise ValueError(f"grid_v_max {list(v)} must exceed grid_v_min {list(lo)} on both axes")
        return v

    def file_for(self, rig: str) -> Path:
        return Path(self.path) if self.path else REPO_ROOT / "calibration" / f"galvo_{rig}.json"

    def limits(self) -> FitLimits:
        return FitLimits(max_condition=self.max_condition, max_rms_px=self.max_rms_px, max_point_px=self.max_point_px)


class PlannerSettings(BaseModel):
    model_config = STRICT
    mode: Literal["track", "fixed"] = "track"
    scan_length_m: float = Field(DEFAULT_SCAN_LENGTH_M, gt=0, le=0.02)
    microscope_px_m: float = Field(MICROSCOPE_PX_M, gt=0)
    center_offset: float = Field(0.0, ge=-0.5, le=0.5)
    angle_tau_s: float = Field(0.08, ge=0, le=5)
    min_confidence: float = Field(MIN_CONFIDENCE, ge=0, le=1)
    detection_timeout_s: float = Field(0.3, gt=0, le=10)
    fixed_center_px: tuple[float, float] | None = None
    fixed_angle_rad: float = 0.0
    predict: bool = True
    predict_window_s: float = Field(0.25, gt=0, le=2)
    max_predict_s: float = Field(0.15, ge=0, le=1)
    plane_search: bool = True  # step the line sideways when B-scans stop showing the tip
    plane_step_m: float = Field(12e-6, gt=0, le=1e-4)
    plane_search_steps: int = Field(2, ge=0, le=8)
    plane_search_max_steps: int = Field(8, ge=0, le=16)  # widened after each fruitless sweep, up to this
    plane_max_offset_m: float = Field(96e-6, ge=0, le=5e-4)
    plane_min_confidence: float = Field(MIN_CONFIDENCE, ge=0, le=1)
    plane_max_behind_m: float = Field(26e-6, gt=0, le=1e-3)  # a tip further behind than this is no hit
    plane_misses_to_step: int = Field(2, ge=1, le=20)
    plane_lock_move_px: float = Field(10.0, gt=0, le=640)  # a move across the needle's axis that drops the lock
    plane_lock_along_px: float = Field(40.0, gt=0, le=640)  # ... and one along it
    cross_scan: bool = True  # a B-scan across the needle's axis when the plane search keeps missing
    cross_scan_after_misses: int = Field(6, ge=1, le=100)
    cross_scan_length_m: float = Field(0.8e-3, gt=0, le=5e-3)
    cross_scan_behind_m: float = Field(0.1e-3, ge=0, le=3e-3)
    cross_scan_max_offset_m: float = Field(0.3e-3, ge=0, le=2.5e-3)
    cross_refine: bool = True  # once the needle stands still, a cross-scan moves a locked plane onto it
    cross_refine_still_px: float = Field(1.5, gt=0, le=50)
    cross_refine_still_s: float = Field(0.3, gt=0, le=5)
    cross_refine_max_m: float = Field(24e-6, ge=0, le=2e-4)
    cross_refine_again_px: float = Field(4.0, gt=0, le=100)
    cross_refine_again_m: float = Field(0.1e-3, gt=0, le=5e-3)
    # Parallax correction: the microscope camera's centre of projection above the focal plane (about the
    # objective's working distance; 0.15 m is the twin's) and its principal point (None: the image centre).
    # Off (None) by default: with 0.15 m on the twin, the live closed-loop benchmark trial (eye1, seed 0)
    # loses the needle in the B-scan for seconds at its start (not understood); with it off the trial succeeds.
    camera_distance_m: float | None = Field(None, gt=0.01, le=2.0)
    camera_principal_px: tuple[float, float] | None = None

    image_size_px: tuple[int, int] = (640, 480)  # the microscope camera's image: the scan starts at its centre

    def config(self) -> PlannerConfig:
        """The planner's configuration: every field of ``PlannerConfig`` that these settings name."""
        mine = type(self).model_fields
        kw = {f.name: getattr(self, f.name) for f in fields(PlannerConfig) if f.name in mine}
        return PlannerConfig(**kw, default_center_px=(self.image_size_px[0] / 2.0, self.image_size_px[1] / 2.0))


class VolumeSettings(BaseModel):
    model_config = STRICT
    interleave: int = Field(1, ge=0, le=16)  # tracking B-scans between two volume slices
    max_queued: int = Field(4, ge=1, le=64)


class OctSettings(ServiceSettings):
    scanner: ScannerSettings = Field(default_factory=ScannerSettings)
    calibration: CalibrationSettings = Field(default_factory=CalibrationSettings)
    planner: PlannerSettings = Field(default_factory=PlannerSettings)
    volume: VolumeSettings = Field(default_factory=VolumeSettings)

    @field_validator("scanner")
    @classmethod
    def _dv(cls, v: ScannerSettings) -> ScannerSettings:
        if not any(abs(x) > 0 for x in v.fixed_scan_dv):
            raise ValueError("scanner.fixed_scan_dv must not be zero")
        return v
