"""A lockstep campaign's trials on several processes (``eyesurg trials --workers N``).

Each lockstep trial is deterministic by its seed and shares nothing with the others but the galvo
calibration, which is made before the workers start (by the trial that makes it in a serial run), so
N workers give the serial campaign's records, in its order, about N times sooner on N free cores.
Every worker loads the networks once and runs with ``threads`` threads and a passive OpenMP wait
policy, set before torch loads, so the workers together never ask for more threads than the cores.
Workers die with the campaign process, however it ends (a killed campaign leaves no trials running).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from typing import Any, TypeVar

J = TypeVar("J")
R = TypeVar("R")


def worker_threads(workers: int, cores: int | None = None) -> int:
    """Threads per worker when ``workers`` share ``cores`` (default: this machine's)."""
    return max(1, (cores or os.cpu_count() or 1) // max(1, workers))


def _init_worker(threads: int, parent_pid: int) -> None:
    from eyesurg.launcher import die_with_parent
    from shared.threads import POOL_VARIABLES, configure

    die_with_parent(parent_pid)

    os.environ["EYESURG_THREADS"] = str(threads)
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    for var in POOL_VARIABLES:
        os.environ[var] = str(threads)
    configure(threads)


def run_all(
    jobs: Iterable[J],
    runner: Callable[[J], R],
    workers: int = 1,
    on_result: Callable[[R], None] | None = None,
) -> list[R]:
    """``runner(job)`` for every job, results in the jobs' order; ``on_result`` sees each as it is in order.

    ``workers`` > 1 runs them in that many spawned processes (``runner`` and the jobs must pickle)."""
    jobs = list(jobs)
    results: list[R] = []

    def take(r: R) -> None:
        results.append(r)
        if on_result is not None:
            on_result(r)

    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            take(runner(job))
        return results
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    n = min(workers, len(jobs))
    with ProcessPoolExecutor(
        max_workers=n,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_worker,
        initargs=(worker_threads(n), os.getpid()),
    ) as ex:
        for r in ex.map(runner, jobs):
            take(r)
    return results


_ENGINES: dict[tuple[str | None, str], Any] = {}


def engine(models_dir: str | None, networks: str) -> Any:
    """The perception engine of this process (loaded once per weights folder and network size)."""
    key = (models_dir, networks)
    if key not in _ENGINES:
        from eyesurg.runtime.lockstep import default_engine

        _ENGINES[key] = default_engine(models_dir, networks)
    return _ENGINES[key]
