"""Build and serialize ROS messages from plain nested dicts with rosbags' typestores.

``build_message(ts, "sensor_msgs/msg/CameraInfo", {...})`` turns a dict written with ROS 2 field names into
the typestore's message object, for either a ROS 2 or a ROS 1 typestore: ROS 1's upper-case names (``K``,
``D``) are filled from the lower-case keys and a ROS 1 header's ``seq`` defaults to 0. Every other field
must be given (a missing one is a :class:`KeyError` naming it: no silent zero-fill, unlike mcap_ros2).
Primitive arrays accept lists, numpy arrays or (for ``uint8``) bytes.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

_NP = {
    "bool": np.bool_,
    "byte": np.uint8,
    "char": np.uint8,
    "int8": np.int8,
    "uint8": np.uint8,
    "int16": np.int16,
    "uint16": np.uint16,
    "int32": np.int32,
    "uint32": np.uint32,
    "int64": np.int64,
    "uint64": np.uint64,
    "float32": np.float32,
    "float64": np.float64,
}

TF2_MSG = "geometry_msgs/TransformStamped[] transforms"


def typestore(ros_version: int) -> Typestore:
    """A fresh typestore: ROS 2 Humble, or ROS 1 Noetic with ``tf2_msgs/msg/TFMessage`` added."""
    if ros_version == 2:
        return get_typestore(Stores.ROS2_HUMBLE)
    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg(TF2_MSG, "tf2_msgs/msg/TFMessage"))
    return ts


def _value(ts: Typestore, spec: tuple[Any, Any], value: Any, where: str) -> Any:
    kind, arg = spec
    kind = int(kind)
    if kind == 1:  # BASE
        name = arg[0]
        if name == "string":
            return str(value)
        if name == "bool":
            return bool(value)
        return _NP[name](value) if name in _NP else value
    if kind == 2:  # NAME (nested message)
        return build_message(ts, arg, value, where=where)
    # ARRAY (3) or SEQUENCE (4)
    (sub_kind, sub_arg), _n = arg
    if int(sub_kind) == 1 and sub_arg[0] in _NP:
        dtype = _NP[sub_arg[0]]
        if isinstance(value, bytes | bytearray | memoryview):
            return np.frombuffer(bytes(value), dtype=np.uint8).view(dtype).copy()
        return np.asarray(value, dtype=dtype).reshape(-1).copy()
    return [_value(ts, (sub_kind, sub_arg), v, where) for v in value]


def build_message(ts: Typestore, typename: str, data: Mapping[str, Any] | Any, *, where: str = "") -> Any:
    """The typestore message object of ``typename`` from a nested dict (see the module docstring)."""
    if not isinstance(data, Mapping):
        return data  # already a message object
    _consts, fields = ts.fielddefs[typename]
    cls = ts.types[typename]
    kwargs: dict[str, Any] = {}
    for name, spec in fields:
        path = f"{where}.{name}" if where else f"{typename}.{name}"
        if name in data:
            value = data[name]
        elif name.lower() in data:
            value = data[name.lower()]
        elif name == "seq":
            value = 0
        else:
            raise KeyError(f"{path} missing")
        kwargs[name] = _value(ts, spec, value, path)
    return cls(**kwargs)


def serialize(ts: Typestore, typename: str, data: Mapping[str, Any], *, ros_version: int) -> bytes:
    """CDR (ROS 2) or ROS 1 bytes of a message given as a nested dict."""
    msg = build_message(ts, typename, data)
    raw = ts.serialize_cdr(msg, typename) if ros_version == 2 else ts.serialize_ros1(msg, typename)
    return bytes(raw)


def time_dict(t_ns: int) -> dict[str, int]:
    """``builtin_interfaces/Time`` fields of an int-nanosecond time."""
    return {"sec": int(t_ns) // 1_000_000_000, "nanosec": int(t_ns) % 1_000_000_000}


def header_dict(t_ns: int, frame_id: str) -> dict[str, Any]:
    """``std_msgs/Header`` fields (``seq`` 0 for ROS 1)."""
    return {"stamp": time_dict(t_ns), "frame_id": frame_id}
