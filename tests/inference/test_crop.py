"""The microscope crop: where it is placed, when the whole frame is looked at, and that results come back in
frame pixels through the engine and the inference node."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from services.inference import engine as eng
from services.inference.crop import CropConfig, FrameCrop
from services.inference.nets import NULL_LOGIT
from services.inference.node import InferenceNode
from shared import messages as m
from shared import topics as tp
from shared.bus import LocalBus, LocalHub
from shared.clock import SimClock

FRAME = (480, 640)


def _placed(tip, base, conf=0.9, **kw) -> tuple[FrameCrop, tuple[int, int] | None]:
    fc = FrameCrop(CropConfig(**kw), FRAME)
    fc.update(tip, base, conf, conf)
    return fc, fc.choose(FRAME)


def test_crop_contains_tip_and_base_with_margin():
    rng = np.random.default_rng(0)
    cfg = CropConfig()
    for _ in range(200):
        tip = rng.uniform([0, 0], [640, 480])
        base = tip + 50 * np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a)])
        _, corner = _placed(tuple(tip), tuple(base))
        assert corner is not None
        r0, c0 = corner
        h, w = cfg.size
        assert 0 <= r0 <= 480 - h and 0 <= c0 <= 640 - w and r0 % 2 == 0 and c0 % 2 == 0
        for u, v in (tip, base):
            # inside with the margin to spare, except towards a frame border the crop already touches
            assert c0 + cfg.margin <= u or c0 == 0 or u < 0
            assert u <= c0 + w - cfg.margin or c0 + w == 640 or u >= 640
            assert r0 + cfg.margin <= v or r0 == 0 or v < 0
            assert v <= r0 + h - cfg.margin or r0 + h == 480 or v >= 480


def test_whole_frame_when_unsure_or_periodically():
    assert _placed((320, 240), (280, 210), conf=0.1)[1] is None  # not confident
    assert _placed((float("nan"), 240), (280, 210))[1] is None
    assert _placed((320, 240), (280, 210), size=(0, 0))[1] is None  # crops off
    fc = FrameCrop(CropConfig(full_every=4), FRAME)
    seen = []
    for _ in range(12):
        seen.append(fc.choose(FRAME) is not None)
        fc.update((320, 240), (280, 210), 0.9, 0.9)
    assert seen.count(False) >= 3 and not seen[0]
    assert not any(seen[0::4]) and all(s for i, s in enumerate(seen) if i % 4)  # every 4th frame whole
    assert fc.choose((240, 320)) is None  # another frame size


def test_result_at_an_inner_crop_border_sends_the_next_frame_whole():
    fc, corner = _placed((320, 240), (280, 210))
    assert corner is not None
    r0, c0 = corner
    fc.update((c0 + 3, r0 + 100), (c0 + 40, r0 + 120), 0.9, 0.9)  # the tip at the crop's left edge
    assert fc.choose(FRAME) is None


class _Peak(nn.Module):
    """Logits with one peak at a fixed network pixel, whatever the input: where it lands tells the offsets."""

    in_ch = 3

    def __init__(self, rc: tuple[int, int]) -> None:
        super().__init__()
        self.rc = rc
        self.p = nn.Parameter(torch.zeros(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.full((x.shape[0], 2, x.shape[2], x.shape[3]), NULL_LOGIT - 20.0) + self.p
        y[:, :, self.rc[0], self.rc[1]] = 30.0
        return y


def test_engine_reports_crop_results_in_frame_pixels(tmp_path):
    card = {"scale": 2.0, "full_size": list(FRAME)}
    det = eng.MicroscopeDetector(
        str(tmp_path), eng.Backend("cpu", "fp32", False), model=_Peak((10, 20)), card=card, crop=(320, 448)
    )
    img = np.zeros((*FRAME, 3), np.uint8)
    whole = det.detect(img)
    crop = det.detect(img, (64, 100))
    assert abs(crop.tip_px[0] - (whole.tip_px[0] + 100)) < 1e-3 and abs(crop.tip_px[1] - (whole.tip_px[1] + 64)) < 1e-3
    try:
        det.detect(img, (200, 0))  # does not fit
    except ValueError:
        pass
    else:
        raise AssertionError("a crop outside the frame must be refused")


class _Engine:
    microscope_crop = (320, 448)

    def __init__(self) -> None:
        self.calls: list[tuple[int, int] | None] = []

    def detect_microscope(self, image, crop=None):
        self.calls.append(crop)
        return eng.KeypointResult((320.0, 240.0), (285.0, 205.0), 0.9, 0.9)

    def process_bscan(self, bscan, rows=None):  # pragma: no cover - not used here
        raise NotImplementedError


class _Microscope:
    """An inference node on a local bus, fed camera frames one at a time."""

    def __init__(self, engine: _Engine) -> None:
        hub, clock = LocalHub(), SimClock(0.0)
        self.node = InferenceNode(LocalBus("inference", hub, clock=clock), engine)
        self.pub = LocalBus("camera", hub, clock=clock).publisher(tp.CAMERA_FRAME)
        self.out = LocalBus("robot", hub, clock=clock).subscribe(tp.TOOL_DETECTION)

    def frame(self, i: int, t: float = 0.0) -> m.ToolDetection:
        self.pub.put(m.CameraFrame(header=m.Header("camera", i, t), image=np.zeros((*FRAME, 3), np.uint8)))
        assert self.node.process_frame(0)
        det = self.out.recv(0)
        assert det is not None
        return det


def test_node_crops_after_a_confident_frame():
    engine = _Engine()
    mic = _Microscope(engine)
    for i in range(3):
        det = mic.frame(i)
        assert det.visible and abs(det.tip_px[0] - 320) < 1e-6
    assert engine.calls[0] is None and all(c is not None for c in engine.calls[1:])
    assert mic.node.rate_info()["microscope.cropped_fraction"] == "0.67"


class _SplitEngine(_Engine):
    """A confident tip on a glare with the base on the true shaft, 120 px away."""

    def detect_microscope(self, image, crop=None):
        self.calls.append(crop)
        return eng.KeypointResult((420.0, 240.0), (300.0, 240.0), 0.8, 0.9)


def test_a_confident_base_at_the_wrong_distance_from_the_tip_makes_the_tip_not_visible():
    engine = _SplitEngine()
    mic = _Microscope(engine)
    assert not any(mic.frame(i).visible for i in range(2))
    assert engine.calls == [None, None]  # never trusted enough to crop around


class _GlareEngine(_Engine):
    """A confident needle, then a glare over its tip: the base stays confident, the tip does not."""

    def __init__(self) -> None:
        super().__init__()
        self.glare = False
        self.glare_confidence = 0.1

    def detect_microscope(self, image, crop=None):
        self.calls.append(crop)
        if self.glare:
            return eng.KeypointResult((500.0, 400.0), (290.0, 230.0), self.glare_confidence, 0.9)
        return eng.KeypointResult((340.0, 270.0), (300.0, 240.0), 0.9, 0.9)


def test_a_tip_under_a_glare_is_placed_from_the_base_for_a_while_and_marked_estimated():
    engine = _GlareEngine()
    mic = _Microscope(engine)
    det = mic.frame(0, 0.0)
    assert det.visible and not det.tip_estimated
    engine.glare = True
    det = mic.frame(1, 1.0)
    assert det.visible and det.tip_estimated and det.confidence == 0.9
    np.testing.assert_allclose(det.tip_px, [290.0 + 40.0, 230.0 + 30.0])  # 50 px along the last axis (4, 3)/5
    det = mic.frame(2, 1.0 + mic.node.config.tip_from_base_s)  # too long since the tip was last seen
    assert not det.visible and not det.tip_estimated


def test_a_confident_tip_on_a_glare_far_from_the_base_is_replaced_by_one_placed_from_the_base():
    engine = _GlareEngine()
    mic = _Microscope(engine)
    assert mic.frame(0, 0.0).visible
    engine.glare = True
    engine.glare_confidence = 0.7  # the network is sure of the spot 210 px from the base
    det = mic.frame(1, 0.5)
    assert det.visible and det.tip_estimated
    np.testing.assert_allclose(det.tip_px, [330.0, 260.0])
