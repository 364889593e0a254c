"""The B-scan row window: where it is placed, when it falls back to the whole B-scan, and that results come
back in whole-B-scan rows through the engine and the inference node."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import torch

from services.inference import engine as eng
from services.inference.nets import LayerNet
from services.inference.node import InferenceNode
from services.inference.window import RowWindow, WindowConfig
from shared import messages as m
from shared import topics as tp
from shared.bus import LocalBus, LocalHub
from shared.clock import SimClock

torch.set_num_threads(2)


def _layers(ilm: float, rpe: float, n: int = 512, valid: float = 1.0):
    v = np.zeros(n, bool)
    v[: int(valid * n)] = True
    return np.full(n, ilm), np.full(n, rpe), v


def test_window_holds_tip_base_and_layers_with_margin():
    c = WindowConfig(height=512, margin=48, full_every=100)
    w = RowWindow(c)
    assert w.choose(1024) is None  # nothing seen yet: the whole B-scan
    ilm, rpe, v = _layers(500.0, 580.0)
    ilm[:10] = 470.0  # the ILM's extent across the B-scan counts, not its mean
    w.update((256.0, 430.0), (150.0, 400.0), 0.9, ilm, rpe, v)
    r0, r1 = w.choose(1024)
    assert r1 - r0 == 512 and r0 % 2 == 0
    assert r0 <= 400 - 48 and r1 >= 580 + 48
    # Near the bottom of the B-scan the window is clipped inside it.
    w.update((256.0, 950.0), (150.0, 900.0), 0.9, *_layers(960.0, 1000.0))
    assert w.choose(1024) == (512, 1024)


@pytest.mark.parametrize("case", ["unconfident", "no_layers", "too_tall", "nan_tip"])
def test_window_falls_back_to_the_whole_bscan(case):
    w = RowWindow(WindowConfig(height=512, margin=48, full_every=100))
    tip, base, conf, layers = (256.0, 430.0), (150.0, 400.0), 0.9, _layers(500.0, 580.0)
    if case == "unconfident":
        conf = 0.1
    elif case == "no_layers":
        layers = _layers(500.0, 580.0, valid=0.1)
    elif case == "too_tall":
        tip, base = (256.0, 60.0), (150.0, 30.0)  # far above the retina: the span does not fit
    else:
        tip = (float("nan"), float("nan"))
    w.update(tip, base, conf, *layers)
    assert w.choose(1024) is None


def test_window_looks_whole_when_the_scan_is_held_and_every_nth_bscan():
    c = WindowConfig(height=512, full_every=4)
    w = RowWindow(c)
    res = ((256.0, 430.0), (150.0, 400.0), 0.9, *_layers(500.0, 580.0))
    picks = []
    for _ in range(12):
        picks.append(w.choose(1024) is not None)
        w.update(*res)
    assert picks == [False, True, True, True] * 3  # every 4th whole
    assert w.choose(1024, stale=True) is None and w.choose(1024, tracking=False) is None
    assert w.choose(512) is None  # another B-scan size
    assert not RowWindow(WindowConfig(height=0)).enabled


def _tiny_layers(tmp_path) -> None:
    model = LayerNet(1)
    torch.save({k: v.half() for k, v in model.state_dict().items()}, tmp_path / "layers.pt")
    card = {
        "net": "layers",
        "arch_kind": "layers",
        "scale": 2.0,
        "full_size": [1024, 512],
        "sha256": eng.sha256_file(str(tmp_path / "layers.pt")),
    }
    (tmp_path / "layers.json").write_text(json.dumps(card))


@pytest.mark.parametrize("graph", [False, True])
def test_windowed_segmentation_reports_whole_bscan_rows(tmp_path, graph):
    _tiny_layers(tmp_path)
    seg = eng.LayerSegmenter(str(tmp_path), eng.Backend("cpu", "fp32", False, graph=graph), window_rows=512)
    img = np.random.default_rng(1).integers(0, 255, (1024, 512), dtype=np.uint8)
    whole_of_band = eng.LayerSegmenter(str(tmp_path), eng.Backend("cpu", "fp32", False), window_rows=512)
    band = whole_of_band.forward(whole_of_band.resize(img[300:812], allow_rows=True), resized=True)
    y = seg.forward(seg.resize(img[300:812], allow_rows=True), resized=True)
    np.testing.assert_allclose(y, band, atol=1e-3)
    if graph:  # one frozen graph per input size, both made at load
        assert set(seg._graphs) == {(512, 256), (256, 256)}
    out = seg.segment(img, (300, 812))
    ref = eng._layers_from_logits(band, 2.0, 512, whole_of_band.resize(img[300:812], allow_rows=True))
    np.testing.assert_allclose(out.ilm_row[out.ilm_valid], ref.ilm_row[ref.ilm_valid] + 300)
    with pytest.raises(ValueError, match="1024x512"):
        seg.segment(img, (300, 556))  # only the configured window height


class _RecordingEngine:
    """Reports a tip at row 430 and layers at 500-580 in whole-B-scan rows; records the windows asked for."""

    bscan_window_rows = 512

    def __init__(self) -> None:
        self.windows: list[tuple[int, int] | None] = []

    def detect_microscope(self, image):  # pragma: no cover - not used here
        raise AssertionError

    def process_bscan(self, bscan, rows=None):
        self.windows.append(rows)
        kp = eng.KeypointResult((256.0, 430.0), (150.0, 400.0), 0.9, 0.9)
        ilm, rpe, v = _layers(500.0, 580.0)
        return kp, eng.LayerResult(ilm, rpe, v, v.copy())


def test_inference_node_follows_with_a_window_and_looks_whole_at_held_scans():
    hub, clock = LocalHub(), SimClock(0.0)
    engine = _RecordingEngine()
    node = InferenceNode(LocalBus("inference", hub, clock=clock), engine)
    pub = LocalBus("oct", hub, clock=clock).publisher(tp.BSCAN)
    out = LocalBus("robot", hub, clock=clock).subscribe(tp.BSCAN_PERCEPTION)
    for k, stale in enumerate([False, False, False, True, False]):
        geom = m.ScanGeometry(tracking=not stale, stale=stale)
        pub.put(m.BScan(header=m.Header("oct", k, time.time()), image=np.zeros((1024, 512), np.uint8), geometry=geom))
        assert node.process_bscan(timeout=0)
        perc = out.recv(0)
        assert perc is not None and perc.tip_px[1] == pytest.approx(430.0)
    assert engine.windows[0] is None and engine.windows[3] is None
    assert engine.windows[1] == engine.windows[2] == engine.windows[4] is not None
    assert node.rate_info()["bscan.windowed_fraction"] == "0.60"


def test_eval_window_compares_window_and_whole_on_labelled_bscans(tmp_path, capsys):
    """On twin B-scans (held-out eyes) with the shipped weights, the windowed look is as accurate as the whole."""
    from services.inference.eval_window import main
    from shared.twin.dataset import main_dataset as dataset_main

    assert dataset_main(["--kind", "bscan", "--split", "test", "--n", "8", "--out", str(tmp_path), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["--val", str(tmp_path), "--threads", "2"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n"] == 8 and out["rows"] == 512
    assert out["n_windowed"] >= 2, out  # the twin's default pose mix is mostly near the retina
    for k in ("ilm_mae_px", "rpe_mae_px"):
        assert out["window"][k] < 1.0 and abs(out["window"][k] - out["whole"][k]) < 0.3, out
