"""The ``eyesurg`` command: one entry point for running, inspecting and evaluating the system.

Subcommands are imported lazily so ``eyesurg status`` does not pay for torch.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time

COMMANDS: dict[str, tuple[str, str]] = {
    "up": ("eyesurg.launcher:main", "run the whole stack on the twin (what `make run` does)"),
    "router": ("eyesurg.cli:router_main", "a Zenoh router on this machine (stand-in for zenohd)"),
    "status": ("eyesurg.cli:status_main", "which services are alive, and the rate of each topic"),
    "health": ("eyesurg.health:main", "exit 0 if the named service is alive and doing its job (healthcheck)"),
    "robot": ("services.robot.service:main", "the robot control service"),
    "oct": ("services.oct.service:main", "the OCT acquisition service (tool-tracking B-scans, volumes)"),
    "camera": ("services.camera.service:main", "the microscope camera service"),
    "inference": ("services.inference.service:main", "the CNN inference service"),
    "gateway": ("services.gateway.app:main", "the operator UI and latency monitor"),
    "dataset": ("shared.twin.dataset:main_dataset", "render labelled training/test sets from the twin"),
    "gallery": ("shared.twin.gallery:main_gallery", "write representative twin images as PNGs"),
    "train": ("services.inference.train:main_train", "train one network (microscope, bscan, layers)"),
    "gate": ("services.inference.gate:main_gate", "compare a student network with its teacher; record the verdict"),
    "calibrate": ("services.oct.calibrate:main", "calibrate the galvo scanner (`eyesurg calibrate galvo`)"),
    "trials": ("eyesurg.trials.campaign:main", "run the paper's trial campaign on the twin"),
    "agreement": ("eyesurg.trials.agreement:main", "do two campaigns on the same seeds agree (lockstep vs live)"),
    "record": ("shared.recording:record_main", "record all topics to an MCAP file"),
    "replay": ("shared.recording:replay_main", "play an MCAP recording back onto the bus"),
    "profile": ("eyesurg.profile:main", "measure this machine's deployment profile from the live stack"),
    "soak": ("eyesurg.trials.soak:main", "repeated live trials, with memory/backlog/rate figures"),
}


def _resolve(spec: str):
    mod, fn = spec.split(":")
    return getattr(importlib.import_module(mod), fn)


def router_main(argv: list[str] | None = None) -> int:
    import threading

    from shared.bus import open_session, zenoh_config
    from shared.signals import stop_on_signals

    ap = argparse.ArgumentParser(prog="eyesurg router")
    ap.add_argument("--listen", action="append", default=None, help="endpoint, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--config", default=None, help="a zenoh JSON5 config (deploy/zenoh/router.json5)")
    args = ap.parse_args(argv)
    session = open_session(
        zenoh_config("router", listen=args.listen or ["tcp/127.0.0.1:7447"], config_file=args.config)
    )
    stop = threading.Event()
    stop_on_signals(stop)
    print(f"eyesurg router listening on {', '.join(args.listen or ['tcp/127.0.0.1:7447'])}", flush=True)
    stop.wait()
    session.close()
    return 0


def status_main(argv: list[str] | None = None) -> int:
    from shared.bus import alive_services, collect_status, open_session, zenoh_config
    from shared.settings import ServiceSettings, SettingsError, load_settings

    ap = argparse.ArgumentParser(prog="eyesurg status")
    ap.add_argument("--connect", action="append", default=None, help="router endpoint (default from settings)")
    ap.add_argument("--seconds", type=float, default=2.5, help="how long to listen for rates")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        s = load_settings(ServiceSettings)
    except SettingsError as exc:
        print(exc, file=sys.stderr)
        return 2
    connect = args.connect or s.zenoh.connect
    # zenoh.config_file carries an identity for an access-controlled router (deploy/zenoh/acl/observer.json5).
    session = open_session(zenoh_config("client", connect, config_file=s.zenoh.config_file))
    try:
        time.sleep(0.3)
        alive = alive_services(session, s.prefix, s.rig)
        statuses = collect_status(session, args.seconds, s.prefix, s.rig)
    finally:
        session.close()
    if args.json:
        print(
            json.dumps(
                {
                    "alive": alive,
                    "status": {
                        k: {
                            "pub_hz": v.pub_hz,
                            "sub_hz": v.sub_hz,
                            "decode_errors": v.decode_errors,
                            "drops": v.drops,
                            "info": v.info,
                        }
                        for k, v in statuses.items()
                    },
                },
                indent=2,
            )
        )
        return 0
    from eyesurg.launcher import SERVICES

    for name in SERVICES:
        print(f"{name:10s} {'alive' if name in alive else 'DEAD'}")
        st = statuses.get(name)
        if st:
            for topic, hz in sorted(st.pub_hz.items()):
                print(f"    pub {topic:28s} {hz:8.1f} Hz")
            for topic, hz in sorted(st.sub_hz.items()):
                print(f"    sub {topic:28s} {hz:8.1f} Hz")
            if st.decode_errors:
                print(f"    decode errors: {st.decode_errors}")
    others = [a for a in alive if a not in SERVICES]
    for name in others:
        print(f"{name:10s} alive")
    return 0 if all(n in alive for n in SERVICES) else 1


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: eyesurg COMMAND [options]\n\ncommands:")
        for name, (_, help_) in COMMANDS.items():
            print(f"  {name:10s} {help_}")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"eyesurg: unknown command {name!r}; try `eyesurg --help`", file=sys.stderr)
        return 2
    from shared.threads import configure

    try:
        _host_thread_plan(name)
    except ValueError as exc:
        print(f"eyesurg: {exc}", file=sys.stderr)
        return 2
    configure()  # before any subcommand loads torch
    return int(_resolve(COMMANDS[name][0])(rest) or 0)


def _host_thread_plan(name: str) -> None:
    """A service started on its own (a container) whose environment names the services sharing its machine
    (``EYESURG_HOST_SERVICES``, comma-separated) gets its share of the cores from the host plan
    (``eyesurg.hosts.thread_env``), as ``eyesurg up`` gives each process; variables already set win."""
    import os

    from eyesurg.hosts import SERVICES, thread_env

    raw = os.environ.get("EYESURG_HOST_SERVICES", "")
    if name not in SERVICES or not raw.strip():
        return
    together = [s.strip() for s in raw.split(",") if s.strip()]
    unknown = sorted(set(together) - set(SERVICES))
    if unknown or name not in together:
        raise ValueError(f"EYESURG_HOST_SERVICES={raw!r} must list {name!r} and only services of {list(SERVICES)}")
    for var, value in thread_env(name, together).items():
        os.environ.setdefault(var, value)


if __name__ == "__main__":
    sys.exit(main())
