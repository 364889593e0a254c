"""tools/wire_reader.py, the standalone reader (msgpack and numpy only): it reads one message of every
kind, encoded by the project, to the same values the project's own decoder gives."""

from __future__ import annotations

import ast
import dataclasses
import importlib.util
import subprocess
import sys
from pathlib import Path
from typing import Any, get_args, get_origin

import numpy as np
import pytest

from shared import messages as m
from shared.twin.tool import ToolTruth

ROOT = Path(__file__).resolve().parents[2]
READER = ROOT / "tools" / "wire_reader.py"


def _load():
    spec = importlib.util.spec_from_file_location("wire_reader", READER)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


wr = _load()


def _sample(tp: Any, f: dataclasses.Field | None, rng: np.random.Generator, name: str = "") -> Any:
    """A non-default value for a field (arrays of random content and free lengths 1 to 5)."""
    if f is not None and "array" in f.metadata:
        spec = f.metadata["array"]
        bounds = spec.max_shape or (5,) * len(spec.shape)
        shape = tuple(int(rng.integers(1, min(5, b) + 1)) if s is None else s for s, b in zip(spec.shape, bounds))
        dt = np.dtype(spec.dtype)
        if dt.kind == "f":
            a = rng.normal(size=shape).astype(dt)
            if not spec.finite:
                a.flat[0] = np.nan
            return a
        if dt.kind == "b":
            return rng.integers(0, 2, shape).astype(bool)
        return rng.integers(0, 256, shape).astype(dt)
    if dataclasses.is_dataclass(tp):
        hints = m._hints(tp)
        return tp(**{g.name: _sample(hints[g.name], g, rng, g.name) for g in dataclasses.fields(tp)})
    origin = get_origin(tp)
    if origin is list:
        (item,) = get_args(tp)
        return [_sample(item, None, rng) for _ in range(2)]
    if origin is tuple:
        return tuple(_sample(a, None, rng) for a in get_args(tp))
    if origin is dict:
        _, vt = get_args(tp)
        if vt is Any:
            return ToolTruth(time=12.5, q=[0.001, 0.0, 0.002, 0.1, -0.1], punctured=True).to_dict()
        return {f"key{i}": _sample(vt, None, rng) for i in range(2)}
    if tp is float:
        return float(rng.normal())
    if tp is int:
        return int(rng.integers(-1000, 10**12))
    if tp is bool:
        return True
    if tp is str:
        return f"{name or 'value'}-ü-{int(rng.integers(100))}"
    if tp is bytes:
        return bytes(rng.integers(0, 256, 10).astype(np.uint8))
    raise TypeError(tp)


def _plain(obj: Any) -> Any:
    """A decoded message as the reader gives it: dicts, lists, ndarrays."""
    if dataclasses.is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    return obj


def _same(a: Any, b: Any, path: str = "") -> None:
    if isinstance(b, np.ndarray):
        assert isinstance(a, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape, path
        assert np.array_equal(a, b, equal_nan=b.dtype.kind == "f"), path
        assert not a.flags.writeable or a.size == 0, path
    elif isinstance(b, dict):
        assert isinstance(a, dict) and set(a) == set(b), path
        for k in b:
            _same(a[k], b[k], f"{path}.{k}")
    elif isinstance(b, list):
        assert isinstance(a, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{path}[{i}]")
    else:
        assert type(a) is type(b) and a == b, (path, a, b)


@pytest.mark.parametrize("cls", m.ALL_MESSAGES, ids=lambda c: c.KIND)
def test_the_standalone_reader_reads_every_kind(cls):
    rng = np.random.default_rng(sum(map(ord, cls.KIND)))
    msg = _sample(cls, None, rng)
    msg.header = m.Header("oct", 7, 1234.5, [("oct:acquired", 1234.6), ("oct:bscan:pub", 1234.7)])
    data = m.encode(msg)
    kind, version, body = wr.read(data)
    assert (kind, version) == (cls.KIND, cls.VERSION)
    _same(body, _plain(m.decode(data, cls)), cls.KIND)


def test_the_reader_refuses_what_is_not_a_message():
    import msgpack

    for bad in (
        b"",
        b"\xc1",
        msgpack.packb([1, 2]),
        msgpack.packb({"k": "x", "v": 1}),
        msgpack.packb({"k": 1, "v": 1, "m": {}}),
        msgpack.packb({"k": "goal", "v": 1, "m": {"px": ["<f8", [2], b"\x00" * 8]}}, use_bin_type=True),
    ):
        with pytest.raises(wr.ReadError):
            wr.read(bad)


def test_the_reader_imports_nothing_of_the_project(tmp_path):
    tree = ast.parse(READER.read_text())
    roots = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    roots |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert roots <= {"__future__", "json", "math", "sys", "typing", "msgpack", "numpy"}, roots
    payload = tmp_path / "estop.bin"
    payload.write_bytes(m.encode(m.EStop(reason="test")))
    code = (
        f"import runpy, sys; rc = runpy.run_path({str(READER)!r})['main'](sys.argv[1:]); "
        "assert not [k for k in sys.modules if k.split('.')[0] in ('shared', 'services', 'eyesurg')]; "
        "sys.exit(rc)"
    )
    r = subprocess.run(
        [sys.executable, "-I", "-c", code, str(payload)], capture_output=True, text=True, timeout=60, cwd=tmp_path
    )
    assert r.returncode == 0, r.stderr
    assert '"kind": "estop"' in r.stdout and '"reason": "test"' in r.stdout
