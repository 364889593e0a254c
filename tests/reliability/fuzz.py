"""Hypothesis strategies built from the message schemas, and a checker for decoded messages.

Everything is derived from ``shared.messages`` itself (field types, ``ArraySpec`` metadata,
``nan_ok``), so a new message kind or field is fuzzed without touching this file.

* ``valid_message(cls)``: random messages that the schema allows (finite where required,
  arrays of the declared dtype and shape), used to make valid encodings to truncate and mutate.
* ``mutated_payload(cls)``: a valid encoding of ``cls`` with its envelope changed by a few
  targeted mutations (wrong kind/version, a field replaced by any msgpack value, missing or
  unknown fields, NaN/infinity, wrong dtype or shape, huge declared sizes, deep nesting).
* ``schema_problems(obj)``: what is wrong with a decoded message, empty when it conforms; the
  fuzz tests assert that whatever ``decode`` returns conforms.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from typing import Any, get_args, get_origin

import msgpack
import numpy as np
from hypothesis import strategies as st

from shared import messages as m

NONFINITE = (math.nan, math.inf, -math.inf)
HUGE_INTS = (2**31, 2**32 + 1, 2**62, 2**63 - 1, 2**64 - 1, -(2**63))

scalars = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8)
    | st.binary(max_size=16)
)
#: Any value msgpack can carry (maps with string keys, as a sender would produce).
msgpack_values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12,
)


def _hints(cls: type) -> dict[str, Any]:
    return m._hints(cls)


def _finite_float(nan_ok: bool = False) -> st.SearchStrategy[float]:
    f = st.floats(min_value=-1e12, max_value=1e12, allow_nan=False, allow_infinity=False)
    return f | st.just(math.nan) if nan_ok else f


def _array(spec: m.ArraySpec) -> st.SearchStrategy[np.ndarray]:
    dt = np.dtype(spec.dtype)

    @st.composite
    def build(draw: Any) -> np.ndarray:
        bounds = spec.max_shape or (None,) * len(spec.shape)
        shape = tuple(
            draw(st.integers(0, min(4, b if b is not None else 4))) if s is None else s
            for s, b in zip(spec.shape, bounds)
        )
        n = math.prod(shape)
        if dt.kind == "f":
            elems = st.floats(width=dt.itemsize * 8, allow_infinity=False, allow_nan=not spec.finite)
        elif dt.kind == "b":
            elems = st.booleans()
        else:
            info = np.iinfo(dt)
            elems = st.integers(int(info.min), int(info.max))
        values = draw(st.lists(elems, min_size=n, max_size=n))
        return np.array(values, dtype=dt).reshape(shape)

    return build()


def _value(tp: Any, f: dataclasses.Field | None) -> st.SearchStrategy[Any]:
    if f is not None and "array" in f.metadata:
        return _array(f.metadata["array"])
    if dataclasses.is_dataclass(tp):
        return valid_instance(tp)
    origin = get_origin(tp)
    if origin is list:
        (item,) = get_args(tp)
        return st.lists(_value(item, None), max_size=3)
    if origin is tuple:
        return st.tuples(*(_value(a, None) for a in get_args(tp)))
    if origin is dict:
        _, vt = get_args(tp)
        return st.dictionaries(st.text(max_size=6), _value(vt, None), max_size=3)
    if tp is float:
        return _finite_float(bool(f is not None and f.metadata.get("nan_ok")))
    if tp is int:
        return st.integers(-(2**63), 2**63 - 1)
    if tp is bool:
        return st.booleans()
    if tp is str:
        return st.text(max_size=12)
    if tp is bytes:
        return st.binary(max_size=32)
    if tp is Any:
        return st.recursive(
            st.booleans() | st.integers(-1000, 1000) | _finite_float() | st.text(max_size=5),
            lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=4), c, max_size=3),
            max_leaves=6,
        )
    raise TypeError(f"no strategy for {tp!r}")


def valid_instance(cls: type) -> st.SearchStrategy[Any]:
    hints = _hints(cls)
    return st.builds(cls, **{f.name: _value(hints[f.name], f) for f in dataclasses.fields(cls)})


def valid_message(cls: type[m.Message]) -> st.SearchStrategy[m.Message]:
    return valid_instance(cls)


def envelope(msg: m.Message) -> dict[str, Any]:
    return msgpack.unpackb(m.encode(msg), raw=False)


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


# ---- mutations ---------------------------------------------------------------------------------


def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path (sequence of keys/indices) into a nested structure of dicts and lists, to depth 8."""
    out = [prefix]
    if len(prefix) >= 8:
        return out
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, prefix + (i,))
    return out


def _get(node: Any, path: tuple) -> Any:
    for k in path:
        node = node[k]
    return node


def _set(root: Any, path: tuple, value: Any) -> Any:
    if not path:
        return value
    _get(root, path[:-1])[path[-1]] = value
    return root


def _array_triples(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Paths of encoded arrays: ``[dtype str, shape list, bytes]``."""
    out = []
    if len(prefix) >= 8:
        return out
    if (
        isinstance(node, list)
        and len(node) == 3
        and isinstance(node[0], str)
        and isinstance(node[1], list)
        and isinstance(node[2], bytes)
    ):
        out.append(prefix)
    if isinstance(node, dict):
        for k, v in node.items():
            out += _array_triples(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _array_triples(v, prefix + (i,))
    return out


def _deep(depth: int, leaf: Any = None) -> Any:
    x = leaf
    for i in range(depth):
        x = [x] if i % 2 else {"a": x}
    return x


DTYPES = ["<f8", "<f4", ">f8", "|u1", "<i8", "|b1", "<c16", "|O", "<U4", "|V8", "float64", "", "\x00"]


@st.composite
def _mutate(draw: Any, env: dict[str, Any]) -> Any:
    kind = draw(
        st.sampled_from(
            [
                "replace",
                "replace",
                "delete",
                "add_field",
                "version",
                "kind",
                "nonfinite",
                "array",
                "array",
                "deep",
                "envelope",
            ]
        )
    )
    body = env["m"]
    if kind == "version":
        env["v"] = draw(st.sampled_from([0, 2, -1, 99, True, 1.0, 1.5, "1", None, [1], 2**64 - 1]))
    elif kind == "kind":
        env["k"] = draw(st.sampled_from(sorted(m.BY_KIND)) | st.text(max_size=10) | msgpack_values)
    elif kind == "envelope":
        what = draw(st.sampled_from(["drop_k", "drop_m", "extra", "list", "m_not_map"]))
        if what == "drop_k":
            env.pop("k", None)
        elif what == "drop_m":
            env.pop("m", None)
        elif what == "extra":
            env["x"] = 1
        elif what == "list":
            return [env.get("k"), env.get("v"), env.get("m")]
        else:
            env["m"] = draw(msgpack_values.filter(lambda v: not isinstance(v, dict)))
    elif kind == "replace":
        path = draw(st.sampled_from(_paths(body)))
        body = _set(body, path, draw(msgpack_values))
    elif kind == "delete":
        maps = [p for p in _paths(body) if isinstance(_get(body, p), dict) and _get(body, p)]
        if maps:
            p = draw(st.sampled_from(maps))
            del _get(body, p)[draw(st.sampled_from(sorted(_get(body, p), key=repr)))]
    elif kind == "add_field":
        maps = [p for p in _paths(body) if isinstance(_get(body, p), dict)]
        p = draw(st.sampled_from(maps))
        _get(body, p)[draw(st.text(min_size=1, max_size=6))] = draw(msgpack_values)
    elif kind == "nonfinite":
        nums = [
            p
            for p in _paths(body)
            if isinstance(_get(body, p), float)
            or (isinstance(_get(body, p), int) and not isinstance(_get(body, p), bool))
        ]
        if nums:
            body = _set(body, draw(st.sampled_from(nums)), draw(st.sampled_from(NONFINITE + HUGE_INTS)))
        else:
            env["v"] = math.nan
    elif kind == "array":
        triples = _array_triples(body)
        if triples:
            p = draw(st.sampled_from(triples))
            dtype, shape, data = _get(body, p)
            what = draw(st.sampled_from(["dtype", "shape", "huge", "data", "nan", "ndim"]))
            if what == "dtype":
                dtype = draw(st.sampled_from(DTYPES))
            elif what == "shape":
                shape = draw(st.lists(st.integers(-3, 8) | st.sampled_from(HUGE_INTS) | msgpack_values, max_size=4))
            elif what == "huge":
                shape = [
                    draw(st.sampled_from(HUGE_INTS + (10**6, 2**26 + 1))) if i == 0 else s
                    for i, s in enumerate(shape or [0])
                ]
            elif what == "data":
                data = draw(st.binary(max_size=64))
            elif what == "ndim":
                shape = shape + [1] if draw(st.booleans()) else shape[:-1]
            elif all(type(x) is int for x in shape):
                itemsize = max(1, len(data) // max(1, math.prod(shape)))
                if dtype in ("<f8", "<f4") and data:
                    fmt = "<d" if dtype == "<f8" else "<f"
                    bad = struct.pack(fmt, draw(st.sampled_from(NONFINITE)))
                    i = draw(st.integers(0, len(data) // itemsize - 1))
                    data = data[: i * itemsize] + bad + data[(i + 1) * itemsize :]
            _set(body, p, [dtype, shape, data])
        else:
            body = _set(body, draw(st.sampled_from(_paths(body))), ["<f8", [2**40], b""])
    elif kind == "deep":
        path = draw(st.sampled_from(_paths(body)))
        body = _set(body, path, _deep(draw(st.sampled_from([10, 200, 500, 2000]))))
    if kind in ("replace", "deep", "nonfinite", "array"):
        env["m"] = body
    return env


@st.composite
def mutated_payload(draw: Any, cls: type[m.Message]) -> bytes:
    env = envelope(draw(valid_message(cls)))
    for _ in range(draw(st.integers(1, 3))):
        if not isinstance(env, dict) or not isinstance(env.get("m"), dict):
            break
        env = draw(_mutate(env))
    try:
        return pack(env)
    except (ValueError, OverflowError, TypeError):  # e.g. nesting beyond what msgpack packs
        return pack({"k": cls.KIND, "v": cls.VERSION, "m": _deep(100)})


# ---- what a decoded message must satisfy -------------------------------------------------------


def schema_problems(obj: Any, cls: type | None = None, path: str = "") -> list[str]:
    """Violations of the schema by a decoded object (empty list: it conforms)."""
    cls = cls or type(obj)
    path = path or cls.__name__
    if type(obj) is not cls:
        return [f"{path}: {type(obj).__name__} is not {cls.__name__}"]
    problems: list[str] = []
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        problems += _value_problems(getattr(obj, f.name), hints[f.name], f, f"{path}.{f.name}")
    return problems


def _value_problems(v: Any, tp: Any, f: dataclasses.Field | None, path: str) -> list[str]:
    if f is not None and "array" in f.metadata:
        spec: m.ArraySpec = f.metadata["array"]
        if not isinstance(v, np.ndarray):
            return [f"{path}: not an ndarray"]
        out = []
        if v.dtype.str != spec.dtype:
            out.append(f"{path}: dtype {v.dtype.str} != {spec.dtype}")
        if v.ndim != len(spec.shape) or any(w is not None and g != w for g, w in zip(v.shape, spec.shape)):
            out.append(f"{path}: shape {v.shape} vs {spec.shape}")
        if v.size > spec.max_elems:
            out.append(f"{path}: {v.size} elements")
        if v.dtype.kind == "f":
            if np.isinf(v).any():
                out.append(f"{path}: infinity")
            if spec.finite and np.isnan(v).any():
                out.append(f"{path}: NaN")
        return out
    if dataclasses.is_dataclass(tp):
        return schema_problems(v, tp, path)
    origin = get_origin(tp)
    if origin is list:
        (item,) = get_args(tp)
        if not isinstance(v, list):
            return [f"{path}: not a list"]
        return [p for i, x in enumerate(v) for p in _value_problems(x, item, None, f"{path}[{i}]")]
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(v, tuple) or len(v) != len(args):
            return [f"{path}: not a {len(args)}-tuple"]
        return [p for i, (x, a) in enumerate(zip(v, args)) for p in _value_problems(x, a, None, f"{path}[{i}]")]
    if origin is dict:
        _, vt = get_args(tp)
        if not isinstance(v, dict):
            return [f"{path}: not a dict"]
        return [
            p
            for k, x in v.items()
            for p in ([f"{path}: key {k!r}"] if not isinstance(k, str) else [])
            + _value_problems(x, vt, None, f"{path}.{k}")
        ]
    if tp is float:
        if type(v) is not float:
            return [f"{path}: {type(v).__name__} is not float"]
        if math.isinf(v) or (math.isnan(v) and not (f is not None and f.metadata.get("nan_ok"))):
            return [f"{path}: non-finite {v}"]
        return []
    if tp is int:
        return [] if type(v) is int else [f"{path}: {type(v).__name__} is not int"]
    if tp is bool:
        return [] if type(v) is bool else [f"{path}: not bool"]
    if tp is str:
        return [] if type(v) is str else [f"{path}: not str"]
    if tp is bytes:
        return [] if type(v) is bytes else [f"{path}: not bytes"]
    return []  # Any
