"""docs/wire-format.md against the schemas: every kind and nested schema has its section, every field
its row with the type and bound the schema gives, every topic its payload limit, every bound constant
its value.  A failure prints the row the schema expects."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path
from typing import Any, get_args, get_origin

import numpy as np
import pytest

from shared import messages as m
from shared import topics as tp
from shared.bus import PAYLOAD_LIMITS

DOC = Path(__file__).resolve().parents[2] / "docs" / "wire-format.md"


def _type_name(tp_: Any) -> str:
    if dataclasses.is_dataclass(tp_):
        return tp_.__name__
    if get_origin(tp_) is tuple:
        return "[" + ", ".join(_type_name(a) for a in get_args(tp_)) + "]"
    return "any" if tp_ is Any else tp_.__name__


def describe(tp_: Any, f: dataclasses.Field) -> tuple[str, str]:
    """(type, bound) of a field, as the document's table columns write them."""
    if "array" in f.metadata:
        spec: m.ArraySpec = f.metadata["array"]
        dims = ", ".join(str(s) if s is not None else f"≤ {lim}" for s, lim in zip(spec.shape, spec.limits()))
        bound = f"shape ({dims}{',' if len(spec.shape) == 1 else ''})"
        if math.prod(spec.limits()) > spec.max_elems:
            bound += f", ≤ {spec.max_elems} elements"
        if np.dtype(spec.dtype).kind == "f":
            bound += ", finite" if spec.finite else ", NaN allowed (no infinity)"
        return f"array `{spec.dtype}`", bound
    if dataclasses.is_dataclass(tp_):
        return _type_name(tp_), "its fields' bounds"
    origin = get_origin(tp_)
    if origin is list:
        (item,) = get_args(tp_)
        return f"list of {_type_name(item)}", f"≤ {m._max_len(f, tp_)} items"
    if origin is dict:
        _, vt = get_args(tp_)
        bound = f"≤ {m._max_len(f, tp_)} entries, keys ≤ {m.MAX_ID_CHARS} chars"
        if vt is Any:
            bound += (
                f"; ≤ {m.MAX_ANY_NODES} values and keys, depth ≤ {m.MAX_ANY_DEPTH}, strings ≤ {m.MAX_ID_CHARS} chars"
            )
        elif vt is str:
            bound += f", values ≤ {m.MAX_ID_CHARS} chars"
        elif vt is float:
            bound += ", values finite"
        return f"map str → {_type_name(vt)}", bound
    if tp_ is float:
        return "float", "finite or NaN (no infinity)" if f.metadata.get("nan_ok") else "finite"
    simple = {
        int: ("int", "64-bit"),
        bool: ("bool", "—"),
        str: ("str", f"≤ {m._max_len(f, tp_)} chars"),
        bytes: ("bytes", f"≤ {m._max_len(f, tp_)} bytes"),
    }
    return simple[tp_]


def _sections() -> dict[str, str]:
    text = DOC.read_text()
    out = {}
    for block in re.split(r"^### ", text, flags=re.M)[1:]:
        title, _, body = block.partition("\n")
        out[title.strip()] = body.split("\n## ")[0]
    return out


def _rows(section: str) -> dict[str, list[str]]:
    rows = {}
    for line in section.splitlines():  # a "|" inside a cell is written "\\|" (the dtypes "|u1", "|b1")
        cells = [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", line.strip().strip("|"))]
        if len(cells) == 5 and cells[0].startswith("`"):
            rows[cells[0].strip("`")] = cells[1:]
    return rows


SCHEMAS = [m.Header, m.ScanGeometry, *m.ALL_MESSAGES]


def _title(cls: type) -> str:
    return f"`{cls.KIND}` ({cls.__name__})" if issubclass(cls, m.Message) else cls.__name__


@pytest.mark.parametrize("cls", SCHEMAS, ids=lambda c: c.__name__)
def test_every_field_of_every_kind_is_documented_with_its_bound(cls):
    sections = _sections()
    assert _title(cls) in sections, f"docs/wire-format.md has no section '### {_title(cls)}'"
    rows = _rows(sections[_title(cls)])
    hints = m._hints(cls)
    wanted = [f for f in dataclasses.fields(cls) if f.name != "header"]
    for f in wanted:
        t, b = describe(hints[f.name], f)
        assert f.name in rows, (
            f"{_title(cls)}: no row for {f.name}; expected | `{f.name}` | {t} | {b} | unit | meaning |"
        )
        assert rows[f.name][:2] == [t, b], (
            f"{_title(cls)}.{f.name}: documented {rows[f.name][:2]}, schema says {[t, b]}"
        )
    assert set(rows) == {f.name for f in wanted}, f"{_title(cls)}: rows for fields the schema lacks"


def test_every_kind_has_exactly_one_section():
    kinds = [t for t in _sections() if t.startswith("`")]
    assert sorted(kinds) == sorted(_title(c) for c in m.ALL_MESSAGES)


def test_every_topic_is_documented_with_its_payload_limit():
    text = DOC.read_text()
    for t in tp.ALL_TOPICS:
        row = re.search(rf"^\| `{re.escape(t.id)}` \| `{t.msg.KIND}` \| {t.qos} \| (\d+) ", text, flags=re.M)
        assert row, f"no payload limit row for {t.id}"
        assert int(row.group(1)) == PAYLOAD_LIMITS[t.id], t.id
    status = re.search(r"^\| `<service>/status` \| `service_status` \| — \| (\d+) ", text, flags=re.M)
    assert status and int(status.group(1)) == m.max_encoded_bytes(m.ServiceStatus)


@pytest.mark.parametrize(
    "name",
    [
        "MAX_ID_CHARS",
        "MAX_TEXT_CHARS",
        "MAX_STAMPS",
        "MAX_ITEMS",
        "MAX_INFO_ITEMS",
        "MAX_ANY_NODES",
        "MAX_ANY_DEPTH",
        "MAX_IMAGE_SIDE",
        "MAX_DEPTH_PX",
        "MAX_ALINES",
        "MAX_SLICES",
        "MAX_JPEG_BYTES",
        "MAX_MESSAGE_BYTES",
    ],
)
def test_every_bound_constant_is_documented_with_its_value(name):
    value = getattr(m, name)
    shown = {m.MAX_JPEG_BYTES: "16 MiB", m.MAX_MESSAGE_BYTES: "256 MiB"}.get(value, str(value))
    line = next((ln for ln in DOC.read_text().splitlines() if f"(`{name}`)" in ln), None)
    assert line is not None, f"{name} is not in the bounds table"
    assert re.search(rf"(?<![\d.]){re.escape(shown)}(?![\d.])", line), f"{name} = {value} not shown in: {line}"


def test_the_envelope_and_array_dtypes_are_those_of_the_schemas():
    text = DOC.read_text()
    for key in ("`k`", "`v`", "`m`"):
        assert f"| {key} |" in text
    versions = {c.KIND: c.VERSION for c in m.ALL_MESSAGES}
    zoomed = {"camera_frame", "tool_detection", "task_state"}
    assert versions["tool_detection"] == 4 and "`tool_detection` at version 4" in text
    assert versions["camera_frame"] == 3 and "`camera_frame` is at version 3" in text
    assert versions["task_state"] == 2 and "`task_state` at version 2" in text
    assert {v for k, v in versions.items() if k not in zoomed} == {1} and "every other kind is at version 1" in text
    dtypes = {f.metadata["array"].dtype for c in SCHEMAS for f in dataclasses.fields(c) if "array" in f.metadata}
    for d in dtypes:
        assert f'`"{d}"`' in text, d
