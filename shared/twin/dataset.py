"""Labelled training and test sets rendered from the twin (``eyesurg dataset``).

Each sample draws, from its own seed ``(seed, index)``: an eye from ``eyes``, a time (eye motion),
the microscope's magnification, rotation, position and optics (closed eye), a needle pose covering
what the closed loop sees (0-2 mm above the retina, touching and indenting, inserted down to the
RPE) and an appearance (brightness, colour, gamma, noise, blur, vignetting, reflections, needle
shading, OCT gain/noise/contrast/layer reflectivities/axial blur/fall-off).  B-scans are mostly
aligned with the needle with small lateral/angular/centring errors; about a fifth are misaligned
(``--scans tracking``: the tip anywhere along the central 60 % of the line and grazing planes, as the
live tracker produces them).

Format: ``{out_dir}/{kind}_{i:03d}.npz`` (``np.savez_compressed``) and ``meta.json``.

* ``microscope``: ``images`` uint8 (N, 480, 640, 3) RGB; ``tip_px``, ``base_px`` float32 (N, 2) as
  (u = col, v = row); ``visible`` bool (N,) tip inside the image.
* ``bscan``: ``images`` uint8 (N, 1024, 512), rows = depth; ``tip_px``, ``base_px`` float32 (N, 2) as
  (col, row); ``visible`` bool (N,) tip in the scan plane; ``ilm_row``, ``rpe_row`` float32 (N, 512):
  the true rows of the ILM and of the RPE top (the photoreceptor/RPE boundary, i.e. the floor of the
  subretinal space), given also under the needle's shadow (``shadow`` bool (N, 512) marks those
  A-lines) and NaN only where the layer is outside the image.
* extra keys in both: ``eye_index`` int16 (index into meta ``eyes``), ``mode`` int8 (0 above the
  retina, 1 indenting, 2 inserted), ``height_um`` float32 (tip above the undeformed ILM; negative
  below); B-scans also ``aligned`` bool.

Label conventions are those of ``shared.twin.truth``.  ``half=True`` stores images at half
resolution (INTER_AREA) with labels in half-resolution pixels (``x_half = (x + 0.5) / 2 - 0.5``,
B-scan layer rows averaged over column pairs); meta records ``"scale": 2``.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from shared.twin.bscan import BScanAppearance, BScanRenderer
from shared.twin.config import load_twin_config, training_eyes, trial_eyes
from shared.twin.eye import LAYERS, TissueState
from shared.twin.microscope import MicroscopeAppearance, MicroscopeRenderer
from shared.twin.rig import Rig
from shared.twin.robot_sim import make_truth
from shared.twin.tool import ToolTruth
from shared.twin.truth import bscan_label, microscope_label

KINDS = ("microscope", "bscan")


@dataclass(frozen=True)
class PoseMix:
    """How often each needle situation is drawn: above the retina (of which ``high`` are 0.3-``max_height_m``
    above it, the defocused approach poses), indenting, inserted.  The default is the set the weights shipped
    with; ``approach`` over-samples the high poses a trial starts from.  ``on_glint`` of the microscope samples
    have the tip moved under one of the camera-side specular reflections (a glint dot or a glare patch),
    where a tip crossing one during navigation is hardest to see; ``glint`` draws them with the default
    heights."""

    above: float = 0.45
    indenting: float = 0.20
    high: float = 0.5
    max_height_m: float = 2.0e-3
    on_glint: float = 0.0


POSE_MIXES = {
    "default": PoseMix(),
    "approach": PoseMix(above=0.8, indenting=0.1, high=0.8, max_height_m=2.3e-3),
    "glint": PoseMix(above=0.7, indenting=0.15, high=0.5, on_glint=0.85),
}
GLINT_LEVEL = 40  # grey level of the specular map that counts as a reflection
GLINT_MARGIN_PX = 40  # reflections this close to the frame's border are not aimed at


@dataclass(frozen=True)
class ScanMix:
    """How B-scan lines are drawn against the needle.  ``default`` is the set the weights first shipped with:
    the tip within ~60 µm of the scan centre and aligned lines within ~8 µm of the needle.  ``tracking`` is
    what the live tracker produces: the tip anywhere in the central ``2 * centre_spread`` of the line (the
    planner's centre offset, prediction error) and a share of the aligned lines ``grazing_min_m`` to
    ``grazing_max_m`` beside the needle (parallax, calibration residual) - grazing planes that show a needle
    ending short of its tip, which the label calls not visible once the gap exceeds the twin's tolerance."""

    misaligned: float = 0.2
    centre_spread: float = 0.0  # 0: tip at the centre +- N(0, 60 µm); else uniform +- this fraction of the length
    grazing: float = 0.0  # share of the aligned lines offset sideways into the grazing band
    grazing_min_m: float = 8e-6
    grazing_max_m: float = 40e-6


SCAN_MIXES = {"default": ScanMix(), "tracking": ScanMix(misaligned=0.1, centre_spread=0.3, grazing=0.4)}


FIXED_LAYOUT_SEEDS = 1000  # the four microscope renderers of ``layouts="fixed"``: seeds 1000-1003
# ``layouts="fresh"``: each sample's renderer seed is drawn from [base, base + 2**30), a range per split that
# no trial camera (seeded by its trial seed) and no other split reaches.
FRESH_LAYOUT_BASES = {"train": 1 << 30, "test": 1 << 31}
LAYOUTS = ("fixed", "fresh")


class _Scene:
    """Rigs and renderers per eye, reused across samples.  ``layouts``: "fixed" draws each microscope
    sample from four renderers (four camera layouts: specular reflections and fixed-pattern noise);
    "fresh" gives each sample a renderer of its own, seeded in ``[layout_base, layout_base + 2**30)``."""

    def __init__(
        self,
        eyes: list[str],
        mix: PoseMix = PoseMix(),
        scans: ScanMix = ScanMix(),
        layouts: str = "fixed",
        layout_base: int = FRESH_LAYOUT_BASES["train"],
    ) -> None:
        if layouts not in LAYOUTS:
            raise ValueError(f"layouts must be one of {LAYOUTS}, not {layouts!r}")
        self.eyes = list(eyes)
        self.mix = mix
        self.scans = scans
        self.layouts = layouts
        self.layout_base = int(layout_base)
        self.cfg = load_twin_config()
        self.rigs: dict[str, Rig] = {}
        self.micro: dict[tuple[str, int], MicroscopeRenderer] = {}
        self.bscan: dict[str, BScanRenderer] = {}

    def rig(self, eye: str) -> Rig:
        if eye not in self.rigs:
            self.rigs[eye] = Rig(self.cfg, eye)
        return self.rigs[eye]

    def micro_renderer(self, eye: str, variant: int) -> MicroscopeRenderer:
        key = (eye, variant)
        if key not in self.micro:
            self.micro[key] = MicroscopeRenderer(self.rig(eye), seed=FIXED_LAYOUT_SEEDS + variant)
        return self.micro[key]

    def sample_renderer(self, eye: str, rng: np.random.Generator) -> MicroscopeRenderer:
        """A microscope sample's renderer: one of the four fixed layouts, or a fresh one."""
        variant = int(rng.integers(4))
        if self.layouts == "fixed":
            return self.micro_renderer(eye, variant)
        return MicroscopeRenderer(self.rig(eye), seed=self.layout_base + int(rng.integers(1 << 30)))

    def bscan_renderer(self, eye: str) -> BScanRenderer:
        if eye not in self.bscan:
            self.bscan[eye] = BScanRenderer(self.rig(eye))
        return self.bscan[eye]


def sample_pose(
    rig: Rig,
    rng: np.random.Generator,
    t: float,
    lateral_m: float = 2.5e-3,
    mix: PoseMix = PoseMix(),
    tip_xy: np.ndarray | None = None,
) -> tuple[ToolTruth, int, float]:
    """A needle pose and tissue state: (truth, mode, tip height above the undeformed ILM in m); ``tip_xy``
    puts the tip over that robot-frame point instead of the drawn one (the same draws otherwise)."""
    model, eye = rig.model, rig.eye
    q = rig.cfg.start_q_array().copy()
    q[3] += rng.uniform(-np.deg2rad(8), np.deg2rad(8))
    q[4] += rng.uniform(-np.deg2rad(8), np.deg2rad(8))
    tip0 = rig.cfg.start_tip()
    xy = tip0[:2] + rng.uniform(-lateral_m, lateral_m, 2)
    if tip_xy is not None:
        xy = np.asarray(tip_xy, float)[:2]
    O = eye.origin(t)
    xe = xy - O[:2]
    z_ilm = O[2] + float(eye.ilm_height(xe[0], xe[1]))
    thr = eye.params.puncture_threshold_m
    res = eye.params.residual_indent_frac * thr
    th = float(eye.thickness(xe[0], xe[1]))
    u = rng.random()
    if u < mix.above:
        mode = 0
        height = rng.uniform(0.3e-3, mix.max_height_m) if rng.random() >= 1.0 - mix.high else rng.uniform(2e-6, 0.3e-3)
        tissue = TissueState(0.0, False, (float(xe[0]), float(xe[1])))
    elif u < mix.above + mix.indenting:
        mode = 1
        pen = rng.uniform(0.0, thr * 0.98)
        height = -pen
        tissue = TissueState(pen, False, (float(xe[0]), float(xe[1])))
    else:
        mode = 2
        depth = rng.uniform(0.0, th)
        height = -(res + depth)
        tissue = TissueState(res, True, (float(xe[0]), float(xe[1])))
    tip = np.array([xy[0], xy[1], z_ilm + height])
    R = model.rotation(q)
    q[:3] = tip - R @ np.array([0.0, 0.0, -model.tool_length])
    return make_truth(model, eye, q, tissue, t), mode, height


def _micro_appearance(rng: np.random.Generator) -> MicroscopeAppearance:
    return MicroscopeAppearance(
        brightness=rng.uniform(0.75, 1.25),
        color_gain=list(rng.uniform(0.85, 1.15, 3)),
        gamma=rng.uniform(0.8, 1.25),
        noise_sigma=rng.uniform(1.0, 6.0),
        blur_sigma=0.0 if rng.random() < 0.5 else rng.uniform(0.3, 1.5),
        vignetting=rng.uniform(0.1, 0.5),
        specular=rng.uniform(0.0, 1.5),
        needle_gray=rng.uniform(0.7, 1.3),
        needle_tint=list(rng.uniform(0.9, 1.1, 3)),
        shadow_strength=rng.uniform(0.0, 0.5),
        defocus_scale=rng.uniform(0.6, 1.6),
    )


def _bscan_appearance(rng: np.random.Generator) -> BScanAppearance:
    return BScanAppearance(
        gain_db=rng.uniform(-4, 4),
        noise_db=rng.uniform(0.0, 3.0),
        contrast=rng.uniform(0.85, 1.2),
        layer_jitter_db=list(rng.normal(0, 1.5, len(LAYERS))),
        rpe_db=rng.uniform(-3, 3),
        choroid_db=rng.uniform(-3, 3),
        axial_blur_px=rng.uniform(0.7, 1.8),
        needle_db=rng.uniform(-6, 3),
        falloff_scale=rng.uniform(0.5, 1.5),
    )


def _set_optics(rig: Rig, rng: np.random.Generator) -> None:
    rig.magnification = float(rng.uniform(0.75, 1.5))
    rig.yaw_deg = float(rng.uniform(0.0, 360.0))
    rig.microscope_offset = rng.uniform(-1e-3, 1e-3, 2)
    rig.closed_eye = bool(rng.random() < 0.1)
    rig.viewing_card = False


def _reset_optics(rig: Rig) -> None:
    rig.magnification = float(rig.cfg.camera.magnification)
    rig.yaw_deg = float(rig.cfg.camera.yaw_deg)
    rig.microscope_offset = np.zeros(2)
    rig.closed_eye = False


def _glint_target(spec: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
    """A pixel (u, v) inside one of the specular reflections (each reflection equally likely), with a little
    scatter; None when the map has none away from the border."""
    n, labels, _, centroids = cv2.connectedComponentsWithStats((spec > GLINT_LEVEL).astype(np.uint8))
    h, w = spec.shape
    m = GLINT_MARGIN_PX
    inside = [k for k in range(1, n) if m <= centroids[k][0] < w - m and m <= centroids[k][1] < h - m]
    if not inside:
        return None
    k = inside[int(rng.integers(len(inside)))]
    vv, uu = np.nonzero(labels == k)
    j = int(rng.integers(len(uu)))
    return np.array([uu[j], vv[j]], float) + rng.normal(0.0, 2.0, 2)


def _tip_xy_at_pixel(rig: Rig, truth: ToolTruth, target_px: np.ndarray) -> np.ndarray:
    """The robot-frame (x, y) that puts the tip, at its height, at ``target_px`` in the microscope image."""
    pose = rig.camera_pose()
    tip = truth.tip_array.copy()
    for _ in range(3):
        uv = pose.project(tip)
        J = np.stack([(pose.project(tip + d) - uv) / 1e-5 for d in (np.array([1e-5, 0, 0]), np.array([0, 1e-5, 0]))], 1)
        tip[:2] += np.linalg.lstsq(J, np.asarray(target_px, float) - uv, rcond=None)[0]
    return tip[:2]


def render_microscope_sample(scene: _Scene, seed: int, i: int) -> dict:
    rng = np.random.default_rng([seed, i, 1])
    ei = int(rng.integers(len(scene.eyes)))
    rig = scene.rig(scene.eyes[ei])
    _set_optics(rig, rng)
    t = float(rng.uniform(0.0, 600.0))
    drawn = rng.bit_generator.state
    truth, mode, height = sample_pose(rig, rng, t, mix=scene.mix)
    ren = scene.sample_renderer(scene.eyes[ei], rng)
    if scene.mix.on_glint > 0 and rng.random() < scene.mix.on_glint:
        target = _glint_target(ren.specular_map, rng)
        if target is not None:
            after = rng.bit_generator.state
            xy = _tip_xy_at_pixel(rig, truth, target)
            rng.bit_generator.state = drawn
            truth, mode, height = sample_pose(rig, rng, t, mix=scene.mix, tip_xy=xy)
            rng.bit_generator.state = after
    app = _micro_appearance(rng)
    if scene.mix.on_glint > 0:
        app = replace(app, specular=float(max(app.specular, rng.uniform(0.7, 1.5))))
    img = ren.render(truth, t, rng, app)
    lab = microscope_label(rig, truth)
    _reset_optics(rig)
    return {
        "images": img,
        "tip_px": lab.tip_px,
        "base_px": lab.base_px,
        "visible": lab.visible,
        "eye_index": ei,
        "mode": mode,
        "height_um": height * 1e6,
    }


def sample_scan(
    rig: Rig, truth: ToolTruth, rng: np.random.Generator, mix: ScanMix = ScanMix()
) -> tuple[np.ndarray, np.ndarray, bool]:
    """(v0, dv, aligned): a scan like the tracking system's, or (``mix.misaligned``) a misaligned one."""
    R, T = rig.galvo_RT()
    pose = rig.camera_pose()
    px = rig.cfg.camera.pixel_size_m / pose.mag
    X0 = pose.project(truth.tip_array)
    Xb = pose.project(truth.tip_array - 3e-4 * truth.direction_array)
    along = (Xb - X0) / max(np.linalg.norm(Xb - X0), 1e-9)
    half_px = rig.cfg.oct.default_scan_length_m / 2 / px * rng.uniform(0.9, 1.1)
    aligned = rng.random() >= mix.misaligned
    if aligned:
        ang = np.deg2rad(rng.normal(0.0, 3.0))
        lat = rng.normal(0.0, 8e-6) / px
        cen = rng.normal(0.0, 60e-6) / px
        if mix.centre_spread > 0:
            cen = rng.uniform(-mix.centre_spread, mix.centre_spread) * 2.0 * half_px
        if mix.grazing > 0 and rng.random() < mix.grazing:
            lat = rng.choice([-1, 1]) * rng.uniform(mix.grazing_min_m, mix.grazing_max_m) / px
    elif rng.random() < 0.5:
        ang = np.deg2rad(rng.normal(0.0, 3.0))
        lat = rng.choice([-1, 1]) * rng.uniform(50e-6, 800e-6) / px
        cen = rng.normal(0.0, 200e-6) / px
    else:
        ang = np.deg2rad(rng.choice([-1, 1]) * rng.uniform(20.0, 90.0))
        lat = rng.normal(0.0, 200e-6) / px
        cen = rng.normal(0.0, 200e-6) / px
    c, s = np.cos(ang), np.sin(ang)
    d = np.array([c * along[0] - s * along[1], s * along[0] + c * along[1]])
    side = np.array([-along[1], along[0]])
    Xc = X0 + cen * along + lat * side
    sign = 1.0 if rng.random() < 0.5 else -1.0
    return np.linalg.solve(R, Xc - T), np.linalg.solve(R, sign * half_px * d), bool(aligned)


def render_bscan_sample(scene: _Scene, seed: int, i: int) -> dict:
    rng = np.random.default_rng([seed, i, 2])
    ei = int(rng.integers(len(scene.eyes)))
    rig = scene.rig(scene.eyes[ei])
    _reset_optics(rig)
    rig.microscope_offset = rng.uniform(-0.5e-3, 0.5e-3, 2)
    t = float(rng.uniform(0.0, 600.0))
    truth, mode, height = sample_pose(rig, rng, t, lateral_m=1.5e-3, mix=scene.mix)
    v0, dv, aligned = sample_scan(rig, truth, rng, scene.scans)
    v0, dv = rig.galvo.clamp_scan(v0, dv)
    ren = scene.bscan_renderer(scene.eyes[ei])
    geo = ren.geometry(v0, dv, rig.cfg.oct.n_alines, t, truth)
    img = ren.render(geo, rng, _bscan_appearance(rng))
    lab = bscan_label(rig, truth, v0, dv, rig.cfg.oct.n_alines, t, geometry=geo)
    _reset_optics(rig)
    return {
        "images": img,
        "tip_px": lab.tip_px,
        "base_px": lab.base_px,
        "visible": lab.visible,
        "ilm_row": lab.ilm_row,
        "rpe_row": lab.rpe_row,
        "shadow": lab.shadow,
        "eye_index": ei,
        "mode": mode,
        "height_um": height * 1e6,
        "aligned": aligned,
    }


def _halve(kind: str, s: dict) -> dict:
    img = s["images"]
    h, w = img.shape[:2]
    s["images"] = cv2.resize(img, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    for k in ("tip_px", "base_px"):
        s[k] = (np.asarray(s[k]) + 0.5) / 2.0 - 0.5
    if kind == "bscan":
        for k in ("ilm_row", "rpe_row"):
            r = np.asarray(s[k], np.float32).reshape(-1, 2).mean(axis=1)
            s[k] = (r + 0.5) / 2.0 - 0.5
        s["shadow"] = np.asarray(s["shadow"]).reshape(-1, 2).any(axis=1)
    return s


def _stack(kind: str, samples: list[dict]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {
        "images": np.stack([s["images"] for s in samples]).astype(np.uint8),
        "tip_px": np.array([s["tip_px"] for s in samples], np.float32),
        "base_px": np.array([s["base_px"] for s in samples], np.float32),
        "visible": np.array([s["visible"] for s in samples], bool),
        "eye_index": np.array([s["eye_index"] for s in samples], np.int16),
        "mode": np.array([s["mode"] for s in samples], np.int8),
        "height_um": np.array([s["height_um"] for s in samples], np.float32),
    }
    if kind == "bscan":
        out["ilm_row"] = np.array([s["ilm_row"] for s in samples], np.float32)
        out["rpe_row"] = np.array([s["rpe_row"] for s in samples], np.float32)
        out["shadow"] = np.array([s["shadow"] for s in samples], bool)
        out["aligned"] = np.array([s["aligned"] for s in samples], bool)
    return out


def render_dataset(
    kind: str,
    n: int,
    seed: int,
    eyes: list[str],
    out_dir: Path,
    shard_size: int = 100,
    half: bool = False,
    progress: bool = True,
    mix: str = "default",
    scans: str = "default",
    layouts: str = "fixed",
    layout_base: int = FRESH_LAYOUT_BASES["train"],
) -> list[Path]:
    """Render ``n`` labelled samples of ``kind`` into npz shards; returns the shard paths (``layouts``,
    ``layout_base``: the microscope renderers, see ``_Scene``)."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, not {kind!r}")
    if not eyes:
        raise ValueError("at least one eye is needed")
    from tqdm import tqdm

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if mix not in POSE_MIXES:
        raise ValueError(f"mix must be one of {sorted(POSE_MIXES)}, not {mix!r}")
    if scans not in SCAN_MIXES:
        raise ValueError(f"scans must be one of {sorted(SCAN_MIXES)}, not {scans!r}")
    scene = _Scene(eyes, POSE_MIXES[mix], SCAN_MIXES[scans], layouts, layout_base)
    fn = render_microscope_sample if kind == "microscope" else render_bscan_sample
    paths: list[Path] = []
    counts: dict[str, Any] = {"n": 0, "visible": 0, "mode": [0, 0, 0]}
    bar = tqdm(total=n, desc=f"{kind} dataset", unit="img", disable=not progress, file=sys.stderr)
    for shard, start in enumerate(range(0, n, shard_size)):
        samples = []
        for i in range(start, min(start + shard_size, n)):
            s = fn(scene, seed, i)
            if half:
                s = _halve(kind, s)
            samples.append(s)
            counts["n"] += 1
            counts["visible"] += int(s["visible"])
            counts["mode"][s["mode"]] += 1
            bar.update(1)
        p = out_dir / f"{kind}_{shard:03d}.npz"
        np.savez_compressed(p, **_stack(kind, samples))  # type: ignore[arg-type]  # array names, never allow_pickle
        paths.append(p)
    bar.close()
    meta_path = out_dir / "meta.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    info = {
        "kind": kind,
        "n": n,
        "seed": seed,
        "eyes": list(eyes),
        "shard_size": shard_size,
        "half": half,
        "scale": 2 if half else 1,
        "mix": mix,
        "scans": scans,
        "layouts": layouts if kind == "microscope" else None,
        "layout_base": layout_base if kind == "microscope" and layouts == "fresh" else None,
        "shards": [p.name for p in paths],
        "counts": counts,
        "mode_names": ["above", "indenting", "inserted"],
    }
    meta.update({"seed": seed, "eyes": list(eyes), "counts": counts, "half": half})
    meta.setdefault("kinds", {})[kind] = info
    meta_path.write_text(json.dumps(meta, indent=2))
    return paths


def main_dataset(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="eyesurg dataset", description="render labelled twin images (npz shards)")
    ap.add_argument("--kind", choices=KINDS + ("both",), default="both")
    ap.add_argument(
        "--split",
        choices=("train", "test"),
        default="train",
        help="train: training eyes; test: the held-out trial eyes (different default seed)",
    )
    ap.add_argument("--n", type=int, default=None, help="samples per kind (default 2000 microscope / 1050 B-scans)")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--eyes", default=None, help="comma-separated eye names (default by split)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--shard-size", type=int, default=100)
    ap.add_argument("--half", action="store_true", help="store at half resolution")
    ap.add_argument(
        "--mix",
        choices=sorted(POSE_MIXES),
        default="default",
        help="pose mix: default, approach (mostly defocused poses 0.3-2.3 mm above the retina), or glint "
        "(microscope: most tips under a specular reflection)",
    )
    ap.add_argument(
        "--scans",
        choices=sorted(SCAN_MIXES),
        default="default",
        help="B-scan lines: default (tip near the centre), or tracking (tip anywhere in the central 60 %%, "
        "grazing planes beside the needle)",
    )
    ap.add_argument(
        "--layouts",
        choices=LAYOUTS,
        default="fixed",
        help="microscope camera layouts (specular reflections, fixed-pattern noise): fixed (four, the same "
        "for both splits) or fresh (one per sample, from a seed range of the split's own that no trial "
        "camera uses)",
    )
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    eyes = args.eyes.split(",") if args.eyes else (training_eyes() if args.split == "train" else trial_eyes())
    seed = args.seed if args.seed is not None else (0 if args.split == "train" else 1_000_003)
    if args.split == "test" and set(eyes) & set(training_eyes()):
        print("eyesurg dataset: a test split must not use training eyes", file=sys.stderr)
        return 2
    kinds = KINDS if args.kind == "both" else (args.kind,)
    for kind in kinds:
        n = args.n if args.n is not None else (2000 if kind == "microscope" else 1050)
        paths = render_dataset(
            kind,
            n,
            seed,
            eyes,
            args.out,
            args.shard_size,
            args.half,
            progress=not args.quiet,
            mix=args.mix,
            scans=args.scans,
            layouts=args.layouts,
            layout_base=FRESH_LAYOUT_BASES[args.split],
        )
        print(f"{kind}: {n} samples in {len(paths)} shards under {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main_dataset())
