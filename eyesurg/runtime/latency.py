"""Deployment profiles and the lockstep runtime's latency model: what a host set-up costs in time.

A ``DeploymentProfile`` holds the rates and compute-time distributions of one deployment: the
camera's and the OCT's rates, the control rate, one microscope-network call, one B-scan perception
call (keypoint and layer networks) and one bus hop between hosts.  Profiles are versioned JSON files
in ``deploy/profiles/`` (``<name>.latency.json``), each saying whether its numbers were measured on a
named machine, reported by the paper, or projected.

With a profile the lockstep runtime runs each perception stage as the live service does: a
``LatencyStage`` takes the latest input only when it is free, draws its compute time (log-normal
from the profile's median and 90th percentile, deterministic by seed), is busy for that long, and
its result reaches the bus after the compute time plus one hop (``DeferredPublisher``).  Without a
profile only the configured rates stand in for compute latency.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shared.scheduler import Scheduler

PROFILES_DIR = Path(__file__).resolve().parents[2] / "deploy" / "profiles"
PROFILE_SUFFIX = ".latency.json"
PROFILE_VERSION = 1
_Z90 = 1.2815515655446004  # the standard normal's 90th percentile


@dataclass(frozen=True)
class StageTime:
    """A stage's duration (s): log-normal with this median and 90th percentile (equal: constant)."""

    median_s: float
    p90_s: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.median_s) and math.isfinite(self.p90_s) and 0 <= self.median_s <= self.p90_s):
            raise ValueError(f"a stage time needs 0 <= median <= p90, finite; got {self.median_s}, {self.p90_s}")

    def draw(self, rng: np.random.Generator) -> float:
        if self.median_s <= 0 or self.p90_s <= self.median_s:
            return self.median_s
        sigma = math.log(self.p90_s / self.median_s) / _Z90
        return float(self.median_s * math.exp(sigma * rng.standard_normal()))


@dataclass(frozen=True)
class DeploymentProfile:
    name: str
    status: str  # "measured" (on the machine in ``source``), "reported" (by the paper) or "projected"
    description: str
    camera_hz: float
    bscan_hz: float  # B-scans reaching perception per second
    control_hz: float
    microscope: StageTime  # one microscope-network call, frame in -> detection out
    bscan: StageTime  # one B-scan perception call (keypoints and layers)
    link: StageTime  # one bus hop between two hosts
    source: dict[str, Any] = field(default_factory=dict)  # machine, inference path, threads, command, date
    version: int = PROFILE_VERSION

    def __post_init__(self) -> None:
        if self.status not in ("measured", "reported", "projected"):
            raise ValueError(
                f"profile {self.name}: status must be measured, reported or projected, not {self.status!r}"
            )
        for k in ("camera_hz", "bscan_hz", "control_hz"):
            v = getattr(self, k)
            if not (math.isfinite(v) and 0 < v <= 2000):
                raise ValueError(f"profile {self.name}: {k} must be in (0, 2000], not {v}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DeploymentProfile:
        if d.get("version") != PROFILE_VERSION:
            raise ValueError(f"profile version {d.get('version')!r} is not {PROFILE_VERSION}")

        def stage(k: str) -> StageTime:
            return StageTime(float(d[k]["median_s"]), float(d[k]["p90_s"]))

        return cls(
            name=str(d["name"]),
            status=str(d["status"]),
            description=str(d.get("description", "")),
            camera_hz=float(d["camera_hz"]),
            bscan_hz=float(d["bscan_hz"]),
            control_hz=float(d["control_hz"]),
            microscope=stage("microscope"),
            bscan=stage("bscan"),
            link=stage("link"),
            source=dict(d.get("source", {})),
        )


def list_profiles(directory: Path = PROFILES_DIR) -> list[str]:
    return sorted(p.name[: -len(PROFILE_SUFFIX)] for p in directory.glob(f"*{PROFILE_SUFFIX}"))


def load_profile(name_or_path: str, directory: Path = PROFILES_DIR) -> DeploymentProfile:
    """A profile by name (``deploy/profiles/NAME.latency.json``) or by path."""
    path = Path(name_or_path)
    if not path.is_file():
        path = directory / f"{name_or_path}{PROFILE_SUFFIX}"
    if not path.is_file():
        raise FileNotFoundError(
            f"no deployment profile {name_or_path!r} (known: {', '.join(list_profiles(directory))})"
        )
    return DeploymentProfile.from_dict(json.loads(path.read_text()))


def save_profile(profile: DeploymentProfile, directory: Path = PROFILES_DIR) -> Path:
    path = directory / f"{profile.name}{PROFILE_SUFFIX}"
    path.write_text(json.dumps(profile.to_dict(), indent=1) + "\n")
    return path


class LatencyStage:
    """One perception stage on a simulated clock: latest input when free, busy for its compute time,
    result on the bus after compute plus one hop."""

    def __init__(
        self,
        name: str,
        sched: Scheduler,
        rng: np.random.Generator,
        compute: StageTime,
        link: StageTime,
        process: Callable[[], bool],
        poll_s: float = 0.002,
    ) -> None:
        self.name = name
        self.sched = sched
        self.rng = rng
        self.compute = compute
        self.link = link
        self.process = process
        self.busy_until = -math.inf
        self.delay_s = 0.0  # of the result being produced now
        self.calls = 0
        sched.every(name, poll_s, self._tick)

    def _tick(self, t: float) -> None:
        if t < self.busy_until:
            return
        c = self.compute.draw(self.rng)
        self.delay_s = c + self.link.draw(self.rng)
        if self.process():
            self.calls += 1
            self.busy_until = t + c


class DeferredPublisher:
    """A publisher whose messages reach the bus ``stage.delay_s`` after they were put."""

    def __init__(self, inner: Any, stage: LatencyStage) -> None:
        self.inner = inner
        self.stage = stage

    def put(self, msg: Any) -> None:
        sched = self.stage.sched
        sched.at(sched.clock.now() + self.stage.delay_s, lambda _t: self.inner.put(msg), name=f"{self.stage.name}:out")

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)
