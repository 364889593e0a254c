"""Every service of ``docker-compose.yml`` runs from its own command, environment and healthcheck.

No Docker engine: the compose file is read as compose reads it (anchors, merge keys, ``${VAR:-default}``)
and each service's command runs as a process through the image's entry point, with its environment,
on a free loopback port.  What differs from a container is only what must: each container's
volumes are directories here (a path in a command or a variable that lies under one of the
container's mount points is mapped to that directory), the router's port is a free loopback port
and the UI binds loopback.  The init service runs first and must make the deployment's
credentials; then the router (with the deployment's ACL) and the five services, each as its own
identity, must come alive on the bus, and each healthcheck must run: healthy for the router,
robot and gateway, and a valid verdict for the OCT, camera and inference (which on a loaded
machine may still be calibrating or measuring their CPU path).  So a typo in a command, a variable or a
healthcheck fails here, not in the first deployment.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
import yaml

from eyesurg import access
from eyesurg.hosts import NICENESS
from eyesurg.launcher import free_port
from shared.bus import alive_services, open_session, zenoh_config

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
SERVICES = ("robot", "oct", "camera", "inference", "gateway")
READY_S = 90.0  # every service alive on a loaded 2-core machine
HEALTHY_S = 30.0  # then each healthcheck's verdict
VAR = re.compile(r"\$\{(\w+)(?::-([^}]*))?\}")


def interpolate(value: Any, env: dict[str, str]) -> Any:
    """Compose's ``${NAME}`` / ``${NAME:-default}`` substitution."""
    if isinstance(value, str):
        return VAR.sub(lambda mt: env.get(mt.group(1)) or (mt.group(2) or ""), value)
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    return value


class Container:
    """One compose service as a process, its mounts as links under ``root`` (its file system's root)."""

    def __init__(self, name: str, tmp: Path, compose_env: dict[str, str], port: int) -> None:
        spec = interpolate(COMPOSE["services"][name], compose_env)
        self.name, self.spec, self.port = name, spec, port
        self.root = tmp / "containers" / name
        for v in spec.get("volumes", []):
            source, target = v.split(":")[:2]
            host = (ROOT / source) if source.startswith(".") else tmp / "volumes" / source
            host.mkdir(parents=True, exist_ok=True)
            link = self.root / target.lstrip("/")
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to(host, target_is_directory=True)

    def at(self, path: str) -> Path:
        """Where the container's ``path`` is here."""
        return self.root / path.lstrip("/")

    def local(self, value: str) -> str:
        """``value`` as it must be outside the container: paths under its mounts, the router's port."""
        if value.startswith("/") and self.at(value.split("/")[1]).exists():
            return str(self.at(value))
        return value.replace(":7447", f":{self.port}").replace("0.0.0.0", "127.0.0.1")

    def env(self, base: dict[str, str]) -> dict[str, str]:
        return {**base, **{k: self.local(str(v)) for k, v in (self.spec.get("environment") or {}).items()}}

    def argv(self, extra: list[str] | None = None) -> list[str]:
        entry = self.spec.get("entrypoint") or [str(ROOT / "deploy" / "entrypoint.sh")]
        return [self.local(a) for a in [*entry, *self.spec["command"]]] + (extra or [])

    def health_argv(self) -> list[str]:
        test = self.spec["healthcheck"]["test"]
        assert test[0] == "CMD", f"{self.name}: healthcheck in exec form"
        return [self.local(a) for a in test[1:]]


def _base_env(tmp: Path, http_port: int) -> dict[str, str]:
    venv_bin = str(Path(sys.executable).parent)
    return dict(
        os.environ,
        PATH=venv_bin + os.pathsep + os.environ.get("PATH", ""),
        PYTHONPATH=str(ROOT),
        OMP_WAIT_POLICY="PASSIVE",
        EYESURG_LOG_LEVEL="WARNING",
        # Only for running outside a container: the UI on loopback, the calibration and the CPU path
        # record in this test's directories (the image keeps them in its volumes).
        EYESURG_HOST="127.0.0.1",
        EYESURG_HTTP_PORT=str(http_port),
        EYESURG_CALIBRATION__PATH=str(tmp / "volumes" / "calibration" / "galvo_rig0.json"),
        EYESURG_CACHE_DIR=str(tmp / "volumes" / "cache"),
    )


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _until_healthy(c: Container, env: dict[str, str], deadline: float) -> tuple[int, str]:
    rc, out = -1, ""
    while time.monotonic() < deadline:
        p = subprocess.run(c.health_argv(), env=c.env(env), cwd=ROOT, capture_output=True, text=True, timeout=60)
        rc, out = p.returncode, (p.stdout + p.stderr).strip()
        if rc == 0 or rc not in (0, 1):
            break
        time.sleep(2.0)
    return rc, out


def _alive(port: int, observer: Path) -> list[str]:
    conf = zenoh_config("client", [f"tcp/127.0.0.1:{port}"], config_file=observer)
    session = open_session(conf)
    try:
        time.sleep(0.3)
        return alive_services(session)
    finally:
        session.close()


def test_init_makes_the_deployment_once_and_each_container_holds_only_its_own_identity(tmp_path):
    init = Container("init", tmp_path, {}, free_port())
    env = init.env(_base_env(tmp_path, free_port()))
    first = subprocess.run(init.argv(), env=env, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert first.returncode == 0, first.stderr
    volumes = tmp_path / "volumes"
    token = (volumes / "id-gateway" / "operator-token").read_text()
    passwords = dict(line.split(":", 1) for line in (volumes / "id-router" / "credentials.txt").read_text().split())
    assert set(passwords) == {access.ROUTER_USER, *access.IDENTITIES}
    for box, files in access.DEPLOYMENT.items():
        d = volumes / f"id-{box}"
        assert sorted(p.name for p in d.iterdir()) == sorted(files), box
        assert all((d / f).stat().st_mode & 0o077 == 0 for f in files), f"{box}: files are private"
        if box != "router":
            text = (d / f"{box}.json5").read_text()
            assert [u for u, pw in passwords.items() if pw in text] == [box], f"{box} holds another's password"
    again = subprocess.run(init.argv(), env=env, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert again.returncode == 0 and "kept" in again.stdout
    assert (volumes / "id-gateway" / "operator-token").read_text() == token


@pytest.mark.timeout(240)
def test_every_compose_service_starts_from_its_command_and_its_healthcheck_runs(tmp_path):
    port, http = free_port(), free_port()
    compose_env = {"ZENOH_ROUTER": f"tcp/127.0.0.1:{port}"}
    base = _base_env(tmp_path, http)
    c = {n: Container(n, tmp_path, compose_env, port) for n in ("init", "router", *SERVICES)}
    router_dir = c["router"].at("/run/eyesurg")
    init = subprocess.run(
        c["init"].argv(["--mounted-at", str(router_dir)]), env=c["init"].env(base), cwd=ROOT, timeout=60
    )
    assert init.returncode == 0
    procs: list[subprocess.Popen] = []
    logs = tmp_path / "logs"
    logs.mkdir()
    try:
        for name in ("router", *SERVICES):
            with open(logs / f"{name}.log", "wb") as log:
                # compose's cpu_shares as the launcher does it: the heavy services yield to robot control
                nice = NICENESS.get(name, 0)
                procs.append(
                    subprocess.Popen(
                        c[name].argv(),
                        env=c[name].env(base),
                        cwd=ROOT,
                        stdout=log,
                        stderr=log,
                        preexec_fn=lambda n=nice: os.nice(n),  # type: ignore[misc]
                    )
                )
            if name == "router":
                rc, out = _until_healthy(c["router"], base, time.monotonic() + 30)
                assert rc == 0, out
        deadline = time.monotonic() + READY_S
        alive: list[str] = []
        while time.monotonic() < deadline and not set(SERVICES) <= set(alive):
            exited = {n: p.returncode for n, p in zip(("router", *SERVICES), procs) if p.poll() is not None}
            assert not exited, f"exited: {exited}; " + str({n: (logs / f"{n}.log").read_text()[-800:] for n in exited})
            alive = _alive(port, router_dir / "observer.json5")
            time.sleep(1.0)
        assert set(SERVICES) <= set(alive), f"alive after {READY_S:.0f} s: {alive}"
        # Every healthcheck runs and gives a verdict; the light services must be healthy.  The twin's OCT
        # (self-calibrating), camera and inference (maybe measuring its CPU path) may still be starting
        # on a loaded machine; their own checks are in test_health.py and the deployment test.
        deadline = time.monotonic() + HEALTHY_S
        with ThreadPoolExecutor(len(SERVICES)) as pool:
            verdicts = dict(zip(SERVICES, pool.map(lambda n: _until_healthy(c[n], base, deadline), SERVICES)))
        for name, (rc, out) in verdicts.items():
            if name in ("robot", "gateway"):
                assert rc == 0, f"{name}: {out}\n{(logs / f'{name}.log').read_text()[-1500:]}"
            else:
                assert rc in (0, 1) and re.match(rf"{name}: (healthy|UNHEALTHY: )", out), out
        gateway_log = (logs / "gateway.log").read_text()
        token = (tmp_path / "volumes" / "id-gateway" / "operator-token").read_text()
        assert f"#token={token}" in gateway_log  # the operator link, from the deployment's token
        with urllib.request.urlopen(f"http://127.0.0.1:{http}/api/status", timeout=10) as r:
            assert json.loads(r.read())["auth_required"] is True
    finally:
        _stop(procs[::-1])
