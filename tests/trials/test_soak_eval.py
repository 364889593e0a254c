"""The soak's bound checks on hand-made samples."""

from eyesurg.trials.soak import Bounds, evaluate, settled_by_state


def _samples(rss_end: float, rate_end: float, drops_end: int = 0):
    out = []
    for i in range(200):
        f = i / 199
        out.append(
            {
                "t": float(i),
                "oct.rss_mb": 300 + f * (rss_end - 300),
                "oct.pub.oct/bscan": 100 + f * (rate_end - 100),
                "robot.drops": int(f * drops_end) + i,  # latest-only slots overwritten: by design
                "robot.queue_drops": int(f * drops_end),
            }
        )
    return out


def test_steady_run_passes():
    figs, broken = evaluate(_samples(310, 98), Bounds(warmup_s=20))
    assert broken == [] and figs["oct.rss_mb"]["last"] > figs["oct.rss_mb"]["first"]


def test_memory_growth_rate_drop_and_command_drops_are_reported():
    _, broken = evaluate(_samples(500, 40, drops_end=3), Bounds(warmup_s=20))
    text = " ".join(broken)
    assert "oct.rss_mb" in text and "oct.pub.oct/bscan" in text and "robot.queue_drops" in text
    assert "robot.drops" not in text


def test_no_samples_is_a_failure():
    assert evaluate([], Bounds())[1] == ["no samples"]


def test_a_rate_drop_is_judged_only_where_the_rate_window_can_resolve_it():
    def samples(a: float, b: float):
        return [{"t": float(i), "inference.pub.inference/tool": a if i < 100 else b} for i in range(200)]

    # 1.5 -> 1.0 Hz is one message fewer per 2 s window: the count's own step, not a measured drop.
    assert evaluate(samples(1.5, 1.0), Bounds(warmup_s=20))[1] == []
    # 4 -> 2.5 Hz is three fewer per window, and more than 25 %: a drop.
    assert evaluate(samples(4.0, 2.5), Bounds(warmup_s=20))[1]
    assert evaluate(samples(20.0, 14.0), Bounds(warmup_s=20))[1]


def test_a_rate_is_compared_only_between_samples_in_the_same_workflow_state():
    # Navigation loads the CPU (2.5 Hz), a paused stack does not (4 Hz): the rate follows the state.
    def row(i: int, state: str, hz: float):
        return {"t": float(i), "state": state, "inference.pub.inference/tool": hz}

    phases = [row(i, "navigate", 2.5) for i in range(60)] + [row(60 + i, "paused", 4.0) for i in range(60)]
    mixed = phases[60:] + phases[:60]  # paused first, navigating last: 4 -> 2.5 Hz over the run
    figs, broken = evaluate([{**r, "t": float(i)} for i, r in enumerate(mixed)], Bounds(warmup_s=0))
    assert broken == [] and figs["inference.pub.inference/tool"]["compared_in"] in ("navigate", "paused")
    # The same state getting slower is a drop.
    slower = [row(i, "paused", 4.0 if i < 60 else 2.0) for i in range(120)]
    assert evaluate(slower, Bounds(warmup_s=0))[1]


def test_samples_just_after_a_state_change_are_left_out():
    rows = [{"t": float(i), "state": "a" if i < 10 else "b"} for i in range(20)]
    groups = settled_by_state(rows, 2.0)
    assert [r["t"] for r in groups["a"]] == [float(i) for i in range(2, 10)]
    assert [r["t"] for r in groups["b"]] == [float(i) for i in range(12, 20)]


def test_a_rate_swinging_from_second_to_second_is_not_a_drop_but_a_sustained_fall_is():
    # Camera frames on a 2-core machine during navigation swing 15-30 Hz from one second to the next:
    # here the last five samples' median is 29 % below the first five's, yet two of them are as high.
    def rows(hz: list[float]):
        return [{"t": float(i), "state": "navigate", "camera.pub.camera/frame": v} for i, v in enumerate(hz)]

    first = [25.0, 25.0] + [30.0, 22.0, 29.0, 21.0, 28.0]  # the first two settle after the state change
    assert evaluate(rows(first + [16.0, 29.0, 15.0, 30.0, 20.0]), Bounds(warmup_s=0))[1] == []
    assert evaluate(rows(first + [15.0, 14.0, 16.0, 13.0, 20.0]), Bounds(warmup_s=0))[1]
