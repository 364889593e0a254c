"""Zenoh access control for a stack on one machine: per-run credentials, router and client configs.

The deployment's user/password ACL (``deploy/zenoh/acl/``: ``router.json5`` and one client file
per identity) is the template; only what differs per run is filled in: the endpoint, the
router's credentials file and every password.  ``eyesurg up`` uses ``write_run_configs`` so that
each service connects as its own identity and a process without credentials cannot join the
bus; ``tests/reliability/test_acl.py`` builds the same configs in memory to check the rules.

Files with secrets are created with mode 0600 (never readable by anyone else, not even
briefly) in a directory of mode 0700 that the caller removes when the stack stops.
"""

from __future__ import annotations

import json
import os
import secrets
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

ACL_DIR = Path(__file__).resolve().parent.parent / "deploy" / "zenoh" / "acl"
#: The identities the router knows (its subjects), one client file each in ``ACL_DIR``.
IDENTITIES = ("robot", "oct", "camera", "inference", "gateway", "trials", "observer")
#: The router's own user name in the credentials file.
ROUTER_USER = "router"


def new_passwords(identities: Iterable[str] = IDENTITIES) -> dict[str, str]:
    """A fresh random password for the router and each identity."""
    return {u: secrets.token_urlsafe(24) for u in (ROUTER_USER, *identities)}


def credentials_text(passwords: Mapping[str, str]) -> str:
    """The router's dictionary file: one ``user:password`` line each."""
    return "".join(f"{u}:{p}\n" for u, p in passwords.items())


def _put(conf: Any, key: str, value: Any) -> None:
    conf.insert_json5(key, json.dumps(value))


def _explicit(template: Any) -> list[tuple[str, Any]]:
    """The settings in which ``template`` differs from Zenoh's defaults, as (key path, value) leaves."""
    out: list[tuple[str, Any]] = []

    def walk(path: str, mine: Any, default: Any) -> None:
        if isinstance(mine, dict) and isinstance(default, dict):
            for k, v in mine.items():
                walk(f"{path}/{k}" if path else k, v, default.get(k))
        elif mine != default:
            out.append((path, mine))

    walk("", json.loads(str(template)), json.loads(str(zenoh.Config())))
    return out


def router_config(endpoint: str, passwords: Mapping[str, str], credentials_file: Path) -> Any:
    """The ACL router listening on ``endpoint``, checking users against ``credentials_file``."""
    conf = zenoh.Config.from_file(str(ACL_DIR / "router.json5"))
    _put(conf, "listen/endpoints", [endpoint])
    _put(conf, "transport/auth/usrpwd/dictionary_file", str(credentials_file))
    _put(conf, "transport/auth/usrpwd/password", passwords[ROUTER_USER])
    return conf


def client_config(
    name: str, endpoint: str, password: str, base: Path | None = None, shared_memory: bool | None = None
) -> Any:
    """Identity ``name``'s client session to ``endpoint``.

    ``base`` (a Zenoh config such as a deploy profile) is applied first; the identity's own
    settings (mode, authentication, shared memory, scouting) take precedence over it.
    ``shared_memory`` overrides the identity's shared-memory setting (off in the templates, which
    are for sessions on separate hosts).
    """
    template = zenoh.Config.from_file(str(ACL_DIR / f"{name}.json5"))
    if base is None:
        conf = template
    else:
        conf = zenoh.Config.from_file(str(base))
        for key, value in _explicit(template):
            _put(conf, key, value)
    _put(conf, "connect/endpoints", [endpoint])
    _put(conf, "transport/auth/usrpwd/password", password)
    if shared_memory is not None:
        _put(conf, "transport/shared_memory/enabled", shared_memory)
    return conf


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


@dataclass(frozen=True)
class RunConfigs:
    """Where one run's configs are: ``router`` and ``clients[identity]`` (Zenoh JSON files)."""

    directory: Path
    router: Path
    credentials: Path
    clients: dict[str, Path]


def private_dir() -> Path:
    """A new directory only this user can enter (mode 0700), in ``$XDG_RUNTIME_DIR`` when there is one."""
    parent = os.environ.get("XDG_RUNTIME_DIR")
    return Path(
        tempfile.mkdtemp(prefix="eyesurg-run-", dir=parent if parent and os.access(parent, os.W_OK | os.X_OK) else None)
    )


def write_run_configs(
    directory: Path, endpoint: str, base: Path | None = None, shared_memory: bool | None = None
) -> RunConfigs:
    """Fresh credentials and every config of a stack on ``endpoint``, written into ``directory``.

    ``directory`` should be private (``private_dir``); each file is created new with mode 0600.
    ``base`` and ``shared_memory`` are passed on to each client (``client_config``); the router
    does not use them.
    """
    passwords = new_passwords()
    credentials = directory / "credentials.txt"
    _write_private(credentials, credentials_text(passwords))
    router = directory / "router.json5"
    _write_private(router, str(router_config(endpoint, passwords, credentials)))
    clients = {}
    for name in IDENTITIES:
        clients[name] = directory / f"{name}.json5"
        _write_private(clients[name], str(client_config(name, endpoint, passwords[name], base, shared_memory)))
    return RunConfigs(directory, router, credentials, clients)
