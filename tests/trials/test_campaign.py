"""A short campaign on the lockstep runtime with the real networks: metrics computed and sane.

The full 30-trial campaign is `eyesurg trials` (results committed under results/); this runs one
trial so CI exercises the whole closed loop: twin -> camera/OCT -> CNNs -> workflow/MPC/supervisor.
"""

from __future__ import annotations

import json
import math

import pytest

from eyesurg.trials.campaign import main

# The networks keep up at 5 Hz, as on a 2-core CPU without AVX-512 (where they cost 0.3-0.8 s a call):
# a trial then costs about two minutes of such a core, and the whole loop still runs as in a campaign.
PERCEPTION_HZ = "5"


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    out = tmp_path_factory.mktemp("campaign")
    assert main(["--n", "1", "--eyes", "2", "--seed", "7", "--perception-hz", PERCEPTION_HZ, "--out", str(out)]) == 0
    return out


pytestmark = pytest.mark.timeout(2400)


def test_records_report_and_figures_are_written(campaign):
    trials = json.loads((campaign / "trials.json").read_text())
    assert len(trials) == 1  # failed trials are kept, never dropped
    assert [t["eye"] for t in trials] == ["eye1"]
    md = (campaign / "report.md").read_text()
    assert "| Needle insertion error (µm)" in md and "26.0 ± 12.0" in md
    for png in ("metrics.png", "durations.png", "trajectories.png", "ade_fde.png"):
        assert (campaign / png).stat().st_size > 1000
    # The operator's screen over time: each state the trial went through, in order, with its message.
    timeline = trials[0]["timeline"]
    states = [state for _, state, _ in timeline]
    assert "navigate" in states and "insert" in states and states.index("navigate") < states.index("insert")
    times = [t for t, _, _ in timeline]
    assert times == sorted(times) and all(isinstance(msg, str) for _, _, msg in timeline)


def test_metrics_are_within_sane_bounds(campaign):
    trials = json.loads((campaign / "trials.json").read_text())
    for t in trials:
        m = t["metrics"]
        if not t["success"]:
            assert t["failure"], "a failed trial must say why"
            continue
        assert 0 <= m["nav_2d_um"] < 300
        assert 0 <= m["nav_l2_um"] < 400
        assert 0 <= m["insertion_um"] < 400
        assert 0 <= m["rcm_mean_um"] < 50
        assert 5 < m["total_s"] < 300
        assert m.get("below_rpe", 0.0) == 0.0, "the needle must never pass the RPE"
        assert all(math.isfinite(v) for v in m.values())
    assert any(t["success"] for t in trials), [t["failure"] for t in trials]


def test_summary_records_what_ran(campaign):
    s = json.loads((campaign / "summary.json").read_text())
    assert s["runtime"] == "lockstep" and s["n"] == 1 and s["commit"] and s["cpu"]
    assert s["settings"]["lockstep"]["infer_microscope_hz"] == float(PERCEPTION_HZ)
    assert s["settings"]["robot"]["mpc"]["rate_hz"] == 50.0 and "planner" in s["settings"]["oct"]


ARGS = ["--n", "1", "--eyes", "2", "--seed", "7", "--perception-hz", PERCEPTION_HZ]


def test_a_resumed_campaign_runs_only_the_trials_it_lacks_and_refuses_other_options(campaign, tmp_path, capsys):
    before = json.loads((campaign / "trials.json").read_text())
    assert main([*ARGS, "--out", str(campaign), "--resume", "--workers", "2"]) == 0  # holds them all: runs none
    assert json.loads((campaign / "trials.json").read_text()) == before
    assert json.loads((campaign / "summary.json").read_text())["resumed_with"] == 1
    capsys.readouterr()
    assert main([*ARGS[:-1], "7", "--out", str(campaign), "--resume"]) == 2
    assert "perception_hz: 5.0 then, 7.0 now" in capsys.readouterr().err
    assert main(["--n", "1", "--eyes", "2", "--seed", "8", "--out", str(campaign), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "other options" in err and "seed: 7 then, 8 now" in err
    assert main([*ARGS, "--out", str(tmp_path / "empty"), "--resume"]) == 2
    assert "no campaign to resume" in capsys.readouterr().err
