"""ctypes mirror of the samtm wire types (Rust crate `samtm-shm-schemas`).

The mirror is written by hand and checked field by field against the layout description the
Rust crate generates (`layout.json`, produced by the `samtm-layout` binary), so a drift between
the two is a clear `LayoutMismatch` at connect time instead of garbage in shared memory.
"""

from __future__ import annotations

import ctypes
import json
from importlib import resources
from typing import Any

from .errors import LayoutMismatch

PROTOCOL_VERSION = 2
MAX_VIEWS = 4
NUM_STAGES = 8
MESSAGE_LEN = 120
NUM_METRICS = 13
MODEL_NAME_LEN = 32


class ViewDesc(ctypes.Structure):
    """One camera view: RGB8 at `image_offset`, optional u8 labels at `seg_offset`."""

    _fields_ = [
        ("role", ctypes.c_uint32),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("image_offset", ctypes.c_uint32),
        ("seg_offset", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "samtm::ViewDesc"


class RequestHeader(ctypes.Structure):
    """The request's user header; offsets are bytes into the request slice."""

    _fields_ = [
        ("protocol_version", ctypes.c_uint32),
        ("kind", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("num_views", ctypes.c_uint32),
        ("session_id", ctypes.c_uint64),
        ("episode_id", ctypes.c_uint64),
        ("step_index", ctypes.c_uint64),
        ("listener_id", ctypes.c_uint64 * 2),
        ("seed", ctypes.c_uint64),
        ("proprio_offset", ctypes.c_uint32),
        ("proprio_len", ctypes.c_uint32),
        ("task_kind", ctypes.c_uint32),
        ("task_offset", ctypes.c_uint32),
        ("task_len", ctypes.c_uint32),
        ("override_chunk", ctypes.c_uint32),
        ("override_period", ctypes.c_uint32),
        ("override_decay", ctypes.c_float),
        ("views", ViewDesc * MAX_VIEWS),
        ("model", ctypes.c_uint8 * MODEL_NAME_LEN),
    ]

    @staticmethod
    def type_name() -> str:
        return "samtm::RequestHeader"


class ResponseHeader(ctypes.Structure):
    """The response's user header; offsets are bytes into the response slice."""

    _fields_ = [
        ("protocol_version", ctypes.c_uint32),
        ("status", ctypes.c_uint32),
        ("kind", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("session_id", ctypes.c_uint64),
        ("episode_id", ctypes.c_uint64),
        ("step_index", ctypes.c_uint64),
        ("action_dim", ctypes.c_uint32),
        ("chunk_len", ctypes.c_uint32),
        ("action_offset", ctypes.c_uint32),
        ("chunk_offset", ctypes.c_uint32),
        ("chunk_row", ctypes.c_uint32),
        ("track_views", ctypes.c_uint32),
        ("track_points", ctypes.c_uint32),
        ("track_len", ctypes.c_uint32),
        ("tracks_offset", ctypes.c_uint32),
        ("query_points_offset", ctypes.c_uint32),
        ("period", ctypes.c_uint32),
        ("message_len", ctypes.c_uint32),
        ("timings_us", ctypes.c_uint32 * NUM_STAGES),
        ("message", ctypes.c_uint8 * MESSAGE_LEN),
    ]

    @staticmethod
    def type_name() -> str:
        return "samtm::ResponseHeader"


MIRROR = {"ViewDesc": ViewDesc, "RequestHeader": RequestHeader, "ResponseHeader": ResponseHeader}

# Scalar names of the layout JSON -> ctypes types.
_SCALARS = {
    "u8": ctypes.c_uint8,
    "u32": ctypes.c_uint32,
    "u64": ctypes.c_uint64,
    "f32": ctypes.c_float,
}

# Constants the client relies on, with the JSON path where the Rust crate states them.
_CONSTANTS = {
    ("protocol_version",): PROTOCOL_VERSION,
    ("limits", "max_views"): MAX_VIEWS,
    ("limits", "num_stages"): NUM_STAGES,
    ("limits", "message_len"): MESSAGE_LEN,
    ("limits", "num_metrics"): NUM_METRICS,
    ("limits", "model_name_len"): MODEL_NAME_LEN,
}


def load_layout(path: str | None = None) -> dict[str, Any]:
    """The layout description: `path`, or the copy shipped in this package."""
    try:
        if path is None:
            text = resources.files("samtm").joinpath("layout.json").read_text()
        else:
            with open(path, encoding="utf-8") as f:
                text = f.read()
        layout = json.loads(text)
    except (OSError, ValueError) as e:
        raise LayoutMismatch(f"cannot read the layout description: {e}") from e
    if layout.get("format") != "samtm-shm-layout":
        raise LayoutMismatch(f"not a samtm layout description (format {layout.get('format')!r})")
    return layout


def _field_type_name(ctype: Any, count: int) -> tuple[str, int]:
    """(JSON type name, element count) of a ctypes field type."""
    if issubclass(ctype, ctypes.Array):
        elem = ctype._type_
        return _field_type_name(elem, 1)[0], ctype._length_
    if issubclass(ctype, ctypes.Structure):
        return ctype.type_name(), count
    for name, scalar in _SCALARS.items():
        if ctype is scalar:
            return name, count
    raise LayoutMismatch(f"unsupported ctypes field type {ctype!r}")


def _get(layout: dict[str, Any], path: tuple[str, ...]) -> Any:
    value: Any = layout
    for key in path:
        if not isinstance(value, dict) or key not in value:
            return None
        value = value[key]
    return value


def check_layout(layout: dict[str, Any]) -> None:
    """Raises `LayoutMismatch` naming the first difference between the mirror and `layout`."""
    problems: list[str] = []
    for path, expected in _CONSTANTS.items():
        got = _get(layout, path)
        if got != expected:
            problems.append(f"{'.'.join(path)}: Rust says {got}, Python mirror has {expected}")
    types = layout.get("types", {})
    for key, struct in MIRROR.items():
        desc = types.get(key)
        if desc is None:
            problems.append(f"type {key} missing from the layout description")
            continue
        if desc.get("type_name") != struct.type_name():
            problems.append(f"{key}: type name {desc.get('type_name')!r} != {struct.type_name()!r}")
        if desc.get("size") != ctypes.sizeof(struct):
            problems.append(f"{key}: size {desc.get('size')} != {ctypes.sizeof(struct)}")
        if desc.get("align") != ctypes.alignment(struct):
            problems.append(f"{key}: align {desc.get('align')} != {ctypes.alignment(struct)}")
        rust_fields = [(f["name"], f["offset"], f["type"], f["count"]) for f in desc.get("fields", [])]
        py_fields = []
        for name, ctype in struct._fields_:
            type_name, count = _field_type_name(ctype, 1)
            py_fields.append((name, getattr(struct, name).offset, type_name, count))
        if rust_fields != py_fields:
            for r, p in zip(rust_fields + [None] * len(py_fields), py_fields + [None] * len(rust_fields)):
                if r != p:
                    problems.append(f"{key}: Rust field {r} != Python field {p}")
                    break
    if problems:
        raise LayoutMismatch("Python mirror and Rust layout differ: " + "; ".join(problems))


def enum(layout: dict[str, Any], name: str) -> dict[str, int]:
    """An enum table from the layout description."""
    table = _get(layout, ("enums", name))
    if not isinstance(table, dict):
        raise LayoutMismatch(f"enum {name} missing from the layout description")
    return table
