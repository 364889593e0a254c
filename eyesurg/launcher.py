"""``eyesurg up``: the whole stack on one machine, each service its own process, on loopback Zenoh.

Starts a Zenoh router (a Python session in router mode, standing in for zenohd), then the
services connected to it, prints the UI address and waits.  Ctrl-C (or SIGTERM) stops every
child; children also die with the launcher (PR_SET_PDEATHSIG), so nothing is orphaned.

Access control is on unless ``--open`` is given: the router enforces the deployment's ACL
(``deploy/zenoh/acl/``, via ``eyesurg.access``) with credentials made for this run, each service
joins as its own identity in client mode (so every message passes the router's checks and no
service listens for direct connections), and the gateway requires an operator token made for
this run, printed in the UI link.  Any other process on the machine can neither join the bus nor
command through the UI; a browser without the token can watch.  The run's configs live in a
private directory that is removed when the stack stops.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from eyesurg import access
from eyesurg.hosts import NICENESS, REALTIME_PRIORITY, SERVICES, thread_env


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def die_with_parent(parent_pid: int | None = None) -> None:
    """This process gets SIGTERM when its parent dies, however it dies (Linux; elsewhere nothing); with
    ``parent_pid``, it exits at once if that parent is already gone."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass
    if parent_pid is not None and os.getppid() != parent_pid:
        os._exit(1)


def spawn(
    args: list[str], env: dict[str, str], log_dir: Path | None = None, name: str = "", nice: int | None = None
) -> subprocess.Popen:
    """Start ``args`` as a child that dies with us; for a service ``name``, ``nice`` defaults to ``NICENESS``
    (and, with it, the real-time priority of ``REALTIME_PRIORITY``, which the service requests) and the thread plan of a host running every service (``eyesurg.hosts.thread_env``) applies unless
    ``env`` already carries one."""
    if name in SERVICES and "EYESURG_THREADS" not in env:
        env = {**env, **thread_env(name, SERVICES)}
    out = None
    if log_dir is not None:
        log_dir.mkdir(parents=True, exist_ok=True)
        out = open(log_dir / f"{name}.log", "ab")
    increment = NICENESS.get(name, 0) if nice is None else nice
    realtime = REALTIME_PRIORITY.get(name, 0) if nice is None else 0
    if realtime > 0:  # the service asks for it itself (the robot's realtime_priority), as in a container
        env = {"EYESURG_REALTIME_PRIORITY": str(realtime), **env}

    def setup() -> None:
        die_with_parent()
        if increment > 0:
            os.nice(increment)

    return subprocess.Popen(args, env=env, stdout=out, stderr=subprocess.STDOUT if out else None, preexec_fn=setup)


def stack_env(port: int, extra: dict[str, str] | None = None) -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # services share the cores: idle OpenMP workers must not spin
    env["EYESURG_ZENOH__CONNECT"] = json.dumps([f"tcp/127.0.0.1:{port}"])
    env["EYESURG_ZENOH__MODE"] = "peer"
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.update(extra or {})
    return env


def stop_all(procs: list[subprocess.Popen], timeout: float = 8.0) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for p in procs:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


SMALL_MACHINE_CORES = 4
SMALL_MACHINE_BSCAN_HZ = 20.0


def twin_bscan_cap(requested: float | None, cores: int) -> float | None:
    """The twin OCT's B-scan rate cap: what was asked for (0 or less: none), else the small-machine default."""
    if requested is not None:
        return float(requested) if requested > 0 else None
    return SMALL_MACHINE_BSCAN_HZ if cores <= SMALL_MACHINE_CORES else None


def twin_env(requested: float | None = None, cores: int | None = None) -> dict[str, str]:
    """Environment for twin services: the OCT's B-scan cap (``twin_bscan_cap``), if any."""
    cap = twin_bscan_cap(requested, (os.cpu_count() or 1) if cores is None else cores)
    return {} if cap is None else {"EYESURG_SCANNER__OPTIONS": json.dumps({"max_rate_hz": cap})}


def identity_env(name: str, run: access.RunConfigs, token: str) -> dict[str, str]:
    """Environment that makes service ``name`` join the ACL router as its own identity.

    Client mode: every message goes through the router (and its checks), and the service does not
    listen for peers.  The gateway also requires ``token`` for every command, even on loopback.
    """
    env = {"EYESURG_ZENOH__MODE": "client", "EYESURG_ZENOH__CONFIG_FILE": str(run.clients[name])}
    if name == "gateway":
        env.update(EYESURG_REQUIRE_TOKEN="true", EYESURG_OPERATOR_TOKEN=token)
    return env


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="eyesurg up", description="run the whole stack on the twin")
    ap.add_argument("--port", type=int, default=7447, help="loopback Zenoh router port (0: pick a free one)")
    ap.add_argument("--http-port", type=int, default=8000)
    ap.add_argument("--services", default=",".join(SERVICES), help="comma-separated subset to start")
    ap.add_argument("--logs", type=Path, default=None, help="write each service's output to DIR/NAME.log")
    ap.add_argument("--profile", default=None, help="a deploy profile, e.g. paper-11hz (deploy/profiles/NAME.json5)")
    ap.add_argument(
        "--twin-bscan-hz",
        type=float,
        default=None,
        metavar="HZ",
        help="cap the twin OCT's B-scan rate (0: no cap); default: no cap with more than "
        f"{SMALL_MACHINE_CORES} cores, {SMALL_MACHINE_BSCAN_HZ:g} Hz on smaller machines, where "
        "rendering B-scans nobody can process would starve inference",
    )
    ap.add_argument(
        "--open",
        action="store_true",
        help="development only: no Zenoh access control and no operator token, so any process on this "
        "machine can command the robot",
    )
    return ap


def _announce(port: int, http_port: int, wanted: list[str], run: access.RunConfigs | None, token: str) -> None:
    ui = f"http://127.0.0.1:{http_port}/"
    if run is not None and "gateway" in wanted:
        ui += f"#token={token}"
    print(f"eyesurg: stack up on tcp/127.0.0.1:{port}; UI at {ui}  (Ctrl-C stops)", flush=True)
    if run is None:
        return
    print(
        "eyesurg: access control on: each service joins the bus as its own Zenoh identity, with credentials "
        f"made for this run in {run.directory} (removed at exit); commands in the UI need the token in the "
        "link above, a browser without it can only watch",
        flush=True,
    )
    print(f"eyesurg: to watch the bus: EYESURG_ZENOH__CONFIG_FILE={run.clients['observer']} eyesurg status", flush=True)


OPEN_WARNING = (
    "eyesurg: WARNING: --open: NO ACCESS CONTROL. Any process on this machine can join the bus on "
    "tcp/127.0.0.1:{port} and command the robot (goals, e-stop reset, start), and the UI takes commands "
    "without an operator token. For development only."
)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    port = args.port or free_port()
    wanted = [s.strip() for s in args.services.split(",") if s.strip()]
    bad = [s for s in wanted if s not in SERVICES]
    if bad:
        print(f"unknown service(s): {', '.join(bad)} (known: {', '.join(SERVICES)})", file=sys.stderr)
        return 2
    extra = {"EYESURG_HTTP_PORT": str(args.http_port)}
    if args.profile:
        prof = Path(__file__).resolve().parent.parent / "deploy" / "profiles" / f"{args.profile}.json5"
        if not prof.is_file():
            print(f"unknown profile {args.profile!r}: {prof} does not exist", file=sys.stderr)
            return 2
        extra["EYESURG_ZENOH__CONFIG_FILE"] = str(prof)
    cap = twin_bscan_cap(args.twin_bscan_hz, os.cpu_count() or 1)
    extra.update(twin_env(args.twin_bscan_hz))
    env = stack_env(port, extra)
    stopping = False

    def on_signal(_s: int, _f: object) -> None:
        nonlocal stopping
        stopping = True

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, on_signal)
    if args.open:
        print(OPEN_WARNING.format(port=port), file=sys.stderr, flush=True)
    py = sys.executable
    router = [py, "-m", "eyesurg.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"]
    directory = None if args.open else access.private_dir()
    procs: list[subprocess.Popen] = []
    try:
        run, token = None, ""
        if directory is not None:
            base = env.get("EYESURG_ZENOH__CONFIG_FILE")  # a profile: the base of every client config
            # Shared memory stays on, as in an open stack: on one machine it spares large messages (frames,
            # B-scans) the copies through the router, and its segments are readable by this user only (0600).
            endpoint = f"tcp/127.0.0.1:{port}"
            run = access.write_run_configs(directory, endpoint, Path(base) if base else None, shared_memory=True)
            token = env.get("EYESURG_OPERATOR_TOKEN") or secrets.token_urlsafe(24)
            router += ["--config", str(run.router)]
        procs.append(spawn(router, env, args.logs, "router"))
        time.sleep(0.5)
        for name in wanted:
            own = {} if run is None else identity_env(name, run, token)
            procs.append(
                spawn([py, "-m", "eyesurg.cli", name], {**env, **thread_env(name, wanted), **own}, args.logs, name)
            )
        _announce(port, args.http_port, wanted, run, token)
        if cap is not None:
            print(f"eyesurg: the twin OCT is capped at {cap:g} B-scans/s (--twin-bscan-hz 0 lifts the cap)", flush=True)
        while not stopping:
            for p, name in zip(procs, ["router", *wanted]):
                if p.poll() is not None:
                    print(f"eyesurg: {name} exited with {p.returncode}; stopping the stack", file=sys.stderr)
                    stopping = True
            time.sleep(0.2)
    finally:
        stop_all(procs)
        if directory is not None:
            shutil.rmtree(directory, ignore_errors=True)
    print("eyesurg: stopped", flush=True)
    return 0
