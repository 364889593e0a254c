"""The needle (a silver-coated glass pipette) and ``ToolTruth``, the true tool state at one instant.

``ToolTruth`` is what the simulated robot knows and the simulated camera and OCT need: the tip pose
and the needle-tissue state, so indentation and puncture look the same in every renderer and in
every process (it travels as a plain dict on the simulation-only truth key).

The pipette is a cone along the needle axis: a hemispherical cap of radius ``tip_radius_m`` ending
exactly at the tip point, then a radius growing by ``taper`` per unit length up to ``max_radius_m``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, cast

import numpy as np

from shared.twin.config import NeedleConfig


@dataclass
class ToolTruth:
    time: float = 0.0  # s, clock time this state refers to
    q: list[float] = field(default_factory=lambda: [0.0] * 5)  # joint positions
    tip: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # m, robot frame
    direction: list[float] = field(default_factory=lambda: [0.0, 0.0, -1.0])  # unit, handle -> tip
    indentation: float = 0.0  # m, depression of the ILM at the contact point
    punctured: bool = False  # tip inside the retina
    contact_xy: list[float] = field(default_factory=lambda: [0.0, 0.0])  # m, eye frame, dimple centre
    depth_below_ilm: float = -1.0  # m, tip below the undeformed ILM (negative: above it)
    depth_in_tissue: float = 0.0  # m, tip below the deformed ILM (> 0 only when punctured)
    retina_thickness: float = 0.0  # m, ILM to RPE at the tip
    eye_offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # m, eye motion at ``time``

    @property
    def tip_array(self) -> np.ndarray:
        return np.asarray(self.tip, dtype=np.float64)

    @property
    def direction_array(self) -> np.ndarray:
        return np.asarray(self.direction, dtype=np.float64)

    @property
    def below_rpe(self) -> bool:
        """The tip has gone past the RPE top (through the subretinal space): a safety violation."""
        return bool(self.punctured and self.depth_in_tissue > self.retina_thickness)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["time"] = float(self.time)
        d["punctured"] = bool(self.punctured)
        for k in ("q", "tip", "direction", "contact_xy", "eye_offset"):
            d[k] = [float(v) for v in d[k]]
        for k in ("indentation", "depth_below_ilm", "depth_in_tissue", "retina_thickness"):
            d[k] = float(d[k])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ToolTruth:
        known = cls.__dataclass_fields__
        return cls(
            **cast(
                dict[str, Any],
                {k: (list(v) if isinstance(v, (list, tuple, np.ndarray)) else v) for k, v in d.items() if k in known},
            )
        )


class Needle:
    def __init__(self, cfg: NeedleConfig) -> None:
        self.r_tip = float(cfg.tip_radius_m)
        self.taper = float(cfg.taper)
        self.r_max = float(cfg.max_radius_m)
        self.length = float(cfg.length_m)

    def radius(self, s: np.ndarray) -> np.ndarray:
        """Radius (m) at distance ``s`` behind the tip along the axis (0 at the very tip)."""
        s = np.asarray(s, dtype=np.float64)
        cap = np.sqrt(np.clip(s * (2 * self.r_tip - s), 0.0, None))
        cone = np.minimum(self.r_tip + self.taper * (s - self.r_tip), self.r_max)
        return np.where(s < self.r_tip, cap, cone)

    def ray_hits(
        self, origins: np.ndarray, b: np.ndarray, tip: np.ndarray, d: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Entry path length along rays ``origins + s b`` into the needle (inf: miss), and cos incidence."""
        w = origins - tip
        bd = float(b @ d)
        det = max(1.0 - bd * bd, 1e-9)
        wb = w @ b
        wd = w @ d
        sig = (-wb + bd * wd) / det
        s = (-wd + bd * wb) / det  # axis parameter behind the tip
        closest = w + sig[:, None] * b + s[:, None] * d
        D = np.linalg.norm(closest, axis=1)
        r = np.minimum(self.r_tip + self.taper * np.maximum(s - self.r_tip, 0.0), self.r_max)
        cone_ok = (s >= self.r_tip) & (s <= self.length) & (D < r)
        half = np.sqrt(np.clip(r * r - D * D, 0.0, None)) / np.sqrt(det)
        ent = np.where(cone_ok, sig - half, np.inf)
        # hemispherical cap
        wc = origins - (tip - self.r_tip * d)
        B = wc @ b
        disc = B * B - (np.einsum("ij,ij->i", wc, wc) - self.r_tip**2)
        cap = np.where(disc >= 0.0, -B - np.sqrt(np.clip(disc, 0.0, None)), np.inf)
        ent = np.minimum(ent, cap)
        # incidence: surface normal at the entry point vs the beam
        hit = np.isfinite(ent)
        cosi = np.zeros(len(origins))
        if hit.any():
            X = origins[hit] + ent[hit, None] * b - tip
            along = -(X @ d)
            radial = X + np.clip(along, self.r_tip, None)[:, None] * d
            n = radial / np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-12)
            cosi[hit] = np.abs(n @ b)
        return ent, cosi
