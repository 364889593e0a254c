"""``eyesurg profile`` against the live stack: a measured deployment profile the lockstep runtime loads."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from eyesurg.runtime.latency import load_profile

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_profile_measures_the_live_stack(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "eyesurg.cli",
            "profile",
            "--name",
            "probe",
            "--seconds",
            "8",
            "--networks",
            "student",
            "--out",
            str(tmp_path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=800,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    p = load_profile(str(tmp_path / "probe.latency.json"))
    assert p.status == "measured" and p.source["cpu"] and p.source["inference_backend"]
    assert p.source["networks"] == "student"
    assert p.camera_hz > 1 and p.bscan_hz > 1 and p.control_hz > 10
    assert 0 < p.microscope.median_s <= p.microscope.p90_s and 0 < p.bscan.median_s


@pytest.mark.parametrize(
    "argv, option",
    [(["--seconds", "1"], "--seconds"), (["--networks", "tiny"], "--networks"), (["--trials", "31"], "--trials")],
)
def test_profile_options_are_checked(argv, option):
    r = subprocess.run(
        [sys.executable, "-m", "eyesurg.cli", "profile", *argv],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and option in r.stderr
