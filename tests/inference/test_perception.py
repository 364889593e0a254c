"""Perception networks, decoding, weight checks and a training step (fast: small inputs, a few steps)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from services.inference import backend as be_mod
from services.inference import engine as eng
from services.inference.data import layer_mask, load_dataset, resample_columns, synthetic_dataset
from services.inference.losses import keypoint_loss, layer_loss, soft_argmax
from services.inference.nets import (
    NULL_LOGIT,
    FusedBScanNet,
    KeypointNet,
    LayerNet,
    ResNet18Encoder,
    build_net,
    count_params,
)
from services.inference.postprocess import (
    LayerRows,
    decode_keypoints,
    extract_layers,
    full_to_net,
    gaussian_heatmap,
    layers_to_full,
    net_to_full,
)

torch.set_num_threads(2)


def test_encoder_is_resnet18():
    enc = ResNet18Encoder(3)
    # ResNet-18 without fc: 11,176,512 parameters (torchvision's resnet18 minus its 513,000-parameter fc)
    assert count_params(enc) == 11_176_512
    feats = enc(torch.zeros(1, 3, 64, 96))
    assert [f.shape[1] for f in feats] == [64, 64, 128, 256, 512]
    assert [f.shape[-1] for f in feats] == [48, 24, 12, 6, 3]


@pytest.mark.parametrize(
    "net,c,out", [(KeypointNet(3), 3, 2), (KeypointNet(1), 1, 2), (LayerNet(1), 1, 3), (FusedBScanNet(1), 1, 5)]
)
def test_outputs_at_input_size(net, c, out):
    with torch.no_grad():
        y = net.eval()(torch.zeros(1, c, 96, 64))
    assert y.shape == (1, out, 96, 64)


def test_subpixel_decoding_on_gaussian_maps():
    rng = np.random.default_rng(0)
    errs_soft, errs_arg = [], []
    for _ in range(20):
        xy = rng.uniform(10, 50, size=2)
        logits = np.log(gaussian_heatmap(60, 60, tuple(xy), 1.0) * 1e4 + 1e-9)[None]
        kp = decode_keypoints(logits)
        errs_soft.append(np.linalg.norm(kp.xy[0] - xy))
        errs_arg.append(np.linalg.norm(np.round(xy) - xy))
        assert kp.confidence[0] > 0.5
    assert np.mean(errs_soft) < 0.02 and np.mean(errs_arg) > 0.2


def test_confidence_low_on_empty_and_ambiguous_maps():
    empty = np.full((1, 120, 160), NULL_LOGIT - 5.0)
    assert decode_keypoints(empty).confidence[0] < 0.01
    flat = np.zeros((1, 120, 160))
    assert decode_keypoints(flat).confidence[0] < 0.01
    two = np.log(gaussian_heatmap(60, 60, (15, 15), 1.0) + gaussian_heatmap(60, 60, (45, 45), 1.0) + 1e-12)
    assert decode_keypoints(two[None] + 20).confidence[0] < 0.6


def test_coordinate_mapping_round_trip():
    x = np.array([0.0, 10.3, 319.0])
    assert np.allclose(full_to_net(net_to_full(x, 2.0), 2.0), x)
    assert net_to_full(0.0, 2.0) == pytest.approx(0.5)  # half-res pixel 0 covers full-res pixels 0 and 1


def test_layer_rows_from_mask_logits():
    h, w = 100, 40
    ilm = 30 + 5 * np.sin(np.arange(w) / 7.0)
    rpe = ilm + 25.3
    ilm[5] = np.nan  # no layer on this A-line
    mask = layer_mask(ilm[None].astype(np.float32), rpe[None].astype(np.float32), h, scale=1.0)[0]
    assert (mask[:, 5] != 1).all() and (mask == 2).any()
    # logits from a smooth probability picture of the bands
    rows = np.arange(h)[:, None]
    logits = np.zeros((3, h, w))
    logits[1] = np.where(np.isfinite(ilm), -((rows - np.nan_to_num(ilm)) ** 2) / 2.0 + 6, -10)
    logits[2] = -((rows - rpe) ** 2) / 2.0 + 6
    out = extract_layers(logits)
    assert not out.ilm_valid[5] and np.isnan(out.ilm_row[5])
    ok = np.isfinite(ilm)
    assert np.abs(out.ilm_row[ok] - ilm[ok]).max() < 0.1
    assert np.abs(out.rpe_row - rpe).max() < 0.1
    full = layers_to_full(out, 2.0, 2 * w)
    assert full.ilm_row.shape == (2 * w,)
    assert not full.ilm_valid[10] and not full.ilm_valid[11]  # both full-res columns of invalid column 5
    assert full.rpe_valid.all()
    assert np.allclose(full.rpe_row[20], net_to_full(out.rpe_row[10], 2.0), atol=1.0)


def test_resample_columns_marks_partial_layers_missing():
    rows = np.array([[10.0, 12.0, np.nan, 20.0]])
    r = resample_columns(rows, 2.0)
    assert r[0, 0] == pytest.approx(full_to_net(11.0, 2.0)) and np.isnan(r[0, 1])


def test_keypoint_loss_targets_null_bin_when_not_visible():
    logits = torch.full((2, 2, 20, 20), -20.0)
    xy = torch.tensor([[[5.0, 5.0], [15.0, 5.0]]] * 2)
    vis = torch.tensor([False, False])
    low, _ = keypoint_loss(logits, xy, vis)
    high, _ = keypoint_loss(logits + 25.0, xy, vis)
    assert float(low) < 0.01 < float(high)


def test_hard_example_term_weighs_the_batch_s_worst_images():
    # Eight images without a needle: seven the net reads as empty, one it claims a tip on.
    logits = torch.full((8, 2, 20, 20), -20.0)
    logits[3] += 25.0
    xy = torch.zeros((8, 2, 2))
    vis = torch.zeros(8, dtype=torch.bool)
    plain, parts = keypoint_loss(logits, xy, vis)
    hard, hparts = keypoint_loss(logits, xy, vis, hard_weight=1.0)
    assert "hard" not in parts
    # The quarter of the batch (two images) holds the false claim: its mean is four times the batch's.
    assert hparts["hard"] == pytest.approx(4 * parts["ce"], rel=1e-3)
    assert float(hard) == pytest.approx(float(plain) + hparts["hard"], rel=1e-5)


def test_a_negative_hard_example_weight_is_refused(capsys):
    from services.inference.train import parse_args

    with pytest.raises(SystemExit) as exc:
        parse_args(["bscan", "--data", "d", "--hard-weight", "-1"])
    assert exc.value.code == 2 and "--hard-weight" in capsys.readouterr().err


def test_soft_argmax_and_spacing_term():
    maps = torch.from_numpy(
        np.log(np.stack([gaussian_heatmap(40, 40, (10, 20), 1.0), gaussian_heatmap(40, 40, (30, 20), 1.0)]) + 1e-12)
    )[None].float()
    pts = soft_argmax(maps)
    assert torch.allclose(pts[0], torch.tensor([[10.0, 20.0], [30.0, 20.0]]), atol=1e-3)
    xy = pts.clone()
    _, parts_ok = keypoint_loss(maps, xy, torch.tensor([True]), spacing_net_px=20.0)
    _, parts_bad = keypoint_loss(maps, xy, torch.tensor([True]), spacing_net_px=40.0)
    assert parts_ok["spacing"] < 1e-4 < parts_bad["spacing"]


def test_training_steps_reduce_loss_on_toy_batch():
    torch.manual_seed(0)
    ds = synthetic_dataset("bscan", 4, seed=1, scale=1.0, size=(64, 64))
    ds.visible[:] = True
    net = FusedBScanNet(1)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    x = (torch.from_numpy(ds.images).float() - eng.PIXEL_MEAN) / eng.PIXEL_STD
    xy = torch.from_numpy(np.stack([ds.tip, ds.base], 1)).float()
    vis = torch.from_numpy(ds.visible)
    mask = torch.from_numpy(layer_mask(ds.ilm_row, ds.rpe_row, 64, 1.0))

    def loss_now() -> torch.Tensor:
        y = net(x)
        return keypoint_loss(y[:, :2], xy, vis, spacing_net_px=20.0)[0] + layer_loss(y[:, 2:], mask)[0]

    first = float(loss_now().detach())
    for _ in range(10):
        opt.zero_grad()
        loss_now().backward()
        opt.step()
    assert float(loss_now().detach()) < 0.7 * first


def _write_shards(tmp_path, kind: str, n: int = 3):
    ds = synthetic_dataset(kind, n, seed=3, scale=1.0)
    if kind == "microscope":
        arrays = {"images": ds.images.transpose(0, 2, 3, 1)}
    else:
        arrays = {"images": ds.images[:, 0], "ilm_row": ds.ilm_row, "rpe_row": ds.rpe_row}
    np.savez(tmp_path / f"{kind}_000.npz", tip_px=ds.tip, base_px=ds.base, visible=ds.visible, **arrays)
    (tmp_path / "meta.json").write_text(json.dumps({"seed": 3, "eyes": [0]}))
    return ds


@pytest.mark.parametrize("kind", ["microscope", "bscan"])
def test_loader_reads_contract_format(tmp_path, kind):
    full = _write_shards(tmp_path, kind)
    ds = load_dataset(str(tmp_path), kind, scale=2.0)
    expect = (3, 3, 240, 320) if kind == "microscope" else (3, 1, 512, 256)
    assert ds.images.shape == expect and ds.images.dtype == np.uint8
    assert np.allclose(net_to_full(ds.tip, 2.0), full.tip, atol=1e-4)
    assert ds.meta == {"seed": 3, "eyes": [0]}
    if kind == "bscan":
        assert ds.ilm_row.shape == (3, 256) and ds.ilm_full.shape == (3, 512)


def _tiny_weights(tmp_path, net: str = "layers") -> str:
    model = LayerNet(1)
    path = tmp_path / f"{net}.pt"
    torch.save({k: v.half() if v.is_floating_point() else v for k, v in model.state_dict().items()}, path)
    card = {"net": net, "arch_kind": net, "scale": 2.0, "full_size": [1024, 512], "sha256": eng.sha256_file(str(path))}
    (tmp_path / f"{net}.json").write_text(json.dumps(card))
    return str(path)


def test_corrupt_or_missing_weights_raise_clear_error(tmp_path):
    path = _tiny_weights(tmp_path)
    eng.load_weights("layers", str(tmp_path))  # intact: loads
    with open(path, "r+b") as f:
        f.seek(100)
        f.write(b"\x00\x01\x02\x03")
    with pytest.raises(eng.WeightsError) as e:
        eng.load_weights("layers", str(tmp_path))
    msg = str(e.value)
    assert "layers.pt" in msg and "corrupt" in msg and "eyesurg train layers" in msg
    os.remove(path)
    with pytest.raises(eng.WeightsError, match=r"missing.*eyesurg train layers"):
        eng.load_weights("layers", str(tmp_path))
    with pytest.raises(eng.WeightsError, match=r"microscope.json is missing.*eyesurg train microscope"):
        eng.load_weights("microscope", str(tmp_path))


def test_segmenter_returns_full_resolution_rows(tmp_path):
    _tiny_weights(tmp_path)
    seg = eng.LayerSegmenter(str(tmp_path), eng.Backend("cpu", "fp32", False))
    out = seg.segment(np.zeros((1024, 512), np.uint8))
    assert out.ilm_row.shape == out.rpe_row.shape == out.valid.shape == (512,)
    assert out.valid.dtype == bool
    with pytest.raises(ValueError, match="1024x512"):
        seg.segment(np.zeros((512, 256), np.uint8))


def test_runner_output_is_row_major_with_channels_last(tmp_path):
    # Post-processing on a strided (channels_last) view ran 3-15x slower; the runner hands out row-major.
    _tiny_weights(tmp_path)
    seg = eng.LayerSegmenter(str(tmp_path), eng.Backend("cpu", "fp32", True))
    y = seg.forward(np.zeros((1024, 512), np.uint8))
    assert y.shape[0] == 3 and y.flags["C_CONTIGUOUS"]


def test_graph_path_matches_the_eager_network(tmp_path):
    _tiny_weights(tmp_path)
    img = np.random.default_rng(0).integers(0, 255, (1024, 512), dtype=np.uint8)
    eager = eng.LayerSegmenter(str(tmp_path), eng.Backend("cpu", "fp32", False))
    graph = eng.LayerSegmenter(str(tmp_path), eng.Backend("cpu", "fp32", False, graph=True))
    assert isinstance(graph.model, torch.jit.ScriptModule) and not isinstance(eager.model, torch.jit.ScriptModule)
    np.testing.assert_allclose(graph.forward(img), eager.forward(img), atol=1e-3)
    with pytest.raises(ValueError, match="1024x512"):  # the graph is only valid at the size it was traced at
        graph.segment(np.zeros((512, 256), np.uint8))


def test_graph_that_cannot_freeze_falls_back_to_eager(tmp_path, monkeypatch):
    _tiny_weights(tmp_path)

    def refuse(*a, **k):
        raise RuntimeError("no TorchScript here")

    monkeypatch.setattr(eng, "freeze_for_inference", refuse)
    seg = eng.LayerSegmenter(str(tmp_path), eng.Backend("cpu", "fp32", False, graph=True))
    assert not seg.backend.graph and not isinstance(seg.model, torch.jit.ScriptModule)
    assert seg.segment(np.zeros((1024, 512), np.uint8)).ilm_row.shape == (512,)


def test_backend_selection(tmp_path, monkeypatch):
    monkeypatch.setenv("EYESURG_CACHE_DIR", str(tmp_path))
    calls = []

    def ort_fastest():
        calls.append(1)
        return {"fp32": 0.2, "bf16": 0.3, "fp32-graph": 0.15, "onnxruntime": 0.1}

    assert be_mod.measured_cpu_path(1, "paper", ort_fastest) == "onnxruntime" and len(calls) == 1
    assert be_mod.measured_cpu_path(1, "paper", lambda: {"bf16": 0.1}) == "onnxruntime"  # cached: not measured again
    assert be_mod.measured_cpu_path(3, "paper", lambda: {"fp32": 0.1, "bf16": 0.2}) == "fp32"  # another thread count
    assert be_mod.measured_cpu_path(1, "student", lambda: {"fp32": 0.3, "bf16-graph": 0.2}) == "bf16-graph"
    cache = json.loads((tmp_path / "cpu_backend.json").read_text())
    assert len(cache) == 3 and all(be_mod.cpu_model() in k for k in cache)
    be = be_mod.select_backend("cpu", "auto", threads=1)
    assert be.runtime == "onnxruntime" and be.autocast_dtype is None  # what the cache holds at 1 thread
    be = be_mod.select_backend("cpu", "auto", threads=1, size="student")
    assert (be.precision, be.graph, be.channels_last, be.path) == ("bf16", True, True, "bf16-graph")
    assert be_mod.select_backend("cpu", "fp32").autocast_dtype is None
    assert be_mod.select_backend("cpu", "onnxruntime").path == "onnxruntime"


def test_cpu_paths_are_timed_on_this_machine():
    times = be_mod.time_cpu_paths("student", repeats=1, threads=1)
    assert set(times) == set(be_mod.CPU_PATHS) and all(t > 0 for t in times.values())


def test_onnxruntime_path_matches_eager(tmp_path):
    """The ONNX Runtime path runs the same network: logits agree with the eager fp32 module's."""
    for net in ("microscope", "layers"):
        model = build_net(net, "student").eval()
        card = {"scale": 2.0, "full_size": [480, 640] if net == "microscope" else [1024, 512]}
        cls = eng.MicroscopeDetector if net == "microscope" else eng.LayerSegmenter
        eager = cls(str(tmp_path), eng.Backend("cpu", "fp32", False), model=model, card=card)
        ort = cls(str(tmp_path), be_mod.cpu_path_backend("onnxruntime", 1), model=model, card=card)
        img = np.random.default_rng(0).integers(
            0, 255, (*card["full_size"], 3) if net == "microscope" else card["full_size"], np.uint8
        )
        ye, yo = eager.forward(img), ort.forward(img)
        assert ye.shape == yo.shape and np.abs(ye - yo).max() < 1e-3 * max(1.0, float(np.abs(ye).max()))


def test_train_cli_writes_weights_and_card_the_engine_loads(tmp_path):
    from services.inference.train import main_train

    for split, seed in (("train", 1), ("train_extra", 3), ("test", 2)):
        d = tmp_path / split
        d.mkdir()
        ds = synthetic_dataset("bscan", 4 if split == "train_extra" else 8, seed=seed, scale=1.0, size=(128, 64))
        np.savez(
            d / "bscan_000.npz",
            images=ds.images[:, 0],
            tip_px=ds.tip,
            base_px=ds.base,
            visible=ds.visible,
            ilm_row=ds.ilm_row,
            rpe_row=ds.rpe_row,
        )
    out = tmp_path / "models"
    rc = main_train(
        [
            "fused",
            "--data",
            str(tmp_path / "train"),
            str(tmp_path / "train_extra"),
            "--val",
            str(tmp_path / "test"),
            "--epochs",
            "1",
            "--batch-size",
            "4",
            "--out",
            str(out),
            "--ckpt-dir",
            str(tmp_path / "runs"),
            "--no-progress",
            "--precision",
            "fp32",
            "--int8-weights",
        ]
    )
    assert rc == 0
    card = json.loads((out / "fused.json").read_text())
    assert card["weight_storage"] == "int8 per output channel"
    assert card["sha256"] == eng.sha256_file(str(out / "fused.pt"))
    assert card["train_data"]["n"] == 12  # both training directories
    assert card["steps"] == 3 and card["full_size"] == [128, 64] and card["input_size"] == [1, 64, 32]
    assert "tip_median_px" in card["heldout_metrics"] and "ilm_mae_px" in card["heldout_metrics"]
    assert (out / "fused.md").read_text().startswith("# Model card: `fused`")
    det = eng.FusedBScanDetector(str(out), eng.Backend("cpu", "fp32", False))
    kp, layers = det.process(np.zeros((128, 64), np.uint8))
    assert layers.ilm_row.shape == (64,) and 0.0 <= kp.confidence <= 1.0


def test_fine_tuning_starts_from_the_shipped_weights():
    import torch

    from services.inference.nets import build_net
    from services.inference.train import _warm_line, warm_start

    model = build_net("bscan")
    assert warm_start("bscan", model, eng.DEFAULT_MODELS_DIR) == {"bscan": len(model.state_dict())}
    shipped, _ = eng.load_weights("bscan", eng.DEFAULT_MODELS_DIR)
    for k, v in shipped.state_dict().items():
        assert torch.equal(model.state_dict()[k], v), k
    assert "fine-tuned" in _warm_line("bscan", "models") and "`layers`" in _warm_line("fused", "models")


def test_crops_move_labels_and_drop_keypoints_outside():
    from services.inference.train import _crop, _keypoint_visibility

    ds = synthetic_dataset("bscan", 6, seed=4, scale=2.0, size=(256, 128))
    batch = {
        "images": ds.images,
        "tip": ds.tip,
        "base": ds.base,
        "visible": ds.visible,
        "ilm": ds.ilm_row,
        "rpe": ds.rpe_row,
    }
    out = _crop(batch, (40, 64), np.random.default_rng(0))
    assert out["images"].shape == (6, 1, 40, 64) and out["ilm"].shape == (6, 64)
    vis = _keypoint_visibility(out)
    for i in range(6):
        r0 = ds.tip[i, 1] - out["tip"][i, 1]
        c0 = ds.tip[i, 0] - out["tip"][i, 0]
        assert np.array_equal(out["images"][i, 0], ds.images[i, 0, int(r0) : int(r0) + 40, int(c0) : int(c0) + 64])
        inside = -0.5 <= out["tip"][i, 0] <= 63.5 and -0.5 <= out["tip"][i, 1] <= 39.5
        assert vis[i, 0] == (inside and ds.visible[i])
        r = out["ilm"][i]
        assert np.all(np.isnan(r) | ((r >= -0.5) & (r <= 39.5)))


def test_layer_continuity_rejects_jumps():
    from services.inference.postprocess import reject_outliers

    row = 50 + 0.1 * np.arange(100.0)
    row[40:44] = 20.0  # the needle taken for the ILM on four A-lines
    ok = reject_outliers(row, np.ones(100, bool))
    assert not ok[40:44].any() and ok[:40].all() and ok[44:].all()


def test_shadowed_a_lines_are_invalidated():
    from services.inference.postprocess import mark_shadowed

    w = 60
    img = np.full((100, w), 10, np.uint8)
    img[30:55, :] = 120  # retina between ILM (30) and RPE (52)
    img[30:55, 20:30] = 15  # the needle's shadow
    rows = LayerRows(
        ilm_row=np.full(w, 30.0), rpe_row=np.full(w, 52.0), ilm_valid=np.ones(w, bool), rpe_valid=np.ones(w, bool)
    )
    out = mark_shadowed(rows, img)
    assert not out.ilm_valid[20:30].any() and not out.rpe_valid[20:30].any()
    assert out.ilm_valid[:20].all() and out.ilm_valid[30:].all() and np.isnan(out.ilm_row[25])


def test_a_layer_drawn_on_the_needle_inside_its_shadow_is_dropped():
    from services.inference.postprocess import clean_layers

    w = 256
    img = np.full((200, w), 10, np.uint8)
    img[100:125, :] = 120  # retina: ILM 100, RPE 122
    img[100:125, 60:200] = 15  # the needle's shadow
    ilm = 100.0 + 0.05 * np.arange(w)  # a gentle slope stays
    ilm[120:130] = 20.0  # ILM put on the needle, in the shadow
    ilm[248:] = 20.0  # and an isolated run at the edge
    rows = LayerRows(ilm_row=ilm, rpe_row=np.full(w, 122.0), ilm_valid=np.ones(w, bool), rpe_valid=np.ones(w, bool))
    out = clean_layers(rows, img)
    assert not out.ilm_valid[120:130].any() and not out.ilm_valid[248:].any()
    assert out.ilm_valid[:60].all() and out.ilm_valid[200:240].all()
    assert np.allclose(out.ilm_row[:60], ilm[:60])


def test_epoch_score_prefers_fewer_failures_over_a_smaller_p95():
    from services.inference.train import score

    few = {"tip_median_px": 2.3, "tip_p95_px": 250.0, "tip_fail_rate": 0.05, "tip_unflagged_fail_rate": 0.005}
    many = {"tip_median_px": 2.3, "tip_p95_px": 120.0, "tip_fail_rate": 0.12, "tip_unflagged_fail_rate": 0.005}
    unflagged = {"tip_median_px": 2.0, "tip_p95_px": 120.0, "tip_fail_rate": 0.05, "tip_unflagged_fail_rate": 0.03}
    assert score("microscope", few) < score("microscope", many)
    assert score("microscope", few) < score("microscope", unflagged)


def test_epoch_score_counts_confident_tips_on_planes_that_miss_the_tip():
    from services.inference.train import score

    # The two first epochs of the tracking fine-tune: a slightly smaller median does not buy 42 % false alarms.
    epoch1 = {
        "tip_median_px": 0.834,
        "tip_fail_rate": 0.0,
        "tip_unflagged_fail_rate": 0.0,
        "good_rejected_rate": 0.0097,
        "not_visible_false_alarm": 0.4213,
    }
    epoch4 = {
        "tip_median_px": 0.878,
        "tip_fail_rate": 0.0,
        "tip_unflagged_fail_rate": 0.0,
        "good_rejected_rate": 0.0097,
        "not_visible_false_alarm": 0.1726,
    }
    assert score("bscan", epoch4) < score("bscan", epoch1)
    assert score("bscan", {**epoch4, "not_visible_false_alarm": float("nan")}) < score("bscan", epoch4)


def test_shadowed_a_lines_lose_their_layer_labels_for_training():
    from services.inference.train import hide_shadowed_layers

    ds = synthetic_dataset("bscan", 2, seed=4, scale=2.0)
    w_full = ds.ilm_row.shape[1] * 2
    ds.shadow_full = np.zeros((2, w_full), bool)
    ds.shadow_full[0, 100:111] = True  # full-res A-lines 100..110 -> network columns 50..55
    before = ds.ilm_row.copy()
    assert hide_shadowed_layers(ds) == 6
    assert np.isnan(ds.ilm_row[0, 50:56]).all() and np.isnan(ds.rpe_row[0, 50:56]).all()
    keep = np.ones_like(before, bool)
    keep[0, 50:56] = False
    np.testing.assert_array_equal(ds.ilm_row[keep], before[keep])


def test_int8_weight_storage_halves_the_file_and_loads_close_to_the_original(tmp_path):
    from services.inference.train import save_weights

    torch.manual_seed(0)
    model = LayerNet(1).eval()
    save_weights(model, str(tmp_path / "fp16.pt"))
    save_weights(model, str(tmp_path / "int8.pt"), int8=True)
    assert os.path.getsize(tmp_path / "int8.pt") < 0.6 * os.path.getsize(tmp_path / "fp16.pt")
    back, n_int8 = eng.load_state_into(LayerNet(1).eval(), str(tmp_path / "int8.pt"))
    assert n_int8 > 20  # every convolution
    x = torch.randn(1, 1, 64, 64)
    with torch.inference_mode():
        ref, got = model(x), back(x)
    assert float((got - ref).abs().max()) < 0.05 * float(ref.abs().max())


def test_auto_size_runs_a_student_only_where_its_gate_passed(tmp_path):
    """``size="auto"``: per network, the student where its card says it passed its gate, else the paper's."""
    assert eng.resolve_size("auto", "cpu", str(tmp_path), "microscope") == "paper"  # no student at all
    for net, ships in (("microscope", True), ("bscan", False)):
        (tmp_path / f"{net}-student.json").write_text(json.dumps({"net": f"{net}-student", "gate": {"ships": ships}}))
    assert eng.resolve_size("auto", "cpu", str(tmp_path), "microscope") == "student"
    assert eng.resolve_size("auto", "cpu", str(tmp_path), "bscan") == "paper"  # its gate failed
    assert eng.resolve_size("auto", "cuda", str(tmp_path), "microscope") == "paper"  # the paper's nets on a GPU
    assert eng.resolve_size("student", "cpu", str(tmp_path), "bscan") == "student"  # asked for explicitly
    with pytest.raises(ValueError):
        eng.resolve_size("tiny")


def test_gate_without_a_student_or_held_out_set_says_so_and_writes_nothing(tmp_path, capsys):
    from services.inference.gate import main_gate

    assert main_gate(["bscan-student", "--val", str(tmp_path / "none"), "--models", str(tmp_path)]) == 2
    assert "bscan-student.json is missing" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_a_layer_student_is_judged_on_the_failures_of_a_layer_network():
    """Reporting "no layer" in the needle's shadow is what a layer network is taught: not a failure; lit
    A-lines missed, a layer claimed in the shadow and far-off rows are."""
    from services.inference.gate import student_gate

    teacher = {"ilm_mae_px": 0.3, "rpe_mae_px": 0.38, "ilm_p95_px": 0.8, "rpe_p95_px": 0.9}
    teacher |= {"layer_missed_rate": 0.393, "layer_missed_rate_unshadowed": 0.0018}
    teacher |= {"layer_shadow_claimed_valid_rate": 0.02, "layer_outlier_rate": 0.003}
    student = {**teacher, "ilm_mae_px": 0.32, "layer_missed_rate": 0.396}  # a few more shadowed A-lines empty
    assert student_gate("layers", student, teacher)["ships"]
    for failure in ("layer_missed_rate_unshadowed", "layer_shadow_claimed_valid_rate", "layer_outlier_rate"):
        worse = {**student, failure: teacher[failure] * 1.5}
        assert not student_gate("layers", worse, teacher)["ships"], failure
    assert not student_gate("layers", {**student, "ilm_mae_px": 0.34}, teacher)["ships"]


def test_a_student_ships_only_where_it_passes_on_every_held_out_set():
    from services.inference.gate import combined, gate_lines, student_gate

    teacher = {"tip_median_px": 1.0, "tip_p95_px": 4.0, "base_median_px": 2.0, "base_p95_px": 8.0}
    teacher |= {"tip_fail_rate": 0.02, "tip_unflagged_fail_rate": 0.01}
    teacher |= {"good_rejected_rate": 0.005, "not_visible_false_alarm": 0.03}
    standard = {**student_gate("microscope", teacher, teacher), "val": "data/a", "n": 10}
    glare = {**student_gate("microscope", {**teacher, "tip_fail_rate": 0.05}, teacher), "val": "data/b", "n": 4}
    assert standard["ships"] and not glare["ships"]
    assert combined([standard])["ships"] and "more" not in combined([standard])
    both = combined([standard, glare])
    assert not both["ships"] and both["val"] == "data/a" and both["more"][0]["val"] == "data/b"
    text = "\n".join(gate_lines(both))
    assert "does not ship" in text and "`data/a` (10 images): passed" in text
    assert "`data/b` (4 images): not passed" in text and "| tip_fail_rate | 0.05 | 0.02 | 0.02 | no |" in text
