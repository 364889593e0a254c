"""`eyesurg up` (what `make run` runs): the stack comes up, prints the UI address, Ctrl-C leaves no orphans."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from eyesurg.launcher import free_port
from shared.bus import alive_services, open_session, zenoh_config

ROOT = Path(__file__).resolve().parents[2]


def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                fields = (p / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(p.name))
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def test_up_prints_the_ui_address_and_ctrl_c_stops_everything(tmp_path):
    port, http = free_port(), free_port()
    env = dict(
        os.environ,
        PYTHONPATH=str(ROOT),
        EYESURG_CALIBRATION__PATH=str(tmp_path / "galvo.json"),
        EYESURG_LOG_LEVEL="WARNING",
    )
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "eyesurg.cli",
            "up",
            "--port",
            str(port),
            "--http-port",
            str(http),
            "--services",
            "robot,oct,gateway",
            "--logs",
            str(tmp_path / "logs"),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=ROOT,
    )
    try:
        line = proc.stdout.readline()
        assert f"UI at http://127.0.0.1:{http}/#token=" in line
        while "eyesurg status" not in line:  # the observer identity's config, to watch the bus with
            line = proc.stdout.readline()
        observer = Path(line.split("EYESURG_ZENOH__CONFIG_FILE=", 1)[1].split()[0])
        session = open_session(zenoh_config("client", [f"tcp/127.0.0.1:{port}"], config_file=observer))
        deadline = time.time() + 90
        while time.time() < deadline and not {"robot", "oct", "gateway"} <= set(alive_services(session, timeout=0.5)):
            time.sleep(0.5)
        assert {"robot", "oct", "gateway"} <= set(alive_services(session, timeout=0.5))
        session.close()
        kids = _children(proc.pid)
        assert len(kids) == 4  # router + three services
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
        assert "stopped" in out
        deadline = time.time() + 5
        while [k for k in kids if _alive(k)] and time.time() < deadline:
            time.sleep(0.05)
        assert [k for k in kids if _alive(k)] == []
        assert not observer.parent.exists()  # the run's credentials are removed with the stack
    finally:
        if proc.poll() is None:
            proc.kill()


def test_twin_bscan_cap_defaults_by_machine_size_and_can_be_lifted():
    from eyesurg.launcher import SMALL_MACHINE_BSCAN_HZ, twin_bscan_cap

    assert twin_bscan_cap(None, 2) == SMALL_MACHINE_BSCAN_HZ
    assert twin_bscan_cap(None, 16) is None
    assert twin_bscan_cap(0.0, 2) is None
    assert twin_bscan_cap(35.0, 16) == 35.0
    from eyesurg.launcher import twin_env

    assert twin_env(None, cores=16) == {}
    assert twin_env(None, cores=2) == {"EYESURG_SCANNER__OPTIONS": '{"max_rate_hz": 20.0}'}


def test_heavy_services_yield_the_cpu_to_robot_control(tmp_path):
    from eyesurg.launcher import NICENESS, spawn

    probe = [sys.executable, "-c", "import os; print(os.nice(0))"]
    base = os.nice(0)
    for name in ("robot", "inference"):
        p = spawn(probe, dict(os.environ), tmp_path, name)
        assert p.wait(10) == 0
        assert int((tmp_path / f"{name}.log").read_text().split()[-1]) == base + NICENESS[name]
    assert NICENESS["robot"] < NICENESS["inference"]
