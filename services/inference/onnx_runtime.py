"""A perception network run by ONNX Runtime on the CPU: exported from the loaded torch module for one input shape.

The export is done in memory at load time (a few seconds), so the ONNX graph always matches the weights the
engine checked against their card; nothing is written to disk.  ONNX Runtime's intra-op pool is told the
thread count of the host's thread plan and not to spin while idle: busy-waiting workers of two processes on
two cores slowed each other 20x.
"""

from __future__ import annotations

import copy
import io
import warnings

import numpy as np
import torch

OPSET = 17


def export_onnx(net: torch.nn.Module, shape: tuple[int, ...]) -> bytes:
    """``net`` (fp32, contiguous) traced on an input of ``shape`` as an ONNX model."""
    model = copy.deepcopy(net).float().to(memory_format=torch.contiguous_format).eval()  # type: ignore[call-overload]
    buf = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # tracer warnings: shape checks become constants, as intended
        torch.onnx.export(
            model,
            (torch.zeros(shape),),
            buf,  # type: ignore[arg-type]  # a file object is accepted; the stub names paths only
            dynamo=False,
            opset_version=OPSET,
            input_names=["image"],
            output_names=["logits"],
        )
    return buf.getvalue()


class OnnxModel:
    """Callable on a float32 numpy batch of the exported shape, returning the logits as float32 numpy."""

    def __init__(self, net: torch.nn.Module, shape: tuple[int, ...], threads: int | None = None) -> None:
        import onnxruntime as ort  # noqa: PLC0415  (only where this path is chosen)

        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads or torch.get_num_threads())
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        so.log_severity_level = 3
        self.shape = tuple(shape)
        self.session = ort.InferenceSession(export_onnx(net, self.shape), so, providers=["CPUExecutionProvider"])
        self.in_ch = int(getattr(net, "in_ch", shape[1]))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if tuple(x.shape) != self.shape:
            raise ValueError(f"ONNX model exported for {self.shape}, got {tuple(x.shape)}")
        return np.asarray(self.session.run(None, {"image": np.ascontiguousarray(x, np.float32)})[0])
