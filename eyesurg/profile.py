"""``eyesurg profile``: measure this machine's deployment profile from the live stack.

Starts the router and the robot, OCT, camera and inference services on loopback (each with the host's
thread plan), waits until the whole perception pipeline runs, listens for ``--seconds`` and reads the
messages' own header stamps.  With ``--trials N`` it listens instead during N live trials, each on a
fresh stack exactly as ``eyesurg trials --runtime live`` runs them (``spawn_trial_stack``): the stages
then share the cores with a robot that plans every cycle, as they do in a campaign, which an idle
stack does not show.  The stamps: one microscope-network call (``inference:microscope:start`` ->
``done``), one B-scan perception call (``inference:bscan:start`` -> ``done``), one hop (``done`` ->
the robot's receipt, ``robot:bscan:recv``), and the rates of camera frames, B-scans and robot
commands.  Writes ``deploy/profiles/NAME.latency.json`` with status "measured" and the machine (CPU
model, cores, the inference service's backend, thread plan), for ``eyesurg trials --profile NAME``.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np


def _stage(samples: list[float]) -> dict[str, float]:
    if not samples:
        raise RuntimeError("no samples of a stage: did the pipeline run?")
    a = np.asarray(samples, float)
    return {"median_s": round(float(np.median(a)), 5), "p90_s": round(float(np.quantile(a, 0.9)), 5)}


class _Listener:
    def __init__(self, session: Any) -> None:
        from shared import topics as tp
        from shared.bus import ZenohBus

        self.bus = ZenohBus(session, "profile", alive=False)
        self.lock = threading.Lock()
        self.micro: list[float] = []
        self.bscan: list[float] = []
        self.link: list[float] = []
        self.counts = {"frame": 0, "bscan": 0, "command": 0}
        self.recording = False
        self._seen_perc: set[int] = set()
        self.bus.subscribe(tp.CAMERA_FRAME, lambda _m: self._count("frame"))
        self.bus.subscribe(tp.BSCAN, lambda _m: self._count("bscan"))
        self.bus.subscribe(tp.TOOL_DETECTION, self._on_detection)
        self.bus.subscribe(tp.BSCAN_PERCEPTION, self._on_perception)
        self.bus.subscribe(tp.ROBOT_COMMAND, self._on_command)

    def _count(self, k: str) -> None:
        if self.recording:
            with self.lock:
                self.counts[k] += 1

    def _span(self, h: Any, a: str, b: str) -> float | None:
        ta, tb = h.stamp_time(a), h.stamp_time(b)
        return None if ta is None or tb is None or tb < ta else tb - ta

    def _on_detection(self, d: Any) -> None:
        s = self._span(d.header, "inference:microscope:start", "inference:microscope:done")
        if self.recording and s is not None:
            with self.lock:
                self.micro.append(s)

    def _on_perception(self, p: Any) -> None:
        s = self._span(p.header, "inference:bscan:start", "inference:bscan:done")
        if self.recording and s is not None:
            with self.lock:
                self.bscan.append(s)

    def _on_command(self, c: Any) -> None:
        self._count("command")
        seq = int(c.bscan_seq)
        s = self._span(c.header, "inference:bscan:done", "robot:bscan:recv")
        if self.recording and s is not None and seq >= 0 and seq not in self._seen_perc:
            with self.lock:
                self._seen_perc.add(seq)
                self.link.append(s)

    def wait_pipeline(self, timeout_s: float) -> bool:
        deadline = time.time() + timeout_s
        while time.time() < deadline:
            self.recording = True
            with self.lock:
                if self.micro and self.bscan:
                    return True
            time.sleep(0.5)
        return False

    def reset(self) -> None:
        with self.lock:
            self.micro.clear()
            self.bscan.clear()
            self.link.clear()
            self._seen_perc.clear()
            self.counts = dict.fromkeys(self.counts, 0)


def _inference_backend(session: Any) -> str:
    from shared.bus import collect_status

    st = collect_status(session, 2.5).get("inference")
    return str(st.info.get("backend", "")) if st is not None else ""


def _figures(lis: _Listener, dt: float, backend: str, names: tuple[str, ...]) -> dict[str, Any]:
    from eyesurg.hosts import thread_env

    with lis.lock:
        link = lis.link or [0.0]
        return {
            "camera_hz": round(lis.counts["frame"] / dt, 2),
            "bscan_hz": round(lis.counts["bscan"] / dt, 2),
            "control_hz": round(lis.counts["command"] / dt, 2),
            "microscope": _stage(lis.micro),
            "bscan": _stage(lis.bscan),
            "link": _stage(link),
            "backend": backend,
            "threads": {n: thread_env(n, names)["EYESURG_THREADS"] for n in names},
        }


def measure_trials(n: int, logs: Path | None, networks: str | None = None) -> dict[str, Any]:
    """The stages and rates over ``n`` live trials (the campaign's first ``n`` eyes and seeds), each listened
    to from its start to its end, pooled."""
    from eyesurg.launcher import stop_all
    from eyesurg.runtime.live import LiveRig, spawn_trial_stack
    from eyesurg.trials.harness import OperatorConfig, TrialProcedure
    from eyesurg.trials.report import trial_plan
    from shared.bus import open_session, zenoh_config

    pool: _Listener | None = None
    dt, backend = 0.0, ""
    for eye, seed in trial_plan(n, ["eye1", "eye2", "eye3"], 0):
        procs, connect = spawn_trial_stack(eye, seed, logs, networks)
        session = open_session(zenoh_config("peer", [connect]))
        try:
            lis = _Listener(session)
            rig = LiveRig(session, eye)
            try:
                lis.recording = True
                t0 = time.time()
                TrialProcedure(rig, seed, OperatorConfig()).run()
                dt += time.time() - t0
                lis.recording = False
                backend = backend or _inference_backend(session)
            finally:
                rig.close()
        finally:
            session.close()
            stop_all(procs)
        if pool is None:
            pool = lis
        else:
            with lis.lock:
                pool.micro += lis.micro
                pool.bscan += lis.bscan
                pool.link += lis.link
                for k, v in lis.counts.items():
                    pool.counts[k] += v
    assert pool is not None
    return _figures(pool, dt, backend, ("robot", "oct", "camera", "inference"))


def measure(seconds: float, logs: Path | None, networks: str | None = None) -> dict[str, Any]:
    from eyesurg.hosts import thread_env
    from eyesurg.launcher import free_port, spawn, stack_env, stop_all, twin_env
    from shared.bus import open_session, zenoh_config

    port = free_port()
    env = stack_env(port, {"EYESURG_LOG_LEVEL": "WARNING", "EYESURG_START_LATCHED": "false", **twin_env()})
    if networks is not None:
        env["EYESURG_NETWORKS"] = networks
    names = ("robot", "oct", "camera", "inference")
    procs = [
        spawn([sys.executable, "-m", "eyesurg.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"], env, logs, "router")
    ]
    time.sleep(0.5)
    procs += [spawn([sys.executable, "-m", "eyesurg.cli", n], {**env, **thread_env(n, names)}, logs, n) for n in names]
    session = open_session(zenoh_config("peer", [f"tcp/127.0.0.1:{port}"]))
    try:
        lis = _Listener(session)
        if not lis.wait_pipeline(300.0):
            raise RuntimeError("the perception pipeline did not start within 300 s")
        lis.reset()
        t0 = time.time()
        time.sleep(seconds)
        lis.recording = False
        dt = time.time() - t0
        return _figures(lis, dt, _inference_backend(session), names)
    finally:
        session.close()
        stop_all(procs)


def main(argv: list[str] | None = None) -> int:
    from eyesurg.runtime.latency import PROFILES_DIR, DeploymentProfile, save_profile
    from eyesurg.trials.campaign import provenance

    ap = argparse.ArgumentParser(prog="eyesurg profile", description=__doc__.split("\n\n")[0])
    ap.add_argument("--name", default="this-machine", help="profile name (deploy/profiles/NAME.latency.json)")
    ap.add_argument("--seconds", type=float, default=40.0, help="how long to listen once the pipeline runs")
    ap.add_argument("--out", type=Path, default=PROFILES_DIR, help="folder for the profile")
    ap.add_argument("--logs", type=Path, default=None, help="write each service's output to DIR/NAME.log")
    ap.add_argument(
        "--networks",
        choices=("paper", "student"),
        default=None,
        help="the inference service's networks (default: its own choice, `networks: auto`)",
    )
    ap.add_argument(
        "--trials",
        type=int,
        default=0,
        help="listen during this many live trials (fresh stack each, as a live campaign) instead of an idle stack",
    )
    args = ap.parse_args(argv)
    if not 5 <= args.seconds <= 3600:
        ap.error("--seconds must be in [5, 3600]")
    if not 0 <= args.trials <= 30:
        ap.error("--trials must be in [0, 30]")
    if args.trials:
        m = measure_trials(args.trials, args.logs, args.networks)
    else:
        m = measure(args.seconds, args.logs, args.networks)
    prov = provenance()
    source = {
        "cpu": prov["cpu"],
        "cores": os.cpu_count(),
        "inference_backend": m.pop("backend"),
        "threads": m.pop("threads"),
        "networks": args.networks or "auto",
        "load": f"{args.trials} live trials" if args.trials else "idle stack",
        "commit": prov["commit"],
        "measured": time.strftime("%Y-%m-%d"),
        "command": "eyesurg profile " + " ".join(sys.argv[2:] if argv is None else argv),
    }
    d = {
        "version": 1,
        "name": args.name,
        "status": "measured",
        "source": source,
        "description": f"The live stack on one {source['cpu']} machine with {source['cores']} cores: every service "
        "and the twin sharing its cores"
        + (f", measured during {args.trials} live trials." if args.trials else ", measured idle."),
        **m,
    }
    profile = DeploymentProfile.from_dict(d)
    path = save_profile(profile, args.out)
    print(
        f"profile {profile.name}: camera {profile.camera_hz} Hz, B-scans {profile.bscan_hz} Hz, control "
        f"{profile.control_hz} Hz; microscope {profile.microscope.median_s * 1e3:.0f} ms, B-scan "
        f"{profile.bscan.median_s * 1e3:.0f} ms, hop {profile.link.median_s * 1e3:.1f} ms (median) -> {path}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
