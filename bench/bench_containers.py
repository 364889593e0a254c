"""Containers against bare processes: the same live trial on the compose deployment and on ``eyesurg``'s processes.

Same machine, same run, alternating: the bare stack is ``bench_closed_loop``'s (router and services as
processes on loopback, the launcher's niceness and real-time robot); the containers are
``docker compose up`` of ``docker-compose.yml`` with the development overlay ``deploy/compose.open.yml``
(no access control, so this process can drive the trial over the router's published port), the
images built by ``make images``.  Both run the students (``networks: student``) on the twin and one
autonomous trial (eye1, operator seed 0) each, measured from the messages' own header stamps by
``bench_closed_loop.measure``: B-scans processed and used by control per second, B-scan acquisition to
the robot command that used it, camera capture to the scan update.  Reported with the ratios
containers / bare of the medians.  Needs Docker and the image (``make deploy-tools images``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.bench_closed_loop import measure, run  # noqa: E402
from bench.common import RESULTS, emit  # noqa: E402
from eyesurg.compose import ComposeProject, image_missing  # noqa: E402
from eyesurg.launcher import free_port  # noqa: E402
from shared.bus import open_session, zenoh_config  # noqa: E402

NETWORKS = "student"
SERVICES = ("router", "robot", "oct", "camera", "inference", "gateway")


OVERLAYS: list[str] = ["deploy/compose.open.yml"]  # and --overlay's


def in_containers(healthy_s: float = 900.0) -> dict:
    port = free_port()
    project = ComposeProject(
        "eyesurg-bench",
        OVERLAYS,
        ZENOH_PUBLISH=str(port),
        EYESURG_HTTP_PUBLISH=str(free_port()),
        EYESURG_NETWORKS=NETWORKS,
    )
    project.down()
    try:
        project.up()
        took = project.wait_healthy(SERVICES, healthy_s)
        session = open_session(zenoh_config("client", [f"tcp/127.0.0.1:{port}"]))
        try:
            return {"runtime": "containers", "healthy_after_up_s": took, **measure(session)}
        finally:
            session.close()
    finally:
        project.down()


def bare() -> dict:
    return {"runtime": "bare processes", **run(None, 0.0, inference_env={"EYESURG_NETWORKS": NETWORKS})}


def _median(cases: list[dict], key: str, sub: str | None = None) -> float | None:
    vals = [c[key][sub] if sub else c[key] for c in cases if (c[key].get(sub) if sub else c[key]) is not None]
    return float(statistics.median(vals)) if vals else None


def summary(b: list[dict], c: list[dict]) -> dict:
    rows = {}
    for name, key, sub in (
        ("bscans_used_by_control_hz", "bscans_used_by_control_hz", None),
        ("bscans_processed_hz", "chain_hz", "processed_hz"),
        ("microscope_net_hz", "chain_hz", "microscope_net_hz"),
        ("bscan_to_robot_command_p50_ms", "bscan_to_robot_command_ms", "p50"),
        ("bscan_to_robot_command_p99_ms", "bscan_to_robot_command_ms", "p99"),
        ("camera_to_scan_update_p50_ms", "camera_to_scan_update_ms", "p50"),
    ):
        vb, vc = _median(b, key, sub), _median(c, key, sub)
        rows[name] = {"bare": vb, "containers": vc, "ratio": (vc / vb) if vb and vc is not None else None}
    return rows


def markdown(result: dict) -> str:
    m = result["machine"]
    lines = [
        "# Containers against bare processes",
        "",
        f"`python bench/bench_containers.py --repeats {result['repeats']}"
        + "".join(f" --overlay {o}" for o in result["overlays"][1:])
        + f"` on {m['cpu']} ({m['cores']} cores), containers with {', '.join(result['overlays'])}; "
        f"students on the twin, one trial per case, cases alternating; medians over the cases; ratio = containers / bare.",
        "",
        "| figure | bare | containers | ratio |",
        "|---|---|---|---|",
    ]
    for name, r in result["summary"].items():
        f = [("-" if v is None else f"{v:.2f}") for v in (r["bare"], r["containers"], r["ratio"])]
        lines.append(f"| {name} | {f[0]} | {f[1]} | {f[2]} |")
    lines += ["", "| case | trial | robot scheduling | inference path |", "|---|---|---|---|"]
    for c in result["bare"] + result["containers"]:
        t = c["trial"]
        ok = "ok" if t["success"] else f"failed: {t['failure']}"
        lines.append(
            f"| {c['runtime']} | {ok} ({t['wall_s']:.0f} s) | {c['robot_scheduling']} | {c['inference']['path']} |"
        )
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=1, help="cases of each kind, alternating")
    ap.add_argument(
        "--overlay",
        action="append",
        default=[],
        help="another compose file for the containers, e.g. deploy/compose.realtime.yml",
    )
    args = ap.parse_args()
    why = image_missing()
    if why is not None:  # bench/run.py runs every benchmark: on a machine without Docker this one has nothing to do
        print(f"bench_containers: skipped: {why}")
        return 0
    OVERLAYS.extend(args.overlay)
    b: list[dict] = []
    c: list[dict] = []
    for _ in range(args.repeats):
        b.append(bare())
        c.append(in_containers())
    result = emit(
        "containers",
        {"repeats": args.repeats, "overlays": OVERLAYS, "summary": summary(b, c), "bare": b, "containers": c},
    )
    (RESULTS / "containers.md").write_text(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
