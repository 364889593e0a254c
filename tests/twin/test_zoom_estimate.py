"""The zoom estimated from the twin's microscope images, for cameras that do not report it."""

from __future__ import annotations

import numpy as np
import pytest

from services.camera.zoom_estimate import ZoomEstimator
from shared.twin.microscope import MicroscopeRenderer
from shared.twin.rig import Rig


@pytest.mark.parametrize("eye,factor", [("eye2", 1.2), ("eye3", 0.85), ("seed:500777", 1.35)])
def test_a_zoom_step_is_found_and_small_changes_are_not(eye, factor):
    rig = Rig(eye=eye)
    ren = MicroscopeRenderer(rig, 1)
    rng = np.random.default_rng(0)
    est = ZoomEstimator()
    t = 0.0
    for _ in range(5):  # steady: no change reported
        t += 0.2
        assert est.update(ren.render(rig.static_truth(None, t), t, rng), t) == 1.0
    rig.set_magnification(factor)
    for _ in range(3):
        t += 0.2
        mag = est.update(ren.render(rig.static_truth(None, t), t, rng), t)
    assert mag == pytest.approx(factor, rel=0.01) and est.changes == 1
    for _ in range(3):  # and it stays there
        t += 0.2
        assert est.update(ren.render(rig.static_truth(None, t), t, rng), t) == mag
