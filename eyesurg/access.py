"""Zenoh access control for a stack on one machine: per-run credentials, router and client configs.

The deployment's user/password ACL (``deploy/zenoh/acl/``: ``router.json5`` and one client file
per identity) is the template; only what differs per run is filled in: the endpoint, the
router's credentials file and every password.  ``eyesurg up`` uses ``write_run_configs`` so that
each service connects as its own identity and a process without credentials cannot join the
bus; ``tests/reliability/test_acl.py`` builds the same configs in memory to check the rules.

Files with secrets are created with mode 0600 (never readable by anyone else, not even
briefly) in a directory of mode 0700 that the caller removes when the stack stops.

A compose deployment (``docker-compose.yml``) keeps its credentials for good instead: its init
service runs ``python -m eyesurg.access init /secrets`` (``write_deployment``), which fills one
directory per container (``DEPLOYMENT``), each a named volume that only that container mounts, on
the first start and leaves them alone afterwards.  So a container holds its own password only, and
the router the credentials file.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import sys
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


#: A compose deployment: what each container's identity volume holds (``write_deployment``).  The
#: router's also holds the observer's and the trials' files, for tools run next to the router.
DEPLOYMENT: dict[str, tuple[str, ...]] = {
    "router": ("credentials.txt", "router.json5", "observer.json5", "trials.json5"),
    "robot": ("robot.json5",),
    "oct": ("oct.json5",),
    "camera": ("camera.json5",),
    "inference": ("inference.json5",),
    "gateway": ("gateway.json5", "operator-token"),
}
#: Where a container mounts its identity volume (the paths written into the router's config).
MOUNTED_AT = Path("/run/eyesurg")
#: The endpoint written into the clients' files (the services' settings override it).
DEPLOYMENT_ENDPOINT = "tcp/zenohd:7447"


def deployment_complete(root: Path) -> bool:
    """Whether every file of a deployment is in ``root``'s identity directories."""
    return all((root / box / f).is_file() for box, files in DEPLOYMENT.items() for f in files)


def write_deployment(root: Path, endpoint: str = DEPLOYMENT_ENDPOINT, mounted_at: Path = MOUNTED_AT) -> bool:
    """Credentials, configs and an operator token for a deployment, one directory each in ``root``.

    Leaves a complete deployment as it is (returns False); otherwise (the first start, or a volume
    was removed) makes everything anew, so every password the router knows is the one its client
    has (returns True).  ``mounted_at`` is where the router finds its credentials file.
    """
    if deployment_complete(root):
        return False
    for box, files in DEPLOYMENT.items():
        (root / box).mkdir(mode=0o700, parents=True, exist_ok=True)
        for f in files:
            (root / box / f).unlink(missing_ok=True)
    passwords = new_passwords()
    router = root / "router"
    _write_private(router / "credentials.txt", credentials_text(passwords))
    conf = router_config("tcp/0.0.0.0:7447", passwords, mounted_at / "credentials.txt")
    _write_private(router / "router.json5", str(conf))
    for name in IDENTITIES:
        box = name if name in DEPLOYMENT else "router"
        _write_private(root / box / f"{name}.json5", str(client_config(name, endpoint, passwords[name])))
    _write_private(root / "gateway" / "operator-token", secrets.token_urlsafe(24))
    return True


def main(argv: list[str] | None = None) -> int:
    """``python -m eyesurg.access init ROOT``: a compose deployment's credentials, made once."""
    ap = argparse.ArgumentParser(prog="python -m eyesurg.access", description=main.__doc__)
    ap.add_argument("command", choices=["init"])
    ap.add_argument("root", type=Path, help="the directory holding one identity directory per container")
    ap.add_argument("--endpoint", default=DEPLOYMENT_ENDPOINT, help="the router endpoint in the clients' files")
    ap.add_argument(
        "--mounted-at", type=Path, default=MOUNTED_AT, help="where the router container mounts its identity volume"
    )
    args = ap.parse_args(argv)
    made = write_deployment(args.root, args.endpoint, args.mounted_at)
    what = "made new credentials for" if made else "kept the credentials of"
    print(f"eyesurg init: {what} this deployment ({', '.join(IDENTITIES)})", flush=True)
    print("eyesurg init: the operator link is in the gateway's log (docker compose logs gateway)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
