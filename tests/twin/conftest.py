"""Shared fixtures for the twin tests: one rig per eye per session (textures are built once)."""

from __future__ import annotations

import numpy as np
import pytest

from shared.twin.rig import Rig
from shared.twin.tool import ToolTruth


@pytest.fixture(scope="session")
def rig() -> Rig:
    return Rig(eye="eye1")


def aligned_scan(rig: Rig, truth: ToolTruth, half_px: float = 100.0) -> tuple[np.ndarray, np.ndarray]:
    """(v0, dv) of a B-scan centred on the true tip along the projected needle, using the true R, T."""
    pose = rig.camera_pose()
    X0 = pose.project(truth.tip_array)
    Xb = pose.project(truth.tip_array - 3e-4 * truth.direction_array)
    dX = (Xb - X0) / np.linalg.norm(Xb - X0) * half_px
    R, T = rig.galvo_RT()
    return np.linalg.solve(R, X0 - T), np.linalg.solve(R, dX)


def q_at_height(rig: Rig, height_m: float, dx: float = 0.0, dy: float = 0.0) -> np.ndarray:
    """Start configuration moved by (dx, dy) and lowered so the tip is ``height_m`` above the undeformed ILM."""
    q = rig.cfg.start_q_array().copy()
    q[0] += dx
    q[1] += dy
    for _ in range(4):
        pen, _, _ = rig.eye.tip_depth(rig.model.tip(q), 0.0)
        q[2] += pen + height_m  # pen = depth below ILM
    return q
