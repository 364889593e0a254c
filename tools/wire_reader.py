"""A standalone reader of the eyesurg wire format: msgpack and numpy only, nothing of the project.

For a lab that wants to read the rig's messages (a Zenoh payload, a recorded MCAP message body)
from its own code without installing eyesurg.  ``docs/wire-format.md`` is the specification; this
file follows it and checks what it can without the schemas:

* the envelope is a map of exactly ``k`` (kind, str), ``v`` (version, int) and ``m`` (the body, a map);
* an array is a 3-element array ``[dtype, shape, data]``: a NumPy type string of a fixed-size
  little-endian or byte-order-free type, the shape as non-negative ints, and ``prod(shape) *
  itemsize`` bytes in C order; it is read as a read-only ``numpy.ndarray`` (no copy);
* a payload over ``MAX_PAYLOAD_BYTES`` (the largest bound of any kind) is refused unread.

``read(data)`` returns ``(kind, version, body)`` with the body as plain dicts and lists, arrays
as ndarrays; ``ReadError`` is raised for anything that is not a well-formed message.  Usage:
``python tools/wire_reader.py PAYLOAD_FILE`` prints the message as JSON (arrays summarised).
"""

from __future__ import annotations

import json
import math
import sys
from typing import Any

import msgpack
import numpy as np

MAX_PAYLOAD_BYTES = 256 * 1024 * 1024
ARRAY_KINDS = "biuf"  # bool, signed and unsigned integers, floats


class ReadError(ValueError):
    """The bytes are not a well-formed eyesurg message."""


def _array(node: list[Any]) -> np.ndarray | None:
    """The ndarray an encoded ``[dtype, shape, data]`` stands for, or None if ``node`` is not one."""
    dtype, shape, data = node
    if not (isinstance(dtype, str) and isinstance(shape, list) and isinstance(data, bytes)):
        return None
    if not all(type(s) is int and s >= 0 for s in shape):
        return None
    try:
        dt = np.dtype(dtype)
    except TypeError:
        return None
    if dt.kind not in ARRAY_KINDS or dt.str != dtype or dt.byteorder == ">":
        return None
    n = math.prod(shape)
    if len(data) != n * dt.itemsize:
        raise ReadError(f"array of shape {shape} and dtype {dtype} with {len(data)} bytes")
    return np.frombuffer(data, dtype=dt).reshape(shape) if n else np.zeros(shape, dt)


def _convert(node: Any) -> Any:
    if isinstance(node, dict):
        return {k: _convert(v) for k, v in node.items()}
    if isinstance(node, list):
        if len(node) == 3:
            a = _array(node)
            if a is not None:
                return a
        return [_convert(v) for v in node]
    return node


def read(data: bytes | bytearray | memoryview) -> tuple[str, int, dict[str, Any]]:
    """(kind, version, body) of one message; arrays become read-only ndarrays."""
    if len(data) > MAX_PAYLOAD_BYTES:
        raise ReadError(f"payload of {len(data)} bytes is over {MAX_PAYLOAD_BYTES}")
    try:
        env = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:
        raise ReadError(f"not msgpack: {exc}") from None
    if not isinstance(env, dict) or set(env) != {"k", "v", "m"}:
        raise ReadError("not a message envelope {k, v, m}")
    kind, version, body = env["k"], env["v"], env["m"]
    if not isinstance(kind, str) or type(version) is not int or not isinstance(body, dict):
        raise ReadError("envelope: k must be a string, v an integer, m a map")
    return kind, version, _convert(body)


def _jsonable(node: Any) -> Any:
    if isinstance(node, np.ndarray):
        return {
            "dtype": node.dtype.str,
            "shape": list(node.shape),
            **({"values": node.tolist()} if node.size <= 16 else {"min": node.min().item(), "max": node.max().item()}),
        }
    if isinstance(node, dict):
        return {k: _jsonable(v) for k, v in node.items()}
    if isinstance(node, list):
        return [_jsonable(v) for v in node]
    if isinstance(node, bytes):
        return {"bytes": len(node)}
    if isinstance(node, float) and not math.isfinite(node):
        return str(node)
    return node


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: wire_reader.py PAYLOAD_FILE  (or - for stdin)", file=sys.stderr)
        return 2
    data = sys.stdin.buffer.read() if argv[0] == "-" else open(argv[0], "rb").read()
    try:
        kind, version, body = read(data)
    except ReadError as exc:
        print(f"wire_reader: {exc}", file=sys.stderr)
        return 1
    print(json.dumps({"kind": kind, "version": version, "message": _jsonable(body)}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
