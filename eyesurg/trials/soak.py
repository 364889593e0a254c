"""``eyesurg soak``: repeated live trials against the real services, watching for slow failure.

Starts the stack (router + robot, oct, camera, inference, gateway) on loopback, runs trials back to
back for ``--minutes`` on the one stack (eye1, operator seeds ``--seed`` + i; each trial starts where
the last one's retraction left the needle; ``--record`` writes each to ``OUT/trial-N.mcap`` without the
images), and samples every service once a second: resident memory (from /proc), the rates and
subscriber drops it reports in its ServiceStatus, and its liveliness.  At the end it writes the
figures to ``OUT/soak.json`` (every sample to ``OUT/samples.jsonl``) and checks them against stated
bounds: memory growth per service after warm-up, no subscriber backlog (latest-only slots cannot
grow; FIFO command queues must stay empty), and no drop of the achieved rates between the first and
the last part of the run.  On a machine where the networks use all the cores, what a service
achieves depends on what the procedure is doing (navigation loads the B-scan networks, a paused
stack does not), so a rate is compared between samples taken in the same workflow state, each at
least one rate window after the state changed.  Exit code 1 if a bound is broken.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shared import messages as m
from shared import topics as tp


@dataclass
class Bounds:
    memory_growth_mb: float = 64.0  # per service, from the end of warm-up to the end
    rate_drop_fraction: float = 0.25  # achieved rate in the last window vs the first
    # Services count their rates over a sliding window (shared.bus.RateMeter, 2 s): a drop of fewer than
    # this many messages per window is within what the count can resolve, at any bound.
    rate_window_s: float = 2.0
    rate_resolution_msgs: float = 2.0
    rate_min_samples: int = 5  # per window and workflow state, for a rate to be compared at all
    rate_drop_p: float = 0.01  # the last window lower than the first beyond their spread (sustained_drop)
    warmup_s: float = 60.0


@dataclass
class Sampler:
    session: Any
    pids: dict[str, int]
    samples: list[dict[str, Any]] = field(default_factory=list)
    _status: dict[str, m.ServiceStatus] = field(default_factory=dict)
    _task_state: str = ""

    def start(self) -> None:
        def on(sample: Any) -> None:
            try:
                st = m.decode(sample.payload.to_bytes(), m.ServiceStatus)
            except m.DecodeError:
                return
            self._status[st.service] = st

        def on_task(sample: Any) -> None:
            try:
                self._task_state = m.decode(sample.payload.to_bytes(), m.TaskState).state
            except m.DecodeError:
                return

        self._sub = self.session.declare_subscriber(tp.status_pattern(), on)
        self._task_sub = self.session.declare_subscriber(tp.TASK_STATE.key(), on_task)

    def sample(self, t: float) -> None:
        row: dict[str, Any] = {"t": t, "state": self._task_state}
        for name, pid in self.pids.items():
            row[f"{name}.rss_mb"] = rss_mb(pid)
            st = self._status.get(name)
            if st is not None:
                for k, v in st.pub_hz.items():
                    row[f"{name}.pub.{k}"] = v
                row[f"{name}.drops"] = sum(st.drops.values())
                row[f"{name}.queue_drops"] = sum(n for topic, n in st.drops.items() if _is_queue(topic))
        self.samples.append(row)

    def stop(self) -> None:
        self._sub.undeclare()
        self._task_sub.undeclare()


def _is_queue(topic_id: str) -> bool:
    """Is ``topic_id`` received through a FIFO queue (commands), whose drops lose messages?  Latest-only
    subscriptions (frames, B-scans, detections, states) overwrite what was not read yet by design."""
    from shared.bus import QOS

    topic = tp.BY_ID.get(topic_id)
    return topic is not None and not QOS[topic.qos].latest_only


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def evaluate(samples: list[dict[str, Any]], bounds: Bounds) -> tuple[dict[str, Any], list[str]]:
    """Figures and broken bounds from the samples (pure, for tests)."""
    if not samples:
        return {}, ["no samples"]
    t0 = samples[0]["t"]
    warm = [s for s in samples if s["t"] - t0 >= bounds.warmup_s] or samples
    keys = sorted({k for s in samples for k in s if k not in ("t", "state")})
    figures: dict[str, Any] = {"duration_s": samples[-1]["t"] - t0, "samples": len(samples)}
    broken: list[str] = []
    window = max(1, len(warm) // 5)
    by_state = settled_by_state(warm, bounds.rate_window_s)
    for k in keys:
        first = [s[k] for s in warm[:window] if k in s and np.isfinite(s[k])]
        last = [s[k] for s in warm[-window:] if k in s and np.isfinite(s[k])]
        if not first or not last:
            continue
        a, b = float(np.median(first)), float(np.median(last))
        figures[k] = {"first": round(a, 2), "last": round(b, 2)}
        if k.endswith(".rss_mb") and b - a > bounds.memory_growth_mb:
            broken.append(f"{k}: grew {b - a:.1f} MB (bound {bounds.memory_growth_mb} MB)")
        if ".pub." in k:
            drop = rate_drop(k, by_state, bounds)
            if drop is not None:
                figures[k]["compared_in"] = drop[0]
                if drop[1]:
                    broken.append(drop[1])
        if k.endswith(".queue_drops") and b > a:
            broken.append(f"{k}: a command queue dropped messages")
    return figures, broken


def settled_by_state(samples: list[dict[str, Any]], settle_s: float) -> dict[str, list[dict[str, Any]]]:
    """Samples grouped by workflow state, leaving out those within ``settle_s`` of a state change (the
    services' sliding-window rates still count the previous state's messages there)."""
    groups: dict[str, list[dict[str, Any]]] = {}
    changed_at = -np.inf
    prev: str | None = None
    for s in samples:
        state = str(s.get("state", ""))
        if state != prev:
            changed_at, prev = s["t"], state
        if s["t"] - changed_at >= settle_s:
            groups.setdefault(state, []).append(s)
    return groups


def rate_drop(k: str, by_state: dict[str, list[dict[str, Any]]], bounds: Bounds) -> tuple[str, str] | None:
    """(the state compared in, the broken bound or "") for the state with the most samples that has a
    first and a last window of ``rate_min_samples`` each; None when no state has."""
    for state, rows in sorted(by_state.items(), key=lambda kv: -len(kv[1])):
        vals = [float(r[k]) for r in rows if k in r and np.isfinite(r[k])]
        if len(vals) < 2 * bounds.rate_min_samples:
            continue
        w = max(bounds.rate_min_samples, len(vals) // 5)
        first, last = vals[:w], vals[-w:]
        a, b = float(np.median(first)), float(np.median(last))
        resolvable = (a - b) * bounds.rate_window_s >= bounds.rate_resolution_msgs
        label = state or "any"
        if a > 1.0 and b < (1.0 - bounds.rate_drop_fraction) * a and resolvable and sustained_drop(first, last, bounds):
            return label, f"{k}: rate fell from {a:.1f} to {b:.1f} Hz (state {label})"
        return label, ""
    return None


def sustained_drop(first: list[float], last: list[float], bounds: Bounds) -> bool:
    """Are the last window's rates lower than the first's beyond the spread within each (one-sided
    Mann-Whitney U at ``rate_drop_p``)?  On a machine whose cores the networks share, a service's rate
    swings by a third from one second to the next (camera frames 18-30 Hz within one navigation); two
    medians of five such samples differ by 25 % without anything slowing down."""
    from scipy import stats

    return bool(stats.mannwhitneyu(first, last, alternative="greater").pvalue < bounds.rate_drop_p)


def wait_until_perceiving(session: Any, timeout_s: float) -> bool:
    """Until the whole pipeline runs (a tool detection and a B-scan perception arrived): the warm-up is
    measured from then, not from liveliness, which a service declares before it has loaded its networks."""
    from shared.bus import ZenohBus

    bus = ZenohBus(session, "soak", alive=False)
    try:
        det, perc = bus.subscribe(tp.TOOL_DETECTION), bus.subscribe(tp.BSCAN_PERCEPTION)
        deadline = time.time() + timeout_s
        got_det = got_perc = False
        while time.time() < deadline and not (got_det and got_perc):
            got_det = got_det or det.recv(0.2) is not None
            got_perc = got_perc or perc.recv(0.2) is not None
        return got_det and got_perc
    finally:
        bus.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="eyesurg soak", description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--out", type=Path, default=Path("results") / "soak")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--networks",
        choices=("paper", "student"),
        default=None,
        help="the inference service's networks (default: its own choice, `networks: auto`)",
    )
    ap.add_argument(
        "--record",
        action="store_true",
        help="record each trial to OUT/trial-N.mcap, twin truth included, images left out (recording them loads a "
        "small machine enough to change the trials)",
    )
    args = ap.parse_args(argv)
    if args.minutes <= 0:
        ap.error("--minutes must be positive")
    from eyesurg.hosts import thread_env
    from eyesurg.launcher import free_port, spawn, stack_env, stop_all, twin_env
    from eyesurg.runtime.live import LiveRig, ready_for_next_trial
    from eyesurg.trials.harness import TrialProcedure
    from shared.bus import alive_services, open_session, zenoh_config
    from shared.recording import IMAGE_TOPICS, recording

    args.out.mkdir(parents=True, exist_ok=True)
    port = free_port()
    env = stack_env(port, {"EYESURG_LOG_LEVEL": "WARNING", "EYESURG_HTTP_PORT": str(free_port()), **twin_env()})
    if args.networks is not None:
        env["EYESURG_NETWORKS"] = args.networks
    router = spawn(
        [sys.executable, "-m", "eyesurg.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"],
        env,
        args.out / "logs",
        "router",
    )
    time.sleep(0.5)
    names = ("robot", "oct", "camera", "inference", "gateway")
    procs = {
        n: spawn([sys.executable, "-m", "eyesurg.cli", n], {**env, **thread_env(n, names)}, args.out / "logs", n)
        for n in names
    }
    session = open_session(zenoh_config("peer", [f"tcp/127.0.0.1:{port}"]))
    try:
        deadline = time.time() + 120
        while time.time() < deadline and set(alive_services(session)) < set(names):
            time.sleep(0.5)
        wait_until_perceiving(session, 300.0)
        sampler = Sampler(session, {n: p.pid for n, p in procs.items()})
        sampler.start()
        stop = threading.Event()
        t_start = time.time()

        def sample_loop() -> None:
            while not stop.wait(1.0):
                sampler.sample(time.time() - t_start)

        th = threading.Thread(target=sample_loop, daemon=True)
        th.start()
        rig = LiveRig(session, "eye1")
        results = []
        i = 0
        while time.time() - t_start < args.minutes * 60:
            if i > 0:
                ready_for_next_trial(rig)
            rig.reset_samples()
            with recording(session, args.out / f"trial-{i}.mcap" if args.record else None, IMAGE_TOPICS):
                out = TrialProcedure(rig, args.seed + i).run()
            results.append({"trial": i, "success": out.success, "failure": out.failure})
            print(f"soak trial {i}: {'ok' if out.success else out.failure}", flush=True)
            i += 1
        stop.set()
        th.join(3)
        sampler.stop()
        figures, broken = evaluate(sampler.samples, Bounds(warmup_s=min(60.0, args.minutes * 15)))
        report = {
            "minutes": args.minutes,
            "networks": args.networks or "auto",
            "successful": sum(1 for r in results if r["success"]),
            "trials": results,
            "figures": figures,
            "broken_bounds": broken,
        }
        (args.out / "soak.json").write_text(json.dumps(report, indent=1))
        with (args.out / "samples.jsonl").open("w") as f:
            f.writelines(json.dumps(row) + "\n" for row in sampler.samples)
        print(json.dumps(report, indent=1))
        return 1 if broken else 0
    finally:
        session.close()
        stop_all(list(procs.values()) + [router])


if __name__ == "__main__":
    sys.exit(main())
