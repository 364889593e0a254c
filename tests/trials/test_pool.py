"""Trials on several processes: the serial order of results, and each worker's thread policy."""

from __future__ import annotations

import math
import os
from pathlib import Path

from eyesurg.trials.pool import run_all, worker_threads


def test_workers_return_the_serial_results_in_the_serial_order():
    seen: list[int] = []
    jobs = [12, 3, 9, 1, 7]
    assert run_all(jobs, math.factorial, workers=2, on_result=seen.append) == [math.factorial(j) for j in jobs]
    assert seen == [math.factorial(j) for j in jobs]
    assert run_all(jobs, math.factorial, workers=1) == [math.factorial(j) for j in jobs]


def test_each_worker_gets_its_share_of_the_cores_and_sleeps_when_idle():
    got = run_all(["OMP_NUM_THREADS", "EYESURG_THREADS", "OMP_WAIT_POLICY"], os.getenv, workers=2)
    n = str(worker_threads(2))
    assert got == [n, n, "PASSIVE"]
    assert worker_threads(2, cores=2) == 1 and worker_threads(4, cores=16) == 4 and worker_threads(3, cores=2) == 1


def test_workers_are_a_lockstep_option():
    import pytest

    from eyesurg.trials.campaign import parse

    assert parse(["--n", "4", "--workers", "2"]).workers == 2
    for bad in (["--workers", "0"], ["--runtime", "live", "--workers", "2"]):
        with pytest.raises(SystemExit):
            parse(bad)


def test_the_network_size_defaults_to_the_papers_in_lockstep_and_to_the_services_choice_live():
    from eyesurg.trials.campaign import parse

    assert parse([]).networks == "paper"
    assert parse(["--runtime", "live"]).networks is None
    assert parse(["--runtime", "live", "--networks", "student"]).networks == "student"


_KILLED_CAMPAIGN = """
import os, sys, time
from eyesurg.trials.pool import run_all

def job(path):
    with open(path, "a") as f:
        f.write(f"{os.getpid()}\\n")
    time.sleep(120)

if __name__ == "__main__":
    run_all([sys.argv[1]] * 2, job, workers=2)
"""


def test_workers_die_with_a_killed_campaign(tmp_path):
    """SIGKILL to the campaign process (nothing of it runs after) still ends its workers."""
    import signal
    import subprocess
    import sys
    import time

    script, pids = tmp_path / "campaign.py", tmp_path / "pids"
    script.write_text(_KILLED_CAMPAIGN)
    main = subprocess.Popen([sys.executable, str(script), str(pids)], env={**os.environ, "PYTHONPATH": os.getcwd()})
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not pids.exists() or len(pids.read_text().split()) < 2):
        time.sleep(0.1)
    workers = [int(p) for p in pids.read_text().split()]
    assert len(workers) == 2
    main.send_signal(signal.SIGKILL)
    main.wait()

    def alive(pid: int) -> bool:  # a zombie nobody reaped yet has ended too
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except FileNotFoundError:
            return False

    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(alive(p) for p in workers):
        time.sleep(0.1)
    assert not any(alive(p) for p in workers)
