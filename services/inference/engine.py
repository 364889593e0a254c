"""The perception engine: trained networks loaded, checked and run on numpy images, with no I/O beyond
reading the weights.  ``services/inference/service.py`` wraps this in the bus.

* ``MicroscopeDetector.detect(image)`` -- (480, 640, 3) uint8 RGB -> needle tip/base in full-res (u, v) px.
* ``BScanDetector.detect(bscan)`` -- (1024, 512) uint8 B-scan (rows = depth) -> tip/base as (col, row) px.
* ``LayerSegmenter.segment(bscan)`` -- ILM and RPE row per A-line (512,), with validity flags.
* ``FusedBScanDetector`` -- the option beside the paper: one network for B-scan keypoints and layers.
* ``PerceptionEngine`` -- the three (or microscope + fused) together on one backend; the layer net can look
  at a row window of the B-scan only (``window.py`` places it, ``eval_window.py`` measures it).

Weights live in ``models/<name>.pt`` (fp16 state dict; the fused net's convolutions int8 per channel) with a
card ``models/<name>.json`` that records the architecture, input resolution and the file's sha256; loading
refuses a missing or corrupt file with a ``WeightsError`` naming the file and the command that retrains it.
Each net has the paper's size and a student (``nets.SIZES``); ``size="auto"`` runs the paper's on a GPU and
on a CPU each network's student where it passed its gate against its teacher (``student_ships``).

Backend (``backend.py``): CUDA in fp16 with channels_last; on a CPU the path (fp32 or bf16, eager or frozen
graph, or ONNX Runtime) measured fastest on this machine at the first start and cached.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
import torch

from .backend import (
    ONNXRUNTIME,
    Backend,
    freeze_for_inference,
    select_backend,
)
from .nets import build_net, model_name
from .postprocess import clean_layers, decode_keypoints, extract_layers, layers_to_full, net_to_full

log = logging.getLogger(__name__)

DEFAULT_WINDOW_ROWS = 512  # B-scan row window (full-res rows; half the B-scan): see window.py
DEFAULT_MODELS_DIR = os.path.join(
    os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "models"
)
# Image normalisation used in training and inference (uint8 -> roughly zero mean, unit spread).
PIXEL_MEAN = 127.5
PIXEL_STD = 64.0


class WeightsError(RuntimeError):
    """Weights missing, unreadable or not matching their card's sha256."""


#: Each student's training runs, in order (each later one from the weights the one before left in models/).
#: Each student's training stages: (datasets beside its teacher's, arguments); later stages start from the
#: earlier one's weights (``--init-from models``).
STUDENT_STAGES: dict[str, tuple[tuple[tuple[str, ...], str], ...]] = {
    "microscope": (
        ((), "--lr 1e-3 --max-minutes 130"),
        ((), "--init-from models --lr 5e-4 --max-minutes 75"),
        (
            ("data/microscope_extra", "data/microscope_glint"),
            "--init-from models --lr 3e-4 --hard-weight 1.0 --max-minutes 62",
        ),
    ),
    "layers": (((), "--lr 1e-3 --max-minutes 25"),),
    "bscan": (((), "--lr 1e-3 --max-minutes 50"),),
    "fused": (((), "--lr 1e-3 --max-minutes 130"),),
}
#: How the student stages' own datasets are made (training eyes, seeds apart from the teacher's).
STUDENT_DATASETS: dict[str, str] = {
    "data/microscope_extra": "eyesurg dataset --kind microscope --n 1600 --seed 11 --out data/microscope_extra",
    "data/microscope_glint": "eyesurg dataset --kind microscope --n 1400 --seed 13 --mix glint --out data/microscope_glint",
}


def _student_command(net: str) -> str:
    """How a student is trained on its teacher's data and judged against it on its held-out set."""
    kind = net.removesuffix("-student")
    teacher = retrain_command(kind).split(" && eyesurg train ")[0]
    data: tuple[str, ...]
    if kind == "microscope":
        val, data, crop = (
            "data/microscope_test --val-limit 300",
            ("data/microscope_train", "data/microscope_approach"),
            "176 240",
        )
    elif kind == "layers":
        val, data, crop = "data/bscan_test", ("data/bscan_train", "data/bscan_approach"), "256 256"
    else:
        val, crop = "data/bscan_tracking_test", "256 256"
        data = ("data/bscan_train", "data/bscan_approach", "data/bscan_tracking", "data/bscan_tracking_approach")
    extra = sorted({d for more, _ in STUDENT_STAGES[kind] for d in more})
    datasets = "".join(f" && {STUDENT_DATASETS[d]}" for d in extra)
    runs = " && ".join(
        f"eyesurg train {kind} --size student --data {' '.join((*data, *more))} --crop {crop} --val {val} --epochs 40 {stage}"
        for more, stage in STUDENT_STAGES[kind]
    )
    # The gate judges on the whole held-out set (the microscope's 2000 images; epochs are scored on 300 of them).
    return f"{teacher}{datasets} && {runs} && eyesurg gate {net} --val {val.split()[0]}"


def retrain_command(net: str) -> str:
    """How the shipped weights were made (datasets from ``eyesurg dataset``, see README "Perception")."""
    if net.endswith("-student"):
        return _student_command(net)
    if net == "microscope":
        return (
            "eyesurg dataset --kind microscope --out data/microscope_train && "
            "eyesurg dataset --kind microscope --split test --out data/microscope_test && "
            "eyesurg dataset --kind microscope --n 1200 --seed 7 --mix approach --out data/microscope_approach && "
            "eyesurg train microscope --data data/microscope_train data/microscope_approach "
            "--val data/microscope_test --epochs 40 --max-minutes 100 --crop 176 240"
        )
    data = (
        "eyesurg dataset --kind bscan --out data/bscan_train && "
        "eyesurg dataset --kind bscan --split test --n 300 --out data/bscan_test && "
        "eyesurg dataset --kind bscan --n 600 --seed 17 --mix approach --out data/bscan_approach && "
    )
    minutes = {"bscan": 76, "layers": 48, "fused": 45}.get(net, 60)
    # From the shipped bscan + layers nets; int8 weights keep all four files under 100 MB.
    warm = " --init-from models --lr 1e-4 --int8-weights" if net == "fused" else ""
    first = (
        f"eyesurg train {net} --data data/bscan_train data/bscan_approach --val data/bscan_test "
        f"--epochs 60 --max-minutes {minutes} --crop 256 256{warm}"
    )
    if net != "bscan":
        return data + first
    # Then fine-tuned on B-scans lined up as the live tracker lines them up (tip anywhere along the central
    # part of the line, grazing planes): on those the first weights rejected 15 % of visible tips.
    tracking = (
        "eyesurg dataset --kind bscan --n 700 --seed 23 --scans tracking --out data/bscan_tracking && "
        "eyesurg dataset --kind bscan --n 500 --seed 29 --mix approach --scans tracking "
        "--out data/bscan_tracking_approach && "
        "eyesurg dataset --kind bscan --split test --n 300 --mix approach --scans tracking "
        "--out data/bscan_tracking_test && "
    )
    return (
        data + tracking + first + " && eyesurg train bscan --data data/bscan_train data/bscan_approach "
        "data/bscan_tracking data/bscan_tracking_approach --val data/bscan_tracking_test --epochs 60 "
        "--max-minutes 30 --crop 256 256 --init-from models --lr 1e-4"
    )


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_card(net: str, models_dir: str = DEFAULT_MODELS_DIR) -> dict[str, Any]:
    path = os.path.join(models_dir, f"{net}.json")
    if not os.path.exists(path):
        raise WeightsError(f"model card {path} is missing; retrain the network with `{retrain_command(net)}`")
    with open(path) as f:
        return json.load(f)


def load_weights(net: str, models_dir: str = DEFAULT_MODELS_DIR) -> tuple[torch.nn.Module, dict[str, Any]]:
    """Build network ``net``, load ``models/<net>.pt`` after checking its sha256 against ``models/<net>.json``."""
    card = load_card(net, models_dir)
    path = os.path.join(models_dir, f"{net}.pt")
    if not os.path.exists(path):
        raise WeightsError(f"weights {path} are missing; retrain the network with `{retrain_command(net)}`")
    digest = sha256_file(path)
    if digest != card.get("sha256"):
        raise WeightsError(
            f"weights {path} are corrupt (sha256 {digest[:12]}... but its card {net}.json says "
            f"{str(card.get('sha256'))[:12]}...); retrain the network with `{retrain_command(net)}`"
        )
    try:
        model, _ = load_state_into(build_net(card.get("arch_kind", net), card.get("arch_size", "paper")), path)
    except Exception as e:  # a file whose hash matches but does not fit the architecture
        raise WeightsError(
            f"weights {path} do not load ({e}); retrain the network with `{retrain_command(net)}`"
        ) from e
    return model.eval(), card


INT8_SCALE_SUFFIX = ".__int8_scale"  # a weight stored as int8 has its per-output-channel scale under this key


def load_state_into(model: torch.nn.Module, path: str) -> tuple[torch.nn.Module, int]:
    """Load a state dict saved by ``train.save_weights`` (fp16, or int8 weights with per-channel scales)
    into ``model`` as float32; returns the model and how many tensors were stored as int8."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    out, n_int8 = {}, 0
    for k, v in state.items():
        if k.endswith(INT8_SCALE_SUFFIX):
            continue
        scale = state.get(k + INT8_SCALE_SUFFIX)
        if scale is not None:
            out[k] = v.float() * scale.float()
            n_int8 += 1
        else:
            out[k] = v.float() if v.is_floating_point() else v
    model.load_state_dict(out)
    return model, n_int8


class _Runner:
    """One network on one backend: preprocessing, forward pass, logits back as float32 numpy."""

    def __init__(
        self,
        net: str,
        models_dir: str = DEFAULT_MODELS_DIR,
        backend: Backend | None = None,
        model: torch.nn.Module | None = None,
        card: dict[str, Any] | None = None,
        window_rows: int = 0,
        crop: tuple[int, int] = (0, 0),
    ) -> None:
        if model is None:
            model, card = load_weights(net, models_dir)
        self.net = net
        self.card = card or {}
        self.scale = float(self.card.get("scale", 2.0))
        self.backend = backend or select_backend()
        self.window_rows = int(window_rows)  # full-res height of the row window also run (0: none)
        self.crop = (int(crop[0]), int(crop[1]))  # full-res (rows, cols) of the crop also run ((0, 0): none)
        self.eager = self.model = model.eval()
        self._graphs: dict[tuple[int, ...], torch.nn.Module] = {}  # frozen graph per network input size
        if self.backend.precision == "measure":
            self.backend = self._measure_precision()
        self._place()

    def _place(self) -> None:
        self._onnx: dict[tuple[int, ...], Any] = {}
        if self.backend.runtime == ONNXRUNTIME:
            self._place_onnx()
            return
        self.eager = self.eager.to(self.backend.device)
        if self.backend.channels_last:
            self.eager = self.eager.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # Module.to takes memory_format; torch's overloads omit it
        self.model = self.eager
        self._graphs = {}
        if self.backend.graph:
            inputs = self._inputs()
            try:
                for img in inputs:
                    small = self.resize(img, allow_rows=True)
                    self._graphs[small.shape[:2]] = freeze_for_inference(
                        self.eager, self.preprocess(small, True), self.backend
                    )
            except Exception as e:  # e.g. a device/precision TorchScript cannot freeze: the eager net still runs
                log.warning(
                    "%s: frozen graph unavailable on %s/%s (%s); running eager",
                    self.net,
                    self.backend.device,
                    self.backend.precision,
                    e,
                )
                self.backend = replace(self.backend, graph=False)
                self._graphs = {}
                return
            self.model = self._graphs[next(iter(self._graphs))]
            # TorchScript optimises on its first calls (0.8 and 0.5 s here against 0.3 s warm): pay that now,
            # not on the first live frames, whose detections would arrive stale.
            for img in inputs:
                for _ in range(3):
                    self.forward(self.resize(img, allow_rows=True), resized=True)

    def _inputs(self) -> list[np.ndarray]:
        """Full-resolution dummy images of every shape this runner is called with (whole, row window)."""
        full = self._dummy_input()
        out = [full] + ([full[: self.window_rows]] if self.window_rows else [])
        return out + ([full[: self.crop[0], : self.crop[1]]] if self.crop[0] and self.crop[1] else [])

    def _place_onnx(self) -> None:
        from .onnx_runtime import OnnxModel  # noqa: PLC0415  (onnxruntime loads only where it is chosen)

        self.eager = self.eager.to("cpu").to(memory_format=torch.contiguous_format)  # type: ignore[call-overload]
        self.model = self.eager
        for img in self._inputs():
            x = self.preprocess(self.resize(img, allow_rows=True), True)
            self._onnx[tuple(x.shape[-2:])] = OnnxModel(self.eager, tuple(x.shape), self.backend.threads)
        for img in self._inputs():
            self.forward(self.resize(img, allow_rows=True), resized=True)  # first runs allocate: pay that now

    def _measure_precision(self) -> Backend:
        x = self._dummy_input()
        best: tuple[float, Backend] | None = None
        for prec in ("fp32", "bf16"):
            be = Backend("cpu", prec, prec != "fp32", self.backend.threads, self.backend.graph)
            self.backend = be
            self._place()
            times = []
            for _ in range(3):
                t0 = time.perf_counter()
                self.forward(x)
                times.append(time.perf_counter() - t0)
            t = sorted(times)[1]
            if best is None or t < best[0]:
                best = (t, be)
        assert best is not None
        return best[1]

    def _dummy_input(self) -> np.ndarray:
        h, w = self.full_size
        c = self.eager.in_ch  # type: ignore[attr-defined]
        return np.zeros((h, w, 3) if c == 3 else (h, w), np.uint8)

    @property
    def full_size(self) -> tuple[int, int]:
        return tuple(self.card.get("full_size", (480, 640) if self.net.startswith("microscope") else (1024, 512)))  # type: ignore[return-value]

    def resize(self, image: np.ndarray, allow_rows: bool = False) -> np.ndarray:
        """The full-resolution image checked and reduced to the network's input resolution.  With
        ``allow_rows`` a band of whole rows (a row window of a B-scan) or the crop is accepted too."""
        h, w = self.full_size
        shapes = {(h, w)}
        if allow_rows:
            shapes |= {(self.window_rows, w), self.crop}
        if image.shape[:2] not in shapes:
            raise ValueError(f"{self.net} expects images of {h}x{w}, got {image.shape[:2]}")
        if self.scale != 1:
            ih, iw = image.shape[:2]
            image = cv2.resize(
                image, (int(round(iw / self.scale)), int(round(ih / self.scale))), interpolation=cv2.INTER_AREA
            )
        return image

    def preprocess(self, image: np.ndarray, resized: bool = False) -> torch.Tensor:
        if not resized:
            image = self.resize(image)
        x = torch.from_numpy(np.ascontiguousarray(image))
        x = x.permute(2, 0, 1) if x.ndim == 3 else x[None]
        x = (x[None].float() - PIXEL_MEAN) / PIXEL_STD
        x = x.to(self.backend.device)
        if self.backend.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return x

    @torch.inference_mode()
    def forward(self, image: np.ndarray, resized: bool = False) -> np.ndarray:
        x = self.preprocess(image, resized)
        if self._onnx:
            return self._onnx[tuple(x.shape[-2:])](x.numpy())[0]
        dt = self.backend.autocast_dtype
        model = self._graphs.get(tuple(x.shape[-2:]), self.eager) if self._graphs else self.model
        with torch.autocast(self.backend.device, dtype=dt, enabled=dt is not None):
            y = model(x)
        # Row-major before numpy: a channels_last output viewed as (C, H, W) is strided, and the numpy
        # post-processing ran 3-15x slower on it (measured: layers 10.8 -> 3.3 ms, B-scan keypoints 5.6 -> 0.4).
        return y[0].float().contiguous().cpu().numpy()


@dataclass
class KeypointResult:
    """Needle tip and base in full-resolution pixels: (u, v) in the microscope image, (col, row) in a B-scan."""

    tip_px: tuple[float, float]
    base_px: tuple[float, float]
    tip_confidence: float
    base_confidence: float

    @property
    def confidence(self) -> float:
        return min(self.tip_confidence, self.base_confidence)


@dataclass
class LayerResult:
    """ILM and RPE depth (row, full-res px) for each A-line; NaN where not valid."""

    ilm_row: np.ndarray  # (512,) float
    rpe_row: np.ndarray
    ilm_valid: np.ndarray  # (512,) bool
    rpe_valid: np.ndarray
    valid: np.ndarray = field(init=False)  # both layers found on this A-line

    def __post_init__(self) -> None:
        self.valid = self.ilm_valid & self.rpe_valid


def _keypoints_from_logits(logits: np.ndarray, scale: float, row0: int = 0, col0: int = 0) -> KeypointResult:
    """``row0``, ``col0``: the full-resolution row and column the logits start at (a row window, a crop)."""
    kp = decode_keypoints(logits[:2])
    xy = net_to_full(kp.xy, scale)
    xy[:, 0] += col0
    xy[:, 1] += row0
    return KeypointResult(
        tip_px=(float(xy[0, 0]), float(xy[0, 1])),
        base_px=(float(xy[1, 0]), float(xy[1, 1])),
        tip_confidence=float(kp.confidence[0]),
        base_confidence=float(kp.confidence[1]),
    )


def _layers_from_logits(
    logits: np.ndarray, scale: float, full_width: int, small: np.ndarray, row0: int = 0
) -> LayerResult:
    rows = layers_to_full(clean_layers(extract_layers(logits), small), scale, full_width)
    return LayerResult(
        ilm_row=rows.ilm_row + row0, rpe_row=rows.rpe_row + row0, ilm_valid=rows.ilm_valid, rpe_valid=rows.rpe_valid
    )


class MicroscopeDetector(_Runner):
    def __init__(
        self, models_dir: str = DEFAULT_MODELS_DIR, backend: Backend | None = None, size: str = "paper", **kw: Any
    ) -> None:
        super().__init__(model_name("microscope", size), models_dir, backend, **kw)

    def detect(self, image: np.ndarray, crop: tuple[int, int] | None = None) -> KeypointResult:
        """(480, 640, 3) uint8 RGB -> tip and base (u, v) in full-resolution pixels; ``crop``: look only in the
        ``self.crop``-sized region whose top-left corner is (row, col) ``crop``, results still in the frame's
        pixels."""
        if crop is None:
            return _keypoints_from_logits(self.forward(image), self.scale)
        (r0, c0), (h, w) = crop, self.crop
        if not (h and w and 0 <= r0 <= image.shape[0] - h and 0 <= c0 <= image.shape[1] - w):
            raise ValueError(f"crop at {crop} of size {self.crop} does not fit a {image.shape[:2]} frame")
        small = self.resize(image[r0 : r0 + h, c0 : c0 + w], allow_rows=True)
        return _keypoints_from_logits(self.forward(small, resized=True), self.scale, r0, c0)


def _band(bscan: np.ndarray, rows: tuple[int, int] | None) -> tuple[np.ndarray, int]:
    """The rows ``[r0, r1)`` of a B-scan (the whole B-scan for ``None``) and ``r0``."""
    if rows is None:
        return bscan, 0
    return bscan[rows[0] : rows[1]], int(rows[0])


class BScanDetector(_Runner):
    def __init__(
        self, models_dir: str = DEFAULT_MODELS_DIR, backend: Backend | None = None, size: str = "paper", **kw: Any
    ) -> None:
        super().__init__(model_name("bscan", size), models_dir, backend, **kw)

    def detect(self, bscan: np.ndarray, rows: tuple[int, int] | None = None) -> KeypointResult:
        """(1024, 512) uint8 B-scan -> tip and base (col, row) in full-resolution pixels; ``rows``: look only
        in that row window (``window_rows`` high), results still in the whole B-scan's rows."""
        band, r0 = _band(bscan, rows)
        return _keypoints_from_logits(self.forward(self.resize(band, allow_rows=True), resized=True), self.scale, r0)


class LayerSegmenter(_Runner):
    def __init__(
        self, models_dir: str = DEFAULT_MODELS_DIR, backend: Backend | None = None, size: str = "paper", **kw: Any
    ) -> None:
        super().__init__(model_name("layers", size), models_dir, backend, **kw)

    def segment(self, bscan: np.ndarray, rows: tuple[int, int] | None = None) -> LayerResult:
        """(1024, 512) uint8 B-scan -> ILM and RPE row per A-line in full-resolution pixels (``rows``: as
        ``BScanDetector.detect``)."""
        band, r0 = _band(bscan, rows)
        small = self.resize(band, allow_rows=True)
        return _layers_from_logits(self.forward(small, resized=True), self.scale, self.full_size[1], small, r0)


class FusedBScanDetector(_Runner):
    def __init__(
        self, models_dir: str = DEFAULT_MODELS_DIR, backend: Backend | None = None, size: str = "paper", **kw: Any
    ) -> None:
        super().__init__(model_name("fused", size), models_dir, backend, **kw)

    def process(self, bscan: np.ndarray, rows: tuple[int, int] | None = None) -> tuple[KeypointResult, LayerResult]:
        band, r0 = _band(bscan, rows)
        small = self.resize(band, allow_rows=True)
        y = self.forward(small, resized=True)
        return (
            _keypoints_from_logits(y[:2], self.scale, r0),
            _layers_from_logits(y[2:], self.scale, self.full_size[1], small, r0),
        )


SIZE_CHOICES = ("auto", "paper", "student")


def student_ships(net: str, models_dir: str = DEFAULT_MODELS_DIR) -> bool:
    """Whether the student of ``net`` is in ``models_dir`` and passed its gate against its teacher."""
    try:
        card = load_card(model_name(net, "student"), models_dir)
    except WeightsError:
        return False
    return bool((card.get("gate") or {}).get("ships"))


def resolve_size(size: str, device: str = "auto", models_dir: str = DEFAULT_MODELS_DIR, net: str = "microscope") -> str:
    """``auto``: the paper's network on a GPU, on a CPU the student of ``net`` where it ships, else the paper's."""
    if size not in SIZE_CHOICES:
        raise ValueError(f"unknown network size {size!r}; expected one of {SIZE_CHOICES}")
    if size != "auto":
        return size
    on_gpu = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    return "student" if not on_gpu and student_ships(net, models_dir) else "paper"


class PerceptionEngine:
    """All perception networks on one backend; ``fused=True`` uses the fused B-scan network."""

    def __init__(
        self,
        models_dir: str = DEFAULT_MODELS_DIR,
        device: str = "auto",
        precision: str = "auto",
        threads: int | None = None,
        fused: bool = False,
        graph: bool = False,
        bscan_window_rows: int = DEFAULT_WINDOW_ROWS,
        size: str = "paper",
        microscope_crop: tuple[int, int] = (0, 0),
    ) -> None:
        nets = ("microscope", "fused") if fused else ("microscope", "bscan", "layers")
        # Per network: the paper's or its student (``resolve_size``); the CPU path is measured on the microscope's.
        self.sizes = {n: resolve_size(size, device, models_dir, n) for n in nets}
        self.microscope_crop = (int(microscope_crop[0]), int(microscope_crop[1]))  # crop.py; (0, 0): whole frames
        self.backend = select_backend(device, precision, threads, graph, self.sizes["microscope"])
        # The layer net's row window (services/inference/window.py; 0: whole B-scans); none for the fused net.
        self.bscan_window_rows = 0 if fused else int(bscan_window_rows)
        self.microscope = MicroscopeDetector(
            models_dir, self.backend, self.sizes["microscope"], crop=self.microscope_crop
        )
        self.fused: FusedBScanDetector | None = None
        self.bscan: BScanDetector | None = None
        self.layers: LayerSegmenter | None = None
        if fused:  # one forward pass for keypoints and layers: always the whole B-scan (see process_bscan)
            self.fused = FusedBScanDetector(models_dir, self.backend, self.sizes["fused"])
        else:
            self.bscan = BScanDetector(models_dir, self.backend, self.sizes["bscan"])
            self.layers = LayerSegmenter(
                models_dir, self.backend, self.sizes["layers"], window_rows=self.bscan_window_rows
            )

    def detect_microscope(self, image: np.ndarray, crop: tuple[int, int] | None = None) -> KeypointResult:
        """Tip and base in the frame; ``crop``: the top-left corner of a ``microscope_crop``-sized crop to look in."""
        return self.microscope.detect(image, crop)

    def process_bscan(
        self, bscan: np.ndarray, rows: tuple[int, int] | None = None
    ) -> tuple[KeypointResult, LayerResult]:
        """Needle keypoints and retinal layers of one B-scan; the layers only in the row window ``rows``
        (``bscan_window_rows`` high) when given.  The keypoint net always sees the whole B-scan: in a
        window it found the tip as well but put the base straight above it (80 px off, the needle's
        shaft cut at the window's top edge; ``eval_window`` measures it), and the base gives the axis
        a B-scan goal is checked against.  Results are in the whole B-scan's rows either way."""
        if rows is not None and rows[1] - rows[0] != self.bscan_window_rows:
            raise ValueError(f"row window {rows} is not {self.bscan_window_rows} rows high")
        if self.fused is not None:
            return self.fused.process(bscan)
        assert self.bscan is not None and self.layers is not None
        return self.bscan.detect(bscan), self.layers.segment(bscan, rows)
