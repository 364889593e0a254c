"""The soak's short version: `eyesurg soak` for a little over a minute against real service processes.

The 10-minute run is a command a person runs (README "Reliability"); this one checks that the
command runs trials back to back, samples every service, and that no bound breaks in a short
window: memory growth per service, the robot's command queue, achieved rates.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.skipif(
    not (ROOT / "models" / "microscope.json").is_file(), reason="trained weights not present (run `eyesurg train`)"
)


@pytest.mark.timeout(900)  # the stack starts in minutes on a CPU where each network call takes 0.3-0.8 s
def test_short_soak_runs_trials_and_keeps_its_bounds(tmp_path):
    out = tmp_path / "soak"
    proc = subprocess.run(
        [sys.executable, "-m", "eyesurg.cli", "soak", "--minutes", "1.2", "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    report_path = out / "soak.json"
    assert report_path.is_file(), proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads(report_path.read_text())
    figures = report["figures"]
    assert figures["samples"] >= 40, figures
    for name in ("robot", "oct", "camera", "inference", "gateway"):
        assert f"{name}.rss_mb" in figures, sorted(figures)
    assert report["trials"], "no trial ran"
    assert report["broken_bounds"] == [], report["broken_bounds"]
    assert proc.returncode == 0, proc.stdout[-3000:]
