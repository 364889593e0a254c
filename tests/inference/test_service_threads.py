"""The inference service's CPU defaults: two loops share the cores, and idle OpenMP workers sleep."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from services.inference.service import default_threads

ROOT = Path(__file__).resolve().parents[2]


def test_each_loop_gets_half_the_cores():
    assert default_threads(2) == 1
    assert default_threads(16) == 8
    assert default_threads(1) == 1


def test_openmp_workers_sleep_unless_told_otherwise():
    code = "import os, services.inference.service; print(os.environ['OMP_WAIT_POLICY'])"
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    env["PYTHONPATH"] = str(ROOT)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "PASSIVE"
    env["OMP_WAIT_POLICY"] = "ACTIVE"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "ACTIVE"
