"""Bounds of every message field: oversized values are refused at decode (and at encode) with a
``DecodeError`` naming the field and the bound; values at the bound pass; ``max_encoded_bytes``
bounds the encoding of the largest valid message of every kind."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, get_args, get_origin

import msgpack
import numpy as np
import pytest

from shared import messages as m

BIG_CHAR = "\U0001f600"  # 4 bytes in UTF-8: the worst case for the size bound


def _env(msg: m.Message) -> dict:
    return msgpack.unpackb(m.encode(msg), raw=False)


def _pack(env: dict) -> bytes:
    return msgpack.packb(env, use_bin_type=True)


def test_a_50_mb_header_source_is_refused_before_and_at_decoding():
    env = _env(m.RobotState())
    env["m"]["header"]["source"] = "x" * (50 * 1024 * 1024)
    data = _pack(env)
    with pytest.raises(m.DecodeError, match="exceeds the limit"):
        m.decode(data, m.RobotState)  # told the kind: refused before msgpack parses it
    with pytest.raises(m.DecodeError, match="exceeds the limit"):
        m.decode(data)  # not told: refused once the kind is known, before the fields are built
    env["m"]["header"]["source"] = "x" * (m.MAX_ID_CHARS + 1)
    with pytest.raises(m.DecodeError, match=r"RobotState\.header\.source: 257 characters exceed the limit 256"):
        m.decode(_pack(env), m.RobotState)
    env["m"]["header"]["source"] = BIG_CHAR * m.MAX_ID_CHARS  # at the bound
    assert m.decode(_pack(env), m.RobotState).header.source == BIG_CHAR * m.MAX_ID_CHARS


def test_100000_stage_stamps_are_refused():
    env = _env(m.EStop())
    env["m"]["header"]["stamps"] = [["s", 1.0]] * 100_000
    with pytest.raises(m.DecodeError, match="exceeds the limit"):
        m.decode(_pack(env), m.EStop)
    env["m"]["header"]["stamps"] = [["s", 1.0]] * (m.MAX_STAMPS + 1)
    with pytest.raises(m.DecodeError, match=r"EStop\.header\.stamps: 65 items exceed the limit 64"):
        m.decode(_pack(env), m.EStop)
    env["m"]["header"]["stamps"] = [["s" * 257, 1.0]]
    with pytest.raises(m.DecodeError, match=r"header\.stamps\[0\]\[0\]: 257 characters exceed the limit 256"):
        m.decode(_pack(env), m.EStop)
    env["m"]["header"]["stamps"] = [["s", 1.0]] * m.MAX_STAMPS
    assert len(m.decode(_pack(env), m.EStop).header.stamps) == m.MAX_STAMPS


def test_encode_refuses_what_the_bounds_refuse():
    for msg in (
        m.EStop(header=m.Header(source="x" * 257)),
        m.EStop(header=m.Header(stamps=[("s", 1.0)] * 65)),
        m.EStop(reason="r" * (m.MAX_TEXT_CHARS + 1)),
        m.TrialRecord(metrics={f"k{i}": 1.0 for i in range(m.MAX_ITEMS + 1)}),
        m.TrialRecord(metrics={"k" * 257: 1.0}),
        m.ServiceStatus(info={f"k{i}": "v" for i in range(m.MAX_INFO_ITEMS + 1)}),
        m.CameraFrame(image=np.zeros((4097, 1, 3), np.uint8)),
        m.BScanPerception(ilm_row=np.zeros(m.MAX_ALINES + 1, np.float32)),
        m.CScan(geometries=[m.ScanGeometry()] * (m.MAX_SLICES + 1)),
        m.JpegImage(jpeg=bytes(m.MAX_JPEG_BYTES + 1)),
        m.SimTruth(payload={"deep": [[[[[[[[1]]]]]]]]}),
        m.SimTruth(payload={"many": list(range(m.MAX_ITEMS + 1))}),
    ):
        with pytest.raises(m.EncodeError, match="limit"):
            m.encode(msg)


# ---- every bounded field of every kind -----------------------------------------------------------


def _bounded_fields(cls: type, path: tuple = ()) -> list[tuple[tuple, Any, dataclasses.Field]]:
    """(path, type, field) of every string, bytes, list, map and free-axis array field, nested included."""
    out = []
    hints = m._hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        p = path + (f.name,)
        if "array" in f.metadata:
            if None in f.metadata["array"].shape:
                out.append((p, tp, f))
        elif dataclasses.is_dataclass(tp):
            out += _bounded_fields(tp, p)
        elif tp in (str, bytes) or get_origin(tp) in (list, dict):
            out.append((p, tp, f))
    return out


def _over(tp: Any, f: dataclasses.Field) -> Any:
    """An encoded value one over the field's bound."""
    if "array" in f.metadata:
        spec = f.metadata["array"]
        shape = list(spec.limits())
        shape[spec.shape.index(None)] += 1
        return [spec.dtype, shape, b""]  # declared size only: refused before the data are looked at
    n = m._max_len(f, tp) + 1
    if tp is str:
        return "x" * n
    if tp is bytes:
        return bytes(n)
    if get_origin(tp) is list:
        (item,) = get_args(tp)
        return [_env_value(item)] * n
    _, vt = get_args(tp)
    return {f"k{i}": _env_value(vt) for i in range(n)}


def _env_value(tp: Any) -> Any:
    if dataclasses.is_dataclass(tp):  # a valid encoded instance, e.g. a ScanGeometry
        return msgpack.unpackb(msgpack.packb(m._enc_dc(tp(), tp, "x"), use_bin_type=True), raw=False)
    if get_origin(tp) is tuple:
        return ["s", 1.0]
    return {float: 1.0, str: "v", int: 1}.get(tp, 1.0)


CASES = [(cls, p, tp, f) for cls in m.ALL_MESSAGES for p, tp, f in _bounded_fields(cls)]


@pytest.mark.parametrize("cls,path,tp,f", CASES, ids=[f"{c.KIND}.{'.'.join(p)}" for c, p, _, _ in CASES])
def test_every_bounded_field_refuses_one_over_its_bound(cls, path, tp, f):
    env = _env(cls())
    node = env["m"]
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = _over(tp, f)
    bound = str(f.metadata["array"].limits()) if "array" in f.metadata else str(m._max_len(f, tp))
    dotted = re_escape(".".join((cls.__name__,) + path))
    with pytest.raises(m.DecodeError, match=rf"{dotted}.*limit {re_escape(bound)}"):
        m.decode(_pack(env))


def re_escape(s: str) -> str:
    import re

    return re.escape(s)


def test_schema_free_values_are_bounded():
    env = _env(m.SimTruth())
    for payload, why in (
        ({"a": [[[[[[[[0]]]]]]]]}, "nesting"),
        ({"a": [0] * 257}, "257 entries"),
        ({f"k{i}": [0] * 200 for i in range(6)}, "values and keys"),
        ({"a": "x" * 257}, "characters"),
        ({"a": msgpack.ExtType(1, b"x")}, "unsupported"),
    ):
        env["m"]["payload"] = payload
        with pytest.raises(m.DecodeError, match=why):
            m.decode(_pack(env), m.SimTruth)
    env["m"]["payload"] = {"time": 1.0, "q": [0.0] * 5, "deep": [[[[[[1]]]]]]}
    assert m.decode(_pack(env), m.SimTruth).payload["deep"] == [[[[[[1]]]]]]
    with pytest.raises(m.EncodeError, match="keys must be strings"):  # msgpack would send it, decode refuse it
        m.encode(m.SimTruth(payload={"a": {1: 2}}))


def test_every_array_field_has_a_bound_on_every_axis():
    with pytest.raises(TypeError, match="max_shape"):
        m.arr("uint8", None, 3)
    for cls in m.ALL_MESSAGES:
        for f in dataclasses.fields(cls):
            if "array" in f.metadata:
                spec = f.metadata["array"]
                assert len(spec.limits()) == len(spec.shape) and spec.max_size() <= spec.max_elems


# ---- the size bound -----------------------------------------------------------------------------


def _largest(tp: Any, f: dataclasses.Field | None) -> Any:
    """A value at every bound of its field (4-byte characters, full lists and maps, largest arrays)."""
    if f is not None and "array" in f.metadata:
        spec = f.metadata["array"]
        shape = list(spec.limits())
        while math.prod(shape) > spec.max_elems:  # the element bound is the tighter one
            i = int(np.argmax(shape))
            shape[i] = max(1, spec.max_elems // math.prod(shape[:i] + shape[i + 1 :]))
        return np.zeros(shape, np.dtype(spec.dtype))
    if dataclasses.is_dataclass(tp):
        hints = m._hints(tp)
        return tp(**{g.name: _largest(hints[g.name], g) for g in dataclasses.fields(tp)})
    origin = get_origin(tp)
    if origin is list:
        (item,) = get_args(tp)
        one = _largest(item, None)
        return [one] * m._max_len(f, tp)
    if origin is tuple:
        return tuple(_largest(a, None) for a in get_args(tp))
    if origin is dict:
        _, vt = get_args(tp)
        n = m._max_len(f, tp)
        if vt is Any:  # as many long strings as the node budget allows
            n = min(n, (m.MAX_ANY_NODES - 1) // 2)
            return {f"{i:04d}".ljust(m.MAX_ID_CHARS, BIG_CHAR): BIG_CHAR * m.MAX_ID_CHARS for i in range(n)}
        return {f"{i:04d}".ljust(m.MAX_ID_CHARS, BIG_CHAR): _largest(vt, None) for i in range(n)}
    if tp is float:
        return -1.2345678901234567e300
    if tp is int:
        return -(2**63)
    if tp is bool:
        return True
    if tp is str:
        return BIG_CHAR * m._max_len(f, tp)
    if tp is bytes:
        return b"\xff" * m._max_len(f, tp)
    raise TypeError(tp)


@pytest.mark.parametrize("cls", m.ALL_MESSAGES, ids=lambda c: c.KIND)
def test_the_largest_valid_message_fits_its_size_bound(cls):
    msg = _largest(cls, None)
    data = m.encode(msg)
    assert len(data) <= m.max_encoded_bytes(cls)
    assert len(data) > 0.3 * m.max_encoded_bytes(cls)  # and the bound is not loose by much
    m.decode(data, cls)


def test_size_bounds_separate_bulk_data_from_control_messages():
    mib = 1024 * 1024
    assert m.max_encoded_bytes(m.CScan) >= 64 * mib and m.max_encoded_bytes(m.BScan) >= 64 * mib
    assert m.max_encoded_bytes(m.CameraFrame) >= 48 * mib
    for cls in (
        m.EStop,
        m.OperatorCommand,
        m.Goal,
        m.GoalReply,
        m.VolumeRequest,
        m.RobotCommand,
        m.RobotState,
        m.SupervisorStop,
        m.ToolDetection,
        m.Calibration,
    ):
        assert m.max_encoded_bytes(cls) < 128 * 1024, cls
    assert max(m.max_encoded_bytes(c) for c in m.ALL_MESSAGES) <= m.MAX_MESSAGE_BYTES


def test_an_oversized_container_is_refused_from_its_length_prefix():
    """msgpack refuses a list longer than any valid message holds from its length prefix, before building it."""
    env = _env(m.EStop())
    env["m"]["header"]["stamps"] = [["s", 1.0]] * 100_000
    with pytest.raises(m.DecodeError, match=r"exceeds the limit of any valid message \(100000 exceeds max_array_len"):
        m.decode(_pack(env))
