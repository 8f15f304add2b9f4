"""One interface for writing a robot log, whatever its format: :class:`LogWriter`, chosen by :func:`open_log_writer`.

A writer is opened on its output path, gets its connections (a topic with its message type and definition), takes
serialized messages in log-time order, and is closed:

    with open_log_writer(path, "mcap-ros2", library="me") as w:
        conn = w.add_connection("/ft/wrench", "geometry_msgs/msg/WrenchStamped", typestore=ts)
        w.write(conn, log_time_ns, cdr_bytes)

Everything goes to a temporary path beside the output (:func:`virdo_est.files.atomic_path`); :meth:`~LogWriter.close`
finishes the file and renames it onto the output, :meth:`~LogWriter.abort` (or leaving the ``with`` block with an
exception) removes it: nothing is at the output path until the log is complete, and a crash leaves only a hidden
``.<name>.*.partial`` folder beside it.

Formats (:data:`WRITER_FORMATS`), each written by the library that does it:

- ``mcap-ros2``: an MCAP file (``mcap.writer.Writer``), profile ``ros2``, ``ros2msg`` (or ``ros2idl``) schemas and
  CDR messages;
- ``mcap-ros1``: an MCAP file, profile ``ros1``, ``ros1msg`` schemas, ROS 1 serialisation, each channel with its
  ``md5sum`` (and ``callerid`` / ``latching`` when known) metadata;
- either MCAP format with ``chunk_copy``: :class:`ChunkCopyLogWriter`, which copies an input MCAP's chunks as they
  are (:mod:`replay.sinks.mcap_copy`) and adds the new messages in chunks of their own;
- ``ros1-bag``: a ROS 1 bag (``rosbags.rosbag1.Writer``; lz4 chunks unless ``compression="none"``);
- ``rosbag2``: a rosbag2 folder (``rosbags.rosbag2.Writer``, version 9, sqlite3 or MCAP storage).

The MCAP writers also copy an input MCAP's own records (:meth:`McapLogWriter.add_schema`, ``add_channel``,
``add_metadata``, ``add_attachment``), so an annotated log keeps the input's schema and channel ids.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, TYPE_CHECKING, Any, Literal, Protocol, Self

from replay.errors import ReplayError
from virdo_est.files import atomic_path

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

    from replay.sinks.mcap_copy import ChunkCopyPlan

WriterFormat = Literal["mcap-ros2", "mcap-ros1", "ros1-bag", "rosbag2"]
WRITER_FORMATS: tuple[str, ...] = ("mcap-ros2", "mcap-ros1", "ros1-bag", "rosbag2")
COMPRESSIONS: tuple[str, ...] = ("zstd", "lz4", "none")

__all__ = [
    "COMPRESSIONS",
    "WRITER_FORMATS",
    "ChunkCopyLogWriter",
    "ChunkCopySource",
    "LogWriter",
    "McapLogWriter",
    "Ros1BagWriter",
    "Rosbag2Writer",
    "WriterFormat",
    "open_log_writer",
    "ros1_type_name",
]


def ros1_type_name(msgtype: str) -> str:
    """``pkg/msg/Name`` → ``pkg/Name`` (ROS 1 spelling)."""
    return msgtype.replace("/msg/", "/")


class LogWriter(Protocol):
    """A log being written (see the module docstring). Connections are ints, in the order they were added."""

    path: Path
    """The output path (a file, or a folder for ``rosbag2``); it exists only after :meth:`close`."""

    def add_connection(
        self,
        topic: str,
        msgtype: str,
        *,
        typestore: Typestore | None = None,
        msgdef: str | None = None,
        idl: bool = False,
        md5sum: str | None = None,
        callerid: str | None = None,
        latching: int | None = None,
    ) -> int:
        """Add a topic of ``msgtype`` (``pkg/msg/Name``). Its definition is ``msgdef`` (``.msg`` text, or IDL when
        ``idl``; with ``md5sum`` for ROS 1), else generated from ``typestore``. ``callerid`` / ``latching``: the
        ROS 1 connection header fields (ignored by ROS 2 formats). Returns the connection."""
        ...

    def write(
        self, connection: int, log_time_ns: int, data: bytes, *, publish_time_ns: int | None = None, sequence: int = 0
    ) -> None:
        """Write one serialized message at ``log_time_ns`` (``publish_time_ns`` and ``sequence``: MCAP only;
        publish time defaults to the log time)."""
        ...

    def close(self) -> None:
        """Finish the log and rename it onto :attr:`path`."""
        ...

    def abort(self) -> None:
        """Drop the log: nothing appears at :attr:`path`."""
        ...

    def __enter__(self) -> Self: ...

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None: ...


class _AtomicWriter:
    """The life cycle every writer shares: a temporary path from :func:`atomic_path`, renamed by :meth:`close`."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._stack = contextlib.ExitStack()
        self._tmp: Path = self._stack.enter_context(atomic_path(self.path))
        self._done = False
        try:
            self._open()
        except BaseException:
            self.abort()
            raise

    def _open(self) -> None:
        raise NotImplementedError

    def _finish(self) -> None:
        raise NotImplementedError

    def _discard(self) -> None:
        """Release the library's writer after a failure (whatever it left is removed with the temporary path)."""

    def close(self) -> None:
        if self._done:
            return
        try:
            self._finish()
        except BaseException:
            self.abort()
            raise
        self._done = True
        self._stack.close()  # renames the finished log onto the output path

    def abort(self) -> None:
        if self._done:
            return
        self._done = True
        with contextlib.suppress(Exception):
            self._discard()
        err = ReplayError(f"{self.path}: writing aborted")
        self._stack.__exit__(ReplayError, err, None)  # removes the temporary path

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class McapLogWriter(_AtomicWriter):
    """An MCAP file through ``mcap.writer.Writer`` (``mcap-ros2`` or ``mcap-ros1``)."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        ros_version: int,
        profile: str | None = None,
        compression: str = "zstd",
        chunk_size: int | None = None,
        library: str = "virdo-est",
    ) -> None:
        if compression not in COMPRESSIONS:
            raise ReplayError(f"MCAP compression {compression!r} is not zstd, lz4 or none")
        self.ros_version = ros_version
        self.profile = profile if profile is not None else ("ros2" if ros_version == 2 else "ros1")
        self.compression = compression
        self.chunk_size = chunk_size
        self.library = library
        super().__init__(path)

    def _open(self) -> None:
        self._file: IO[bytes] = self._tmp.open("wb")
        self._w: Any = self._make_writer(self._file)
        self._w.start(profile=self.profile, library=self.library)

    def _make_writer(self, fh: IO[bytes]) -> Any:
        from mcap.writer import CompressionType, Writer

        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if self.chunk_size is None:
            return Writer(fh, compression=comp[self.compression])
        return Writer(fh, compression=comp[self.compression], chunk_size=self.chunk_size)

    def _finish(self) -> None:
        self._w.finish()
        self._file.close()

    def _discard(self) -> None:
        self._file.close()

    # the MCAP records themselves (an input MCAP's, copied with their ids' order)
    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Register a schema record; returns its id."""
        return int(self._w.register_schema(name, encoding, data))

    def add_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]) -> int:
        """Register a channel record (``schema_id`` 0: schemaless); returns its id (a connection)."""
        return int(self._w.register_channel(topic, message_encoding, schema_id, metadata))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._w.add_metadata(name, data)

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        self._w.add_attachment(create_time, log_time, name, media_type, data)

    def add_connection(
        self,
        topic: str,
        msgtype: str,
        *,
        typestore: Typestore | None = None,
        msgdef: str | None = None,
        idl: bool = False,
        md5sum: str | None = None,
        callerid: str | None = None,
        latching: int | None = None,
    ) -> int:
        meta: dict[str, str] = {}
        if self.ros_version == 2:
            schema_encoding = "ros2idl" if idl else "ros2msg"
            if idl or msgdef:
                text = msgdef or ""
            else:
                text = _typestore(typestore, msgtype).generate_msgdef(msgtype, ros_version=2)[0]
            name, encoding = msgtype, "cdr"
        else:
            if msgdef is None or md5sum is None:
                msgdef, md5sum = _typestore(typestore, msgtype).generate_msgdef(msgtype, ros_version=1)
            text, schema_encoding, name, encoding = msgdef, "ros1msg", ros1_type_name(msgtype), "ros1"
            meta["md5sum"] = md5sum
            if callerid:
                meta["callerid"] = str(callerid)
            if latching is not None:
                meta["latching"] = str(int(latching))
        sid = self.add_schema(name, schema_encoding, text.encode())
        return self.add_channel(topic, encoding, sid, meta)

    def write(
        self, connection: int, log_time_ns: int, data: bytes, *, publish_time_ns: int | None = None, sequence: int = 0
    ) -> None:
        t = int(log_time_ns)
        self._w.add_message(connection, t, data, t if publish_time_ns is None else int(publish_time_ns), sequence)


@dataclass(frozen=True)
class ChunkCopySource:
    """An input MCAP whose chunks a :class:`ChunkCopyLogWriter` copies: its open stream and its plan."""

    stream: IO[bytes]
    plan: ChunkCopyPlan
    path: str = ""
    """The input's name, for error messages."""


class ChunkCopyLogWriter(McapLogWriter):
    """An MCAP file that holds an input MCAP's chunks as they are (:class:`~replay.sinks.mcap_copy.ChunkCopyWriter`):
    its schemas and channels keep their ids (add them first, in id order, with :meth:`add_schema` /
    :meth:`add_channel`), :meth:`copy_until` copies the chunks up to a log time, and new messages go in chunks of
    their own."""

    def __init__(self, path: str | os.PathLike[str], source: ChunkCopySource, **kw: Any) -> None:
        self.source = source
        super().__init__(path, **kw)

    def _make_writer(self, fh: IO[bytes]) -> Any:
        from replay.sinks.mcap_copy import ChunkCopyWriter

        s = self.source
        return ChunkCopyWriter(fh, s.stream, s.plan, compression=self.compression, path=s.path)

    def copy_until(self, log_time_ns: int | None) -> None:
        """Copy the input's chunks that start at or before ``log_time_ns`` (None: all that are left)."""
        self._w.copy_until(log_time_ns)

    @property
    def copied_messages(self) -> int:
        return int(self._w.copied_messages)

    @property
    def copied_chunks(self) -> int:
        return int(self._w.copied_chunks)


class _RosbagsWriter(_AtomicWriter):
    """What the two rosbags writers share: their connections by index, ``close`` to finish or discard, and
    ``write`` (rosbags keeps no publish time or sequence)."""

    _conns: list[Any]
    _w: Any  # rosbags.rosbag1.Writer or rosbags.rosbag2.Writer, made by _open

    def _finish(self) -> None:
        self._w.close()

    def _discard(self) -> None:
        self._w.close()

    def write(
        self, connection: int, log_time_ns: int, data: bytes, *, publish_time_ns: int | None = None, sequence: int = 0
    ) -> None:
        self._w.write(self._conns[connection], int(log_time_ns), data)


class Ros1BagWriter(_RosbagsWriter):
    """A ROS 1 bag through ``rosbags.rosbag1.Writer`` (lz4 chunks unless ``compression == "none"``)."""

    def __init__(self, path: str | os.PathLike[str], *, compression: str = "none") -> None:
        if compression not in COMPRESSIONS:
            raise ReplayError(f"bag compression {compression!r} is not zstd, lz4 or none")
        self.compression = compression
        self._conns: list[Any] = []
        super().__init__(path)

    def _open(self) -> None:
        from rosbags.rosbag1 import Writer

        self._w = Writer(self._tmp)
        if self.compression != "none":
            self._w.set_compression(Writer.CompressionFormat.LZ4)
        self._w.open()

    def add_connection(
        self,
        topic: str,
        msgtype: str,
        *,
        typestore: Typestore | None = None,
        msgdef: str | None = None,
        idl: bool = False,
        md5sum: str | None = None,
        callerid: str | None = None,
        latching: int | None = None,
    ) -> int:
        if idl:
            raise ReplayError(f"topic {topic}: a ROS 1 bag cannot hold an IDL message definition ({msgtype})")
        self._conns.append(
            self._w.add_connection(
                topic, msgtype, typestore=typestore, msgdef=msgdef, md5sum=md5sum, callerid=callerid, latching=latching
            )
        )
        return len(self._conns) - 1


class Rosbag2Writer(_RosbagsWriter):
    """A rosbag2 folder through ``rosbags.rosbag2.Writer`` (version 9; ``storage`` "sqlite3" or "mcap")."""

    def __init__(self, path: str | os.PathLike[str], *, storage: str = "sqlite3") -> None:
        if storage not in ("sqlite3", "mcap"):
            raise ReplayError(f"rosbag2 storage {storage!r} is not sqlite3 or mcap")
        self.storage = storage
        self._conns: list[Any] = []
        super().__init__(path)

    def _open(self) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3
        self._w = Writer(self._tmp, version=9, storage_plugin=plugin)
        self._w.open()

    def add_connection(
        self,
        topic: str,
        msgtype: str,
        *,
        typestore: Typestore | None = None,
        msgdef: str | None = None,
        idl: bool = False,
        md5sum: str | None = None,
        callerid: str | None = None,
        latching: int | None = None,
    ) -> int:
        if msgdef is not None:
            raise ReplayError(f"topic {topic}: the rosbag2 writer takes its definitions from a typestore")
        self._conns.append(self._w.add_connection(topic, msgtype, typestore=_typestore(typestore, msgtype)))
        return len(self._conns) - 1


def _typestore(ts: Typestore | None, msgtype: str) -> Typestore:
    if ts is None:
        raise ReplayError(f"message type {msgtype}: no definition given and no typestore to generate it from")
    return ts


def open_log_writer(
    path: str | os.PathLike[str],
    fmt: WriterFormat,
    *,
    compression: str = "zstd",
    chunk_size: int | None = None,
    profile: str | None = None,
    library: str = "virdo-est",
    ros2_storage: str = "sqlite3",
    chunk_copy: ChunkCopySource | None = None,
) -> LogWriter:
    """The writer of format ``fmt`` (:data:`WRITER_FORMATS`) on ``path`` (see the module docstring).

    MCAP: ``compression`` of its chunks, ``chunk_size`` in bytes (None: the library's 1 MiB), ``profile`` (None: the
    format's), ``library`` in its header, ``chunk_copy``: an input whose chunks are copied. ROS 1 bag:
    ``compression`` "zstd" / "lz4" give lz4 chunks. rosbag2: ``ros2_storage``."""
    if fmt in ("mcap-ros2", "mcap-ros1"):
        kw: dict[str, Any] = {
            "ros_version": 2 if fmt == "mcap-ros2" else 1,
            "profile": profile,
            "compression": compression,
            "chunk_size": chunk_size,
            "library": library,
        }
        if chunk_copy is not None:
            return ChunkCopyLogWriter(path, chunk_copy, **kw)
        return McapLogWriter(path, **kw)
    if chunk_copy is not None:
        raise ReplayError(f"{path}: only an MCAP output can copy an input's chunks, not {fmt}")
    if fmt == "ros1-bag":
        return Ros1BagWriter(path, compression=compression)
    if fmt == "rosbag2":
        return Rosbag2Writer(path, storage=ros2_storage)
    raise ReplayError(f"{path}: unknown log format {fmt!r} (one of {', '.join(WRITER_FORMATS)})")
