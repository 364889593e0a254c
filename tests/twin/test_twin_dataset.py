"""Datasets: format, determinism by seed, pose coverage, half resolution, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from shared.twin.dataset import POSE_MIXES, SCAN_MIXES, main_dataset, render_dataset, sample_pose, sample_scan
from shared.twin.rig import Rig
from shared.twin.truth import bscan_label


def test_microscope_and_bscan_shards(tmp_path: Path) -> None:
    pm = render_dataset("microscope", 5, 7, ["train1", "train2"], tmp_path, shard_size=3, progress=False)
    pb = render_dataset("bscan", 4, 7, ["train1"], tmp_path, shard_size=10, progress=False)
    assert [p.name for p in pm] == ["microscope_000.npz", "microscope_001.npz"]
    assert [p.name for p in pb] == ["bscan_000.npz"]
    with np.load(pm[0]) as z:
        assert z["images"].shape == (3, 480, 640, 3) and z["images"].dtype == np.uint8
        assert z["tip_px"].shape == (3, 2) and z["tip_px"].dtype == np.float32
        assert z["base_px"].dtype == np.float32 and z["visible"].dtype == bool
        d = np.linalg.norm(z["base_px"] - z["tip_px"], axis=1)
        assert np.allclose(d, 50.0, atol=1e-3)
    with np.load(pb[0]) as z:
        assert z["images"].shape == (4, 1024, 512) and z["images"].dtype == np.uint8
        assert z["ilm_row"].shape == (4, 512) and z["rpe_row"].dtype == np.float32
        ok = np.isfinite(z["ilm_row"]) & np.isfinite(z["rpe_row"])
        assert ok.mean() > 0.9
        th_um = (z["rpe_row"][ok] - z["ilm_row"][ok]) * 2.6
        assert 100 < np.median(th_um) < 320
        for k in ("shadow", "aligned", "mode", "height_um", "eye_index"):
            assert k in z
    meta = json.loads((tmp_path / "meta.json").read_text())
    assert set(meta["kinds"]) == {"microscope", "bscan"}
    assert meta["kinds"]["microscope"]["eyes"] == ["train1", "train2"] and meta["seed"] == 7


def test_deterministic_by_seed(tmp_path: Path) -> None:
    a = render_dataset("bscan", 2, 3, ["train3"], tmp_path / "a", progress=False)[0]
    b = render_dataset("bscan", 2, 3, ["train3"], tmp_path / "b", progress=False)[0]
    c = render_dataset("bscan", 2, 4, ["train3"], tmp_path / "c", progress=False)[0]
    with np.load(a) as za, np.load(b) as zb, np.load(c) as zc:
        for k in za:
            assert np.array_equal(za[k], zb[k], equal_nan=True), k
        assert not np.array_equal(za["images"], zc["images"])


def test_half_resolution(tmp_path: Path) -> None:
    p = render_dataset("bscan", 2, 1, ["train1"], tmp_path, half=True, progress=False)[0]
    full = render_dataset("bscan", 2, 1, ["train1"], tmp_path / "full", progress=False)[0]
    with np.load(p) as z, np.load(full) as f:
        assert z["images"].shape == (2, 512, 256) and z["ilm_row"].shape == (2, 256)
        assert np.allclose(z["tip_px"], (f["tip_px"] + 0.5) / 2 - 0.5, atol=1e-4)
    assert json.loads((tmp_path / "meta.json").read_text())["kinds"]["bscan"]["scale"] == 2


def test_pose_sampling_covers_the_closed_loop() -> None:
    rig = Rig(eye="train4")
    rng = np.random.default_rng(0)
    modes, heights, inserted_frac = [], [], []
    for _ in range(300):
        tr, mode, h = sample_pose(rig, rng, float(rng.uniform(0, 100)))
        modes.append(mode)
        heights.append(h)
        if mode == 2:
            assert tr.punctured and 0 <= tr.depth_in_tissue <= tr.retina_thickness + 1e-9
            inserted_frac.append(tr.depth_in_tissue / tr.retina_thickness)
        elif mode == 1:
            assert not tr.punctured and tr.indentation > 0
    heights = np.array(heights)
    assert set(modes) == {0, 1, 2}
    assert heights.max() > 1.5e-3 and (heights > 0).mean() > 0.3
    assert max(inserted_frac) > 0.9  # down to the RPE


def test_approach_mix_over_samples_high_defocused_poses() -> None:
    rig = Rig(eye="train4")

    def high_fraction(mix: str) -> float:
        rng = np.random.default_rng(1)
        hs = np.array([sample_pose(rig, rng, 0.0, mix=POSE_MIXES[mix])[2] for _ in range(300)])
        assert hs.max() <= POSE_MIXES[mix].max_height_m + 1e-12
        return float((hs > 1.0e-3).mean())

    assert high_fraction("approach") > 2.5 * high_fraction("default")


def test_tracking_scans_move_the_tip_along_the_line_and_graze_the_needle() -> None:
    """The live tracker puts the tip anywhere along the central part of the line and, through parallax and
    calibration error, 10-40 µm beside the needle; the default set keeps the tip at the centre."""
    rig = Rig(eye="train2")

    def draw(mix: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rng = np.random.default_rng(3)
        cols, dists, vis = [], [], []
        for _ in range(120):
            tr, _, _ = sample_pose(rig, rng, 0.0, mix=POSE_MIXES["approach"])
            v0, dv, aligned = sample_scan(rig, tr, rng, SCAN_MIXES[mix])
            if not aligned:
                continue
            v0, dv = rig.galvo.clamp_scan(v0, dv)
            lab = bscan_label(rig, tr, v0, dv, rig.cfg.oct.n_alines, 0.0)
            cols.append(lab.tip_px[0])
            dists.append(lab.plane_distance_m)
            vis.append(lab.visible)
        return np.array(cols), np.array(dists), np.array(vis)

    cols, dists, vis = draw("default")
    n = rig.cfg.oct.n_alines
    assert np.median(np.abs(cols - n / 2)) < 0.05 * n and np.median(dists) < 10e-6
    cols, dists, vis = draw("tracking")
    assert np.mean(np.abs(cols - n / 2) > 0.15 * n) > 0.3  # e.g. the planner's quarter-length offset
    grazing = (dists > 10e-6) & (dists < 45e-6)
    assert grazing.mean() > 0.25 and (~vis[grazing]).mean() > 0.3  # planes that miss the tip itself


def test_cli_refuses_training_eyes_in_a_test_split(tmp_path: Path) -> None:
    assert main_dataset(["--split", "test", "--eyes", "train1", "--out", str(tmp_path), "--quiet"]) == 2
    assert main_dataset(["--kind", "microscope", "--n", "1", "--split", "test", "--out", str(tmp_path), "--quiet"]) == 0
    meta = json.loads((tmp_path / "meta.json").read_text())
    assert meta["eyes"] == ["eye1", "eye2", "eye3"]


def test_glint_mix_puts_most_tips_under_a_specular_reflection() -> None:
    from shared.twin.dataset import GLINT_LEVEL, _Scene, render_microscope_sample

    def near_glint(scene: _Scene, seed: int, n: int) -> float:
        hits = 0
        for i in range(n):
            s = render_microscope_sample(scene, seed, i)
            rng = np.random.default_rng([seed, i, 1])
            ei = int(rng.integers(len(scene.eyes)))
            spec = np.maximum.reduce(
                [scene.micro[(scene.eyes[ei], v)].specular_map for v in range(4) if (scene.eyes[ei], v) in scene.micro]
            )
            u, v = np.round(s["tip_px"]).astype(int)
            win = spec[max(v - 6, 0) : v + 7, max(u - 6, 0) : u + 7]
            hits += int(s["visible"] and win.size > 0 and win.max() > GLINT_LEVEL)
        return hits / n

    eyes = ["train1", "train2"]
    assert near_glint(_Scene(eyes, POSE_MIXES["glint"]), 5, 16) >= 0.6
    assert near_glint(_Scene(eyes, POSE_MIXES["default"]), 5, 16) <= 0.25


def test_fresh_layouts_give_each_sample_a_camera_of_its_own_in_its_split_range() -> None:
    """With ``layouts="fresh"`` no two samples share a specular layout, none is one of the four fixed
    layouts, and the seeds lie in the split's own range (trial cameras use their small trial seeds)."""
    from shared.twin.dataset import FRESH_LAYOUT_BASES, _Scene

    fixed = _Scene(["train1"])
    fixed_maps = [fixed.micro_renderer("train1", v).specular_map for v in range(4)]
    base = FRESH_LAYOUT_BASES["test"]
    fresh = _Scene(["train1"], layouts="fresh", layout_base=base)
    rng = np.random.default_rng(3)
    maps = [fresh.sample_renderer("train1", rng).specular_map for _ in range(4)]
    for i, a in enumerate(maps):
        assert not any(np.array_equal(a, f) for f in fixed_maps)
        assert not any(np.array_equal(a, b) for b in maps[i + 1 :])
    assert FRESH_LAYOUT_BASES["train"] + (1 << 30) <= base
    assert np.array_equal(
        fixed.sample_renderer("train1", np.random.default_rng(5)).specular_map,
        fixed_maps[int(np.random.default_rng(5).integers(4))],
    )
