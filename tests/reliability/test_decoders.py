"""Property-based fuzzing of every message decoder: bad bytes only ever raise ``DecodeError``.

For every kind in ``ALL_MESSAGES``: random bytes, random msgpack documents, every truncation of
a valid encoding, single-byte corruptions, and envelopes mutated in targeted ways (wrong kind or
version, fields replaced by arbitrary values, missing or unknown fields, NaN and infinities,
wrong dtype or shape, huge declared sizes, deep nesting).  The property is the same for all:
``decode`` either raises ``messages.DecodeError`` or returns an object that conforms to the
schema (right type, finite where the schema says so, arrays of the declared dtype and shape).
Any other exception fails the test, and hypothesis prints the payload that caused it.
"""

from __future__ import annotations

import math
import os

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shared import messages as m

from .fuzz import envelope, msgpack_values, mutated_payload, pack, schema_problems, valid_message

#: Examples per kind and test; the default keeps the suite fast, EYESURG_FUZZ_EXAMPLES=2000 digs deeper.
N = int(os.environ.get("EYESURG_FUZZ_EXAMPLES", "15"))
_HC = [HealthCheck.too_slow, HealthCheck.data_too_large]
FUZZ = settings(max_examples=N, deadline=None, suppress_health_check=_HC)
KINDS = pytest.mark.parametrize("cls", m.ALL_MESSAGES, ids=lambda c: c.KIND)


def check(payload: object, cls: type[m.Message] | None) -> m.Message | None:
    """Decode; only DecodeError may escape, and anything decoded must conform to its schema."""
    try:
        out = m.decode(payload, cls)  # type: ignore[arg-type]
    except m.DecodeError as exc:
        assert str(exc), "a DecodeError must say what is wrong"
        return None
    if cls is not None:
        assert type(out) is cls
    problems = schema_problems(out)
    assert not problems, problems
    return out


@KINDS
@FUZZ
@given(data=st.data())
def test_valid_messages_round_trip_and_conform(cls, data):
    msg = data.draw(valid_message(cls))
    out = check(m.encode(msg), cls)
    assert out is not None
    assert m.encode(out) == m.encode(msg)


@KINDS
@FUZZ
@given(payload=st.binary(max_size=512))
def test_random_bytes(cls, payload):
    check(payload, cls)
    check(payload, None)


@KINDS
@FUZZ
@given(doc=msgpack_values)
def test_random_msgpack_documents(cls, doc):
    check(pack(doc), cls)
    check(pack({"k": cls.KIND, "v": cls.VERSION, "m": doc}), cls)


@KINDS
@FUZZ
@given(data=st.data())
def test_every_truncation_of_a_valid_encoding_is_rejected(cls, data):
    full = m.encode(data.draw(valid_message(cls)))
    cut = data.draw(st.integers(0, len(full) - 1))
    assert check(full[:cut], cls) is None
    assert check(memoryview(full)[:cut], None) is None


@KINDS
@FUZZ
@given(data=st.data())
def test_corrupted_bytes(cls, data):
    buf = bytearray(m.encode(data.draw(valid_message(cls))))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(buf) - 1))
        buf[i] = data.draw(st.integers(0, 255))
    check(bytes(buf), cls)
    check(buf, None)


@KINDS
@settings(max_examples=3 * N, deadline=None, suppress_health_check=_HC)
@given(data=st.data())
def test_mutated_envelopes(cls, data):
    payload = data.draw(mutated_payload(cls))
    check(payload, cls)
    check(payload, None)


# ---- specific hazards, one example each --------------------------------------------------------


@pytest.mark.parametrize("version", [0, 2, -1, True, 1.0, "1", None])
def test_wrong_versions_are_rejected(version):
    env = envelope(m.EStop(reason="x"))
    env["v"] = version
    with pytest.raises(m.DecodeError, match="version"):
        m.decode(pack(env), m.EStop)


def test_wrong_kind_is_rejected_even_if_it_decodes():
    with pytest.raises(m.DecodeError, match="expected 'robot_command'"):
        m.decode(m.encode(m.Goal()), m.RobotCommand)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize(
    "cls,path",
    [
        (m.ToolDetection, ("confidence",)),
        (m.RobotCommand, ("solve_time_s",)),
        (m.RobotCommand, ("header", "capture_time")),
        (m.BScan, ("geometry", "depth_spacing_m")),
    ],
)
def test_nonfinite_scalars_are_rejected(cls, path, value):
    env = envelope(cls())
    node = env["m"]
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    with pytest.raises(m.DecodeError, match="non-finite"):
        m.decode(pack(env), cls)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nonfinite_array_elements_are_rejected(bad):
    for cls, field in [(m.RobotCommand, "qd"), (m.ToolDetection, "tip_px"), (m.Goal, "px"), (m.Calibration, "R")]:
        env = envelope(cls())
        dtype, shape, data = env["m"][field]
        a = np.frombuffer(data, dtype=np.dtype(dtype)).copy()
        a.flat[0] = bad
        env["m"][field] = [dtype, shape, a.tobytes()]
        with pytest.raises(m.DecodeError, match="NaN or infinity|infinity"):
            m.decode(pack(env), cls)


def test_infinity_is_rejected_even_where_nan_is_allowed():
    env = envelope(
        m.BScanPerception(
            ilm_row=np.full(3, np.nan, np.float32), rpe_row=np.zeros(3, np.float32), layer_valid=np.zeros(3, bool)
        )
    )
    assert np.isnan(m.decode(pack(env), m.BScanPerception).ilm_row).all()
    dtype, shape, _ = env["m"]["ilm_row"]
    env["m"]["ilm_row"] = [dtype, shape, np.array([1, np.inf, 2], np.float32).tobytes()]
    with pytest.raises(m.DecodeError, match="infinity"):
        m.decode(pack(env), m.BScanPerception)
    env2 = envelope(m.TaskState())
    env2["m"]["tip_to_ilm_m"] = math.inf
    with pytest.raises(m.DecodeError, match="non-finite"):
        m.decode(pack(env2), m.TaskState)


@pytest.mark.parametrize("shape", [[2**31, 2**31, 3], [2**26 + 1, 1, 3], [2**64 - 1, 1, 3], [0, 2**63 - 1, 3]])
def test_huge_declared_array_sizes_are_rejected_without_allocating(shape):
    env = envelope(m.CameraFrame())
    env["m"]["image"] = ["|u1", shape, b""]
    with pytest.raises(m.DecodeError):
        m.decode(pack(env), m.CameraFrame)


@pytest.mark.parametrize(
    "header",
    [
        b"\xdd\xff\xff\xff\xff",
        b"\xdf\xff\xff\xff\xff",
        b"\xc6\xff\xff\xff\xff",
        b"\xdb\xff\xff\xff\xff",
        b"\xc9\xff\xff\xff\xff\x05",
    ],
)
def test_huge_declared_msgpack_lengths_are_rejected(header):
    """msgpack container and bin/str/ext headers that claim 4 GiB of content in a few bytes."""
    with pytest.raises(m.DecodeError):
        m.decode(header, m.BScan)


def test_oversized_payload_is_rejected_before_parsing():
    big = bytes(m.MAX_MESSAGE_BYTES + 1)
    with pytest.raises(m.DecodeError, match="exceeds"):
        m.decode(big, m.BScan)


@pytest.mark.parametrize("depth", [100, 1000, 100_000])
def test_deep_nesting_is_rejected_or_bounded(depth):
    nested = b"\x91" * depth + b"\xc0"  # [[[...[nil]...]]]
    with pytest.raises(m.DecodeError):
        m.decode(nested, m.SimTruth)
    env = envelope(m.SimTruth())
    x = None
    for _ in range(min(depth, 500)):
        x = [x]
    env["m"]["payload"] = {"deep": x}
    check(pack(env), m.SimTruth)  # the one schema-free field: accepted, but only as data
    env2 = envelope(m.Goal())
    env2["m"]["px"] = x
    with pytest.raises(m.DecodeError):
        m.decode(pack(env2), m.Goal)


@pytest.mark.parametrize("payload", ["text", None, 42, [1, 2], {"k": "goal"}])
def test_non_bytes_payloads_are_rejected(payload):
    with pytest.raises(m.DecodeError, match="bytes"):
        m.decode(payload, m.Goal)  # type: ignore[arg-type]


def test_invalid_utf8_and_ext_types_are_rejected():
    env = envelope(m.OperatorCommand(action="start"))
    raw = pack(env).replace(b"start", b"st\xffrt")
    with pytest.raises(m.DecodeError):
        m.decode(raw, m.OperatorCommand)
    env["m"]["action"] = msgpack.ExtType(5, b"start")
    with pytest.raises(m.DecodeError):
        m.decode(pack(env), m.OperatorCommand)
