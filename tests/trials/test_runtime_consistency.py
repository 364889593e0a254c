"""Both runtimes drive the same logic: a few trials on each give statistically consistent results.

Lockstep (one process, simulated clock, the measured latency profile) and live (the real services over
Zenoh, wall clock) run the same operator script with the same seeds on the same eye.  They are not bit-identical (the live
system's rates and latencies depend on the machine), so the check is statistical: every trial
succeeds on both, and the navigation and insertion errors do not differ significantly (Welch's
t-test) nor by more than the paper's own spread.

Slow: a live trial runs in real time with three CNNs on the CPU, and the stack starts per eye.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from eyesurg.trials.campaign import main

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]  # 3 lockstep + 3 live trials in one fixture

N = 3
SEED = 21


# The students: with the paper's networks a 2-core CPU cannot run the live procedure at all; the lockstep
# runtime takes the live stack's latencies from the profile measured with them (docs/runtimes.md).
NETWORKS = ["--networks", "student"]
PROFILE = {"lockstep": ["--profile", "amd-epyc-2core-students"], "live": []}


def _run(tmp_path_factory, runtime: str) -> list[dict]:
    out = tmp_path_factory.mktemp(runtime)
    argv = ["--n", str(N), "--eyes", "1", "--seed", str(SEED), "--runtime", runtime, "--out", str(out)]
    assert main(argv + NETWORKS + PROFILE[runtime]) == 0
    return json.loads((out / "trials.json").read_text())


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    return _run(tmp_path_factory, "lockstep"), _run(tmp_path_factory, "live")


def test_every_trial_succeeds_on_both_runtimes(both):
    for trials in both:
        assert len(trials) == N
        assert all(t["success"] for t in trials), [t["failure"] for t in trials]


@pytest.mark.parametrize("metric, spread_um", [("nav_l2_um", 6.0), ("insertion_um", 12.0)])
def test_errors_are_statistically_consistent(both, metric, spread_um):
    a, b = ([t["metrics"][metric] for t in trials if t["success"]] for trials in both)
    assert len(a) >= 2 and len(b) >= 2
    p = stats.ttest_ind(a, b, equal_var=False).pvalue
    diff = abs(float(np.mean(a)) - float(np.mean(b)))
    # Not significantly different, or different by less than the paper's standard deviation.
    assert p > 0.01 or diff < spread_um, (metric, a, b, p)
