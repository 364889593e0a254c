"""`eyesurg up` is access-controlled by default; `--open` is the explicit development opt-out.

The launcher runs as a real process (robot on the twin + gateway, on free loopback ports), and the
claims are checked from outside it, as another process on the machine would try: a Zenoh session
without credentials or with a wrong password cannot join the bus; a session with valid
credentials of another identity (a compromised host) cannot release the e-stop; the gateway
refuses commands without the printed token (401) and takes them with it; no service listens for
direct connections that would bypass the router; the run's credentials are private and gone when
the stack stops.  With ``--open`` the same rogue session joins and commands without a token.
"""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest
import zenoh

from eyesurg import access
from eyesurg.launcher import free_port
from shared import messages as m
from shared import topics as tp
from shared.bus import ZenohBus, alive_services, open_session, zenoh_config

ROOT = Path(__file__).resolve().parents[2]
READY_S = 120.0  # a loaded 2-core machine takes a while to import and start the services
WAIT_S = 15.0


class Stack:
    """`eyesurg up ARGS` as a child process; its output lines are collected as they come."""

    def __init__(self, tmp: Path, *args: str) -> None:
        self.port, self.http = free_port(), free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.logs = tmp / "logs"
        env = dict(
            os.environ,
            PYTHONPATH=str(ROOT),
            EYESURG_CALIBRATION__PATH=str(tmp / "galvo.json"),
            EYESURG_LOG_LEVEL="WARNING",
        )
        cmd = [sys.executable, "-m", "eyesurg.cli", "up", "--port", str(self.port), "--http-port", str(self.http)]
        cmd += ["--services", "robot,gateway", "--logs", str(self.logs), *args]
        self.proc = subprocess.Popen(
            cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT
        )
        self.token = ""  # the operator token, from the printed UI link
        self.run_dir = Path("/nonexistent")  # the run's private config directory, from the output
        self.lines: list[str] = []
        self._new: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)
            self._new.put(line)

    def wait_line(self, pattern: str, timeout: float = READY_S) -> re.Match[str]:
        """The first output line matching ``pattern`` (waiting for it)."""
        for line in self.lines:
            if hit := re.search(pattern, line):
                return hit
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self._new.get(timeout=0.5)
            except queue.Empty:
                assert self.proc.poll() is None, f"eyesurg up exited: {''.join(self.lines)}{self.log_tail()}"
                continue
            if hit := re.search(pattern, line):
                return hit
        raise AssertionError(f"no line matching {pattern!r} in {''.join(self.lines)!r}{self.log_tail()}")

    def log_tail(self) -> str:
        return "".join(f"\n----- {p.name}\n{p.read_text()[-2000:]}" for p in sorted(self.logs.glob("*.log")))

    def http_json(self, method: str, path: str, token: str | None = None) -> tuple[int, Any]:
        headers = {"Content-Type": "application/json"}
        if token is not None:
            headers["X-Operator-Token"] = token
        req = urllib.request.Request(
            f"http://127.0.0.1:{self.http}{path}", data=b"{}" if method == "POST" else None, headers=headers
        )
        req.method = method
        try:
            with urllib.request.urlopen(req, timeout=10) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read() or b"null")
        except OSError:  # not listening yet
            return 0, None

    def task_state(self) -> str | None:
        code, body = self.http_json("GET", "/api/status")
        return (body.get("task") or {}).get("state") if code == 200 else None

    def wait_task(self, state: str, timeout: float = READY_S) -> None:
        deadline = time.monotonic() + timeout
        while self.task_state() != state:
            assert time.monotonic() < deadline, f"the robot never reached {state!r}{self.log_tail()}"
            assert self.proc.poll() is None, f"eyesurg up exited: {''.join(self.lines)}{self.log_tail()}"
            time.sleep(0.3)

    def pids(self) -> dict[str, int]:
        """The service processes by name (``eyesurg.cli NAME`` among the launcher's children)."""
        out = {}
        for p in Path("/proc").iterdir():
            if not p.name.isdigit():
                continue
            try:
                parent = int((p / "stat").read_text().rsplit(")", 1)[1].split()[1])
                argv = (p / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if parent == self.proc.pid and b"eyesurg.cli" in argv:
                out[argv[argv.index(b"eyesurg.cli") + 1].decode()] = int(p.name)
        return out

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        time.sleep(0.2)  # the reader thread drains the pipe
        return "".join(self.lines)


def _rogue(endpoint: str, mode: str = "client", base: Any = None) -> Any:
    """Open a session to ``endpoint`` that gives up after 2 s instead of retrying forever."""
    conf = base if base is not None else zenoh_config(mode, [endpoint])
    conf.insert_json5("connect/timeout_ms", "2000")
    conf.insert_json5("connect/exit_on_failure", "true")
    return open_session(conf)


def _listening_ports(pid: int) -> set[int]:
    """TCP ports process ``pid`` listens on (its sockets in LISTEN state)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = set()
    for table in ("tcp", "tcp6"):
        for row in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            f = row.split()
            if f[3] == "0A" and f[9] in inodes:  # 0A: LISTEN
                ports.add(int(f[1].rsplit(":", 1)[1], 16))
    return ports


@pytest.fixture(scope="module")
def secure(tmp_path_factory):
    """The default stack, up and ready: the robot's e-stop latched, seen through the gateway."""
    stack = Stack(tmp_path_factory.mktemp("secure"))
    try:
        stack.token = stack.wait_line(r"UI at http://127\.0\.0\.1:\d+/#token=([A-Za-z0-9_-]+)").group(1)
        stack.run_dir = Path(stack.wait_line(r"credentials made for this run in (\S+) ").group(1))
        stack.wait_task("estopped")
        yield stack
    finally:
        out = stack.stop()
    assert "stopped" in out
    assert not stack.run_dir.exists(), "the run's credentials outlived the stack"


def test_the_run_configs_are_private(secure):
    assert os.stat(secure.run_dir).st_mode & 0o777 == 0o700
    files = sorted(p.name for p in secure.run_dir.iterdir())
    assert files == sorted(["credentials.txt", "router.json5", *(f"{n}.json5" for n in access.IDENTITIES)])
    for p in secure.run_dir.iterdir():
        assert os.stat(p).st_mode & 0o777 == 0o600, p
    assert "CHANGE-ME" not in (secure.run_dir / "credentials.txt").read_text()
    gw = zenoh.Config.from_file(str(secure.run_dir / "gateway.json5"))
    assert json.loads(gw.get_json("mode")) == "client"
    assert json.loads(gw.get_json("connect/endpoints")) == [secure.endpoint]
    assert json.loads(gw.get_json("transport/auth/usrpwd/user")) == "gateway"
    assert json.loads(gw.get_json("transport/shared_memory/enabled")) is True  # one machine: as in an open stack


def test_a_profile_is_the_base_of_each_identity():
    """`eyesurg up --profile paper-11hz`: each service keeps the profile's downsampling and its own identity."""
    profile = ROOT / "deploy" / "profiles" / "paper-11hz.json5"
    c = access.client_config("inference", "tcp/127.0.0.1:7447", "pw", base=profile)
    assert json.loads(c.get_json("downsampling"))[0]["rules"][0]["freq"] == 11.0
    assert json.loads(c.get_json("transport/auth/usrpwd")) == {
        "user": "inference",
        "password": "pw",
        "dictionary_file": None,
    }
    assert json.loads(c.get_json("mode")) == "client"


def test_a_session_without_credentials_cannot_join(secure):
    for mode in ("client", "peer"):
        with pytest.raises(zenoh.ZError):
            _rogue(secure.endpoint, mode).close()


def test_a_wrong_password_is_refused(secure):
    for name in ("gateway", "robot"):
        with pytest.raises(zenoh.ZError):
            _rogue(secure.endpoint, base=access.client_config(name, secure.endpoint, "not-the-password")).close()
    _rogue(secure.endpoint, base=zenoh.Config.from_file(str(secure.run_dir / "gateway.json5"))).close()  # the right one


def test_no_service_listens_for_direct_connections(secure):
    """Services are router clients: nothing to connect to around the router's checks."""
    pids = secure.pids()
    assert set(pids) == {"router", "robot", "gateway"}
    assert _listening_ports(pids["robot"]) == set()
    assert _listening_ports(pids["gateway"]) == {secure.http}
    assert _listening_ports(pids["router"]) == {secure.port}


def test_another_identity_cannot_release_the_estop(secure):
    """Valid credentials of the inference host: its reset never reaches the robot; the observer watches."""
    observer = open_session(zenoh_config("client", [secure.endpoint], config_file=secure.run_dir / "observer.json5"))
    intruder = open_session(zenoh_config("client", [secure.endpoint], config_file=secure.run_dir / "inference.json5"))
    try:
        assert {"robot", "gateway"} <= set(alive_services(observer, timeout=5.0))
        watch = ZenohBus(observer, "observer", alive=False)
        tasks = watch.subscribe(tp.TASK_STATE)
        markers: list[bytes] = []
        observer.declare_subscriber(
            f"{tp.DEFAULT_PREFIX}/{tp.DEFAULT_RIG}/inference/marker", lambda s: markers.append(1)
        )
        bus = ZenohBus(intruder, "gateway", alive=False)  # claims to be the gateway
        deadline = time.monotonic() + WAIT_S
        while not markers:  # the intruder's session is routed: its own key arrives
            assert time.monotonic() < deadline, "the intruder's messages never reached the router"
            bus.publish(tp.OPERATOR, m.OperatorCommand(action="reset", note="intruder"))
            intruder.put(f"{tp.DEFAULT_PREFIX}/{tp.DEFAULT_RIG}/inference/marker", b"after-reset")
            time.sleep(0.2)
        seen = []
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            t = tasks.recv(1.0)
            if t is not None:
                seen.append(t.state)
        assert seen and set(seen) == {"estopped"}, seen
        watch.close()
        bus.close()
    finally:
        observer.close()
        intruder.close()


def test_the_gateway_commands_only_with_the_printed_token(secure):
    status, body = secure.http_json("GET", "/api/status")
    assert status == 200 and body["auth_required"] is True
    assert secure.http_json("POST", "/api/command/reset")[0] == 401
    assert secure.http_json("POST", "/api/command/reset", token="not-the-token")[0] == 401
    time.sleep(1.0)
    assert secure.task_state() == "estopped"
    status, body = secure.http_json("POST", "/api/command/reset", token=secure.token)
    assert status == 200 and body["ok"], body
    secure.wait_task("wait_entry", WAIT_S)
    status, _ = secure.http_json("POST", "/api/estop")  # stopping never needs the token
    assert status == 200
    secure.wait_task("estopped", WAIT_S)


def test_open_runs_without_access_control(tmp_path):
    stack = Stack(tmp_path, "--open")
    try:
        stack.wait_line(r"WARNING: --open: NO ACCESS CONTROL")
        assert "#token=" not in stack.wait_line(r"UI at \S+").group(0)
        stack.wait_task("estopped")
        rogue = _rogue(stack.endpoint)  # no credentials at all
        try:
            assert "robot" in alive_services(rogue, timeout=5.0)
            bus = ZenohBus(rogue, "rogue", alive=False)
            deadline = time.monotonic() + WAIT_S
            while stack.task_state() != "wait_entry":
                assert time.monotonic() < deadline, "the rogue's reset never reached the open stack's robot"
                bus.publish(tp.OPERATOR, m.OperatorCommand(action="reset", note="rogue"))
                time.sleep(0.5)
            bus.close()
        finally:
            rogue.close()
        assert stack.http_json("POST", "/api/estop")[0] == 200
        stack.wait_task("estopped", WAIT_S)
        status, body = stack.http_json("POST", "/api/command/reset")  # no token
        assert status == 200 and body["ok"], body
        stack.wait_task("wait_entry", WAIT_S)
    finally:
        out = stack.stop()
    assert "access control on" not in out and "stopped" in out
