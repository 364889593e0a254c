"""The agreement check between two campaigns on the same seeds (lockstep prediction against live)."""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np

from eyesurg.trials.agreement import compare, main
from eyesurg.trials.report import TrialResult


def _campaign(n: int, nav: float, ins: float, dur: float, failed: tuple[int, ...] = (), seed0: int = 0):
    rng = np.random.default_rng(seed0)
    return [
        TrialResult(
            f"t{i}",
            "eye1",
            "autonomous",
            i,
            i not in failed,
            metrics={
                "nav_l2_um": float(nav + rng.normal(0, 2)),
                "insertion_um": float(ins + rng.normal(0, 1)),
                "total_s": float(dur + rng.normal(0, 1)),
            },
        )
        for i in range(n)
    ]


def test_same_system_agrees_and_reports_welch():
    v = compare(_campaign(30, 15, 6, 13, seed0=1), _campaign(30, 15.5, 6.2, 13.5, failed=(4,), seed0=2))
    assert v["agree"] and v["successes"] == [30, 29] and v["seeds_with_different_outcome"] == [4]
    assert all(np.isfinite(r["welch_p"]) for r in v["metrics"])


def test_disagreement_in_successes_or_in_a_mean_is_found():
    assert not compare(_campaign(30, 15, 6, 13), _campaign(30, 15, 6, 13, failed=(1, 2)))["agree"]
    v = compare(_campaign(30, 15, 6, 13), _campaign(30, 15, 6, 20))  # trials 54 % longer
    assert not v["agree"] and [r["agrees"] for r in v["metrics"]] == [True, True, False]


def test_only_common_seeds_are_compared_and_the_cli_writes_its_files(tmp_path):
    a, b = tmp_path / "lockstep", tmp_path / "live"
    for d, rs in ((a, _campaign(30, 15, 6, 13)), (b, _campaign(10, 15, 6, 13))):
        d.mkdir()
        (d / "trials.json").write_text(json.dumps([asdict(r) for r in rs]))
    assert main([str(a), str(b)]) == 0
    out = json.loads((b / "agreement.json").read_text())
    assert out["n"] == 10 and out["agree"] and (b / "agreement.md").read_text().startswith("# Agreement")
    assert main([str(a), str(tmp_path / "missing")]) == 2
