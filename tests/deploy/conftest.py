"""The deployment tests run only when asked for (``-m deploy``, what ``make test-deploy`` runs).

They build and start containers for many minutes, so neither ``make test`` (``-m "not slow"``)
nor ``make test-all`` runs them; and they need a Docker engine with Compose v2
(``deploy/install-docker.sh``).
"""

from __future__ import annotations

import shutil
import subprocess

import pytest


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    asked = "deploy" in (config.getoption("-m") or "")
    usable = shutil.which("docker") is not None and (
        subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0
        and subprocess.run(["docker", "info"], capture_output=True).returncode == 0
    )
    for item in items:
        if "deploy" not in item.keywords:
            continue
        if not asked:
            item.add_marker(pytest.mark.skip(reason="deployment test: run with -m deploy (make test-deploy)"))
        elif not usable:
            item.add_marker(pytest.mark.skip(reason="needs a running Docker engine with Compose v2"))
