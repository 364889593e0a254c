"""Thread policy: the inference loops share the cores, idle OpenMP workers sleep, and every entry point
applies the policy before torch starts its pools."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from services.inference.service import default_threads

ROOT = Path(__file__).resolve().parents[2]
VARS = ("OMP_WAIT_POLICY", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "EYESURG_THREADS")


def test_each_loop_gets_half_the_cores():
    assert default_threads(2) == 1
    assert default_threads(16) == 8
    assert default_threads(1) == 1


def _run(code: str, **extra: str) -> list[str]:
    env = {k: v for k, v in os.environ.items() if k not in VARS}
    env.update(PYTHONPATH=str(ROOT), **extra)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True, timeout=120)
    return out.stdout.split()


def test_openmp_workers_sleep_and_pools_are_capped_unless_told_otherwise():
    code = (
        "import os, torch; from shared.threads import configure; n = configure(); "
        "print(os.environ['OMP_WAIT_POLICY'], os.environ['OMP_NUM_THREADS'], torch.get_num_threads(), n)"
    )
    policy, omp, torch_threads, n = _run(code, EYESURG_THREADS="1")
    assert (policy, omp, torch_threads, n) == ("PASSIVE", "1", "1", "1")
    assert _run(code, EYESURG_THREADS="1", OMP_WAIT_POLICY="ACTIVE")[0] == "ACTIVE"  # the caller's choice wins


def test_every_entry_point_applies_the_policy_first():
    """Services (the process shell), the ``eyesurg`` command, benchmarks and the test suite."""
    shell = (ROOT / "shared" / "service.py").read_text().split("def run_service", 1)[1]
    assert shell.index("configure()") < shell.index("load_settings(")
    cli = (ROOT / "eyesurg" / "cli.py").read_text().split("def main", 1)[1]
    assert cli.index("configure()") < cli.index("_resolve(")
    assert "_configure_threads()" in (ROOT / "bench" / "__init__.py").read_text()
    assert "configure()" in (ROOT / "tests" / "conftest.py").read_text()
