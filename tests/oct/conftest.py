"""Test doubles for the OCT service: a scanner and a camera that follow a known linear galvo map."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from shared.devices import CameraDriver, Frame, OCTScanner, RawBScan, ScanCommand

R_FAKE = np.array([[60.0, -12.0], [10.0, 58.0]])
T_FAKE = np.array([322.0, 236.0])


class FakeScanner(OCTScanner):
    """B-scans of ``depth`` x n_alines; a bright column marks where the scan line passes ``marker_px``."""

    def __init__(self, period_s: float = 0.002, depth: int = 32, marker_px: np.ndarray | None = None) -> None:
        self.period_s = period_s
        self.depth = depth
        self.cmd = ScanCommand(np.zeros(2), np.array([1.0, 0.0]), 64)
        self.commands: list[ScanCommand] = []
        self.viewing_card = False
        self.beam = np.zeros(2)
        self.marker_px = marker_px
        self.lock = threading.Lock()

    def set_scan(self, scan: ScanCommand) -> None:
        with self.lock:
            self.cmd = scan
            self.commands.append(scan)

    def acquire(self) -> RawBScan:
        with self.lock:
            c = self.cmd
        t0 = time.time()
        time.sleep(self.period_s)
        img = np.full((self.depth, c.n_alines), 10, np.uint8)
        v0, dv = np.clip(c.v0, -5, 5), c.dv
        return RawBScan(
            image=img, start_time=t0, end_time=time.time(), v0=v0, dv=dv, aline_spacing=5.3e-6, depth_spacing=2.6e-6
        )

    def voltage_limits(self):
        return np.array([-5.0, -5.0]), np.array([5.0, 5.0])

    def point_beam(self, v):
        self.beam = np.asarray(v, float)

    def set_viewing_card(self, enabled: bool) -> None:
        self.viewing_card = enabled


class SpotCamera(CameraDriver):
    """Shows a Gaussian aiming spot at R_FAKE V + T_FAKE (plus noise) when the card is in."""

    def __init__(
        self,
        scanner: FakeScanner,
        noise: float = 4.0,
        seed: int = 0,
        sigma_px: float = 1.8,
        period_s: float = 0.0,
        amplitude: float = 120.0,
    ) -> None:
        self.scanner = scanner
        self.rng = np.random.default_rng(seed)
        self.noise = noise
        self.sigma = sigma_px
        self.period_s = period_s
        self.amplitude = amplitude
        vv, uu = np.mgrid[0 : self.height, 0 : self.width]
        self._uu, self._vv = uu.astype(np.float32), vv.astype(np.float32)

    def spot_px(self) -> np.ndarray:
        return R_FAKE @ self.scanner.beam + T_FAKE

    def read(self) -> Frame:
        if self.period_s:
            time.sleep(self.period_s)
        base = 120.0 + 40.0 * (self._uu / self.width)  # uneven card illumination
        img = np.repeat(base[..., None], 3, axis=2)
        if self.scanner.viewing_card:
            x = self.spot_px()
            spot = self.amplitude * np.exp(-((self._uu - x[0]) ** 2 + (self._vv - x[1]) ** 2) / (2 * self.sigma**2))
            img[..., 0] += spot
            img[..., 1] += 0.8 * spot  # a saturating amplitude gives a flat-topped spot
        img += self.rng.normal(0, self.noise, img.shape)
        return Frame(image=np.clip(img, 0, 255).astype(np.uint8), capture_time=time.time())


@pytest.fixture()
def fake_scanner():
    return FakeScanner()
