"""The robot service asks real-time FIFO scheduling for all its threads where the host permits it.

Runs in a child process, so the test runner keeps its own scheduling."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CHILD = """
import os, threading
from services.robot.service import _request_fifo, _scheduling
started = threading.Event(); done = threading.Event()
t = threading.Thread(target=lambda: (started.set(), done.wait()), daemon=True)
t.start(); started.wait()
_request_fifo(3)
tids = [int(x) for x in os.listdir("/proc/self/task")]
later = []
u = threading.Thread(target=lambda: later.append(os.sched_getscheduler(0)))
u.start(); u.join()
print(_scheduling(), all(os.sched_getscheduler(i) == os.SCHED_FIFO for i in tids), later == [os.SCHED_FIFO])
done.set()
"""


def _may_use_fifo() -> bool:
    try:
        out = subprocess.run(["chrt", "-f", "1", "true"], capture_output=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return False
    return out.returncode == 0


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling")
def test_every_thread_runs_under_fifo_where_permitted_and_threads_started_later_inherit_it():
    got = subprocess.run([sys.executable, "-c", CHILD], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert got.returncode == 0, got.stderr
    if _may_use_fifo():
        assert got.stdout.split() == ["fifo,", "priority", "3", "True", "True"]
    else:  # refused: scheduling stays as it was, and the log says so
        assert got.stdout.startswith("normal") and "refused" in got.stderr
