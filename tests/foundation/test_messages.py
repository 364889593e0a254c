"""Message schemas: round trips, and rejection of bad payloads with the one error type."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from shared import messages as m


@pytest.mark.parametrize("cls", m.ALL_MESSAGES)
def test_every_message_round_trips_with_defaults(cls):
    msg = cls()
    msg.header.stamp("a", 1.5)
    out = m.decode(m.encode(msg), cls)
    assert type(out) is cls
    assert out.header.stamps == [("a", 1.5)]


def test_bscan_round_trip_keeps_pixels_and_geometry():
    img = np.random.default_rng(0).integers(0, 255, (1024, 512), dtype=np.uint8)
    g = m.ScanGeometry(x0_px=np.array([320.0, 240.0]), dx_px=np.array([80.0, -30.0]), n_alines=512)
    msg = m.BScan(image=img, geometry=g)
    msg.header = m.Header("oct", 7, 12.5, [("oct:acquired", 12.6)])
    out = m.decode(m.encode(msg), m.BScan)
    assert np.array_equal(out.image, img)
    assert out.header.seq == 7 and out.header.capture_time == 12.5
    assert np.allclose(out.geometry.dx_px, [80.0, -30.0])
    assert not out.image.flags.writeable  # zero-copy view of the received buffer


def test_geometry_maps_columns_to_the_scan_line():
    g = m.ScanGeometry(x0_px=np.array([100.0, 50.0]), dx_px=np.array([10.0, 0.0]), n_alines=4)
    assert np.allclose(g.column_to_image_px(0), [100 - 7.5, 50])
    assert np.allclose(g.column_to_image_px(3), [100 + 7.5, 50])


def test_nan_allowed_only_where_declared():
    t = m.TaskState()
    assert math.isnan(m.decode(m.encode(t), m.TaskState).tip_to_ilm_m)
    p = m.BScanPerception(
        ilm_row=np.array([np.nan, 1.0], np.float32), rpe_row=np.zeros(2, np.float32), layer_valid=np.zeros(2, bool)
    )
    assert np.isnan(m.decode(m.encode(p), m.BScanPerception).ilm_row[0])
    body = _envelope(m.ToolDetection())
    body["m"]["tip_px"] = ["<f8", [2], np.array([np.nan, 1.0]).tobytes()]
    with pytest.raises(m.DecodeError, match="NaN"):
        m.decode(_pack(body), m.ToolDetection)
    body = _envelope(m.RobotCommand())
    body["m"]["solve_time_s"] = math.inf
    with pytest.raises(m.DecodeError, match="non-finite"):
        m.decode(_pack(body), m.RobotCommand)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize(
    "make",
    [
        lambda x: m.ToolDetection(tip_px=np.array([x, 1.0])),
        lambda x: m.ToolDetection(confidence=x),
        lambda x: m.RobotCommand(qd=np.array([0.0, 0.0, x, 0.0, 0.0])),
        lambda x: m.RobotCommand(header=m.Header(capture_time=x)),
        lambda x: m.RobotCommand(header=m.Header(stamps=[("a", x)])),
        lambda x: m.Calibration(rms_residual_px=x),
        lambda x: m.Calibration(R=np.array([[x, 0.0], [0.0, 1.0]])),
        lambda x: m.BScan(geometry=m.ScanGeometry(depth_spacing_m=x)),
        lambda x: m.CScan(geometries=[m.ScanGeometry(), m.ScanGeometry(dx_px=np.array([x, 0.0]))]),
        lambda x: m.ServiceStatus(pub_hz={"bscan": x}),
        lambda x: m.TrialRecord(metrics={"error_m": x}),
        lambda x: m.CameraFrame(image=np.full((2, 2, 3), x)),  # float NaN cannot become uint8
    ],
    ids=[
        "array",
        "scalar",
        "qd",
        "capture_time",
        "stamp",
        "calibration_rms",
        "calibration_R",
        "nested",
        "list_of_nested",
        "dict_value",
        "metrics",
        "to_int_array",
    ],
)
def test_encode_refuses_what_decode_would_refuse(make, bad):
    msg = make(bad)
    with pytest.raises(m.EncodeError):
        m.encode(msg)
    body = _envelope(make(0.5))  # the same message with a finite value encodes, and decodes
    m.decode(_pack(body), type(msg))


def test_encode_refuses_infinity_where_nan_is_allowed():
    assert math.isnan(m.decode(m.encode(m.RobotState(rcm_error_m=math.nan)), m.RobotState).rcm_error_m)
    for msg in (
        m.RobotState(rcm_error_m=math.inf),
        m.TaskState(tip_to_goal_m=-math.inf),
        m.RobotState(rcm_m=np.array([0.0, math.inf, 0.0])),
        m.BScanPerception(ilm_row=np.array([math.inf], np.float32)),
    ):
        with pytest.raises(m.EncodeError, match="infinity|non-finite"):
            m.encode(msg)


def test_encode_wrong_values_raise_encode_error_only():
    for msg in (
        m.ToolDetection(confidence="high"),
        m.ToolDetection(frame_seq=math.nan),  # type: ignore[arg-type]
        m.ToolDetection(tip_px=np.zeros(3)),
        m.Goal(px=np.array(["a", "b"])),
    ):
        with pytest.raises(m.EncodeError):
            m.encode(msg)


def _envelope(msg: m.Message) -> dict:
    return msgpack.unpackb(m.encode(msg), raw=False)


def _pack(env: dict) -> bytes:
    return msgpack.packb(env, use_bin_type=True)


def test_rejections():
    good = m.ToolDetection(tip_px=np.array([1.0, 2.0]))
    data = m.encode(good)
    cases = {
        "truncated": data[:-5],
        "garbage": b"\xc1\xff\x00",
        "empty": b"",
        "not an envelope": msgpack.packb([1, 2, 3]),
    }
    env = _envelope(good)
    env_v = dict(env, v=99)
    cases["wrong version"] = _pack(env_v)
    env_k = dict(env, k="nope")
    cases["unknown kind"] = _pack(env_k)
    body = dict(env["m"])
    body["tip_px"] = ["<f8", [3], b"\x00" * 24]
    cases["wrong shape"] = _pack(dict(env, m=body))
    body2 = dict(env["m"])
    body2["tip_px"] = ["<f8", [2], b"\x00" * 8]
    cases["short data"] = _pack(dict(env, m=body2))
    body3 = dict(env["m"])
    body3["confidence"] = "high"
    cases["wrong type"] = _pack(dict(env, m=body3))
    body4 = dict(env["m"])
    body4.pop("visible")
    cases["missing field"] = _pack(dict(env, m=body4))
    body5 = dict(env["m"], extra=1)
    cases["unknown field"] = _pack(dict(env, m=body5))
    body6 = dict(env["m"])
    body6["tip_px"] = ["<i4", [2], b"\x00" * 8]
    cases["wrong dtype"] = _pack(dict(env, m=body6))
    for name, payload in cases.items():
        with pytest.raises(m.DecodeError):
            m.decode(payload, m.ToolDetection)
        print("rejected", name)


def test_wrong_kind_for_expected_type():
    with pytest.raises(m.DecodeError, match="expected"):
        m.decode(m.encode(m.EStop()), m.Goal)


def test_huge_declared_array_is_rejected_before_allocation():
    env = _envelope(m.BScan())
    env["m"]["image"] = ["|u1", [100000, 100000], b""]
    with pytest.raises(m.DecodeError, match="exceed|bytes"):
        m.decode(_pack(env), m.BScan)


def test_derived_header_inherits_stamps():
    h = m.Header("oct", 3, 1.0, [("oct:acquired", 1.1)])
    d = h.derived("inference", 9)
    d.stamp("inference:done", 1.2)
    assert d.capture_time == 1.0 and d.seq == 9 and [s for s, _ in d.stamps] == ["oct:acquired", "inference:done"]
    assert h.stamps == [("oct:acquired", 1.1)]
