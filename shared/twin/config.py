"""Configuration of the digital twin: the rig (robot servo, microscope, galvo, OCT, needle) and the eyes.

Every number the twin uses lives in a dataclass here with a default close to the paper's rig, and can
be overridden from YAML (``shared/twin/config/rig.yaml`` and ``eyes.yaml`` are the shipped defaults).
Values that the steering code must not know (the camera's rotation and offset, the galvo's mapping
into the image) are part of this configuration, which only the twin and evaluation read.

Eyes are selected by name: ``eyes.yaml`` gives each a seed and optional overrides, and every
parameter not given is drawn from that seed, so ``eye1`` is the same eye on every machine.
"""

from __future__ import annotations

import dataclasses
import zlib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import yaml

from shared.kinematics import RobotModel

CONFIG_DIR = Path(__file__).with_name("config")
RIG_YAML = CONFIG_DIR / "rig.yaml"
EYES_YAML = CONFIG_DIR / "eyes.yaml"


@dataclass
class RobotSimConfig:
    latency_s: float = 0.004  # command latency: a velocity command takes effect this long after it is sent
    servo_tau_s: float = 0.010  # first-order servo lag of the joint velocity loop
    encoder_res_m: float = 1.0e-6  # quantization of the linear encoders
    encoder_res_rad: float = 1.0e-5  # quantization of the roll/tilt encoders
    watchdog_s: float = 0.25  # with no command for this long the robot stops
    substep_s: float = 0.001  # physics substep
    history_s: float = 5.0  # how far back truth_at(t) can look (a volume's slices, labelled after it arrives)


@dataclass
class CameraConfig:
    width: int = 640
    height: int = 480
    rate_hz: float = 30.0
    exposure_s: float = 0.008
    pixel_size_m: float = 13.6e-6  # object-space pixel size at magnification 1
    working_distance_m: float = 0.15  # camera centre of projection above the focal plane
    yaw_deg: float = 23.0  # rotation of the image axes relative to the robot's XY axes (unknown to the system)
    tilt_deg: float = 3.0  # optical axis tilt from the robot's Z axis
    tilt_azimuth_deg: float = 55.0  # direction (in robot XY) of the tilt axis
    offset_m: list[float] = field(default_factory=lambda: [3.5e-4, -2.5e-4])  # image centre vs start tip (XY)
    principal_offset_px: list[float] = field(default_factory=lambda: [4.0, -3.0])
    k1: float = -0.03  # radial distortion, radius normalised to ``distortion_radius_px``
    k2: float = 0.0
    distortion_radius_px: float = 400.0
    closed_eye_k1: float = -0.14  # extra distortion of cornea and lens in closed-eye mode
    closed_eye_k2: float = 0.04
    closed_eye_mag: float = 0.85
    closed_eye_pupil_px: float = 225.0
    defocus_px_per_mm: float = 3.0  # blur sigma (px at magnification 1) per mm away from the focal plane
    noise_sigma: float = 3.0  # DN
    vignetting: float = 0.35  # relative fall-off at the image corner
    light_tilt_deg: float = 6.0  # illumination direction from the optical axis (needle shadow offset)
    light_azimuth_deg: float = 110.0
    shadow_strength: float = 0.35
    magnification: float = 1.0
    mirror: bool = False  # image mirrored left-right (a beam-splitter port); unknown to the system
    report_magnification: bool = True  # the driver reports the zoom with each frame (a motorised zoom's encoder)
    mag_range: list[float] = field(default_factory=lambda: [0.6, 2.0])


@dataclass
class GalvoConfig:
    scale_m_per_v: float = 1.0e-3  # beam displacement in the focal plane per volt
    angle_deg: float = -31.0  # galvo axes vs image axes (unknown to the system)
    skew: float = 0.03  # non-orthogonality of the two mirrors
    aspect: float = 1.02  # second mirror's relative gain
    offset_m: list[float] = field(default_factory=lambda: [2.1e-4, -1.4e-4])  # beam at V = 0 vs image centre
    cubic: float = 0.004  # small nonlinearity (fraction of full scale at the voltage limit)
    v_min: list[float] = field(default_factory=lambda: [-5.0, -5.0])
    v_max: list[float] = field(default_factory=lambda: [5.0, 5.0])
    tau_s: float = 1.2e-4  # galvo step response time constant
    flyback_s: float = 5.0e-4  # time between the last A-line of one B-scan and the first of the next


@dataclass
class OCTConfig:
    aline_rate_hz: float = 100_000.0
    n_alines: int = 512
    n_depth: int = 1024
    depth_spacing_m: float = 2.6e-6
    default_scan_length_m: float = 512 * 5.3e-6  # gives 5.3 um between A-lines
    zero_delay_above_focus_m: float = 1.8e-3  # focal plane at row ~692
    falloff_db_per_mm: float = 2.5  # sensitivity roll-off with depth
    focus_db_per_mm2: float = 1.5  # confocal gating around the focal plane
    in_plane_tol_m: float = 25e-6  # tip counts as in the B-scan plane within this distance
    tip_visible_gap_m: float = 25e-6  # ... and when the drawn needle reaches within this of its column
    cscan_spacing_m: float = 13.6e-6
    beam_sigma_m: float = 6e-6  # lateral beam profile


@dataclass
class NeedleConfig:
    tip_radius_m: float = 15e-6  # 30 um tip diameter
    taper: float = 0.08  # radius growth per unit length behind the tip
    max_radius_m: float = 0.45e-3
    length_m: float = 0.025  # pipette length that can appear in the view


@dataclass
class EyeMotionConfig:
    breathing_amp_m: float = 30e-6
    breathing_hz: float = 0.25
    drift_amp_m: float = 120e-6  # lateral; a quarter of it vertically
    drift_hz_max: float = 0.02
    heartbeat_amp_m: float = 0.0  # ocular pulse, along the breathing direction
    heartbeat_hz: float = 1.2


@dataclass
class TwinConfig:
    """The rig: everything about the simulated set-up except the eye.

    ``start_q`` puts the needle tip ``start_height_m`` above the retina, under the image centre; the
    sclera entry point is on the needle axis ``rcm_back_m`` behind the tip at ``start_q``.
    """

    start_q: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0, 0.0])
    start_height_m: float = 1.5e-3
    rcm_back_m: float = 10e-3
    robot: RobotSimConfig = field(default_factory=RobotSimConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    galvo: GalvoConfig = field(default_factory=GalvoConfig)
    oct: OCTConfig = field(default_factory=OCTConfig)
    needle: NeedleConfig = field(default_factory=NeedleConfig)
    eye_motion: EyeMotionConfig = field(default_factory=EyeMotionConfig)

    def robot_model(self) -> RobotModel:
        return RobotModel()

    def start_q_array(self) -> np.ndarray:
        return np.asarray(self.start_q, dtype=float)

    def start_tip(self) -> np.ndarray:
        return self.robot_model().tip(self.start_q_array())

    def p_rcm(self) -> np.ndarray:
        """Sclera entry point (robot frame, m): on the needle axis ``rcm_back_m`` behind the tip at start_q."""
        m = self.robot_model()
        q = self.start_q_array()
        return m.tip(q) - self.rcm_back_m * m.needle_direction(q)


@dataclass
class EyeParams:
    """One eye. Fields left ``None`` in YAML are drawn from ``seed``."""

    name: str = "eye1"
    seed: int = 1
    radius_m: float = 12e-3  # RPE sphere
    thickness_mean_m: float = 200e-6
    thickness_var_m: float = 30e-6
    apex_offset_m: list[float] = field(default_factory=lambda: [0.0, 0.0])  # sphere apex vs start tip (XY)
    puncture_threshold_m: float = 100e-6  # indentation at which the tip enters the retina
    residual_indent_frac: float = 0.25  # indentation left after puncture, as a fraction of the threshold
    indent_sigma_m: float = 180e-6  # width of the dimple
    rpe_indent_ratio: float = 0.5  # how much of the ILM's displacement the RPE follows
    breathing_amp_m: float | None = None  # None: the rig's eye_motion default
    breathing_hz: float | None = None
    drift_amp_m: float | None = None
    base_rgb: list[float] = field(default_factory=lambda: [205.0, 112.0, 66.0])
    vessel_rgb: list[float] = field(default_factory=lambda: [128.0, 34.0, 28.0])
    n_vessel_trunks: int = 7
    disc_dist_m: float = 4.5e-3  # optic disc centre from the apex
    disc_angle_deg: float = 30.0
    disc_radius_m: float = 0.8e-3
    layer_gain_db: float = 0.0  # OCT reflectivity offset of this eye
    rpe_gain_db: float = 0.0


T = TypeVar("T")


def _from_dict(cls: type[T], data: dict[str, Any] | None, where: str) -> T:
    """Build dataclass ``cls`` from ``data``, recursing into nested dataclasses; unknown keys are errors."""
    data = dict(data or {})
    kwargs: dict[str, Any] = {}
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for key, value in data.items():
        if key not in fields:
            raise ValueError(f"{where}: unknown key {key!r} (known: {', '.join(fields)})")
        default = getattr(cls(), key)  # type: ignore[call-arg]
        if dataclasses.is_dataclass(default):
            kwargs[key] = _from_dict(type(default), value, f"{where}.{key}")
        else:
            kwargs[key] = value
    return cls(**kwargs)


def load_twin_config(path: str | Path | None = None, **overrides: Any) -> TwinConfig:
    """The rig configuration from ``path`` (default: the shipped rig.yaml), top-level keys overridable."""
    p = Path(path) if path is not None else RIG_YAML
    data = yaml.safe_load(p.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{p}: expected a mapping")
    data.update(overrides)
    return _from_dict(TwinConfig, data, str(p))


@lru_cache(maxsize=8)
def _eyes_table(path: str) -> dict[str, dict[str, Any]]:
    data = yaml.safe_load(Path(path).read_text()) or {}
    eyes = data.get("eyes", {})
    if not isinstance(eyes, dict):
        raise ValueError(f"{path}: 'eyes' must be a mapping of name -> parameters")
    return eyes


def list_eyes(path: str | Path | None = None) -> list[str]:
    return list(_eyes_table(str(path or EYES_YAML)))


def trial_eyes() -> list[str]:
    return ["eye1", "eye2", "eye3"]


def training_eyes(path: str | Path | None = None) -> list[str]:
    return [n for n in list_eyes(path) if n.startswith("train")]


def random_eye_params(name: str, seed: int) -> EyeParams:
    """Every seed-drawn parameter of an eye (the YAML can override any of them)."""
    rng = np.random.default_rng([7919, int(seed)])
    ang = rng.uniform(0, 2 * np.pi)
    r_off = rng.uniform(0.3e-3, 2.0e-3)
    base = np.array([205.0, 112.0, 66.0]) * rng.uniform(0.85, 1.1, 3)
    vessel = np.array([128.0, 34.0, 28.0]) * rng.uniform(0.8, 1.15, 3)
    return EyeParams(
        name=name,
        seed=int(seed),
        radius_m=float(rng.uniform(11.0e-3, 13.0e-3)),
        thickness_mean_m=float(rng.uniform(180e-6, 225e-6)),
        thickness_var_m=float(rng.uniform(15e-6, 40e-6)),
        apex_offset_m=[float(r_off * np.cos(ang)), float(r_off * np.sin(ang))],
        puncture_threshold_m=float(rng.uniform(70e-6, 130e-6)),
        residual_indent_frac=float(rng.uniform(0.15, 0.35)),
        indent_sigma_m=float(rng.uniform(140e-6, 240e-6)),
        rpe_indent_ratio=float(rng.uniform(0.35, 0.6)),
        base_rgb=[float(v) for v in np.clip(base, 0, 255)],
        vessel_rgb=[float(v) for v in np.clip(vessel, 0, 255)],
        n_vessel_trunks=int(rng.integers(5, 9)),
        disc_dist_m=float(rng.uniform(3.5e-3, 7.5e-3)),
        disc_angle_deg=float(rng.uniform(0, 360)),
        disc_radius_m=float(rng.uniform(0.6e-3, 0.95e-3)),
        layer_gain_db=float(rng.uniform(-2.0, 2.0)),
        rpe_gain_db=float(rng.uniform(-2.0, 2.0)),
    )


def load_eye_params(name: str, path: str | Path | None = None) -> EyeParams:
    """The named eye from eyes.yaml; ``seed:<int>`` gives an unnamed random eye (for augmentation)."""
    if name.startswith("seed:"):
        return random_eye_params(name, int(name.split(":", 1)[1]))
    table = _eyes_table(str(path or EYES_YAML))
    if name not in table:
        raise KeyError(f"no eye named {name!r} (known: {', '.join(table)}; or 'seed:<int>')")
    entry = dict(table[name] or {})
    seed = int(entry.pop("seed", zlib.crc32(name.encode()) % 100000))
    params = random_eye_params(name, seed)
    known = {f.name for f in dataclasses.fields(EyeParams)}
    for k, v in entry.items():
        if k not in known:
            raise ValueError(f"eyes.yaml: eye {name!r} has unknown key {k!r}")
        setattr(params, k, v)
    return params
