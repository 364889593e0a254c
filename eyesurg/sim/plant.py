"""A minimal kinematic plant and synthetic sensors for the robot logic's tests and benchmarks.

Not the twin (``shared.twin`` simulates the eye, the optics and the devices); this is the smallest
world in which the controllers can be exercised closed-loop and deterministically: joint
positions integrated from commanded joint velocities with a command delay and measurement noise,
a camera that maps the tip's XY position to pixels through an unknown similarity plus mild
distortion (with magnification and offset that can change), and a B-scan "perception" over a
tilted planar retina.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from services.robot.logic.kinematics import Kinematics
from services.robot.logic.types import BScanGeometry, BScanPerception, MicroscopeDetection, RobotState


class KinematicPlant:
    """``q`` integrated from commanded ``qdot``, applied ``delay_steps`` cycles late."""

    def __init__(
        self,
        q0: np.ndarray,
        dt: float,
        delay_steps: int = 1,
        kinematics: Kinematics | None = None,
        q_noise: tuple[float, float] = (0.5e-6, 5e-6),
        actuation_noise: float = 0.0,
        seed: int = 0,
    ) -> None:
        self.kin = kinematics or Kinematics()
        self.q = np.asarray(q0, dtype=float).copy()
        self.dt = dt
        self.t = 0.0
        self._queue: deque[np.ndarray] = deque(np.zeros(5) for _ in range(delay_steps))
        self._sigma = np.array([q_noise[0]] * 3 + [q_noise[1]] * 2)
        self._act = actuation_noise
        self._rng = np.random.default_rng(seed)
        self.qdot_applied = np.zeros(5)

    def measure(self) -> RobotState:
        noise = self._rng.normal(0.0, 1.0, 5) * self._sigma
        return RobotState(self.t, self.q + noise, self.qdot_applied.copy())

    def apply(self, qdot: np.ndarray) -> None:
        """Queue ``qdot`` and advance one step with the command that is due now."""
        self._queue.append(np.asarray(qdot, dtype=float).copy())
        due = self._queue.popleft()
        if self._act > 0:
            due = due * (1.0 + self._act * self._rng.normal(0.0, 1.0, 5))
        self.qdot_applied = due
        self.q = self.q + self.dt * due
        self.t += self.dt

    @property
    def tip(self) -> np.ndarray:
        return self.kin.tip(self.q)


@dataclass
class SyntheticCamera:
    """Tip XY (m) -> pixel (u, v): rotation, scale, offset, mild radial distortion, tilt coupling."""

    scale_px_per_m: float = 1.0 / 13.6e-6
    rotation_rad: float = 0.4
    offset_px: np.ndarray = field(default_factory=lambda: np.array([320.0, 240.0]))
    centre_m: np.ndarray = field(default_factory=lambda: np.zeros(2))
    distortion_per_m2: float = 2e3  # radial term k * r^2 (r in m): ~0.2 % at 1 mm
    z_coupling: np.ndarray = field(default_factory=lambda: np.array([0.05, -0.03]))  # optical axis tilt
    flip: bool = False
    size: tuple[int, int] = (640, 480)

    def project(self, p: np.ndarray) -> np.ndarray:
        xy = np.asarray(p[:2], float) - self.centre_m + self.z_coupling * float(p[2])
        r2 = float(xy @ xy)
        xy = xy * (1.0 + self.distortion_per_m2 * r2)
        c, s = np.cos(self.rotation_rad), np.sin(self.rotation_rad)
        R = np.array([[c, -s], [s, c]])
        if self.flip:
            R = R @ np.diag([1.0, -1.0])
        return self.offset_px + self.scale_px_per_m * (R @ xy)

    def jacobian(self, p: np.ndarray, h: float = 1e-7) -> np.ndarray:
        J = np.zeros((2, 2))
        for j in range(2):
            e = np.zeros(3)
            e[j] = h
            J[:, j] = (self.project(p + e) - self.project(p - e)) / (2 * h)
        return J

    def detect(
        self,
        p_tip: np.ndarray,
        received_t: float,
        noise_px: float = 0.0,
        rng: np.random.Generator | None = None,
        confidence: float = 0.95,
        magnification: float = 0.0,
    ) -> MicroscopeDetection:
        px = self.project(p_tip)
        if noise_px > 0 and rng is not None:
            px = px + rng.normal(0.0, noise_px, 2)
        base = px + np.array([-50.0, 0.0])
        return MicroscopeDetection(
            received_t,
            (float(px[0]), float(px[1])),
            (float(base[0]), float(base[1])),
            confidence,
            0.0,
            self.size,
            magnification,
        )


@dataclass
class PlanarRetina:
    """A tilted planar retina: ILM at ``z_ilm(x, y)``, RPE ``thickness_m`` below, seen along -Z."""

    z_ilm0: float = -0.0325
    slope: np.ndarray = field(default_factory=lambda: np.array([0.02, -0.01]))
    thickness_m: float = 200e-6
    geometry: BScanGeometry = field(default_factory=lambda: BScanGeometry(5.3e-6, 2.6e-6, 512, 1024))
    z_top: float = -0.0300  # depth row 0

    def z_ilm(self, xy: np.ndarray) -> float:
        return float(self.z_ilm0 + self.slope @ np.asarray(xy, float))

    def row_of(self, z: float) -> float:
        return (self.z_top - z) / self.geometry.depth_spacing_m

    def perceive(
        self,
        p_tip: np.ndarray,
        d: np.ndarray,
        received_t: float,
        noise_px: float = 0.0,
        rng: np.random.Generator | None = None,
        confidence: float = 0.95,
    ) -> BScanPerception:
        g = self.geometry
        u = np.asarray(d[:2], float)
        u = u / (np.linalg.norm(u) + 1e-12)
        cols = np.arange(g.n_alines)
        c_tip = (g.n_alines - 1) / 2.0
        xy = p_tip[:2][None, :] + ((cols - c_tip) * g.aline_spacing_m)[:, None] * u[None, :]
        ilm = np.array([self.row_of(self.z_ilm(p)) for p in xy])
        rpe = ilm + self.thickness_m / g.depth_spacing_m
        tip_row = self.row_of(float(p_tip[2]))
        if noise_px > 0 and rng is not None:
            tip_row += float(rng.normal(0.0, noise_px))
        # base 100 px back along the needle's image of its axis
        dl = np.array([-u @ d[:2] / g.aline_spacing_m, d[2] / g.depth_spacing_m])  # (col, row) per m
        dl = dl / np.linalg.norm(dl)
        base = np.array([c_tip, tip_row]) + 100.0 * dl
        return BScanPerception(
            received_t,
            (c_tip, tip_row),
            (float(base[0]), float(base[1])),
            confidence,
            ilm,
            rpe,
            np.ones(g.n_alines, bool),
            g,
        )
