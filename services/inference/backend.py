"""Where and how the perception networks run, chosen by measuring this machine rather than reading CPU flags.

A CUDA device runs fp16 with channels_last.  On a CPU there are five candidate paths (``CPU_PATHS``): the
eager module in fp32 or in bf16 autocast with channels_last, each of those as a frozen TorchScript graph
(batch norms folded, oneDNN fusions), and ONNX Runtime in fp32 (``onnx_runtime.py``).  Which is fastest
depends on the CPU in ways no flag predicts (bf16 is 2.6-3.5x faster than fp32 on a Xeon with AMX and 7x
slower on an EPYC with AVX2 only; ONNX Runtime wins on small channel counts), so ``precision="auto"`` times
every path on the microscope network of the size in use, at this process's thread count, at the first start,
and caches the winner per CPU model, thread count, library versions and network size (``cpu_backend.json``
under ``$EYESURG_CACHE_DIR``, default ``~/.cache/eyesurg``).
"""

from __future__ import annotations

import copy
import json
import logging
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from .nets import build_net

log = logging.getLogger(__name__)

TORCH = "torch"
ONNXRUNTIME = "onnxruntime"


@dataclass
class Backend:
    """Where and how networks run."""

    device: str  # "cuda" or "cpu"
    precision: str  # "fp16", "bf16" or "fp32"
    channels_last: bool
    threads: int | None = None
    # Run a frozen TorchScript graph (conv+BN folded, oneDNN-fused) instead of the eager module; outputs
    # differ from eager only by rounding (see ``freeze_for_inference``).
    graph: bool = False
    runtime: str = TORCH  # or ONNXRUNTIME (fp32 on the CPU)

    @property
    def autocast_dtype(self) -> torch.dtype | None:
        if self.runtime != TORCH:
            return None
        return {"fp16": torch.float16, "bf16": torch.bfloat16}.get(self.precision)

    @property
    def path(self) -> str:
        """The CPU path's name in ``CPU_PATHS`` (``cuda-fp16`` and the like on a GPU)."""
        if self.runtime == ONNXRUNTIME:
            return ONNXRUNTIME
        if self.device != "cpu":
            return f"{self.device}-{self.precision}"
        return self.precision + ("-graph" if self.graph else "")


CPU_PATHS: dict[str, Backend] = {
    "fp32": Backend("cpu", "fp32", False),
    "fp32-graph": Backend("cpu", "fp32", False, graph=True),
    "bf16": Backend("cpu", "bf16", True),
    "bf16-graph": Backend("cpu", "bf16", True, graph=True),
    ONNXRUNTIME: Backend("cpu", "fp32", False, runtime=ONNXRUNTIME),
}


def cpu_path_backend(path: str, threads: int | None) -> Backend:
    if path not in CPU_PATHS:
        raise ValueError(f"unknown CPU path {path!r}; expected one of {tuple(CPU_PATHS)}")
    b = CPU_PATHS[path]
    return Backend(b.device, b.precision, b.channels_last, threads, b.graph, b.runtime)


def has_amx() -> bool:
    """True when the CPU has AMX tiles for bf16 (reported beside the measured choice, never deciding it)."""
    try:
        if "AMX" in str(torch.backends.cpu.get_cpu_capability()).upper():
            return True
    except Exception:
        pass
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = line.split()
                    return "amx_bf16" in flags and "amx_tile" in flags
    except OSError:
        pass
    return False


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def backend_cache_path() -> Path:
    root = os.environ.get("EYESURG_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "eyesurg")
    return Path(root) / "cpu_backend.json"


def freeze_for_inference(model: torch.nn.Module, example: torch.Tensor, backend: Backend) -> torch.nn.Module:
    """``model`` traced on ``example`` (the deployment input size) and frozen: batch norms folded into the
    convolutions, constants inlined, oneDNN fusions applied.  Only valid for inputs of ``example``'s shape,
    which the runner guarantees (it checks and resizes every image)."""
    dt = backend.autocast_dtype
    with (
        torch.inference_mode(False),
        torch.no_grad(),
        torch.autocast(backend.device, dtype=dt, enabled=dt is not None, cache_enabled=False),
    ):
        with warnings.catch_warnings():  # shape checks become constants: exactly what is wanted here
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            traced = torch.jit.trace(model.eval(), example, check_trace=False)
        frozen = torch.jit.optimize_for_inference(torch.jit.freeze(traced))
    frozen.in_ch = getattr(model, "in_ch", example.shape[1])  # type: ignore[attr-defined]
    return frozen


def _forward_fn(net: torch.nn.Module, x: torch.Tensor, backend: Backend) -> Callable[[], Any]:
    """One forward pass of ``net`` on ``x`` along ``backend``'s path, ready to time."""
    if backend.runtime == ONNXRUNTIME:
        from .onnx_runtime import OnnxModel  # noqa: PLC0415  (onnxruntime loads only where it is used)

        ort = OnnxModel(net, tuple(x.shape), backend.threads)
        xn = x.numpy()
        return lambda: ort(xn)
    m = copy.deepcopy(net)
    xx = x
    if backend.channels_last:
        m = m.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        xx = x.contiguous(memory_format=torch.channels_last)
    if backend.graph:
        m = freeze_for_inference(m, xx, backend)
    dt = backend.autocast_dtype

    def run() -> Any:
        with torch.inference_mode(), torch.autocast("cpu", dtype=dt, enabled=dt is not None):
            return m(xx)

    return run


def time_cpu_paths(size: str = "paper", repeats: int = 3, threads: int | None = None) -> dict[str, float]:
    """Seconds per forward pass of the microscope network of ``size`` (random weights: speed does not depend on
    them) at its deployment input size along every CPU path, on this process's threads.  A path whose first
    timed pass is over 3x the best so far is not timed further (bf16 without bf16 hardware costs seconds)."""
    net = build_net("microscope", size).eval()
    x = torch.randn(1, 3, 240, 320)
    out: dict[str, float] = {}
    for name in CPU_PATHS:
        try:
            fn = _forward_fn(net, x, cpu_path_backend(name, threads))
        except Exception as e:  # a path this machine cannot run (no onnxruntime, TorchScript refusing)
            log.warning("CPU path %s unavailable here: %s", name, e)
            continue
        fn()  # first call: kernels chosen and caches warmed
        times: list[float] = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
            if out and times[0] > 3 * min(out.values()):
                break
        out[name] = min(times)
    return out


def _versions() -> str:
    try:
        import onnxruntime  # noqa: PLC0415

        ort = onnxruntime.__version__
    except ImportError:
        ort = "none"
    return f"torch={torch.__version__} | onnxruntime={ort}"


def cpu_backend_record(
    threads: int | None = None,
    size: str = "paper",
    measure: Callable[[], dict[str, float]] | None = None,
) -> dict[str, Any]:
    """This machine's CPU path record (``path``, ``forward_ms`` per path): cached, or measured now and cached."""
    n = threads or torch.get_num_threads()
    key = f"{cpu_model()} | threads={n} | {_versions()} | size={size}"
    path = backend_cache_path()
    try:
        cache = json.loads(path.read_text())
        if not isinstance(cache, dict):
            cache = {}
    except (OSError, ValueError):
        cache = {}
    hit = cache.get(key)
    if isinstance(hit, dict) and hit.get("path") in CPU_PATHS and isinstance(hit.get("forward_ms"), dict):
        return hit
    times = measure() if measure is not None else time_cpu_paths(size, threads=n)
    best = min(times, key=lambda k: times[k])
    record = {
        "path": best,
        "forward_ms": {k: round(v * 1e3, 1) for k, v in times.items()},
        "measured_unix": time.time(),
    }
    cache[key] = record
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(cache, indent=1))
        tmp.replace(path)
    except OSError as e:
        log.warning("backend cache %s not written (%s): the next start measures again", path, e)
    log.info("CPU path for %s: %s (%s)", key, best, ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in times.items()))
    return record


def measured_cpu_path(
    threads: int | None = None, size: str = "paper", measure: Callable[[], dict[str, float]] | None = None
) -> str:
    """The fastest CPU path on this machine: from the cache, or measured now and cached."""
    return str(cpu_backend_record(threads, size, measure)["path"])


def select_backend(
    device: str = "auto",
    precision: str = "auto",
    threads: int | None = None,
    graph: bool = False,
    size: str = "paper",
) -> Backend:
    """Device and path: CUDA fp16; on a CPU with ``precision="auto"`` the measured fastest path for networks of
    ``size`` (``"auto-eager"``: the faster of the eager fp32 and bf16 paths); ``"onnxruntime"`` or an explicit
    ``fp32``/``bf16`` (with ``graph``) as asked.
    ``precision="measure"`` is resolved later by the runner timing fp32 and bf16 on each network."""
    if threads is not None:
        torch.set_num_threads(threads)
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        prec = "fp16" if precision in ("auto", "auto-eager", "measure", ONNXRUNTIME) else precision
        return Backend("cuda", prec, True, threads, graph)
    if precision == "auto":
        return cpu_path_backend(measured_cpu_path(threads, size), threads)
    if precision == "auto-eager":  # the faster eager torch path: what the lockstep runtime pins
        ms = cpu_backend_record(threads, size)["forward_ms"]
        fp32, bf16 = ms.get("fp32", float("inf")), ms.get("bf16", float("inf"))
        return cpu_path_backend("bf16" if bf16 < fp32 else "fp32", threads)
    if precision == ONNXRUNTIME:
        return cpu_path_backend(ONNXRUNTIME, threads)
    return Backend("cpu", precision, precision not in ("fp32", "measure"), threads, graph)
