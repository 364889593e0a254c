"""The live runtime's trial rig: the operator script against the real services over Zenoh.

``LiveRig`` is a ``TrialRig`` backed by a ``ZenohBus`` (service name "trials"): it clicks goals by
querying the robot, sends operator commands, and scores with the twin's ground truth received on
the sim-only truth key (``SIM_TRUTH``, published by the simulated robot driver's service).  Time is
the wall clock, as in the services.
"""

from __future__ import annotations

import argparse
import bisect
import math
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from eyesurg.trials.harness import OperatorConfig, TrialProcedure, TrialRig
from eyesurg.trials.report import TrialResult, trial_plan, write_records
from shared import messages as m
from shared import topics as tp
from shared.bus import ZenohBus, open_session, zenoh_config
from shared.recording import recording

TRUTH_HISTORY = 1000  # truths kept for truth_at: 20 s at the 50 Hz control rate


class LiveRig:
    def __init__(self, session: Any, eye: str, prefix: str = tp.DEFAULT_PREFIX, rig_id: str = tp.DEFAULT_RIG) -> None:
        from shared.twin.rig import Rig
        from shared.twin.tool import ToolTruth

        self._ToolTruth = ToolTruth
        self.rig = Rig(eye=eye)
        self.bus = ZenohBus(session, "trials", rig=rig_id, prefix=prefix, alive=False)
        self._lock = threading.Lock()
        self._samples: list[tuple[float, str, m.RobotState]] = []
        self._volumes: list[tuple[float, m.CScan]] = []
        self._last: dict[str, Any] = {}
        self._task = self.bus.subscribe(tp.TASK_STATE, lambda x: self._set("task", x))
        self.bus.subscribe(tp.ROBOT_STATE, self._on_state)
        self.bus.subscribe(tp.TOOL_DETECTION, lambda x: self._set("det", x))
        self.bus.subscribe(tp.BSCAN_PERCEPTION, lambda x: self._set("perc", x))
        self.bus.subscribe(tp.BSCAN, lambda x: self._set("geo", x.geometry))
        self.bus.subscribe(tp.CSCAN, lambda v: self._volumes.append((time.time(), v)))
        self._truths: deque[tuple[float, Any]] = deque(maxlen=TRUTH_HISTORY)  # (truth time, message)
        self.bus.subscribe(tp.SIM_TRUTH, self._on_truth)
        self._op = self.bus.publisher(tp.OPERATOR)
        self._op.wait_for_subscribers(10.0)

    def _set(self, k: str, v: Any) -> None:
        with self._lock:
            self._last[k] = v

    def _get(self, k: str) -> Any:
        with self._lock:
            return self._last.get(k)

    def _on_truth(self, x: Any) -> None:
        with self._lock:
            self._last["truth"] = x
            raw = x.payload.get("time") if isinstance(x.payload, dict) else None
            t = float(raw) if isinstance(raw, (int, float)) and not isinstance(raw, bool) else math.nan
            if math.isfinite(t) and (not self._truths or t > self._truths[-1][0]):  # time order, for truth_at
                self._truths.append((t, x))

    def _on_state(self, s: m.RobotState) -> None:
        t = self._get("task")
        with self._lock:
            self._samples.append((time.time(), t.state if t is not None else "", s))

    def reset_samples(self) -> None:
        with self._lock:
            self._samples = []

    def now(self) -> float:
        return time.time()

    def advance(self, dt: float) -> None:
        time.sleep(dt)

    def task(self) -> m.TaskState | None:
        return self._get("task")

    def robot_state(self) -> m.RobotState | None:
        with self._lock:
            return self._samples[-1][2] if self._samples else None

    def detection(self) -> m.ToolDetection | None:
        return self._get("det")

    def perception(self) -> m.BScanPerception | None:
        return self._get("perc")

    def last_bscan_geometry(self) -> m.ScanGeometry | None:
        return self._get("geo")

    def truth(self) -> Any:
        msg = self._get("truth")
        return None if msg is None else self._ToolTruth.from_dict(msg.payload)

    def truth_at(self, t: float) -> Any:
        """The twin's truth nearest in time to ``t`` among those received (the robot publishes one every
        control cycle), or None."""
        with self._lock:
            if not self._truths:
                return None
            times = [a for a, _ in self._truths]
            i = bisect.bisect_left(times, t)
            near = min((j for j in (i - 1, i) if 0 <= j < len(times)), key=lambda j: abs(times[j] - t))
            msg = self._truths[near][1]
        return self._ToolTruth.from_dict(msg.payload)

    def goal(self, view: str, px: np.ndarray) -> m.GoalReply:
        r = self.bus.query(tp.GOAL, m.Goal(view=view, px=np.asarray(px, float)), m.GoalReply, timeout=3.0)
        return r or m.GoalReply(accepted=False, message="robot service not reachable")

    def command(self, action: str) -> None:
        self._op.put(m.OperatorCommand(action=action))

    def volume(self, after: float) -> m.CScan | None:
        with self._lock:
            for t, v in reversed(self._volumes):
                if t >= after:
                    return v
        return None

    def samples(self) -> list[tuple[float, str, m.RobotState]]:
        with self._lock:
            return list(self._samples)

    def close(self) -> None:
        self.bus.close()


def ready_for_next_trial(rig: TrialRig, timeout_s: float = 60.0) -> None:
    """As an operator between trials on one stack: abort what is left of the last one, retract the needle
    if it is still in, then start a new trial.  Each command is sent once the robot's published task state
    shows the last one taken (the state reaches the rig a task-state period late), and again if it was not.
    """

    def state() -> str:
        t = rig.task()
        return t.state if t is not None else ""

    deadline = rig.now() + timeout_s
    sent: dict[str, float] = {}  # command -> when it was last sent

    def send(action: str, retry_s: float = 1.0) -> None:
        if rig.now() - sent.get(action, -math.inf) >= retry_s:
            rig.command(action)
            sent[action] = rig.now()

    while rig.now() < deadline:
        s = state()
        if s in ("wait_entry", "wait_microscope_goal"):
            return
        if s == "done":
            send("new_trial")
        elif s == "aborted":
            # Retract first; a retract refused (nothing is in) leaves the state aborted, and the new trial
            # is taken from here.
            since = rig.now() - sent.get("retract", -math.inf)
            if since >= 4.0:
                send("retract", retry_s=4.0)
            elif since >= 1.5:
                send("new_trial", retry_s=4.0)
        elif s != "retract":  # mid-trial, paused (a retract that paused too), estopped: abort it
            send("abort")
        rig.advance(0.2)


def bscan_limit_profile(hz: float, out: Path) -> Path:
    """A Zenoh config limiting B-scans to ``hz`` on ingress (deploy/profiles/paper-11hz.json5 is the 11 Hz one)."""
    import json

    path = out / f"bscan-{hz:g}hz.json5"
    path.write_text(
        json.dumps(
            {
                "scouting": {"multicast": {"enabled": False}},
                "downsampling": [
                    {
                        "id": "bscan-limit",
                        "flows": ["ingress"],
                        "messages": ["put"],
                        "rules": [{"key_expr": "*/*/oct/bscan", "freq": float(hz)}],
                    }
                ],
            },
            indent=1,
        )
    )
    return path


def spawn_trial_stack(
    eye: str, seed: int, logs: Path | None, networks: str | None = None, zenoh_config_file: Path | None = None
) -> tuple[list, str]:
    """A private stack for one trial (router, robot, OCT, camera, inference under ``eyesurg up``), its twin seeded
    with the trial's eye and seed: its processes and the endpoint to connect to."""
    import sys

    from eyesurg.launcher import free_port, spawn, stack_env

    port = free_port()
    env = stack_env(port, {"EYESURG_EYE": eye, "EYESURG_SEED": str(seed), "EYESURG_LOG_LEVEL": "WARNING"})
    if networks:
        env["EYESURG_NETWORKS"] = networks
    if zenoh_config_file is not None:
        # Zenoh downsampling on the sessions' ingress, as in the paper-11hz deploy profile.
        env["EYESURG_ZENOH__CONFIG_FILE"] = str(zenoh_config_file)
    proc = spawn(
        [
            sys.executable,
            "-m",
            "eyesurg.cli",
            "up",
            "--port",
            str(port),
            "--services",
            "robot,oct,camera,inference",
            "--http-port",
            "0",
            "--open",  # a private stack: the rig clicks goals and commands as the operator would
        ],
        env,
        logs,
        f"stack-{eye}-{seed}",
    )
    time.sleep(2.0)
    return [proc], f"tcp/127.0.0.1:{port}"


def run_live_campaign(
    args: argparse.Namespace, eyes: list[str], out: Path, held: list[TrialResult] | None = None
) -> list[TrialResult]:
    """Trials against running services.  Without ``--connect`` each trial gets a fresh stack whose twin is
    seeded with the trial's seed, so trial i starts where lockstep trial i starts; against an external
    stack (``--connect``) the trials follow one another, each from where the last one left the needle.
    Trials ``held`` (a resumed folder's) are not run again."""
    from tqdm import tqdm

    from eyesurg.launcher import stop_all
    from eyesurg.trials.resume import in_plan_order

    plan = trial_plan(args.n, eyes, args.seed)
    ids = [f"live-{eye}-{seed}" for eye, seed in plan]
    results: list[TrialResult] = [r for r in held or [] if r.trial_id in ids]
    have = {r.trial_id for r in results}
    bar = tqdm(total=len(plan), initial=len(results), desc="live trials", unit="trial")
    ran = 0
    for (eye, seed), tid in zip(plan, ids, strict=True):
        if tid in have:
            continue
        i, ran = ran, ran + 1
        procs: list = []
        connect = args.connect
        if connect is None:
            bscan_cfg = bscan_limit_profile(args.bscan_hz, out) if args.bscan_hz else None
            procs, connect = spawn_trial_stack(eye, seed, out / "logs", getattr(args, "networks", None), bscan_cfg)
        session = open_session(zenoh_config("peer", [connect]))
        rig = LiveRig(session, eye)
        try:
            if args.connect is not None and (i > 0 or len(results) > 0):
                ready_for_next_trial(rig)
            rig.reset_samples()
            t0 = time.perf_counter()
            with recording(session, out / f"trial-{eye}-{seed}.mcap" if args.record else None):
                outc = TrialProcedure(rig, seed, OperatorConfig()).run()
            results.append(
                TrialResult(
                    tid,
                    eye,
                    "autonomous",
                    seed,
                    outc.success,
                    outc.failure,
                    outc.interventions,
                    outc.metrics,
                    outc.goals,
                    outc.trajectory,
                    time.perf_counter() - t0,
                    outc.notes,
                    timeline=outc.timeline,
                )
            )
            write_records(in_plan_order(results, ids), out)  # after every trial: a campaign cut short can resume
            bar.update(1)
            bar.set_postfix(ok=sum(r.success for r in results), last="ok" if outc.success else outc.failure[:30])
        finally:
            rig.close()
            session.close()
            stop_all(procs)
    bar.close()
    return in_plan_order(results, ids)
