"""Condition families: deterministic draws, overrides the twin takes, bad files refused."""

from __future__ import annotations

import numpy as np
import pytest

from eyesurg.trials.campaign import CONDITIONS_SEED0, parse
from shared.twin.conditions import apply_overrides, load_families, sample
from shared.twin.config import load_twin_config
from shared.twin.optics import camera_rotation


def test_every_shipped_family_draws_the_same_conditions_on_every_run():
    fams = load_families()
    assert {"default", "zoom-step", "camera-mirrored", "breathing-strong", "unseen-eyes"} <= set(fams)
    for fam in fams.values():
        a, b = sample(fam, 10_003, index=2), sample(fam, 10_003, index=2)
        assert a == b
        a.twin_config()  # the twin takes every override
    rot = sample(fams["camera-rotated"], 1).rig["camera"]["yaw_deg"]
    assert 0.0 <= rot <= 360.0 and rot != sample(fams["camera-rotated"], 2).rig["camera"]["yaw_deg"]
    zoom = sample(fams["zoom-step"], 5).events[0]
    assert zoom.kind == "magnification" and zoom.values["factor"] in (0.75, 0.85, 1.2, 1.35)
    assert sample(fams["unseen-eyes"], 5).eye.startswith("seed:")


def test_a_mirrored_camera_flips_the_image_columns():
    cfg = apply_overrides(load_twin_config(), {"camera": {"mirror": True}})
    plain = camera_rotation(load_twin_config())
    mirrored = camera_rotation(cfg)
    np.testing.assert_allclose(mirrored[:, 0], -plain[:, 0])
    np.testing.assert_allclose(mirrored[:, 1:], plain[:, 1:])


def test_bad_families_are_refused(tmp_path):
    bad = tmp_path / "c.yaml"
    bad.write_text("families:\n  x:\n    rig: {camera: {zoom_knob: 3}}\n")
    with pytest.raises(ValueError, match="zoom_knob"):
        load_families(bad)
    bad.write_text("families:\n  x:\n    events: [{kind: earthquake}]\n")
    with pytest.raises(ValueError, match="earthquake"):
        load_families(bad)


def test_the_campaign_cli_takes_families_and_keeps_their_seeds_apart():
    args = parse(["--family", "zoom-step", "--family", "default", "--n", "2"])
    assert [f.name for f in args.families] == ["zoom-step", "default"] and args.seed == CONDITIONS_SEED0
    assert parse(["--n", "2"]).seed == 0 and parse(["--n", "2"]).families is None
    with pytest.raises(SystemExit):
        parse(["--family", "nope"])
    with pytest.raises(SystemExit):
        parse(["--family", "default", "--runtime", "live"])
