"""The needle in a B-scan across its axis: its shadow's A-lines, on synthetic scans and on the twin."""

from __future__ import annotations

import numpy as np
import pytest

from services.oct.cross_scan import needle_aline


def _scan(rng, shadow_cols=None, shadow_keep=0.15, vessel_cols=None):
    """A retina band over the noise floor; columns under a needle (or a vessel) keep part of its signal."""
    img = rng.normal(16.0, 6.0, (1024, 512))
    band = np.zeros(512) + 1.0
    if shadow_cols is not None:
        band[shadow_cols] = shadow_keep
    if vessel_cols is not None:
        band[vessel_cols] = 0.6
    img[700:790] += 90.0 * band[None, :]
    img[790:950] += 30.0 * band[None, :]
    if shadow_cols is not None:
        img[60:70, shadow_cols] = 230.0  # the needle's own reflection
    return np.clip(img, 0, 255).astype(np.uint8)


def test_the_needle_is_the_widest_deep_shadow():
    rng = np.random.default_rng(0)
    img = _scan(rng, shadow_cols=slice(180, 221), vessel_cols=slice(330, 400))
    assert needle_aline(img) == pytest.approx(200.0)


def _deep_vessel(img, cols):
    """A wide vessel shadowing the retina below it almost wholly; the inner layers above it stay."""
    out = img.astype(float)
    out[735:950, cols] = 16.0 + 0.15 * (out[735:950, cols] - 16.0)
    return np.clip(out, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("kind", ["nothing", "vessel only", "deep wide vessel", "one dark A-line"])
def test_no_needle_no_answer(kind):
    rng = np.random.default_rng(1)
    if kind == "nothing":
        img = _scan(rng)
    elif kind == "vessel only":
        img = _scan(rng, vessel_cols=slice(330, 400))
    elif kind == "deep wide vessel":
        img = _deep_vessel(_scan(rng), slice(370, 500))
    else:
        img = _scan(rng, shadow_cols=slice(250, 251))
    assert needle_aline(img) is None


def test_a_needle_beside_a_deep_wide_vessel_is_still_the_needle():
    rng = np.random.default_rng(2)
    img = _deep_vessel(_scan(rng, shadow_cols=slice(200, 231)), slice(330, 480))
    assert needle_aline(img) == pytest.approx(215.0)


def test_degenerate_images_give_no_answer():
    assert needle_aline(np.zeros((1024, 512), np.uint8)) is None
    assert needle_aline(np.zeros((4,), np.uint8)) is None


@pytest.mark.parametrize("height_m", [0.4e-3, 1.2e-3])
def test_on_the_twin_a_cross_scan_finds_the_needle_where_its_beam_meets_it(height_m):
    """A twin B-scan across the needle 100 µm behind its tip: the A-line found lies among those whose beam
    hits the needle."""
    from shared.twin.bscan import BScanRenderer, bscan_geometry
    from shared.twin.rig import Rig

    rig = Rig(eye="eye1")
    q = rig.cfg.start_q_array().copy()
    for _ in range(4):  # lowered until the tip is height_m above the ILM
        pen, _, _ = rig.eye.tip_depth(rig.model.tip(q), 0.0)
        q[2] += pen + height_m
    truth = rig.static_truth(q)
    pose = rig.camera_pose()
    x0 = pose.project(truth.tip_array - 100e-6 * truth.direction_array)
    xb = pose.project(truth.tip_array - 400e-6 * truth.direction_array)
    u = (xb - x0) / np.linalg.norm(xb - x0)
    R, T = rig.galvo_RT()
    v0, dv = np.linalg.solve(R, x0 - T), np.linalg.solve(R, 30.0 * np.array([-u[1], u[0]]))
    geo = bscan_geometry(rig, v0, dv, 512, 0.0, truth)
    hit = np.flatnonzero(np.isfinite(geo.needle_row))
    assert len(hit) > 5
    img = BScanRenderer(rig).render(geo, np.random.default_rng(0))
    col = needle_aline(img)
    assert col is not None and hit[0] - 1 <= col <= hit[-1] + 1
