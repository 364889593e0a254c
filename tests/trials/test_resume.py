"""A campaign cut short goes on where it stopped: only the trials its folder lacks run, in the plan's order."""

from __future__ import annotations

import json

import pytest

from eyesurg.trials import campaign
from eyesurg.trials.report import TrialResult


@pytest.fixture
def ran(monkeypatch):
    """Trials 'run' instantly: the jobs each run records (eye, seed)."""
    seen: list[tuple[str, int]] = []

    def fake_job(job):
        eye, seed, args, _cal, cond = job
        seen.append((eye, seed))
        metrics = {"nav_2d_um": 10.0, "nav_l2_um": 12.0, "insertion_um": 5.0, "total_s": 20.0}
        return TrialResult(
            campaign.lockstep_trial_id(args.mode, eye, seed, cond), eye, args.mode, seed, True, metrics=metrics
        )

    monkeypatch.setattr(campaign, "lockstep_job", fake_job)
    return seen


def test_resume_runs_only_the_missing_trials_and_keeps_the_plan_order(tmp_path, ran):
    out = tmp_path / "c"
    args = ["--n", "4", "--eyes", "2", "--seed", "3", "--perception-hz", "5", "--out", str(out)]
    assert campaign.main(args) == 0
    assert ran == [("eye1", 3), ("eye2", 4), ("eye1", 5), ("eye2", 6)]
    records = json.loads((out / "trials.json").read_text())
    del records[1], records[2]  # cut short: as if the campaign had stopped (records are rewritten per trial)
    (out / "trials.json").write_text(json.dumps(records))
    ran.clear()
    assert campaign.main([*args, "--resume"]) == 0
    assert ran == [("eye2", 4), ("eye2", 6)]
    assert [r["seed"] for r in json.loads((out / "trials.json").read_text())] == [3, 4, 5, 6]
    s = json.loads((out / "summary.json").read_text())
    assert s["n"] == 4 and s["resumed_with"] == 2


def test_resume_needs_the_folder(tmp_path, capsys, ran):
    assert campaign.main(["--n", "1", "--resume"]) == 2
    assert "--resume needs --out" in capsys.readouterr().err
    assert ran == []
