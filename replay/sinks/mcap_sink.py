"""The annotated log: every input message copied through byte for byte, plus ``/virdo_est/*`` topics.

Output format by input (this paragraph is meant for the README):

    The annotated log keeps the input's encoding family. A ROS 2 input (an ``.mcap`` with the ``ros2``
    profile, a rosbag2 directory with sqlite3 or MCAP storage) gives an MCAP file with the ``ros2`` profile:
    every input message copied byte for byte (same topics, schemas, message encodings, channel metadata,
    log and publish times, sequence numbers; attachments and metadata records too), and the estimates as
    ROS 2 CDR messages with their ``ros2msg`` definitions embedded, so rosbags, mcap-ros2-support, ``ros2
    bag``, Foxglove and Rerun's MCAP importer read it. A ROS 1 ``.bag`` input gives a ROS 1 bag when the
    output name ends in ``.bag`` (read by ``rosbag``, ``rqt_bag``, rosbags and Foxglove: the ROS 1 route)
    and otherwise an MCAP file with the ``ros1`` profile (``ros1msg`` schemas, ROS 1 serialisation; read by
    Foxglove and the ``mcap`` tools). Estimate topics (``<prefix>`` = ``/virdo_est``):

    - ``<prefix>/surface``: ``sensor_msgs/PointCloud2``, the estimated surface vertices in the object frame
      with float32 fields x, y, z, dx, dy, dz (deflection vector, m) and deflection (its norm, m);
    - ``<prefix>/mesh``: ``foxglove_msgs/SceneUpdate``, one entity with a ``TriangleListPrimitive``
      (indexed triangles, per-vertex colours by deflection) replaced every frame;
    - ``<prefix>/wrench``: ``geometry_msgs/WrenchStamped``, the compensated contact wrench used;
    - ``<prefix>/state``: ``virdo_est_msgs/LatentState``, latent code, covariance (row-major), solver
      status, flag, residual, iterations, tip deflection.

    Every estimate message has the log time of the depth image it was estimated from, and its header stamp
    is that frame's stamp.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from importlib import resources
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Self, cast

import numpy as np
from rosbags.interfaces import MessageDefinitionFormat
from rosbags.typesys import get_types_from_msg
from rosbags.typesys.store import Typestore

from replay.errors import LogReadError, ReplayError
from replay.sinks import FrameOutput, deflection_colors
from replay.sinks.logwriter import (
    ChunkCopyLogWriter,
    ChunkCopySource,
    LogWriter,
    McapLogWriter,
    WriterFormat,
    open_log_writer,
    ros1_type_name,
)
from replay.sinks.mcap_copy import plan_chunk_copy
from replay.sinks.rosmsg import build_message, header_dict, time_dict, typestore
from replay.sources import detect_format
from replay.sources.base import one_line, wrap_errors

POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
SCENE_UPDATE = "foxglove_msgs/msg/SceneUpdate"
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
LATENT_STATE = "virdo_est_msgs/msg/LatentState"

MESH_ENTITY_ID = "virdo_est/mesh"
MESH_COLOR = (0.6, 0.6, 0.6, 1.0)
_SURFACE_FIELDS = ("x", "y", "z", "dx", "dy", "dz", "deflection")
_SURFACE_DTYPE = np.dtype([(n, "<f4") for n in _SURFACE_FIELDS])


def register_msgdefs(ts: Typestore) -> Typestore:
    """Add the embedded ``foxglove_msgs`` and ``virdo_est_msgs`` definitions (``replay/msgdefs``) to ``ts``."""
    types: dict[str, Any] = {}
    for entry in sorted(resources.files("replay").joinpath("msgdefs").iterdir(), key=lambda e: e.name):
        if not entry.name.endswith(".msg"):
            continue
        pkg, name = entry.name.removesuffix(".msg").split("__")
        types.update(get_types_from_msg(entry.read_text(), f"{pkg}/msg/{name}"))
    ts.register(types)
    return ts


def _mesh_metadata(out: FrameOutput) -> list[tuple[str, str]]:
    return [("status", out.status), ("frame_index", str(out.index))]


class _Wire:
    """A minimal serializer: ROS 2 CDR (little-endian, 4-byte encapsulation header, natural alignment relative
    to the payload) or ROS 1 (packed little-endian, strings without NUL, Time as two uint32)."""

    def __init__(self, *, ros2: bool) -> None:
        self.ros2 = ros2
        self.parts: list[bytes] = [b"\x00\x01\x00\x00"] if ros2 else []
        self.n = 0  # payload bytes so far

    def _put(self, b: bytes, align: int) -> None:
        if self.ros2 and align > 1 and self.n % align:
            pad = align - self.n % align
            self.parts.append(b"\x00" * pad)
            self.n += pad
        self.parts.append(b)
        self.n += len(b)

    def u8(self, v: int) -> None:
        self._put(bytes([v]), 1)

    def u32(self, v: int) -> None:
        self._put(int(v).to_bytes(4, "little"), 4)

    def i32(self, v: int) -> None:
        self._put(int(v).to_bytes(4, "little", signed=True), 4)

    def time(self, t_ns: int) -> None:
        sec, nsec = divmod(int(t_ns), 1_000_000_000)
        if self.ros2:  # builtin_interfaces/Time: int32 sec, uint32 nanosec
            self.i32(sec)
        else:  # ROS 1 time: uint32 secs, uint32 nsecs
            self.u32(sec)
        self.u32(nsec)

    def duration(self, t_ns: int) -> None:
        sec, nsec = divmod(int(t_ns), 1_000_000_000)
        self.i32(sec)
        if self.ros2:  # builtin_interfaces/Duration: int32 sec, uint32 nanosec
            self.u32(nsec)
        else:  # ROS 1 duration: int32 secs, int32 nsecs
            self.i32(nsec)

    def string(self, s: str) -> None:
        raw = s.encode()
        if self.ros2:
            self.u32(len(raw) + 1)
            self._put(raw + b"\x00", 1)
        else:
            self.u32(len(raw))
            self._put(raw, 1)

    def f64s(self, a: np.ndarray) -> None:
        if a.size:
            self._put(np.ascontiguousarray(a, dtype="<f8").tobytes(), 8)

    def seq_f64(self, rows: np.ndarray) -> None:
        self.u32(rows.shape[0])
        self.f64s(rows)

    def seq_u32(self, a: np.ndarray) -> None:
        self.u32(a.size)
        if a.size:
            self._put(np.ascontiguousarray(a, dtype="<u4").tobytes(), 4)

    def bytes(self) -> bytes:
        return b"".join(self.parts)


class _Encoder:
    """Serialises one :class:`FrameOutput` into the estimate topics' messages."""

    def __init__(self, ros_version: int, prefix: str, deflection_scale_m: float | None) -> None:
        self.ros_version = ros_version
        self.ts = register_msgdefs(typestore(ros_version))
        self.prefix = prefix.rstrip("/")
        self.scale = deflection_scale_m
        self.topics = {
            f"{self.prefix}/surface": POINT_CLOUD2,
            f"{self.prefix}/mesh": SCENE_UPDATE,
            f"{self.prefix}/wrench": WRENCH_STAMPED,
            f"{self.prefix}/state": LATENT_STATE,
        }
        T = self.ts.types
        self._Point = T["geometry_msgs/msg/Point"]
        self._Color = T["foxglove_msgs/msg/Color"]

    def msgdef(self, typename: str) -> tuple[str, str]:
        """(definition text, md5) in this encoding family."""
        text, md5 = self.ts.generate_msgdef(typename, ros_version=self.ros_version)
        return text, md5

    def schema_name(self, typename: str) -> str:
        return typename if self.ros_version == 2 else ros1_type_name(typename)

    def _ser(self, typename: str, data: dict[str, Any]) -> bytes:
        msg = build_message(self.ts, typename, data)
        raw = self.ts.serialize_cdr(msg, typename) if self.ros_version == 2 else self.ts.serialize_ros1(msg, typename)
        return bytes(raw)

    def mesh_colors(self, out: FrameOutput) -> np.ndarray:
        """(V, 4) float64 RGBA in [0, 1] by deflection magnitude."""
        mag = out.deflection_norm_m
        scale = self.scale if self.scale is not None else max(float(mag.max(initial=0.0)), 1e-6)
        return deflection_colors(mag, scale_m=scale).astype(np.float64) / 255.0

    def mesh_dict(self, out: FrameOutput) -> dict[str, Any]:
        """The ``foxglove_msgs/SceneUpdate`` of one frame as a nested dict (the reference encoding)."""
        rgba = self.mesh_colors(out)
        P, C = self._Point, self._Color
        entity = {
            "timestamp": time_dict(out.stamp_ns),
            "frame_id": out.frame_id,
            "id": MESH_ENTITY_ID,
            "lifetime": {"sec": 0, "nanosec": 0},
            "frame_locked": True,
            "metadata": [{"key": k, "value": v} for k, v in _mesh_metadata(out)],
            "arrows": [],
            "cubes": [],
            "spheres": [],
            "cylinders": [],
            "lines": [],
            "triangles": [
                {
                    "pose": {
                        "position": {"x": 0.0, "y": 0.0, "z": 0.0},
                        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                    },
                    "points": [P(x=x, y=y, z=z) for x, y, z in out.vertices_m.astype(np.float64).tolist()],
                    "color": dict(zip("rgba", MESH_COLOR, strict=True)),
                    "colors": [C(r=r, g=g, b=b, a=a) for r, g, b, a in rgba.tolist()],
                    "indices": out.faces.astype(np.uint32).ravel(),
                }
            ],
            "texts": [],
            "models": [],
        }
        return {"deletions": [], "entities": [entity]}

    def mesh_bytes(self, out: FrameOutput) -> bytes:
        """The serialized ``SceneUpdate`` of :meth:`mesh_dict`, written with numpy (≈50x faster than building
        10k point objects; tests check it is byte-identical to rosbags' serialisation of the dict)."""
        w = _Wire(ros2=self.ros_version == 2)
        w.u32(0)  # deletions
        w.u32(1)  # entities
        w.time(out.stamp_ns)
        w.string(out.frame_id)
        w.string(MESH_ENTITY_ID)
        w.duration(0)
        w.u8(1)  # frame_locked
        meta = _mesh_metadata(out)
        w.u32(len(meta))
        for k, v in meta:
            w.string(k)
            w.string(v)
        for _ in range(5):  # arrows, cubes, spheres, cylinders, lines
            w.u32(0)
        w.u32(1)  # triangles
        w.f64s(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))  # pose
        w.seq_f64(out.vertices_m.astype(np.float64))
        w.f64s(np.array(MESH_COLOR))
        w.seq_f64(self.mesh_colors(out))
        w.seq_u32(out.faces.astype(np.uint32).ravel())
        w.u32(0)  # texts
        w.u32(0)  # models
        return w.bytes()

    def encode(self, out: FrameOutput) -> list[tuple[str, bytes]]:
        """(topic, serialized bytes) of every estimate message of one frame."""
        p = self.prefix
        header = header_dict(out.stamp_ns, out.frame_id)
        mag = out.deflection_norm_m
        n = out.vertices_m.shape[0]
        cloud = np.empty(n, dtype=_SURFACE_DTYPE)
        for k, c in enumerate("xyz"):
            cloud[c] = out.vertices_m[:, k]
            cloud["d" + c] = out.deflection_m[:, k]
        cloud["deflection"] = mag
        msgs = [
            (
                f"{p}/surface",
                self._ser(
                    POINT_CLOUD2,
                    {
                        "header": header,
                        "height": 1,
                        "width": n,
                        "fields": [
                            {"name": name, "offset": 4 * k, "datatype": 7, "count": 1}
                            for k, name in enumerate(_SURFACE_FIELDS)
                        ],
                        "is_bigendian": False,
                        "point_step": _SURFACE_DTYPE.itemsize,
                        "row_step": _SURFACE_DTYPE.itemsize * n,
                        "data": cloud.tobytes(),
                        "is_dense": bool(np.isfinite(out.vertices_m).all()),
                    },
                ),
            )
        ]
        msgs.append((f"{p}/mesh", self.mesh_bytes(out)))
        if out.wrench_force_N is not None and out.wrench_torque_Nm is not None:
            f, t = out.wrench_force_N, out.wrench_torque_Nm
            msgs.append(
                (
                    f"{p}/wrench",
                    self._ser(
                        WRENCH_STAMPED,
                        {
                            "header": header_dict(out.stamp_ns, out.wrench_frame_id),
                            "wrench": {
                                "force": dict(zip("xyz", map(float, f), strict=True)),
                                "torque": dict(zip("xyz", map(float, t), strict=True)),
                            },
                        },
                    ),
                )
            )
        tip = out.tip
        msgs.append(
            (
                f"{p}/state",
                self._ser(
                    LATENT_STATE,
                    {
                        "header": header,
                        "frame_index": out.index,
                        "dim": out.latent.shape[0],
                        "latent": out.latent,
                        "latent_covariance": out.latent_cov.ravel(),
                        "status": out.status,
                        "flagged": out.flagged,
                        "reason": out.reason,
                        "residual": float(out.residual),
                        "iterations": int(out.iterations),
                        "tip_deflection": dict(zip("xyz", map(float, tip), strict=True)),
                        "max_deflection": float(mag.max(initial=0.0)),
                    },
                ),
            )
        )
        return msgs


class McapAnnotator:
    """Copy a log through and add the estimates (see the module docstring for formats and topics).

    Use as a context manager; call :meth:`write` once per frame in non-decreasing ``log_time_ns`` order.
    The output appears at ``output_path`` only when the block exits without an exception. An MCAP input with
    a summary and message indexes — a file, or the one uncompressed file of a rosbag2 folder — has its chunks
    copied as they are (:mod:`replay.sinks.mcap_copy`: no decompression and recompression; ``chunks_copied``
    counts them); any other input is copied message by message (``copied`` counts the messages either way).

    ``topic_prefix``: namespace of the added topics; ``compression``: "zstd" | "lz4" | "none" for MCAP chunks
    (a ROS 1 bag uses lz4 for "zstd"/"lz4"); ``deflection_scale_m``: deflection (m) shown red in the mesh
    colours (None: each frame's largest).
    """

    def __init__(
        self,
        input_path: str | os.PathLike[str],
        output_path: str | os.PathLike[str],
        *,
        topic_prefix: str = "/virdo_est",
        compression: str = "zstd",
        deflection_scale_m: float | None = None,
    ) -> None:
        self.input_path = Path(input_path)
        self.output_path = Path(output_path)
        if compression not in ("zstd", "lz4", "none"):
            raise ReplayError(f"MCAP compression {compression!r} is not zstd, lz4 or none")
        if not topic_prefix.startswith("/") or topic_prefix.rstrip("/") == "":
            raise ReplayError(f"topic prefix {topic_prefix!r} must be an absolute namespace such as /virdo_est")
        self.compression = compression
        self.fmt, self.storage = detect_format(self.input_path)
        with contextlib.suppress(OSError):
            if self.output_path.exists() and self.output_path.resolve() == self.input_path.resolve():
                raise ReplayError(f"{self.output_path}: the output would overwrite the input log")
        if self.fmt == "ros1":
            self.output_format = "ros1-bag" if self.output_path.suffix == ".bag" else "mcap-ros1"
        else:
            self.output_format = "mcap-ros2"
        self._prefix = topic_prefix
        self._scale = deflection_scale_m
        self.copied = 0
        self.chunks_copied = 0
        self.estimates = 0
        self._last_log_time: int | None = None
        self._open = False

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> Self:
        parent = self.output_path.parent
        if not parent.is_dir():
            raise ReplayError(f"{self.output_path}: the output directory {parent} does not exist")
        try:
            self._start()
        except BaseException:
            self._abort()
            raise
        self._open = True
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if not self._open:
            return
        self._open = False
        if exc_type is not None:
            self._abort()
            return
        try:
            self._copy_until(None)
            self._writer.close()  # the finished log renamed onto the output path
        finally:
            self._abort()

    def _abort(self) -> None:
        """Close the input and drop an unfinished output (nothing appears at the output path)."""
        for closer in ("_close_input", "_abort_output"):
            fn = getattr(self, closer, None)
            if fn is not None:
                with contextlib.suppress(Exception):
                    fn()

    # ------------------------------------------------------------------ input
    def _start(self) -> None:
        ros_version = 1 if self.output_format != "mcap-ros2" else 2
        self._mcap_path: Path | None = self.input_path if self.fmt == "mcap" else None
        self._bag_count: int | None = None  # a rosbag2 folder's message count
        if self.fmt == "ros2" and self.storage == "mcap":
            with wrap_errors(self.input_path, "cannot read the rosbag2 folder"):
                found = _single_mcap_file(self.input_path)
            if found is not None:
                self._mcap_path, self._bag_count = found
        if self._mcap_path is not None:
            self._open_mcap_input()
            ros_version = 1 if self._profile == "ros1" else 2
            self.output_format = "mcap-ros1" if ros_version == 1 else "mcap-ros2"  # the input's profile
            copyable = self._plan is not None and self._plan.statistics.message_count == self._bag_count
            if self._bag_count is not None and not copyable:  # a bag's file whose chunks cannot be copied (or
                # that holds other messages than the bag lists): the bag through rosbags, message by message
                self._close_input()
                self._mcap_path = self._bag_count = None
        if self._mcap_path is None:
            self._open_rosbags_input()
        self._enc = _Encoder(ros_version, self._prefix, self._scale)
        clash = sorted(set(self._enc.topics) & self._input_topics)
        if clash:
            raise ReplayError(
                f"{self.input_path}: already has topic {clash[0]}; choose another topic prefix for the estimates"
            )
        self._open_output()
        self._pending: tuple[Any, int, int, int, bytes] | None = None

    def _open_mcap_input(self) -> None:
        from mcap.reader import make_reader

        assert self._mcap_path is not None
        path = self._mcap_path
        self._fin: IO[bytes] = path.open("rb")
        self._close_input = self._fin.close
        with wrap_errors(path, "cannot read MCAP"):
            self._reader = make_reader(self._fin, validate_crcs=True)
            header = self._reader.get_header()
            self._profile = header.profile
            self._summary = self._reader.get_summary()
            self._attachments = list(self._reader.iter_attachments()) if self._summary is not None else []
            self._metadata = list(self._reader.iter_metadata()) if self._summary is not None else []
            # an indexed, chunked input: its chunks are copied as they are (no decompression, no recompression)
            self._plan = plan_chunk_copy(self._fin, self._summary, path=str(path))
        self._input_topics = {c.topic for c in self._summary.channels.values()} if self._summary else set()

        def messages() -> Iterator[tuple[Any, int, int, int, bytes]]:
            for schema, channel, message in self._reader.iter_messages():
                yield (
                    (schema, channel),
                    int(message.log_time),
                    int(message.publish_time),
                    int(message.sequence),
                    message.data,
                )

        self._messages = messages()
        # an input message's output channel: the input's channel, registered (with its schema) on first use when
        # the input has no summary to register them all up front
        self._connection_of: Callable[[Any], int] = lambda key: self._mcap_channel(key[1], key[0])

    def _open_rosbags_input(self) -> None:
        self._plan = None
        from replay.sources.rosbags_source import RosbagsSource

        src = RosbagsSource(self.input_path, fmt=self.fmt, storage=self.storage)
        self._close_input = src.close
        self._anyreader = src.anyreader
        self._input_topics = {c.topic for c in self._anyreader.connections}

        def messages() -> Iterator[tuple[Any, int, int, int, bytes]]:
            for conn, t_ns, data in self._anyreader.messages():
                yield conn, int(t_ns), int(t_ns), 0, bytes(data)

        self._messages = messages()
        self._connection_of = lambda conn: self._conns[(id(conn.owner), conn.id)]

    def _next_input(self) -> tuple[Any, int, int, int, bytes] | None:
        with wrap_errors(self.input_path, "cannot read messages"):
            return next(self._messages, None)

    # ------------------------------------------------------------------ output
    def _open_output(self) -> None:
        """The output's writer (:func:`~replay.sinks.logwriter.open_log_writer`, by ``output_format``), with the
        input's connections and then the estimate topics."""
        mcap_input = self._mcap_path is not None
        copy = ChunkCopySource(self._fin, self._plan, str(self._mcap_path)) if self._plan is not None else None
        self._writer: LogWriter = open_log_writer(
            self.output_path,
            cast(WriterFormat, self.output_format),
            compression=self.compression,
            profile=self._profile if mcap_input else None,
            library="virdo-est",
            chunk_copy=copy,
        )
        self._abort_output = self._writer.abort
        self._copier = self._writer if isinstance(self._writer, ChunkCopyLogWriter) else None
        self._conns: dict[Any, int] = {}  # input channel / connection -> output connection
        self._schema_ids: dict[int, int] = {}
        if mcap_input:
            w = self._mcap_writer()
            if self._copier is None and self._summary is not None:
                # the input's schemas and channels in id order (a chunk copy's writer holds them already)
                for sid in sorted(self._summary.schemas):
                    self._mcap_schema(self._summary.schemas[sid])
                for cid in sorted(self._summary.channels):
                    self._mcap_channel(self._summary.channels[cid])
            for m in self._metadata:
                w.add_metadata(m.name, dict(m.metadata))
            for a in self._attachments:
                w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        else:
            for conn in self._anyreader.connections:
                self._conns[(id(conn.owner), conn.id)] = self._rosbags_connection(conn)
        self._est_channels = {
            topic: self._writer.add_connection(topic, typename, typestore=self._enc.ts)
            for topic, typename in self._enc.topics.items()
        }

    def _mcap_writer(self) -> McapLogWriter:
        w = self._writer
        assert isinstance(w, McapLogWriter)  # an MCAP input gives an MCAP output
        return w

    def _mcap_schema(self, schema: Any) -> int:
        if schema.id not in self._schema_ids:
            self._schema_ids[schema.id] = self._mcap_writer().add_schema(schema.name, schema.encoding, schema.data)
        return self._schema_ids[schema.id]

    def _mcap_channel(self, channel: Any, schema: Any = None) -> int:
        if channel.id not in self._conns:
            sid = 0
            if channel.schema_id:
                if channel.schema_id in self._schema_ids:
                    sid = self._schema_ids[channel.schema_id]
                elif schema is not None:
                    sid = self._mcap_schema(schema)
            self._conns[channel.id] = self._mcap_writer().add_channel(
                channel.topic, channel.message_encoding, sid, dict(channel.metadata)
            )
        return self._conns[channel.id]

    def _rosbags_connection(self, conn: Any) -> int:
        """A rosbags connection on the output: its definition (generated from the reader's typestore when the input
        has none), hash and ROS 1 header fields."""
        fmt = conn.msgdef.format
        ext = conn.ext
        return self._writer.add_connection(
            conn.topic,
            conn.msgtype,
            typestore=self._anyreader.typestore,
            msgdef=None if fmt == MessageDefinitionFormat.NONE else conn.msgdef.data,
            idl=fmt == MessageDefinitionFormat.IDL,
            md5sum=conn.digest,
            callerid=getattr(ext, "callerid", None),
            latching=getattr(ext, "latching", None),
        )

    def _write_copy(self, item: tuple[Any, int, int, int, bytes]) -> None:
        key, log_time, publish_time, sequence, data = item
        self._writer.write(self._connection_of(key), log_time, data, publish_time_ns=publish_time, sequence=sequence)
        self.copied += 1

    def _copy_until(self, log_time_ns: int | None) -> None:
        if self._copier is not None:
            with wrap_errors(self._mcap_path or self.input_path, "cannot copy chunks"):
                self._copier.copy_until(log_time_ns)
            self.copied = self._copier.copied_messages
            self.chunks_copied = self._copier.copied_chunks
            return
        while True:
            item = self._pending if self._pending is not None else self._next_input()
            self._pending = None
            if item is None:
                return
            if log_time_ns is not None and item[1] > log_time_ns:
                self._pending = item
                return
            self._write_copy(item)

    # ------------------------------------------------------------------ estimates
    def write(self, out: FrameOutput) -> None:
        """Add one frame's estimates at ``out.log_time_ns`` (copying the input up to that time first)."""
        if not self._open:
            raise ReplayError("McapAnnotator.write called outside its with block")
        if self._last_log_time is not None and out.log_time_ns < self._last_log_time:
            raise ReplayError(
                f"FrameOutput {out.index}: log time {out.log_time_ns} is before the previous frame's "
                f"{self._last_log_time}; write estimates in log-time order"
            )
        self._last_log_time = out.log_time_ns
        self._copy_until(out.log_time_ns)
        try:
            msgs = self._enc.encode(out)
        except (KeyError, ValueError, TypeError) as exc:
            raise ReplayError(f"FrameOutput {out.index}: cannot encode the estimate: {one_line(exc)}") from exc
        for topic, data in msgs:
            self._writer.write(self._est_channels[topic], out.log_time_ns, data, publish_time_ns=out.log_time_ns)
        self.estimates += 1


def _single_mcap_file(folder: Path) -> tuple[Path, int] | None:
    """The MCAP file of a rosbag2 folder that holds one, uncompressed, and the bag's message count (None: several
    files, or compressed files or messages: those are copied message by message through rosbags). Its chunks can
    then be copied as they are, with the channels' metadata (QoS profiles) that rosbag2 stored in it."""
    from rosbags.rosbag2 import Reader

    files = sorted(p for p in folder.iterdir() if p.suffix == ".mcap" and p.is_file())
    if len(files) != 1:
        return None
    with Reader(folder) as bag:
        if bag.compression_mode:
            return None
        return files[0], int(bag.message_count)


def default_output_suffix(input_path: str | os.PathLike[str]) -> str:
    """``.bag`` for a ROS 1 input (so ROS 1 tooling reads the annotated log), ``.mcap`` otherwise."""
    try:
        fmt, _ = detect_format(Path(input_path))
    except LogReadError:
        return ".mcap"
    return ".bag" if fmt == "ros1" else ".mcap"
