"""Which nodes run on which host, and with how many threads: the deployment graph in one place.

The paper ran three computers: the robot computer (control), the OCT computer (acquisition, tool
tracking) and the GPU workstation (the CNNs, the operator's UI).  ``HOSTS`` names the services each
runs; the microscope camera is its own service, on the OCT host here (a lab may move it to the GPU
host, as the paper had it: the topics do not change).  ``eyesurg up`` runs every host on one machine;
``docker-compose.yml`` has one profile per host.

``thread_env`` is the thread plan for the processes of one host: the CNN service gets the cores the
others leave (each of the others needs one thread: control, rendering, encoding), split between its
two loops (camera frames and B-scans); every process gets a passive OpenMP wait policy.  The
processes of one host therefore never ask for more threads than it has cores.
"""

from __future__ import annotations

import os

#: The services, in the order they are started.
SERVICES: tuple[str, ...] = ("robot", "oct", "camera", "inference", "gateway")

HOSTS: dict[str, tuple[str, ...]] = {
    "robot-host": ("robot",),
    "oct-host": ("oct", "camera"),
    "gpu-host": ("inference", "gateway"),
}

#: Robot control is cheap but late control is what fails a procedure (the MPC has a real-time limit),
#: so on a shared machine the heavy services (CNNs, twin rendering) yield to it, as a lab's real-time
#: controller runs at a higher priority than its perception hosts.
NICENESS: dict[str, int] = {"robot": 0, "gateway": 2, "oct": 10, "camera": 10, "inference": 10}

#: ... and where the OS allows it (Linux, root or CAP_SYS_NICE), the control loop runs under the real-time
#: FIFO policy at this priority, as a lab's real-time controller does: niceness alone left its MPC solves
#: 3-5x slower on a loaded 2-core machine (median 15 ms against 3 ms alone), past the solver's real-time limit.
#: The loop sleeps between its 50 Hz cycles, and Linux keeps 5 % of each second for other tasks anyway.
REALTIME_PRIORITY: dict[str, int] = {"robot": 10}

INFERENCE_LOOPS = 2  # camera frames and B-scans, each in its own thread


def host_of(service: str) -> str:
    for host, names in HOSTS.items():
        if service in names:
            return host
    raise KeyError(f"no host runs {service!r} (services: {', '.join(SERVICES)})")


def thread_env(service: str, together: tuple[str, ...] | list[str], cores: int | None = None) -> dict[str, str]:
    """Thread variables for ``service`` when ``together`` (it included) share ``cores`` (default: this machine's)."""
    cores = cores or os.cpu_count() or 1
    if service == "inference":
        others = sum(1 for s in together if s != "inference")
        per_loop = max(1, (cores - min(others, cores - 1)) // INFERENCE_LOOPS)
        n = per_loop
    else:
        n = 1
    return {
        "OMP_WAIT_POLICY": "PASSIVE",
        "EYESURG_THREADS": str(n),
        **{var: str(n) for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")},
    }
