"""The inference service (the paper's GPU workstation): thin Zenoh shell around ``InferenceNode``.

Two loops, one per input kind, each taking the latest message only.  Missing or corrupt weights
stop start-up with a message naming the file and the command that retrains it.
"""

from __future__ import annotations

import logging
import os
import threading
from typing import Any, Literal

from pydantic import Field, field_validator

from shared.bus import ZenohBus
from shared.service import run_service
from shared.settings import ServiceSettings
from shared.trust import MIN_CONFIDENCE

log = logging.getLogger(__name__)


class InferenceSettings(ServiceSettings):
    device: str = "auto"  # auto | cuda | cpu
    # auto: the path measured fastest on this CPU (services/inference/backend.py) | fp32 | bf16 | fp16 |
    # onnxruntime | measure
    precision: str = "auto"
    # auto: the paper's networks on a GPU; on a CPU each one's student where it passed its gate | paper | student
    networks: Literal["auto", "paper", "student"] = "auto"
    threads: int | None = Field(None, ge=1, le=256)  # torch threads per loop; default: cores / 2 loops
    fused: bool = False  # one B-scan network for keypoints and layers instead of two
    # Frozen TorchScript graphs (bench/bench_inference.py measures both paths and their agreement). The
    # lockstep runtime keeps the eager path, so campaigns stay reproducible across torch's graph fusions.
    graph: bool = True
    # Row window of the B-scan nets (full-res rows, a multiple of 64; 0: whole B-scans): services/inference/window.py
    bscan_window_rows: int = Field(512, ge=0, le=1024, multiple_of=64)
    # Crop of the microscope frame the network looks at, (rows, cols) full resolution, multiples of 64 (the
    # network's stride at half resolution); (0, 0): whole frames.  services/inference/crop.py
    microscope_crop: tuple[int, int] = (0, 0)
    models_dir: str | None = None
    min_confidence: float = Field(MIN_CONFIDENCE, ge=0.0, le=1.0)

    @field_validator("microscope_crop")
    @classmethod
    def _crop_fits(cls, v: tuple[int, int]) -> tuple[int, int]:
        if v != (0, 0) and not all(0 < x and x % 64 == 0 for x in v):
            raise ValueError(f"microscope_crop {v}: (0, 0) or positive multiples of 64")
        return v


N_LOOPS = 2  # camera frames and B-scans, each in its own thread


def default_threads(cores: int) -> int:
    """Torch threads per inference loop: the loops run side by side, so they share the cores."""
    return max(1, cores // N_LOOPS)


class InferenceService:
    def __init__(self, bus: ZenohBus, settings: InferenceSettings) -> None:
        from services.inference.engine import DEFAULT_MODELS_DIR, PerceptionEngine
        from services.inference.node import InferenceConfig, InferenceNode

        self.bus = bus
        engine = PerceptionEngine(
            settings.models_dir or DEFAULT_MODELS_DIR,
            settings.device,
            settings.precision,
            settings.threads or default_threads(os.cpu_count() or 1),
            settings.fused,
            settings.graph,
            settings.bscan_window_rows,
            settings.networks,
            settings.microscope_crop,
        )
        version = getattr(engine, "version", "") or ("fused" if settings.fused else "three-nets")
        self.node = InferenceNode(bus, engine, InferenceConfig(settings.min_confidence, model_version=str(version)))
        bus.info["backend"] = engine.backend.path
        bus.info["networks"] = ",".join(f"{n}={s}" for n, s in engine.sizes.items())

    def _loop(self, fn: Any, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                fn(timeout=0.1)
            except Exception:
                log.exception("inference step failed")
                stop.wait(0.1)
            self.bus.info.update(self.node.rate_info())

    def run(self, stop: threading.Event) -> None:
        threads = [
            threading.Thread(target=self._loop, args=(f, stop), daemon=True, name=n)
            for n, f in (("microscope", self.node.process_frame), ("bscan", self.node.process_bscan))
        ]
        for t in threads:
            t.start()
        stop.wait()
        for t in threads:
            t.join(timeout=2.0)


def main(argv: list[str] | None = None) -> int:
    return run_service("inference", InferenceSettings, InferenceService, argv)
