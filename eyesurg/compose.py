"""A ``docker compose`` project of this repository, driven from Python: the deployment test and the container
benchmark bring the compose stack up the same way.

``ComposeProject`` runs ``docker compose -p NAME -f docker-compose.yml -f <overlays>`` in the repository root
with its own environment (profiles, published ports, settings), so a deployment already running on the
machine under another project name is left alone; ``wait_healthy`` polls the containers' healthchecks and
``down`` removes the project with its volumes.  ``image_missing`` says why the project's image cannot be
used here (no engine, not built).  Nothing here starts without Docker; ``make images`` builds the image.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
COMPOSE_FILE = "docker-compose.yml"


def version() -> str:
    """The project version, which tags its image."""
    found = re.search(r'^version = "(.+)"', (ROOT / "pyproject.toml").read_text(), re.M)
    return found.group(1) if found else ""


def image() -> str:
    return f"eyesurg:{os.environ.get('EYESURG_TAG') or version()}"


def dotenv(name: str) -> str:
    """A variable of the repository's ``.env``, which a bare ``docker compose up`` reads."""
    for line in (ROOT / ".env").read_text().splitlines():
        if line.startswith(f"{name}="):
            return line.split("=", 1)[1].strip()
    raise KeyError(name)


def image_missing() -> str | None:
    """Why the project's image cannot run here (no Docker engine, image not built), or None."""
    try:
        if subprocess.run(["docker", "image", "inspect", image()], capture_output=True, timeout=60).returncode != 0:
            return f"no image {image()} (make deploy-tools images)"
    except (OSError, subprocess.SubprocessError) as exc:
        return f"no Docker engine ({exc})"
    return None


def parse_health(ps_json: str) -> dict[str, str]:
    """``docker compose ps --format json`` (one object per line, or one list) as service -> health or state."""
    rows: list[Any] = [json.loads(line) for line in ps_json.splitlines() if line.strip()]
    if len(rows) == 1 and isinstance(rows[0], list):
        rows = rows[0]
    return {r["Service"]: r.get("Health") or r.get("State", "") for r in rows}


class ComposeProject:
    """``docker compose -p NAME`` of ``docker-compose.yml`` plus ``overlays``, with its own environment."""

    def __init__(self, name: str, overlays: Iterable[str] = (), profile: str = "all", **env: str) -> None:
        self.name, self.profile = name, profile
        self.files = [a for f in (COMPOSE_FILE, *overlays) for a in ("-f", str(ROOT / f))]
        self.env = {**os.environ, "COMPOSE_PROFILES": profile, **env}

    def compose(self, *args: str, check: bool = True, **kw: Any) -> subprocess.CompletedProcess:
        cmd = ["docker", "compose", "-p", self.name, *self.files, *args]
        return subprocess.run(cmd, cwd=ROOT, env=self.env, check=check, text=True, capture_output=True, **kw)

    def up(self) -> None:
        self.compose("up", "-d", "--quiet-pull")

    def down(self) -> None:
        self.compose("down", "-v", "--timeout", "20", check=False)

    def health(self) -> dict[str, str]:
        return parse_health(self.compose("ps", "-a", "--format", "json").stdout)

    def wait_healthy(self, services: Iterable[str], timeout_s: float, unhealthy_after_s: float = 600.0) -> float:
        """Seconds until every one of ``services`` reports healthy; raises with the logs' tail when they do not
        within ``timeout_s``, or when one still reports unhealthy after ``unhealthy_after_s``."""
        wanted = tuple(services)
        t0 = time.monotonic()
        states: dict[str, str] = {}
        while time.monotonic() - t0 < timeout_s:
            states = self.health()
            if all(states.get(s) == "healthy" for s in wanted):
                return time.monotonic() - t0
            if time.monotonic() - t0 > unhealthy_after_s and any(states.get(s) == "unhealthy" for s in wanted):
                break
            time.sleep(5)
        logs = self.compose("logs", "--tail", "30", check=False).stdout
        raise RuntimeError(f"{self.name}: not healthy after {time.monotonic() - t0:.0f} s: {states}\n{logs[-6000:]}")

    def logs(self, service: str) -> str:
        return self.compose("logs", "--no-log-prefix", service).stdout

    def read(self, service: str, path: str) -> str:
        return self.compose("exec", "-T", service, "cat", path).stdout
