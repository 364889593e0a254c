"""Typed, versioned msgpack messages for every topic of the system.

Each message is a dataclass with a ``KIND`` and a ``VERSION``; ``encode`` turns it into bytes and
``decode`` turns bytes back into the same dataclass, validating everything on the way: kind,
version, field names and types, array dtype and shape, finiteness of floats.  Any problem raises
``DecodeError`` (and only that), so a service can count bad input and keep running.  ``encode``
refuses, with ``EncodeError``, what ``decode`` would refuse (NaN or infinity where not allowed,
arrays over the size limit), so a service never publishes a message its receivers drop.

Every field is bounded, so a valid message is also a small enough one: strings (``MAX_ID_CHARS``
for identifiers, ``MAX_TEXT_CHARS`` for text a person reads), bytes, lists and maps (``MAX_ITEMS``
entries unless the field says otherwise; ``MAX_STAMPS`` header stamps), the schema-free values of
``SimTruth`` (``MAX_ANY_NODES``, ``MAX_ANY_DEPTH``) and every dimension of every array.  From these
bounds ``max_encoded_bytes(cls)`` is an upper bound on the encoding of any valid message of a kind:
the bus refuses bigger payloads before decoding them, and so does ``decode`` when told the kind.
``docs/wire-format.md`` lists every kind with its fields and bounds.

Arrays travel as raw bytes with dtype and shape: the encoder hands msgpack a memoryview of a
C-contiguous array (one copy, into the packed buffer) and the decoder wraps the received buffer
with ``np.frombuffer`` (no copy; the array is read-only).

Every message carries a ``Header``: source, sequence number, capture time (s, the capturing
host's wall clock) and a list of ``(stage, time)`` stamps that each hop appends, so the latency of
every stage can be computed downstream.  A message derived from another (a detection from a
frame) inherits its upstream's stamps, so one list tells the whole path.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar, Union, cast, get_args, get_origin, get_type_hints

import msgpack
import numpy as np

MAX_MESSAGE_BYTES = 256 * 1024 * 1024
MAX_STAMPS = 64
MAX_ID_CHARS = 256  # identifiers: sources, stages, names, codes, states, map keys
MAX_TEXT_CHARS = 4096  # what a person reads: messages, reasons, notes
MAX_ITEMS = 256  # entries of a list or map field that declares no bound of its own
MAX_INFO_ITEMS = 64  # entries of a service's free-form status info
MAX_ANY_NODES = 1024  # values (and keys) in the schema-free part of a message
MAX_ANY_DEPTH = 8
MAX_IMAGE_SIDE = 4096  # camera frames, px
MAX_ALINES = 8192  # B-scan columns
MAX_DEPTH_PX = 8192  # B-scan rows
MAX_SLICES = 512  # C-scan slices
MAX_JPEG_BYTES = 16 * 1024 * 1024


class DecodeError(ValueError):
    """Raised for any payload that is not a valid message of the expected kind."""


class EncodeError(ValueError):
    """Raised when a message cannot be encoded: wrong field type or shape, or a value that ``decode``
    would refuse (NaN or infinity where not allowed, too large), so nothing undecodable is sent."""


@dataclass(frozen=True)
class ArraySpec:
    """Allowed dtype and shape of an ndarray field; ``None`` in the shape means any length up to
    the same axis of ``max_shape`` (a fixed length is its own maximum)."""

    dtype: str
    shape: tuple[int | None, ...]
    finite: bool = True
    max_elems: int = 64 * 1024 * 1024
    max_shape: tuple[int, ...] = ()

    def limits(self) -> tuple[int, ...]:
        """The largest length of each axis."""
        return tuple(s if s is not None else self.max_shape[i] for i, s in enumerate(self.shape))

    def max_size(self) -> int:
        """The most elements an array of this spec holds."""
        return min(math.prod(self.limits()), self.max_elems)


def arr(dtype: str, *shape: int | None, finite: bool = True, max_shape: tuple[int, ...] = (), **kw: Any) -> Any:
    """Declare an ndarray field: ``image: np.ndarray = arr("uint8", None, None, 3, max_shape=(4096, 4096, 3))``.

    Every free axis (``None``) needs its bound in ``max_shape``."""
    if any(s is None for s in shape) and len(max_shape) != len(shape):
        raise TypeError(f"array of shape {shape} needs a max_shape with one bound per axis")
    spec = ArraySpec(np.dtype(dtype).str, tuple(shape), finite, max_shape=tuple(max_shape))
    return field(metadata={"array": spec}, **kw)


def text(default: str = "", max_chars: int = MAX_TEXT_CHARS) -> Any:
    """A string field a person reads (a message, a reason); identifiers take ``MAX_ID_CHARS``."""
    return field(default=default, metadata={"max_len": max_chars})


def bounded(max_len: int, **kw: Any) -> Any:
    """A string, bytes, list or map field with its own bound (characters, bytes or entries)."""
    return field(metadata={"max_len": max_len}, **kw)


def nan_ok(**kw: Any) -> Any:
    """A float field where NaN means 'not available' (infinities are still rejected)."""
    return field(metadata={"nan_ok": True}, **kw)


@dataclass
class Header:
    source: str = ""
    seq: int = 0
    capture_time: float = 0.0
    stamps: list[tuple[str, float]] = bounded(MAX_STAMPS, default_factory=list)

    def stamp(self, stage: str, t: float) -> None:
        if len(self.stamps) < MAX_STAMPS:
            self.stamps.append((stage, float(t)))

    def stamp_time(self, stage: str) -> float | None:
        for name, t in reversed(self.stamps):
            if name == stage:
                return t
        return None

    def derived(self, source: str, seq: int) -> Header:
        """Header for a message computed from the one carrying this header."""
        return Header(source, seq, self.capture_time, list(self.stamps))


# --------------------------------------------------------------------------------------------
# The schemas
# --------------------------------------------------------------------------------------------


@dataclass
class Message:
    KIND: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1
    header: Header = field(default_factory=Header)


@dataclass
class CameraFrame(Message):
    KIND: ClassVar[str] = "camera_frame"
    VERSION: ClassVar[int] = 3
    image: np.ndarray = arr(
        "uint8",
        None,
        None,
        3,
        max_shape=(MAX_IMAGE_SIDE, MAX_IMAGE_SIDE, 3),
        default_factory=lambda: np.zeros((1, 1, 3), np.uint8),
    )
    exposure_s: float = 0.0
    magnification: float = 0.0  # the zoom the camera driver reported (0: not reported)
    # [u, v] the zoom scales the image about, as measured at zoom changes (empty: not measured yet)
    zoom_centre_px: np.ndarray = arr("float64", None, max_shape=(2,), default_factory=lambda: np.zeros(0))


@dataclass
class JpegImage(Message):
    """A preview for the browser: ``view`` is "microscope" or "bscan"."""

    KIND: ClassVar[str] = "jpeg"
    view: str = "microscope"
    jpeg: bytes = bounded(MAX_JPEG_BYTES, default=b"")
    width: int = 0
    height: int = 0


@dataclass
class ScanGeometry:
    """The galvo scan that produced a B-scan and how its pixels map to the microscope image.

    Column c of the B-scan lies at ``x0_px + t * dx_px`` in the microscope image, with
    ``t = -1 + (2c + 1) / n_alines``; row r lies ``r * depth_spacing_m`` below the zero-delay plane.
    """

    x0_px: np.ndarray = arr("float64", 2, default_factory=lambda: np.zeros(2))
    dx_px: np.ndarray = arr("float64", 2, default_factory=lambda: np.array([1.0, 0.0]))
    v0: np.ndarray = arr("float64", 2, default_factory=lambda: np.zeros(2))
    dv: np.ndarray = arr("float64", 2, default_factory=lambda: np.zeros(2))
    aline_spacing_m: float = 5.3e-6
    depth_spacing_m: float = 2.6e-6
    n_alines: int = 512
    n_depth: int = 1024
    start_time: float = 0.0
    end_time: float = 0.0
    tracking: bool = False  # the scan follows a fresh tool detection
    stale: bool = False  # held from an old detection
    slice_offset_m: float = 0.0  # perpendicular offset (C-scan slices)

    def column_to_image_px(self, col: float) -> np.ndarray:
        t = -1.0 + (2.0 * col + 1.0) / self.n_alines
        return self.x0_px + t * self.dx_px


@dataclass
class BScan(Message):
    KIND: ClassVar[str] = "bscan"
    image: np.ndarray = arr(
        "uint8", None, None, max_shape=(MAX_DEPTH_PX, MAX_ALINES), default_factory=lambda: np.zeros((1, 1), np.uint8)
    )
    geometry: ScanGeometry = field(default_factory=ScanGeometry)


@dataclass
class CScan(Message):
    """A volume: slices parallel to the tool axis, ``slice_spacing_m`` apart, centred on the tool."""

    KIND: ClassVar[str] = "cscan"
    volume: np.ndarray = arr(
        "uint8",
        None,
        None,
        None,
        max_shape=(MAX_SLICES, MAX_DEPTH_PX, MAX_ALINES),
        default_factory=lambda: np.zeros((1, 1, 1), np.uint8),
    )
    geometries: list[ScanGeometry] = bounded(MAX_SLICES, default_factory=list)
    slice_spacing_m: float = 13.6e-6
    request_id: str = ""


@dataclass
class VolumeRequest(Message):
    KIND: ClassVar[str] = "volume_request"
    n_slices: int = 21
    slice_spacing_m: float = 13.6e-6
    request_id: str = ""


@dataclass
class ToolDetection(Message):
    """Needle tip and base in the microscope image (px, [u, v]) from the microscope network."""

    KIND: ClassVar[str] = "tool_detection"
    VERSION: ClassVar[int] = 4
    tip_px: np.ndarray = arr("float64", 2, default_factory=lambda: np.zeros(2))
    base_px: np.ndarray = arr("float64", 2, default_factory=lambda: np.zeros(2))
    confidence: float = 0.0
    visible: bool = False
    frame_seq: int = 0
    image_width: int = 640
    image_height: int = 480
    model_version: str = ""
    magnification: float = 0.0  # the zoom of the frame it came from (0: not reported)
    zoom_centre_px: np.ndarray = arr("float64", None, max_shape=(2,), default_factory=lambda: np.zeros(0))  # frame's
    # The tip was not seen and stands where the confident base and the needle's last seen axis put it: good
    # enough to steer the scan plane and the servo across a glare, never to learn from or to end a search.
    tip_estimated: bool = False
    base_confidence: float = 0.0  # the network's confidence in the base (0 to 1)


@dataclass
class BScanPerception(Message):
    """What the B-scan networks saw in one B-scan, with the geometry of that B-scan.

    ``tip_px``/``base_px`` are [column, row]; ``ilm_row``/``rpe_row`` hold one row per A-line,
    meaningful where ``layer_valid`` is true.
    """

    KIND: ClassVar[str] = "bscan_perception"
    tip_px: np.ndarray = arr("float64", 2, default_factory=lambda: np.zeros(2))
    base_px: np.ndarray = arr("float64", 2, default_factory=lambda: np.zeros(2))
    tool_confidence: float = 0.0
    tool_visible: bool = False
    ilm_row: np.ndarray = arr(
        "float32", None, finite=False, max_shape=(MAX_ALINES,), default_factory=lambda: np.zeros(0, np.float32)
    )
    rpe_row: np.ndarray = arr(
        "float32", None, finite=False, max_shape=(MAX_ALINES,), default_factory=lambda: np.zeros(0, np.float32)
    )
    layer_valid: np.ndarray = arr("bool", None, max_shape=(MAX_ALINES,), default_factory=lambda: np.zeros(0, bool))
    geometry: ScanGeometry = field(default_factory=ScanGeometry)
    bscan_seq: int = 0
    model_version: str = ""


@dataclass
class RobotState(Message):
    KIND: ClassVar[str] = "robot_state"
    q: np.ndarray = arr("float64", 5, default_factory=lambda: np.zeros(5))
    qd: np.ndarray = arr("float64", 5, default_factory=lambda: np.zeros(5))
    tip_m: np.ndarray = arr("float64", 3, default_factory=lambda: np.zeros(3))
    needle_dir: np.ndarray = arr("float64", 3, default_factory=lambda: np.array([0.0, 0.0, -1.0]))
    twist: np.ndarray = arr("float64", 6, default_factory=lambda: np.zeros(6))
    operating_state: str = "DISABLED"
    mode: str = "hold"
    rcm_m: np.ndarray = arr("float64", 3, finite=False, default_factory=lambda: np.full(3, np.nan))
    rcm_error_m: float = nan_ok(default=math.nan)
    estop: bool = False


@dataclass
class RobotCommand(Message):
    """The joint velocity sent to the robot driver, after the supervisor.

    ``bscan_seq``/``frame_seq`` name the perception that this command was computed from, and
    the header carries that perception's stamps, so end-to-end latency is visible.
    """

    KIND: ClassVar[str] = "robot_command"
    qd: np.ndarray = arr("float64", 5, default_factory=lambda: np.zeros(5))
    mode: str = "hold"
    bscan_seq: int = -1
    frame_seq: int = -1
    solve_time_s: float = 0.0
    supervised: bool = True


GOAL_VIEWS = ("microscope", "bscan")


@dataclass
class Goal(Message):
    """An operator's click: ``view`` "microscope" ([u, v] px) or "bscan" ([column, row] px)."""

    KIND: ClassVar[str] = "goal"
    view: str = "microscope"
    px: np.ndarray = arr("float64", 2, default_factory=lambda: np.zeros(2))
    bscan_seq: int = -1


@dataclass
class GoalReply(Message):
    KIND: ClassVar[str] = "goal_reply"
    accepted: bool = False
    message: str = text()


OPERATOR_ACTIONS = (
    "confirm_entry",
    "start",
    "pause",
    "resume",
    "abort",
    "retract",
    "reset",
    "new_trial",
)


@dataclass
class OperatorCommand(Message):
    KIND: ClassVar[str] = "operator_command"
    action: str = "pause"
    note: str = text()


@dataclass
class EStop(Message):
    KIND: ClassVar[str] = "estop"
    engaged: bool = True
    reason: str = text()


@dataclass
class SupervisorStop(Message):
    KIND: ClassVar[str] = "supervisor_stop"
    code: str = ""
    message: str = text()
    latched: bool = False


@dataclass
class TaskState(Message):
    KIND: ClassVar[str] = "task_state"
    VERSION: ClassVar[int] = 2
    #: The states in which the robot moves the needle only along its own axis (the OCT holds its scan line).
    AXIAL_STATES: ClassVar[frozenset[str]] = frozenset({"insert", "inject", "retract"})
    state: str = "idle"
    waiting_for: str = ""
    message: str = text()
    last_stop: str = text()
    microscope_goal_px: np.ndarray = arr("float64", 2, finite=False, default_factory=lambda: np.full(2, np.nan))
    bscan_goal_px: np.ndarray = arr("float64", 2, finite=False, default_factory=lambda: np.full(2, np.nan))
    tip_to_ilm_m: float = nan_ok(default=math.nan)
    tip_to_goal_m: float = nan_ok(default=math.nan)
    trial_id: str = ""
    durations_s: dict[str, float] = field(default_factory=dict)
    recoveries: dict[str, int] = field(default_factory=dict)  # what the workflow recovered from this trial, by kind


@dataclass
class Calibration(Message):
    """Galvo calibration X = R V + T (X in microscope px, V in volts)."""

    KIND: ClassVar[str] = "calibration"
    R: np.ndarray = arr("float64", 2, 2, default_factory=lambda: np.eye(2))
    T: np.ndarray = arr("float64", 2, default_factory=lambda: np.zeros(2))
    rig_id: str = ""
    created_unix: float = 0.0
    rms_residual_px: float = 0.0
    max_residual_px: float = 0.0
    n_points: int = 0
    status: str = "missing"  # "ok", "missing", "stale", "invalid"
    message: str = text()


@dataclass
class ServiceStatus(Message):
    """Periodic health of one service: rates (Hz) of what it publishes and receives."""

    KIND: ClassVar[str] = "service_status"
    service: str = ""
    pid: int = 0
    started_unix: float = 0.0
    pub_hz: dict[str, float] = field(default_factory=dict)
    sub_hz: dict[str, float] = field(default_factory=dict)
    decode_errors: int = 0
    drops: dict[str, int] = field(default_factory=dict)
    info: dict[str, str] = bounded(MAX_INFO_ITEMS, default_factory=dict)


@dataclass
class SimTruth(Message):
    """Simulation only: the twin's true tool state, for the simulated camera and OCT backends."""

    KIND: ClassVar[str] = "sim_truth"
    payload: dict[str, Any] = field(default_factory=dict)


@dataclass
class TrialRecord(Message):
    """Metrics of one finished trial (evaluation output, for the UI's trial view)."""

    KIND: ClassVar[str] = "trial_record"
    trial_id: str = ""
    eye: str = ""
    success: bool = False
    failure: str = text()
    metrics: dict[str, float] = field(default_factory=dict)


ALL_MESSAGES: tuple[type[Message], ...] = (
    CameraFrame,
    JpegImage,
    BScan,
    CScan,
    VolumeRequest,
    ToolDetection,
    BScanPerception,
    RobotState,
    RobotCommand,
    Goal,
    GoalReply,
    OperatorCommand,
    EStop,
    SupervisorStop,
    TaskState,
    Calibration,
    ServiceStatus,
    SimTruth,
    TrialRecord,
)
BY_KIND: dict[str, type[Message]] = {m.KIND: m for m in ALL_MESSAGES}


# --------------------------------------------------------------------------------------------
# Codec
# --------------------------------------------------------------------------------------------

_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    h = _HINTS.get(cls)
    if h is None:
        h = get_type_hints(cls)
        _HINTS[cls] = h
    return h


def _is_optional(tp: Any) -> tuple[bool, Any]:
    if get_origin(tp) in (Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(get_args(tp)) == 2:
            return True, args[0]
    return False, tp


def _enc(value: Any, tp: Any, f: dataclasses.Field | None, path: str) -> Any:
    opt, tp = _is_optional(tp)
    if value is None:
        if opt:
            return None
        raise EncodeError(f"{path}: None is not allowed")
    if f is not None and "array" in f.metadata:
        spec: ArraySpec = f.metadata["array"]
        a = np.asarray(value)
        want = np.dtype(spec.dtype)
        if a.dtype.kind in "fc" and want.kind not in "fc" and not np.isfinite(a).all():
            raise EncodeError(f"{path}: NaN or infinity cannot become {want}")
        if a.dtype.str != spec.dtype:
            try:
                a = a.astype(want)
            except (TypeError, ValueError) as exc:
                raise EncodeError(f"{path}: cannot convert to {want}: {exc}") from None
        _check_shape(a.shape, spec, path, EncodeError)
        if a.size > spec.max_elems:
            raise EncodeError(f"{path}: {a.size} elements exceed the limit {spec.max_elems}")
        if want.kind == "f":
            if spec.finite and not np.isfinite(a).all():
                raise EncodeError(f"{path}: array contains NaN or infinity")
            if np.isinf(a).any():
                raise EncodeError(f"{path}: array contains infinity")
        a = np.ascontiguousarray(a)
        # ndarray has the buffer protocol; numpy types it (__buffer__) only for Python >= 3.12
        return [spec.dtype, list(a.shape), memoryview(a).cast("B") if a.size else b""]  # type: ignore[arg-type]
    if dataclasses.is_dataclass(tp):
        return _enc_dc(value, cast(type, tp), path)  # a dataclass type from the hints
    origin = get_origin(tp)
    if origin is list:
        (item,) = get_args(tp)
        items = list(value)
        _check_len(len(items), _max_len(f, tp), "items", path, EncodeError)
        return [_enc(v, item, None, f"{path}[{i}]") for i, v in enumerate(items)]
    if origin is tuple:
        args = get_args(tp)
        return [_enc(v, a, None, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
    if origin is dict:
        kt, vt = get_args(tp)
        _check_len(len(value), _max_len(f, tp), "entries", path, EncodeError)
        if vt is Any:
            _check_any(value, path, EncodeError)
        out = {}
        for k, v in value.items():
            key = str(k)
            _check_len(len(key), MAX_ID_CHARS, "characters in a key", path, EncodeError)
            out[key] = _enc(v, vt, None, f"{path}.{k}")
        return out
    if tp is float:
        x = float(value)
        if math.isinf(x) or (math.isnan(x) and not (f is not None and f.metadata.get("nan_ok"))):
            raise EncodeError(f"{path}: non-finite number {x}")
        return x
    if tp is int:
        return int(value)
    if tp is bool:
        return bool(value)
    if tp is str:
        out_s = str(value)
        _check_len(len(out_s), _max_len(f, tp), "characters", path, EncodeError)
        return out_s
    if tp is bytes:
        out_b = bytes(value)
        _check_len(len(out_b), _max_len(f, tp), "bytes", path, EncodeError)
        return out_b
    if tp is Any:
        if f is not None:  # a field of its own (values of a map of Any are checked with the map)
            _check_any(value, path, EncodeError)
        return value
    raise EncodeError(f"{path}: unsupported type {tp!r}")


def _enc_dc(obj: Any, cls: type, path: str) -> dict[str, Any]:
    hints = _hints(cls)
    return {f.name: _enc(getattr(obj, f.name), hints[f.name], f, f"{path}.{f.name}") for f in dataclasses.fields(cls)}


def _check_shape(shape: tuple[int, ...], spec: ArraySpec, path: str, err: type[Exception]) -> None:
    if len(shape) != len(spec.shape):
        raise err(f"{path}: expected {len(spec.shape)}-d array, got shape {tuple(shape)}")
    for got, want in zip(shape, spec.shape):
        if want is not None and got != want:
            raise err(f"{path}: expected shape {spec.shape}, got {tuple(shape)}")
    limits = spec.limits()
    if any(got > lim for got, lim in zip(shape, limits)):
        raise err(f"{path}: shape {tuple(shape)} exceeds the limit {limits}")


def _max_len(f: dataclasses.Field | None, tp: Any) -> int:
    """The bound of a string, bytes, list or map: the field's own, else the default for its type."""
    if f is not None and "max_len" in f.metadata:
        return int(f.metadata["max_len"])
    return MAX_ID_CHARS if tp in (str, bytes) else MAX_ITEMS


def _check_len(n: int, limit: int, what: str, path: str, err: type[Exception]) -> None:
    if n > limit:
        raise err(f"{path}: {n} {what} exceed the limit {limit}")


_ANY_SCALARS = (bool, int, float, type(None))


def _check_any(value: Any, path: str, err: type[Exception]) -> None:
    """Bound a schema-free value: plain msgpack types only, at most ``MAX_ANY_NODES`` values and keys,
    ``MAX_ANY_DEPTH`` levels, ``MAX_ITEMS`` entries per container, ``MAX_ID_CHARS`` per string or bytes."""
    nodes = 0
    stack: list[tuple[Any, int]] = [(value, 1)]
    while stack:
        v, depth = stack.pop()
        nodes += 1
        if nodes > MAX_ANY_NODES:
            raise err(f"{path}: {nodes} values and keys exceed the limit {MAX_ANY_NODES}")
        if isinstance(v, _ANY_SCALARS):
            continue
        if isinstance(v, (str, bytes)):
            _check_len(len(v), MAX_ID_CHARS, "characters or bytes in a value", path, err)
            continue
        if not isinstance(v, (list, tuple, dict)) or isinstance(v, msgpack.ExtType):
            raise err(f"{path}: unsupported value of type {type(v).__name__}")
        if depth >= MAX_ANY_DEPTH:
            raise err(f"{path}: nesting deeper than the limit {MAX_ANY_DEPTH}")
        _check_len(len(v), MAX_ITEMS, "entries", path, err)
        if isinstance(v, dict):
            if not all(isinstance(k, str) for k in v):
                raise err(f"{path}: map keys must be strings")
            stack.extend((k, depth + 1) for k in v)
            stack.extend((x, depth + 1) for x in v.values())
        else:
            stack.extend((x, depth + 1) for x in v)


def _dec(raw: Any, tp: Any, f: dataclasses.Field | None, path: str) -> Any:
    opt, tp = _is_optional(tp)
    if raw is None:
        if opt:
            return None
        raise DecodeError(f"{path}: missing value")
    if f is not None and "array" in f.metadata:
        return _dec_array(raw, f.metadata["array"], path)
    if dataclasses.is_dataclass(tp):
        return _dec_dc(raw, cast(type, tp), path)  # a dataclass type from the hints
    origin = get_origin(tp)
    if origin is list:
        if not isinstance(raw, list):
            raise DecodeError(f"{path}: expected a list")
        _check_len(len(raw), _max_len(f, tp), "items", path, DecodeError)
        (item,) = get_args(tp)
        return [_dec(v, item, None, f"{path}[{i}]") for i, v in enumerate(raw)]
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(raw, list) or len(raw) != len(args):
            raise DecodeError(f"{path}: expected a {len(args)}-tuple")
        return tuple(_dec(v, a, None, f"{path}[{i}]") for i, (v, a) in enumerate(zip(raw, args)))
    if origin is dict:
        if not isinstance(raw, dict):
            raise DecodeError(f"{path}: expected a map")
        _check_len(len(raw), _max_len(f, tp), "entries", path, DecodeError)
        kt, vt = get_args(tp)
        if vt is Any:
            _check_any(raw, path, DecodeError)
        out = {}
        for k, v in raw.items():
            if not isinstance(k, str):
                raise DecodeError(f"{path}: map keys must be strings")
            _check_len(len(k), MAX_ID_CHARS, "characters in a key", path, DecodeError)
            out[k] = _dec(v, vt, None, f"{path}.{k}")
        return out
    if tp is float:
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise DecodeError(f"{path}: expected a number, got {type(raw).__name__}")
        x = float(raw)
        if math.isinf(x) or (math.isnan(x) and not (f is not None and f.metadata.get("nan_ok"))):
            raise DecodeError(f"{path}: non-finite number {x}")
        return x
    if tp is int:
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise DecodeError(f"{path}: expected an integer")
        return raw
    if tp is bool:
        if not isinstance(raw, bool):
            raise DecodeError(f"{path}: expected a boolean")
        return raw
    if tp is str:
        if not isinstance(raw, str):
            raise DecodeError(f"{path}: expected a string")
        _check_len(len(raw), _max_len(f, tp), "characters", path, DecodeError)
        return raw
    if tp is bytes:
        if not isinstance(raw, (bytes, bytearray, memoryview)):
            raise DecodeError(f"{path}: expected bytes")
        _check_len(len(raw), _max_len(f, tp), "bytes", path, DecodeError)
        return bytes(raw)
    if tp is Any:
        if f is not None:  # a field of its own (values of a map of Any are checked with the map)
            _check_any(raw, path, DecodeError)
        return raw
    raise DecodeError(f"{path}: unsupported type {tp!r}")


def _dec_array(raw: Any, spec: ArraySpec, path: str) -> np.ndarray:
    if not (isinstance(raw, list) and len(raw) == 3):
        raise DecodeError(f"{path}: expected [dtype, shape, bytes]")
    dtype, shape, data = raw
    if dtype != spec.dtype:
        raise DecodeError(f"{path}: dtype {dtype!r}, expected {spec.dtype!r}")
    if not isinstance(shape, list) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise DecodeError(f"{path}: bad shape {shape!r}")
    _check_shape(tuple(shape), spec, path, DecodeError)
    n = math.prod(shape)
    if n > spec.max_elems:
        raise DecodeError(f"{path}: {n} elements exceed the limit {spec.max_elems}")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError(f"{path}: array data must be bytes")
    dt = np.dtype(dtype)
    if len(data) != n * dt.itemsize:
        raise DecodeError(f"{path}: {len(data)} bytes for shape {tuple(shape)} of {dtype}")
    a = np.frombuffer(data, dtype=dt).reshape(shape) if n else np.zeros(shape, dt)
    if spec.finite and dt.kind == "f" and not np.isfinite(a).all():
        raise DecodeError(f"{path}: array contains NaN or infinity")
    if dt.kind == "f" and np.isinf(a).any():
        raise DecodeError(f"{path}: array contains infinity")
    return a


def _dec_dc(raw: Any, cls: type, path: str) -> Any:
    if not isinstance(raw, dict):
        raise DecodeError(f"{path}: expected a map for {cls.__name__}")
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    extra = set(raw) - names
    if extra:
        raise DecodeError(f"{path}: unknown fields {sorted(map(str, extra))}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in raw:
            raise DecodeError(f"{path}: missing field {f.name!r}")
        kwargs[f.name] = _dec(raw[f.name], hints[f.name], f, f"{path}.{f.name}")
    return cls(**kwargs)


def encode(msg: Message) -> bytes:
    cls = type(msg)
    if cls.KIND not in BY_KIND:
        raise EncodeError(f"{cls.__name__} is not a registered message")
    try:
        body = _enc_dc(msg, cls, cls.__name__)
    except EncodeError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:  # float("x"), int(nan), ...
        raise EncodeError(f"{cls.__name__}: {exc}") from None
    data = msgpack.packb({"k": cls.KIND, "v": cls.VERSION, "m": body}, use_bin_type=True)
    limit = min(MAX_MESSAGE_BYTES, max_encoded_bytes(cls))
    if len(data) > limit:
        raise EncodeError(f"{cls.__name__}: {len(data)} bytes exceed {limit}")
    return data


# msgpack's largest encodings: a str, bin, array or map header, and a number (int or float64).
_HEADER_BYTES = 5
_NUMBER_BYTES = 9
_MAX_BYTES: dict[type, int] = {}


def max_encoded_bytes(cls: type[Message]) -> int:
    """An upper bound on the size of any valid message of kind ``cls``, envelope included, from the
    bounds of its fields (strings count 4 bytes a character, numbers 9 bytes)."""
    n = _MAX_BYTES.get(cls)
    if n is None:
        envelope = _HEADER_BYTES + 3 * (_HEADER_BYTES + 1) + _HEADER_BYTES + len(cls.KIND.encode()) + _NUMBER_BYTES
        n = _MAX_BYTES[cls] = envelope + _max_dc_bytes(cls)
    return n


def _max_dc_bytes(cls: type) -> int:
    hints = _hints(cls)
    return _HEADER_BYTES + sum(
        _HEADER_BYTES + len(f.name.encode()) + _max_value_bytes(hints[f.name], f) for f in dataclasses.fields(cls)
    )


def _max_any_bytes() -> int:
    return MAX_ANY_NODES * (_HEADER_BYTES + 4 * MAX_ID_CHARS)


def _max_value_bytes(tp: Any, f: dataclasses.Field | None) -> int:
    opt, tp = _is_optional(tp)
    if f is not None and "array" in f.metadata:
        spec: ArraySpec = f.metadata["array"]
        data = spec.max_size() * np.dtype(spec.dtype).itemsize
        return (
            _HEADER_BYTES
            + (_HEADER_BYTES + len(spec.dtype))
            + (_HEADER_BYTES + _NUMBER_BYTES * len(spec.shape))
            + (_HEADER_BYTES + data)
        )
    if dataclasses.is_dataclass(tp):
        return _max_dc_bytes(cast(type, tp))
    origin = get_origin(tp)
    if origin is list:
        (item,) = get_args(tp)
        return _HEADER_BYTES + _max_len(f, tp) * _max_value_bytes(item, None)
    if origin is tuple:
        return _HEADER_BYTES + sum(_max_value_bytes(a, None) for a in get_args(tp))
    if origin is dict:
        _, vt = get_args(tp)
        n = _max_len(f, tp)
        keys = n * (_HEADER_BYTES + 4 * MAX_ID_CHARS)
        return _HEADER_BYTES + keys + (_max_any_bytes() if vt is Any else n * _max_value_bytes(vt, None))
    if tp is float or tp is int:
        return _NUMBER_BYTES
    if tp is bool:
        return 1
    if tp is str:
        return _HEADER_BYTES + 4 * _max_len(f, tp)
    if tp is bytes:
        return _HEADER_BYTES + _max_len(f, tp)
    if tp is Any:
        return _max_any_bytes()
    raise TypeError(f"no size bound for {tp!r}")


M = typing.TypeVar("M", bound=Message)


#: No container or string in any valid message is larger than these, so msgpack refuses a bigger one from its
#: length prefix, before building it (a header with 100,000 stamps costs nothing to refuse).
_UNPACK_LIMITS = {
    "max_str_len": 4 * MAX_TEXT_CHARS,  # UTF-8 bytes
    "max_bin_len": MAX_MESSAGE_BYTES,
    "max_array_len": max(MAX_ITEMS, MAX_STAMPS, MAX_SLICES, MAX_ANY_NODES),
    "max_map_len": max(MAX_ITEMS, MAX_INFO_ITEMS, MAX_ANY_NODES),
}


def decode(data: bytes | bytearray | memoryview, expected: type[M] | None = None) -> M:
    """Decode ``data``; with ``expected``, anything that is not that message kind is an error."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError(f"payload must be bytes, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise DecodeError(f"payload of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    if expected is not None and len(data) > max_encoded_bytes(expected):
        raise DecodeError(
            f"payload of {len(data)} bytes exceeds the limit {max_encoded_bytes(expected)} "
            f"of a {expected.KIND!r} message"
        )
    try:
        env = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True, **_UNPACK_LIMITS)
    except ValueError as exc:
        if "exceeds max_" in str(exc):
            raise DecodeError(f"a string, list or map exceeds the limit of any valid message ({exc})") from None
        raise DecodeError(f"not msgpack: {exc}") from None
    except Exception as exc:  # msgpack raises several unrelated types for bad bytes
        raise DecodeError(f"not msgpack: {exc}") from None
    if not isinstance(env, dict) or set(env) != {"k", "v", "m"}:
        raise DecodeError("not a message envelope")
    kind, version = env["k"], env["v"]
    cls = BY_KIND.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise DecodeError(f"unknown message kind {kind!r}")
    if expected is not None and cls is not expected:
        raise DecodeError(f"expected {expected.KIND!r}, got {kind!r}")
    if type(version) is not int or version != cls.VERSION:
        raise DecodeError(f"{kind}: version {version!r}, this build speaks {cls.VERSION}")
    if len(data) > max_encoded_bytes(cls):
        raise DecodeError(
            f"payload of {len(data)} bytes exceeds the limit {max_encoded_bytes(cls)} of a {kind!r} message"
        )
    try:
        return _dec_dc(env["m"], cls, cls.__name__)  # type: ignore[return-value]
    except DecodeError:
        raise
    except (TypeError, ValueError, OverflowError, RecursionError) as exc:
        raise DecodeError(f"{kind}: {exc}") from None
