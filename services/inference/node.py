"""The inference node: latest camera frame -> tool detection, latest B-scan -> tool + layers.

No threads and no device I/O: each ``process_*`` call takes the newest input (latest-only, so a
slow network never builds a backlog), runs the engine and publishes the result with the input's
header stamps carried forward plus ``inference:<net>:start``/``done`` stamps.  The Zenoh service
runs the two calls in two loops; the lockstep runtime calls them on its simulated clock.

A microscope tip the network loses, or puts on something else (a glare), while it still sees the base
confidently is placed where the base and the needle's axis from the last confident pair put it, for
``tip_from_base_s``, and marked ``tip_estimated``: the scan plane and the servo follow the needle across
the glare, and the robot neither learns from the estimate nor takes it as the needle found.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from shared import messages as m
from shared import topics as tp
from shared.bus import BaseBus, RateMeter
from shared.keypoints import MICRO_BASE_PX, MICRO_LABEL_WIDTH_PX, MICRO_SPACING_TOL_PX, spacing_error_px
from shared.trust import MIN_CONFIDENCE

from .crop import CropConfig, FrameCrop
from .window import RowWindow, WindowConfig


class Engine(Protocol):
    def detect_microscope(self, image: np.ndarray, crop: tuple[int, int] | None = None) -> Any: ...

    def process_bscan(self, bscan: np.ndarray, rows: tuple[int, int] | None = None) -> tuple[Any, Any]: ...


@dataclass
class InferenceConfig:
    min_confidence: float = MIN_CONFIDENCE  # below this a keypoint is reported as not visible
    # A confident microscope base this much closer to or farther from the tip than the labels' spacing
    # (shared.keypoints) means the tip is on something else: the tip is reported as not visible.
    spacing_tol_px: float = MICRO_SPACING_TOL_PX
    # A tip the network loses (a glare over it), or puts at the wrong distance from a confident base, is
    # reported where the base and the needle's axis from the last confident pair put it, for at most this
    # long after that pair's capture (the robot's motion check judges the estimate like any detection).
    tip_from_base_s: float = 1.5
    model_version: str = ""


def _inside(px: tuple[float, float] | np.ndarray, width: int, height: int) -> bool:
    return bool(np.isfinite(px).all() and 0 <= px[0] < width and 0 <= px[1] < height)


class InferenceNode:
    def __init__(self, bus: BaseBus, engine: Engine, config: InferenceConfig | None = None) -> None:
        self.bus = bus
        self.engine = engine
        self.config = config or InferenceConfig()
        self.frames = bus.subscribe(tp.CAMERA_FRAME)
        self.bscans = bus.subscribe(tp.BSCAN)
        self.tool_pub = bus.publisher(tp.TOOL_DETECTION)
        self.bscan_pub = bus.publisher(tp.BSCAN_PERCEPTION)
        # The engine's B-scan row window (window.py); engines without one look at whole B-scans.
        self.window = RowWindow(WindowConfig(height=int(getattr(engine, "bscan_window_rows", 0) or 0)))
        # The engine's microscope crop (crop.py); engines without one look at whole frames.
        self.crop = FrameCrop(CropConfig(size=tuple(getattr(engine, "microscope_crop", (0, 0)))))  # type: ignore[arg-type]
        self.rates = {"microscope": RateMeter(), "bscan": RateMeter()}
        self._seq = {"microscope": 0, "bscan": 0}
        # The newest confident tip-base pair: its capture time and the needle's image axis (unit, base to tip).
        self._axis: tuple[float, np.ndarray] | None = None

    def process_frame(self, timeout: float | None = None) -> bool:
        frame = self.frames.recv(timeout)
        if frame is None:
            return False
        clock = self.bus.clock
        header = frame.header.derived("inference", frame.header.seq)
        header.stamp("inference:microscope:start", clock.now())
        h, w = frame.image.shape[:2]
        corner = self.crop.choose((h, w))
        kp = (
            self.engine.detect_microscope(frame.image)
            if corner is None
            else self.engine.detect_microscope(frame.image, corner)
        )
        header.stamp("inference:microscope:done", clock.now())
        conf = float(getattr(kp, "tip_confidence", kp.confidence))
        base_conf = float(getattr(kp, "base_confidence", kp.confidence))
        cfg = self.config
        # Visibility rests on the tip; the base only orients the axis and is reported with it, but a confident
        # base at the wrong distance from the tip says the pair is not one needle.
        one_needle = base_conf < cfg.min_confidence or (
            spacing_error_px(kp.tip_px, kp.base_px, MICRO_BASE_PX * w / MICRO_LABEL_WIDTH_PX) <= cfg.spacing_tol_px
        )
        self.crop.update(kp.tip_px, kp.base_px, conf if one_needle else 0.0, base_conf)
        visible = conf >= cfg.min_confidence and _inside(kp.tip_px, w, h) and one_needle
        tip, spacing = np.asarray(kp.tip_px, float), MICRO_BASE_PX * w / MICRO_LABEL_WIDTH_PX
        base_seen = base_conf >= cfg.min_confidence and _inside(kp.base_px, w, h)
        estimated = False
        t_cap = frame.header.capture_time
        if visible and base_seen:
            axis = tip - np.asarray(kp.base_px, float)
            self._axis = (t_cap, axis / max(float(np.hypot(*axis)), 1e-9))
        elif not visible and base_seen and self._axis is not None:  # tip lost, or on something else
            if 0.0 <= t_cap - self._axis[0] <= cfg.tip_from_base_s:
                guess = np.asarray(kp.base_px, float) + spacing * self._axis[1]
                if _inside(guess, w, h):
                    tip, conf, visible, estimated = guess, base_conf, True, True
        self.tool_pub.put(
            m.ToolDetection(
                header=header,
                tip_px=tip,
                base_px=np.array(kp.base_px),
                confidence=conf,
                visible=bool(visible),
                frame_seq=frame.header.seq,
                image_width=w,
                image_height=h,
                model_version=self.config.model_version,
                magnification=float(frame.magnification),
                zoom_centre_px=np.asarray(frame.zoom_centre_px, float),
                tip_estimated=estimated,
                base_confidence=base_conf,
            )
        )
        self.rates["microscope"].tick()
        return True

    def process_bscan(self, timeout: float | None = None) -> bool:
        bscan = self.bscans.recv(timeout)
        if bscan is None:
            return False
        clock = self.bus.clock
        header = bscan.header.derived("inference", bscan.header.seq)
        header.stamp("inference:bscan:start", clock.now())
        g = bscan.geometry
        window = self.window.choose(
            bscan.image.shape[0], tracking=bool(getattr(g, "tracking", True)), stale=bool(getattr(g, "stale", False))
        )
        if window is None:
            kp, layers = self.engine.process_bscan(bscan.image)
        else:
            kp, layers = self.engine.process_bscan(bscan.image, window)
        header.stamp("inference:bscan:done", clock.now())
        rows, cols = bscan.image.shape
        conf = float(getattr(kp, "tip_confidence", kp.confidence))
        visible = conf >= self.config.min_confidence and _inside(kp.tip_px, cols, rows)
        valid = np.asarray(layers.valid, bool) & np.isfinite(layers.ilm_row) & np.isfinite(layers.rpe_row)
        # Physically impossible layers (RPE above ILM, outside the image) are never reported valid.
        valid &= (layers.rpe_row > layers.ilm_row) & (layers.ilm_row >= 0) & (layers.rpe_row < rows)
        self.window.update(kp.tip_px, kp.base_px, conf, layers.ilm_row, layers.rpe_row, valid)
        self.bscan_pub.put(
            m.BScanPerception(
                header=header,
                tip_px=np.array(kp.tip_px),
                base_px=np.array(kp.base_px),
                tool_confidence=conf,
                tool_visible=bool(visible),
                ilm_row=np.asarray(layers.ilm_row, np.float32),
                rpe_row=np.asarray(layers.rpe_row, np.float32),
                layer_valid=valid,
                geometry=bscan.geometry,
                bscan_seq=bscan.header.seq,
                model_version=self.config.model_version,
            )
        )
        self.rates["bscan"].tick()
        return True

    def rate_info(self) -> dict[str, str]:
        info = {f"rate.{k}_hz": f"{r.hz():.1f}" for k, r in self.rates.items()}
        seen = self.window.n_window + self.window.n_full
        if self.window.enabled and seen:
            info["bscan.windowed_fraction"] = f"{self.window.n_window / seen:.2f}"
        frames = self.crop.n_crop + self.crop.n_full
        if self.crop.enabled and frames:
            info["microscope.cropped_fraction"] = f"{self.crop.n_crop / frames:.2f}"
        return info
