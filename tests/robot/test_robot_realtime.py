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
    """Whether this host lets a process of this user take the FIFO policy (asked in a child)."""
    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True, timeout=30).returncode == 0


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling")
def test_every_thread_runs_under_fifo_where_permitted_and_threads_started_later_inherit_it():
    got = subprocess.run([sys.executable, "-c", CHILD], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert got.returncode == 0, got.stderr
    if _may_use_fifo():
        assert got.stdout.split() == ["fifo,", "priority", "3", "True", "True"]
    else:  # refused: scheduling stays as it was, and the log says so
        assert got.stdout.startswith("normal") and "refused" in got.stderr


def test_the_launcher_asks_the_robot_service_for_its_real_time_priority_and_no_other_service(tmp_path):
    from eyesurg.hosts import REALTIME_PRIORITY
    from eyesurg.launcher import spawn

    show = [sys.executable, "-c", "import os; print(os.environ.get('EYESURG_REALTIME_PRIORITY', '-'))"]
    for name in ("robot", "inference"):
        assert spawn(show, {"PATH": os.environ.get("PATH", "")}, tmp_path, name).wait(30) == 0
    got = {name: (tmp_path / f"{name}.log").read_text().strip() for name in ("robot", "inference")}
    assert got == {"robot": str(REALTIME_PRIORITY["robot"]), "inference": "-"}
