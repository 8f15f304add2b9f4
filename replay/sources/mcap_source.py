"""Reading MCAP files with ``mcap`` + ``mcap-ros2-support`` (the fallback where rosbags refuses a file).

rosbags refuses a whole MCAP when its profile is not ``ros2`` or when one schema does not parse (service
events); this reader decodes lazily per channel, so the other topics stay readable and the bad one fails
alone with an error naming it. Chunk CRCs are validated.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from mcap.reader import McapReader, make_reader
from mcap.records import Channel, Schema
from mcap_ros2.decoder import DecoderFactory

from replay.errors import LogReadError
from replay.records import RawMessage
from replay.sources.base import LogSource, TopicInfo, guarded, one_line, wrap_errors
from replay.sources.decode import normalize_type


class McapSource(LogSource):
    """One ``.mcap`` file read with the ``mcap`` library; ROS 2 CDR channels decode with ``mcap_ros2``."""

    backend = "mcap"
    storage = "mcap"
    format = "mcap"

    def __init__(self, path: Path) -> None:
        self.path = path
        self.note = ""
        with wrap_errors(path, "cannot open MCAP"):
            self._file: IO[bytes] = path.open("rb")
        self._closed = False
        try:
            with wrap_errors(path, "cannot open MCAP"):
                # one decoder factory per file: mcap_ros2 caches decoders by schema id across readers
                self._factory = DecoderFactory()
                self._reader: McapReader = make_reader(self._file, validate_crcs=True)
                self.profile = self._reader.get_header().profile
                self._summary = self._reader.get_summary()
                self._index()
        except BaseException:
            self.close()
            raise
        self._decoders: dict[int, Callable[[bytes], Any]] = {}

    def _index(self) -> None:
        s = self._summary
        self._channels: dict[int, Channel] = {}
        self._schemas: dict[int, Schema] = {}
        counts: dict[int, int] = {}
        if s is not None and s.statistics is not None:
            self._channels = dict(s.channels)
            self._schemas = dict(s.schemas)
            counts = {int(k): int(v) for k, v in s.statistics.channel_message_counts.items()}
            st = s.statistics
            self._start = int(st.message_start_time) if st.message_count else None
            self._end = int(st.message_end_time) if st.message_count else None
        else:
            # no summary (or no statistics): one linear pass over the records, nothing kept but counts
            self._start = self._end = None
            for schema, channel, message in self._reader.iter_messages():
                self._channels[channel.id] = channel
                if schema is not None:
                    self._schemas[schema.id] = schema
                counts[channel.id] = counts.get(channel.id, 0) + 1
                t = int(message.log_time)
                self._start = t if self._start is None else min(self._start, t)
                self._end = t if self._end is None else max(self._end, t)
            if s is not None:
                self._channels.update(s.channels)
                self._schemas.update(s.schemas)
        by_topic: dict[str, list[int]] = {}
        for cid, ch in self._channels.items():
            by_topic.setdefault(ch.topic, []).append(cid)
        self._topics = []
        for name in sorted(by_topic):
            cid = by_topic[name][0]
            schema = self._schemas.get(self._channels[cid].schema_id)
            msgtype = normalize_type(schema.name) if schema is not None else ""
            n = sum(counts.get(c, 0) for c in by_topic[name])
            self._topics.append(TopicInfo(name=name, type=msgtype, count=n))

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._file.close()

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
        names: list[str] | None = None
        if topics is not None:
            names = list(topics)
            for name in names:
                self.topic(name)
            if not names:
                return
        it = self._reader.iter_messages(topics=names, starting_at=start_ns, ending_before=stop_ns)
        for item in guarded(self.path, it):
            schema, channel, message = item
            self._channels.setdefault(channel.id, channel)
            if schema is not None:
                self._schemas.setdefault(schema.id, schema)
            msgtype = normalize_type(schema.name) if schema is not None else ""
            yield RawMessage(
                topic=channel.topic,
                msgtype=msgtype,
                log_time_ns=int(message.log_time),
                data=bytes(message.data),
                channel_id=channel.id,
            )

    def _decoder(self, channel_id: int, topic: str) -> Callable[[bytes], Any]:
        dec = self._decoders.get(channel_id)
        if dec is not None:
            return dec
        channel = self._channels[channel_id]
        schema = self._schemas.get(channel.schema_id)
        what = f"{self.path}: topic {topic}"
        if schema is None:
            raise LogReadError(f"{what}: channel has no schema; cannot decode")
        # mcap_ros2's parser prints to stderr before raising: keep that noise out of the user's terminal
        with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
            try:
                found = self._factory.decoder_for(channel.message_encoding, schema)
            except Exception as exc:  # the parser raises several unrelated types
                raise LogReadError(f"{what}: cannot parse schema {schema.name!r}: {one_line(exc)}") from exc
        if found is None and channel.message_encoding == "ros1" and schema.encoding == "ros1msg":
            found = _ros1_decoder(schema, what)
        if found is None:
            raise LogReadError(
                f"{what}: cannot decode message encoding {channel.message_encoding!r} with schema encoding "
                f"{schema.encoding!r} (only ROS 2 CDR with ros2msg schemas and ROS 1 with ros1msg schemas)"
            )
        self._decoders[channel_id] = found
        return found

    def decode(self, raw: RawMessage) -> Any:
        cid = raw.channel_id
        if cid not in self._channels:
            cid = next((c for c, ch in self._channels.items() if ch.topic == raw.topic), -1)
            if cid < 0:
                raise LogReadError(f"{self.path}: no topic {raw.topic!r}")
        dec = self._decoder(cid, raw.topic)
        try:
            return dec(raw.data)
        except Exception as exc:  # CDR decoding raises struct/Index/Value errors
            raise LogReadError(
                f"{self.path}: topic {raw.topic}: cannot decode {raw.msgtype} at log time {raw.log_time_ns}: "
                f"{one_line(exc)}"
            ) from exc


def _ros1_decoder(schema: Any, what: str) -> Callable[[bytes], Any]:
    """A decoder for a ``ros1``-profile channel (``mcap convert`` of a ROS 1 bag, or our annotated log of one):
    rosbags' ROS 1 deserializer for the type defined by the schema's embedded ``ros1msg`` text."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    name = normalize_type(schema.name)
    try:
        ts = get_typestore(Stores.EMPTY)
        ts.register(get_types_from_msg(bytes(schema.data).decode(), name))
    except Exception as exc:  # the parser raises several unrelated types
        raise LogReadError(f"{what}: cannot parse schema {schema.name!r}: {one_line(exc)}") from exc

    def decode(data: bytes) -> Any:
        return ts.deserialize_ros1(data, name)

    return decode
