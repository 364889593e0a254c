"""The lockstep runtime's latency model: deployment profiles, busy perception stages, deferred results."""

from __future__ import annotations

import json

import numpy as np
import pytest

from eyesurg.runtime.latency import (
    DeferredPublisher,
    DeploymentProfile,
    LatencyStage,
    StageTime,
    list_profiles,
    load_profile,
)
from shared.clock import SimClock
from shared.scheduler import Scheduler


def test_shipped_profiles_load_and_say_where_their_numbers_come_from():
    names = list_profiles()
    assert {"paper-rig", "gpu-workstation"} <= set(names)
    for name in names:
        p = load_profile(name)
        assert p.status in ("measured", "reported", "projected") and p.source and p.description
    paper = load_profile("paper-rig")
    assert paper.bscan_hz == 11.0 and paper.camera_hz == 30.0 and paper.microscope.median_s <= 0.025


def test_a_bad_profile_is_refused(tmp_path):
    good = load_profile("paper-rig").to_dict()
    with pytest.raises(ValueError):
        DeploymentProfile.from_dict({**good, "version": 99})
    with pytest.raises(ValueError):
        DeploymentProfile.from_dict({**good, "bscan_hz": -1})
    with pytest.raises(ValueError):
        DeploymentProfile.from_dict({**good, "link": {"median_s": 0.01, "p90_s": 0.001}})
    (tmp_path / "x.latency.json").write_text(json.dumps(good))
    assert load_profile(str(tmp_path / "x.latency.json")).name == "paper-rig"


def test_stage_times_follow_their_median_and_p90():
    rng = np.random.default_rng(0)
    st = StageTime(0.1, 0.2)
    x = np.array([st.draw(rng) for _ in range(20000)])
    assert abs(np.median(x) - 0.1) < 0.005 and abs(np.quantile(x, 0.9) - 0.2) < 0.01
    assert StageTime(0.05, 0.05).draw(rng) == 0.05


class _Input:
    """A latest-only input slot fed at 30 Hz, and what a stage published, with times."""

    def __init__(self, sched: Scheduler) -> None:
        self.latest: float | None = None
        self.out: list[tuple[float, float]] = []  # (delivered at, capture time)
        self.sched = sched
        sched.every("source", 1 / 30, lambda t: setattr(self, "latest", t))

    def put(self, capture: float) -> None:
        self.out.append((self.sched.clock.now(), capture))


def _run(seed: int) -> list[tuple[float, float]]:
    clock = SimClock(0.0)
    sched = Scheduler(clock)
    src = _Input(sched)
    holder: dict[str, DeferredPublisher] = {}

    def process() -> bool:
        if src.latest is None:
            return False
        capture, src.latest = src.latest, None
        holder["pub"].put(capture)
        return True

    stage = LatencyStage(
        "net", sched, np.random.default_rng(seed), StageTime(0.1, 0.15), StageTime(0.01, 0.01), process
    )
    holder["pub"] = DeferredPublisher(src, stage)
    sched.run(3.0)
    return src.out


def test_a_busy_stage_takes_the_latest_input_and_delivers_after_compute_plus_a_hop():
    out = _run(1)
    ages = np.array([d - c for d, c in out])
    assert 20 <= len(out) <= 35  # ~10 results/s: busy ~0.1 s each, not the input's 30/s
    assert ages.min() >= 0.04 and 0.11 <= np.median(ages) < 0.2  # compute (median 0.1) + the 0.01 s hop
    assert _run(1) == out and _run(2) != out  # deterministic by seed


def test_campaign_options_refuse_an_unknown_profile_and_a_silly_rate(capsys):
    from eyesurg.trials.campaign import parse

    for argv, word in ((["--profile", "no-such-rig"], "--profile"), (["--perception-hz", "0"], "--perception-hz")):
        with pytest.raises(SystemExit) as e:
            parse(argv)
        assert e.value.code == 2 and word in capsys.readouterr().err
    assert parse(["--profile", "paper-rig"]).profile == "paper-rig"
