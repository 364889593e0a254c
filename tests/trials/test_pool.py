"""Trials on several processes: the serial order of results, and each worker's thread policy."""

from __future__ import annotations

import math
import os

from eyesurg.trials.pool import run_all, worker_threads


def test_workers_return_the_serial_results_in_the_serial_order():
    seen: list[int] = []
    jobs = [12, 3, 9, 1, 7]
    assert run_all(jobs, math.factorial, workers=2, on_result=seen.append) == [math.factorial(j) for j in jobs]
    assert seen == [math.factorial(j) for j in jobs]
    assert run_all(jobs, math.factorial, workers=1) == [math.factorial(j) for j in jobs]


def test_each_worker_gets_its_share_of_the_cores_and_sleeps_when_idle():
    got = run_all(["OMP_NUM_THREADS", "EYESURG_THREADS", "OMP_WAIT_POLICY"], os.getenv, workers=2)
    n = str(worker_threads(2))
    assert got == [n, n, "PASSIVE"]
    assert worker_threads(2, cores=2) == 1 and worker_threads(4, cores=16) == 4 and worker_threads(3, cores=2) == 1


def test_workers_are_a_lockstep_option():
    import pytest

    from eyesurg.trials.campaign import parse

    assert parse(["--n", "4", "--workers", "2"]).workers == 2
    for bad in (["--workers", "0"], ["--runtime", "live", "--workers", "2"]):
        with pytest.raises(SystemExit):
            parse(bad)


def test_the_network_size_defaults_to_the_papers_in_lockstep_and_to_the_services_choice_live():
    from eyesurg.trials.campaign import parse

    assert parse([]).networks == "paper"
    assert parse(["--runtime", "live"]).networks is None
    assert parse(["--runtime", "live", "--networks", "student"]).networks == "student"
