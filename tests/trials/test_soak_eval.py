"""The soak's bound checks on hand-made samples."""

from eyesurg.trials.soak import Bounds, evaluate


def _samples(rss_end: float, rate_end: float, drops_end: int = 0):
    out = []
    for i in range(200):
        f = i / 199
        out.append(
            {
                "t": float(i),
                "oct.rss_mb": 300 + f * (rss_end - 300),
                "oct.pub.oct/bscan": 100 + f * (rate_end - 100),
                "robot.drops": int(f * drops_end),
            }
        )
    return out


def test_steady_run_passes():
    figs, broken = evaluate(_samples(310, 98), Bounds(warmup_s=20))
    assert broken == [] and figs["oct.rss_mb"]["last"] > figs["oct.rss_mb"]["first"]


def test_memory_growth_rate_drop_and_command_drops_are_reported():
    _, broken = evaluate(_samples(500, 40, drops_end=3), Bounds(warmup_s=20))
    text = " ".join(broken)
    assert "oct.rss_mb" in text and "oct.pub.oct/bscan" in text and "robot.drops" in text


def test_no_samples_is_a_failure():
    assert evaluate([], Bounds())[1] == ["no samples"]
