"""This process's thread policy, set before torch or a BLAS library starts its thread pools.

On a machine whose cores several processes share (the whole stack on a 2-core laptop), OpenMP's
default busy-waiting makes a torch process's idle workers spin at every barrier while the cores
they wait for are busy elsewhere: a forward pass ran 20x slower beside one other torch process.
``configure`` makes idle workers sleep (``OMP_WAIT_POLICY=PASSIVE``) and caps every pool (torch
intra-op and inter-op, OpenMP, MKL, OpenBLAS) at ``threads``.  The host composition
(``eyesurg.hosts``) decides the count per process and passes it as ``EYESURG_THREADS``; every entry
point (services, the ``eyesurg`` command, benchmarks, tests) calls ``configure`` first.
"""

from __future__ import annotations

import os
import sys

POOL_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def planned_threads() -> int:
    """The thread count this process was given (``EYESURG_THREADS``), else its cores."""
    raw = os.environ.get("EYESURG_THREADS", "")
    try:
        n = int(raw)
    except ValueError:
        n = 0
    return n if n > 0 else (os.cpu_count() or 1)


def configure(threads: int | None = None) -> int:
    """Apply the policy (variables already set by the caller win) and return the thread count."""
    n = int(threads) if threads else planned_threads()
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    for var in POOL_VARIABLES:
        os.environ.setdefault(var, str(n))
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
    return n
