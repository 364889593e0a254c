"""The perception engine: trained networks loaded, checked and run on numpy images, with no I/O beyond
reading the weights.  ``services/inference/service.py`` wraps this in the bus.

* ``MicroscopeDetector.detect(image)`` -- (480, 640, 3) uint8 RGB -> needle tip/base in full-res (u, v) px.
* ``BScanDetector.detect(bscan)`` -- (1024, 512) uint8 B-scan (rows = depth) -> tip/base as (col, row) px.
* ``LayerSegmenter.segment(bscan)`` -- ILM and RPE row per A-line (512,), with validity flags.
* ``FusedBScanDetector`` -- the option beside the paper: one network for B-scan keypoints and layers.
* ``PerceptionEngine`` -- the three (or microscope + fused) together on one backend.

Weights live in ``models/<net>.pt`` (fp16 state dict) with a card ``models/<net>.json`` that records the
input resolution and the file's sha256; loading refuses a missing or corrupt file with a ``WeightsError``
naming the file and the command that retrains it.

Backend: CUDA in fp16 with channels_last when present; on a CPU with AMX, bfloat16 autocast with
channels_last (3-4x faster than fp32 measured here); elsewhere fp32, or whichever of fp32 / bf16 is faster
when ``precision="measure"``.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import time
import warnings
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
import torch

from .nets import build_net
from .postprocess import clean_layers, decode_keypoints, extract_layers, layers_to_full, net_to_full

log = logging.getLogger(__name__)
DEFAULT_MODELS_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
                                  "models")
# Image normalisation used in training and inference (uint8 -> roughly zero mean, unit spread).
PIXEL_MEAN = 127.5
PIXEL_STD = 64.0


class WeightsError(RuntimeError):
    """Weights missing, unreadable or not matching their card's sha256."""


def retrain_command(net: str) -> str:
    """How the shipped weights were made (datasets from ``eyesurg dataset``, see README "Perception")."""
    if net == "microscope":
        return ("eyesurg dataset --kind microscope --out data/microscope_train && "
                "eyesurg dataset --kind microscope --split test --out data/microscope_test && "
                "eyesurg dataset --kind microscope --n 1200 --seed 7 --mix approach --out data/microscope_approach && "
                "eyesurg train microscope --data data/microscope_train data/microscope_approach "
                "--val data/microscope_test --epochs 40 --max-minutes 100 --crop 176 240")
    data = ("eyesurg dataset --kind bscan --out data/bscan_train && "
            "eyesurg dataset --kind bscan --split test --n 300 --out data/bscan_test && "
            "eyesurg dataset --kind bscan --n 600 --seed 17 --mix approach --out data/bscan_approach && ")
    minutes = {"bscan": 76, "layers": 48}.get(net, 60)
    return (data + f"eyesurg train {net} --data data/bscan_train data/bscan_approach --val data/bscan_test "
            f"--epochs 60 --max-minutes {minutes} --crop 256 256")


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
        raise WeightsError(f"weights {path} are corrupt (sha256 {digest[:12]}... but its card {net}.json says "
                           f"{str(card.get('sha256'))[:12]}...); retrain the network with `{retrain_command(net)}`")
    model = build_net(card.get("arch_kind", net))
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        model.load_state_dict({k: v.float() for k, v in state.items()})
    except Exception as e:  # a file whose hash matches but does not fit the architecture
        raise WeightsError(f"weights {path} do not load ({e}); retrain the network with `{retrain_command(net)}`")
    return model.eval(), card


def has_amx() -> bool:
    """True when the CPU has AMX tiles for bf16 (what makes bf16 autocast pay off on the CPU)."""
    try:
        cap = torch.backends.cpu.get_cpu_capability()
        if "AMX" in str(cap).upper():
            return True
    except Exception:
        pass
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = line.split()
                    return "amx_bf16" in flags and "amx_tile" in flags
    except OSError:
        pass
    return False


@dataclass
class Backend:
    """Where and how networks run."""

    device: str  # "cuda" or "cpu"
    precision: str  # "fp16", "bf16" or "fp32"
    channels_last: bool
    threads: int | None = None
    # Run a frozen TorchScript graph (conv+BN folded, oneDNN-fused) instead of the eager module: ~20 % faster
    # on this CPU; outputs differ from eager only by bf16 rounding (see ``freeze_for_inference``).
    graph: bool = False

    @property
    def autocast_dtype(self) -> torch.dtype | None:
        return {"fp16": torch.float16, "bf16": torch.bfloat16}.get(self.precision)


def select_backend(device: str = "auto", precision: str = "auto", threads: int | None = None,
                   graph: bool = False) -> Backend:
    """Choose device and precision.  ``precision="measure"`` is resolved later by ``_Runner`` timing both."""
    if threads is not None:
        torch.set_num_threads(threads)
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        prec = "fp16" if precision in ("auto", "measure") else precision
        return Backend("cuda", prec, True, threads, graph)
    if precision == "auto":
        precision = "bf16" if has_amx() else "fp32"
    return Backend("cpu", precision, precision != "fp32", threads, graph)


def freeze_for_inference(model: torch.nn.Module, example: torch.Tensor, backend: Backend) -> torch.nn.Module:
    """``model`` traced on ``example`` (the deployment input size) and frozen: batch norms folded into the
    convolutions, constants inlined, oneDNN fusions applied.  Only valid for inputs of ``example``'s shape,
    which the runner guarantees (it checks and resizes every image)."""
    dt = backend.autocast_dtype
    with torch.inference_mode(False), torch.no_grad(), \
            torch.autocast(backend.device, dtype=dt, enabled=dt is not None, cache_enabled=False):
        with warnings.catch_warnings():  # shape checks become constants: exactly what is wanted here
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            traced = torch.jit.trace(model.eval(), example, check_trace=False)
        frozen = torch.jit.optimize_for_inference(torch.jit.freeze(traced))
    frozen.in_ch = getattr(model, "in_ch", example.shape[1])  # type: ignore[attr-defined]
    return frozen


class _Runner:
    """One network on one backend: preprocessing, forward pass, logits back as float32 numpy."""

    def __init__(self, net: str, models_dir: str = DEFAULT_MODELS_DIR, backend: Backend | None = None,
                 model: torch.nn.Module | None = None, card: dict[str, Any] | None = None) -> None:
        if model is None:
            model, card = load_weights(net, models_dir)
        self.net = net
        self.card = card or {}
        self.scale = float(self.card.get("scale", 2.0))
        self.backend = backend or select_backend()
        self.eager = self.model = model.eval()
        if self.backend.precision == "measure":
            self.backend = self._measure_precision()
        self._place()

    def _place(self) -> None:
        self.eager = self.eager.to(self.backend.device)
        if self.backend.channels_last:
            self.eager = self.eager.to(memory_format=torch.channels_last)
        self.model = self.eager
        if self.backend.graph:
            x = self.preprocess(self._dummy_input())
            try:
                self.model = freeze_for_inference(self.eager, x, self.backend)
            except Exception as e:  # e.g. a device/precision TorchScript cannot freeze: the eager net still runs
                log.warning("%s: frozen graph unavailable on %s/%s (%s); running eager", self.net,
                            self.backend.device, self.backend.precision, e)
                self.backend = replace(self.backend, graph=False)
                return
            # TorchScript optimises on its first calls (0.8 and 0.5 s here against 0.3 s warm): pay that now,
            # not on the first live frames, whose detections would arrive stale.
            for _ in range(3):
                self.forward(self._dummy_input())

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
        return tuple(self.card.get("full_size", (480, 640) if self.net == "microscope" else (1024, 512)))  # type: ignore[return-value]

    def resize(self, image: np.ndarray) -> np.ndarray:
        """The full-resolution image checked and reduced to the network's input resolution."""
        h, w = self.full_size
        if image.shape[:2] != (h, w):
            raise ValueError(f"{self.net} expects images of {h}x{w}, got {image.shape[:2]}")
        if self.scale != 1:
            image = cv2.resize(image, (int(round(w / self.scale)), int(round(h / self.scale))),
                               interpolation=cv2.INTER_AREA)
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
        dt = self.backend.autocast_dtype
        with torch.autocast(self.backend.device, dtype=dt, enabled=dt is not None):
            y = self.model(x)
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


def _keypoints_from_logits(logits: np.ndarray, scale: float) -> KeypointResult:
    kp = decode_keypoints(logits[:2])
    xy = net_to_full(kp.xy, scale)
    return KeypointResult(tip_px=(float(xy[0, 0]), float(xy[0, 1])), base_px=(float(xy[1, 0]), float(xy[1, 1])),
                          tip_confidence=float(kp.confidence[0]), base_confidence=float(kp.confidence[1]))


def _layers_from_logits(logits: np.ndarray, scale: float, full_width: int, small: np.ndarray) -> LayerResult:
    rows = layers_to_full(clean_layers(extract_layers(logits), small), scale, full_width)
    return LayerResult(ilm_row=rows.ilm_row, rpe_row=rows.rpe_row, ilm_valid=rows.ilm_valid,
                       rpe_valid=rows.rpe_valid)


class MicroscopeDetector(_Runner):
    def __init__(self, models_dir: str = DEFAULT_MODELS_DIR, backend: Backend | None = None, **kw: Any) -> None:
        super().__init__("microscope", models_dir, backend, **kw)

    def detect(self, image: np.ndarray) -> KeypointResult:
        """(480, 640, 3) uint8 RGB -> tip and base (u, v) in full-resolution pixels."""
        return _keypoints_from_logits(self.forward(image), self.scale)


class BScanDetector(_Runner):
    def __init__(self, models_dir: str = DEFAULT_MODELS_DIR, backend: Backend | None = None, **kw: Any) -> None:
        super().__init__("bscan", models_dir, backend, **kw)

    def detect(self, bscan: np.ndarray) -> KeypointResult:
        """(1024, 512) uint8 B-scan -> tip and base (col, row) in full-resolution pixels."""
        return _keypoints_from_logits(self.forward(bscan), self.scale)


class LayerSegmenter(_Runner):
    def __init__(self, models_dir: str = DEFAULT_MODELS_DIR, backend: Backend | None = None, **kw: Any) -> None:
        super().__init__("layers", models_dir, backend, **kw)

    def segment(self, bscan: np.ndarray) -> LayerResult:
        """(1024, 512) uint8 B-scan -> ILM and RPE row per A-line in full-resolution pixels."""
        small = self.resize(bscan)
        return _layers_from_logits(self.forward(small, resized=True), self.scale, self.full_size[1], small)


class FusedBScanDetector(_Runner):
    def __init__(self, models_dir: str = DEFAULT_MODELS_DIR, backend: Backend | None = None, **kw: Any) -> None:
        super().__init__("fused", models_dir, backend, **kw)

    def process(self, bscan: np.ndarray) -> tuple[KeypointResult, LayerResult]:
        small = self.resize(bscan)
        y = self.forward(small, resized=True)
        return (_keypoints_from_logits(y[:2], self.scale),
                _layers_from_logits(y[2:], self.scale, self.full_size[1], small))


class PerceptionEngine:
    """All perception networks on one backend; ``fused=True`` uses the fused B-scan network."""

    def __init__(self, models_dir: str = DEFAULT_MODELS_DIR, device: str = "auto", precision: str = "auto",
                 threads: int | None = None, fused: bool = False, graph: bool = False) -> None:
        self.backend = select_backend(device, precision, threads, graph)
        self.microscope = MicroscopeDetector(models_dir, self.backend)
        self.fused: FusedBScanDetector | None = None
        self.bscan: BScanDetector | None = None
        self.layers: LayerSegmenter | None = None
        if fused:
            self.fused = FusedBScanDetector(models_dir, self.backend)
        else:
            self.bscan = BScanDetector(models_dir, self.backend)
            self.layers = LayerSegmenter(models_dir, self.backend)

    def detect_microscope(self, image: np.ndarray) -> KeypointResult:
        return self.microscope.detect(image)

    def process_bscan(self, bscan: np.ndarray) -> tuple[KeypointResult, LayerResult]:
        """Needle keypoints and retinal layers of one B-scan."""
        if self.fused is not None:
            return self.fused.process(bscan)
        assert self.bscan is not None and self.layers is not None
        return self.bscan.detect(bscan), self.layers.segment(bscan)
