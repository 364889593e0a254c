"""The perception engine: trained networks loaded, checked and run on numpy images, with no I/O beyond
reading the weights.  ``services/inference/service.py`` wraps this in the bus.

* ``MicroscopeDetector.detect(image)`` -- (480, 640, 3) uint8 RGB -> needle tip/base in full-res (u, v) px.
* ``BScanDetector.detect(bscan)`` -- (1024, 512) uint8 B-scan (rows = depth) -> tip/base as (col, row) px.
* ``LayerSegmenter.segment(bscan)`` -- ILM and RPE row per A-line (512,), with validity flags.
* ``FusedBScanDetector`` -- the option beside the paper: one network for B-scan keypoints and layers.
* ``PerceptionEngine`` -- the three (or microscope + fused) together on one backend; the layer net can look
  at a row window of the B-scan only (``window.py`` places it, ``eval_window.py`` measures it).

Weights live in ``models/<net>.pt`` (fp16 state dict; the fused net's convolutions int8 per channel) with a card ``models/<net>.json`` that records the
input resolution and the file's sha256; loading refuses a missing or corrupt file with a ``WeightsError``
naming the file and the command that retrains it.

Backend: CUDA in fp16 with channels_last when present.  On a CPU, ``precision="auto"`` is whichever of
fp32 and bf16 autocast with channels_last runs the microscope network faster on this CPU at this thread
count, measured at the first start and cached per CPU model, thread count and torch version
(``cpu_backend.json`` under ``$EYESURG_CACHE_DIR``, default ``~/.cache/eyesurg``): bf16 is 2.6-3.5x faster
on a Xeon with AMX and about 2x on an EPYC with avx512_bf16, and 7x slower than fp32 on an EPYC with
AVX2 only, so no CPU flag decides it.  ``precision="measure"`` times both on each network instead.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from .nets import build_net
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


def retrain_command(net: str) -> str:
    """How the shipped weights were made (datasets from ``eyesurg dataset``, see README "Perception")."""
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
        model, _ = load_state_into(build_net(card.get("arch_kind", net)), path)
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


CPU_PRECISIONS = ("fp32", "bf16")


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def backend_cache_path() -> Path:
    root = os.environ.get("EYESURG_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "eyesurg")
    return Path(root) / "cpu_backend.json"


def time_cpu_precisions(repeats: int = 2) -> dict[str, float]:
    """Seconds per forward pass of the microscope network (random weights: speed does not depend on them)
    at its deployment input size, in fp32 and in bf16 autocast with channels_last, on this process's threads."""
    net = build_net("microscope").eval()
    x = torch.randn(1, 3, 240, 320)
    out: dict[str, float] = {}
    for prec in CPU_PRECISIONS:
        m, xx = net, x
        if prec != "fp32":
            m = copy.deepcopy(net).to(memory_format=torch.channels_last)  # type: ignore[call-overload]
            xx = x.contiguous(memory_format=torch.channels_last)
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=prec == "bf16"):
            m(xx)  # first call: kernels chosen and caches warmed
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                m(xx)
                times.append(time.perf_counter() - t0)
        out[prec] = min(times)
    return out


def cpu_backend_record(
    threads: int | None = None, measure: Callable[[], dict[str, float]] = time_cpu_precisions
) -> dict[str, Any]:
    """This machine's CPU precision record (``precision``, ``forward_ms`` per precision): cached, or measured
    now and cached."""
    key = f"{cpu_model()} | threads={threads or torch.get_num_threads()} | torch={torch.__version__}"
    path = backend_cache_path()
    try:
        cache = json.loads(path.read_text())
        if not isinstance(cache, dict):
            cache = {}
    except (OSError, ValueError):
        cache = {}
    hit = cache.get(key)
    if isinstance(hit, dict) and hit.get("precision") in CPU_PRECISIONS and isinstance(hit.get("forward_ms"), dict):
        return hit
    times = measure()
    best = min(times, key=lambda k: times[k])
    record = {
        "precision": best,
        "forward_ms": {k: round(v * 1e3, 1) for k, v in times.items()},
        "measured_unix": time.time(),
    }
    cache[key] = record
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(cache, indent=1))
        tmp.replace(path)
    except OSError as e:
        log.warning("backend cache %s not written (%s): the next start measures again", path, e)
    log.info("CPU backend for %s: %s (%s)", key, best, ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in times.items()))
    return record


def measured_cpu_precision(
    threads: int | None = None, measure: Callable[[], dict[str, float]] = time_cpu_precisions
) -> str:
    """The faster CPU precision on this machine: from the cache, or measured now and cached."""
    return str(cpu_backend_record(threads, measure)["precision"])


def select_backend(
    device: str = "auto", precision: str = "auto", threads: int | None = None, graph: bool = False
) -> Backend:
    """Choose device and precision: CUDA fp16, or on a CPU the measured faster precision (``auto``).
    ``precision="measure"`` is resolved later by ``_Runner`` timing both on each network."""
    if threads is not None:
        torch.set_num_threads(threads)
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        prec = "fp16" if precision in ("auto", "measure") else precision
        return Backend("cuda", prec, True, threads, graph)
    if precision == "auto":
        precision = measured_cpu_precision(threads)
    return Backend("cpu", precision, precision != "fp32", threads, graph)


def freeze_for_inference(model: torch.nn.Module, example: torch.Tensor, backend: Backend) -> torch.nn.Module:
    """``model`` traced on ``example`` (the deployment input size) and frozen: batch norms folded into the
    convolutions, constants inlined, oneDNN fusions applied.  Only valid for inputs of ``example``'s shape,
    which the runner guarantees (it checks and resizes every image)."""
    dt = backend.autocast_dtype
    with (
        torch.inference_mode(False),
        torch.no_grad(),
        torch.autocast(backend.device, dtype=dt, enabled=dt is not None, cache_enabled=False),
    ):
        with warnings.catch_warnings():  # shape checks become constants: exactly what is wanted here
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            traced = torch.jit.trace(model.eval(), example, check_trace=False)
        frozen = torch.jit.optimize_for_inference(torch.jit.freeze(traced))
    frozen.in_ch = getattr(model, "in_ch", example.shape[1])  # type: ignore[attr-defined]
    return frozen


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
    ) -> None:
        if model is None:
            model, card = load_weights(net, models_dir)
        self.net = net
        self.card = card or {}
        self.scale = float(self.card.get("scale", 2.0))
        self.backend = backend or select_backend()
        self.window_rows = int(window_rows)  # full-res height of the row window also run (0: none)
        self.eager = self.model = model.eval()
        self._graphs: dict[tuple[int, ...], torch.nn.Module] = {}  # frozen graph per network input size
        if self.backend.precision == "measure":
            self.backend = self._measure_precision()
        self._place()

    def _place(self) -> None:
        self.eager = self.eager.to(self.backend.device)
        if self.backend.channels_last:
            self.eager = self.eager.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # Module.to takes memory_format; torch's overloads omit it
        self.model = self.eager
        self._graphs = {}
        if self.backend.graph:
            inputs = [self._dummy_input()] + ([self._dummy_input()[: self.window_rows]] if self.window_rows else [])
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

    def resize(self, image: np.ndarray, allow_rows: bool = False) -> np.ndarray:
        """The full-resolution image checked and reduced to the network's input resolution.  With
        ``allow_rows`` a band of whole rows (a row window of a B-scan) is accepted too."""
        h, w = self.full_size
        if allow_rows:
            h = image.shape[0] if image.shape[0] in (h, self.window_rows) else h
        if image.shape[:2] != (h, w):
            raise ValueError(f"{self.net} expects images of {h}x{w}, got {image.shape[:2]}")
        if self.scale != 1:
            image = cv2.resize(
                image, (int(round(w / self.scale)), int(round(h / self.scale))), interpolation=cv2.INTER_AREA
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


def _keypoints_from_logits(logits: np.ndarray, scale: float, row0: int = 0) -> KeypointResult:
    """``row0``: the full-resolution row the logits' first row starts at (a row window)."""
    kp = decode_keypoints(logits[:2])
    xy = net_to_full(kp.xy, scale)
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
    def __init__(self, models_dir: str = DEFAULT_MODELS_DIR, backend: Backend | None = None, **kw: Any) -> None:
        super().__init__("microscope", models_dir, backend, **kw)

    def detect(self, image: np.ndarray) -> KeypointResult:
        """(480, 640, 3) uint8 RGB -> tip and base (u, v) in full-resolution pixels."""
        return _keypoints_from_logits(self.forward(image), self.scale)


def _band(bscan: np.ndarray, rows: tuple[int, int] | None) -> tuple[np.ndarray, int]:
    """The rows ``[r0, r1)`` of a B-scan (the whole B-scan for ``None``) and ``r0``."""
    if rows is None:
        return bscan, 0
    return bscan[rows[0] : rows[1]], int(rows[0])


class BScanDetector(_Runner):
    def __init__(self, models_dir: str = DEFAULT_MODELS_DIR, backend: Backend | None = None, **kw: Any) -> None:
        super().__init__("bscan", models_dir, backend, **kw)

    def detect(self, bscan: np.ndarray, rows: tuple[int, int] | None = None) -> KeypointResult:
        """(1024, 512) uint8 B-scan -> tip and base (col, row) in full-resolution pixels; ``rows``: look only
        in that row window (``window_rows`` high), results still in the whole B-scan's rows."""
        band, r0 = _band(bscan, rows)
        return _keypoints_from_logits(self.forward(self.resize(band, allow_rows=True), resized=True), self.scale, r0)


class LayerSegmenter(_Runner):
    def __init__(self, models_dir: str = DEFAULT_MODELS_DIR, backend: Backend | None = None, **kw: Any) -> None:
        super().__init__("layers", models_dir, backend, **kw)

    def segment(self, bscan: np.ndarray, rows: tuple[int, int] | None = None) -> LayerResult:
        """(1024, 512) uint8 B-scan -> ILM and RPE row per A-line in full-resolution pixels (``rows``: as
        ``BScanDetector.detect``)."""
        band, r0 = _band(bscan, rows)
        small = self.resize(band, allow_rows=True)
        return _layers_from_logits(self.forward(small, resized=True), self.scale, self.full_size[1], small, r0)


class FusedBScanDetector(_Runner):
    def __init__(self, models_dir: str = DEFAULT_MODELS_DIR, backend: Backend | None = None, **kw: Any) -> None:
        super().__init__("fused", models_dir, backend, **kw)

    def process(self, bscan: np.ndarray, rows: tuple[int, int] | None = None) -> tuple[KeypointResult, LayerResult]:
        band, r0 = _band(bscan, rows)
        small = self.resize(band, allow_rows=True)
        y = self.forward(small, resized=True)
        return (
            _keypoints_from_logits(y[:2], self.scale, r0),
            _layers_from_logits(y[2:], self.scale, self.full_size[1], small, r0),
        )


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
    ) -> None:
        self.backend = select_backend(device, precision, threads, graph)
        # The layer net's row window (services/inference/window.py; 0: whole B-scans); none for the fused net.
        self.bscan_window_rows = 0 if fused else int(bscan_window_rows)
        self.microscope = MicroscopeDetector(models_dir, self.backend)
        self.fused: FusedBScanDetector | None = None
        self.bscan: BScanDetector | None = None
        self.layers: LayerSegmenter | None = None
        if fused:  # one forward pass for keypoints and layers: always the whole B-scan (see process_bscan)
            self.fused = FusedBScanDetector(models_dir, self.backend)
        else:
            self.bscan = BScanDetector(models_dir, self.backend)
            self.layers = LayerSegmenter(models_dir, self.backend, window_rows=self.bscan_window_rows)

    def detect_microscope(self, image: np.ndarray) -> KeypointResult:
        return self.microscope.detect(image)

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
