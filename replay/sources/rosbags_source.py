"""Reading ROS 1 bags, rosbag2 directories and ROS 2 storage files through rosbags' ``AnyReader``."""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.typesys import Stores, get_typestore

from replay.errors import LogReadError, ReplayError
from replay.records import RawMessage, Record
from replay.sources.base import LogSource, TopicInfo, as_log_error, guarded, one_line, wrap_errors
from replay.sources.decode import WRENCH_STAMPED, fast_wrench_stamped, normalize_type, to_records


def _qos_mismatch(reader: AnyReader) -> bool:
    """True when a rosbag2 directory's metadata connections match none of its storage's connections.

    rosbags matches the two by topic, type and QoS/serialisation; when metadata.yaml's QoS text differs from
    the storage file's it silently yields no message although ``message_count`` says otherwise.
    """
    for sub in reader.readers:
        storage = getattr(sub, "storage", None)
        meta_conns = getattr(storage, "connections", None)
        storages = getattr(storage, "storages", None)
        if meta_conns is None or storages is None:
            continue
        stored = [c for s in storages for c in getattr(s, "connections", [])]
        for conn in meta_conns:
            if conn.msgcount == 0:
                continue
            if not any(x.topic == conn.topic and x.msgtype == conn.msgtype and x.ext == conn.ext for x in stored):
                return True
    return False


def _storage_files(path: Path) -> list[Path]:
    return sorted(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))


class RosbagsSource(LogSource):
    """A log read with ``rosbags.highlevel.AnyReader`` (the fast path for every ROS log family).

    A rosbag2 directory whose metadata.yaml QoS disagrees with its single storage file is read from the
    storage file itself (``note`` says so); with several storage files that case is an error, not a silent
    empty read.
    """

    backend = "rosbags"

    def __init__(self, path: Path, *, fmt: str, storage: str) -> None:
        self.path = path
        self.format = fmt
        self.storage = storage
        self.note = ""
        self._reader = self._open(path)
        self._closed = False
        try:
            with wrap_errors(path, f"cannot read the {fmt} log's connections"):
                mismatch = path.is_dir() and _qos_mismatch(self._reader)
            if mismatch:
                files = _storage_files(path)
                if len(files) != 1:
                    raise LogReadError(
                        f"{path}: metadata.yaml's topic QoS disagrees with the storage files and the bag is "
                        f"split over {len(files)} files: open one storage file at a time"
                    )
                self._reader.close()
                self.note = f"metadata.yaml QoS disagrees with {files[0].name}; read the storage file directly"
                self._closed = True
                self._reader = self._open(files[0])
                self._closed = False
            # the topic list and time range once, under the guard: rosbags computes them lazily from index data
            # (a corrupt storage file breaks them with a TypeError or the like)
            with wrap_errors(path, f"cannot read the {self.format} log's topic index"):
                self._conns: dict[str, list[Any]] = {}
                for c in self._reader.connections:
                    self._conns.setdefault(str(c.topic), []).append(c)
                self._topics = self._read_topics()
                count = int(self._reader.message_count)
                self._start = int(self._reader.start_time) if count > 0 else None
                self._end = int(self._reader.end_time) - 1 if count > 0 else None
        except BaseException:
            self.close()
            raise

    def _open(self, path: Path) -> AnyReader:
        with wrap_errors(self.path, f"cannot open {self.format} log"), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                reader = AnyReader([path])
                reader.open()
            except AnyReaderError as exc:
                if "no type definitions" not in str(exc):
                    raise
                # an old rosbag2 bag without embedded definitions: fall back to the Humble types (loading that
                # typestore costs ~0.7 s, so only here)
                reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
                reader.open()
        return reader

    @property
    def anyreader(self) -> AnyReader:
        """The open ``rosbags`` reader (for byte-for-byte copying by the annotator)."""
        return self._reader

    def close(self) -> None:
        if not getattr(self, "_closed", True):
            self._closed = True
            self._reader.close()

    def _read_topics(self) -> list[TopicInfo]:
        out = []
        for name, info in sorted(self._reader.topics.items()):
            msgtype = info.msgtype or info.connections[0].msgtype
            out.append(TopicInfo(name=str(name), type=normalize_type(str(msgtype)), count=int(info.msgcount)))
        return out

    @property
    def topics(self) -> list[TopicInfo]:
        return list(self._topics)

    @property
    def start_ns(self) -> int | None:
        return self._start

    @property
    def end_ns(self) -> int | None:
        return self._end

    def raw_messages(
        self, topics: Iterable[str] | None = None, *, start_ns: int | None = None, stop_ns: int | None = None
    ) -> Iterator[RawMessage]:
        if topics is None:
            conns = list(self._reader.connections)
        else:
            names = list(topics)
            for name in names:
                self.topic(name)
            conns = [c for name in names for c in self._conns.get(name, [])]
        if not conns:
            return
        it = self._reader.messages(connections=conns, start=start_ns, stop=stop_ns)
        for item in guarded(self.path, it):
            conn, t_ns, data = item
            yield RawMessage(topic=conn.topic, msgtype=normalize_type(conn.msgtype), log_time_ns=int(t_ns), data=data)

    def _records(self, names: list[str], start_ns: int | None, stop_ns: int | None) -> Iterator[Record]:
        # the hot path of replay: no RawMessage per message, types normalised once per connection
        conns = [c for name in names for c in self._conns.get(name, [])]
        if not conns:
            return
        types = {(id(c.owner), c.id): normalize_type(c.msgtype) for c in conns}
        deserialize = self._reader.deserialize
        ros2 = self.format != "ros1"
        it = self._reader.messages(connections=conns, start=start_ns, stop=stop_ns)
        while True:
            try:
                item = next(it, None)
            except ReplayError:
                raise
            except Exception as exc:
                raise as_log_error(self.path, "cannot read messages", exc) from exc
            if item is None:
                return
            conn, t_ns, data = item
            msgtype = types[(id(conn.owner), conn.id)]
            if msgtype == WRENCH_STAMPED:  # the high-rate stream: decoded straight from the bytes
                rec = fast_wrench_stamped(data, ros2=ros2, topic=conn.topic, log_time_ns=int(t_ns))
                if rec is not None:
                    yield rec
                    continue
            try:
                msg = deserialize(data, conn.msgtype)
            except Exception as exc:  # rosbags raises several unrelated types for bad payloads
                raise LogReadError(
                    f"{self.path}: topic {conn.topic}: cannot decode {msgtype} at log time {t_ns}: {one_line(exc)}"
                ) from exc
            try:
                yield from to_records(msg, msgtype, topic=conn.topic, log_time_ns=int(t_ns))
            except LogReadError as exc:
                raise LogReadError(f"{self.path}: {exc}") from exc

    def decode(self, raw: RawMessage) -> Any:
        conn = self._conns[raw.topic][0]
        try:
            return self._reader.deserialize(raw.data, conn.msgtype)
        except Exception as exc:  # rosbags raises several unrelated types for bad payloads
            raise LogReadError(
                f"{self.path}: topic {raw.topic}: cannot decode {raw.msgtype} at log time {raw.log_time_ns}: "
                f"{one_line(exc)}"
            ) from exc
