"""The one reader interface every log family implements (:class:`LogSource`), and the guard around the libraries.

Where the guard against corrupt logs sits: at the boundary, around every call into a reading library
(:func:`wrap_errors` for opening and indexing, :func:`guarded` for iteration, a ``try`` per decode), not in
re-validating the libraries' length fields before they read them. The libraries open the files themselves (no
bounded file object can be slipped under them) and read lengths in many places (records, chunk indexes,
compressed and uncompressed sizes, CDR sequences); checking all of them first would re-implement both parsers.
A length beyond the bytes left in the file makes a library ask for one buffer of that size, and that has one
of two ends: the allocation fails at once (``MemoryError``: nothing was allocated, so it is safe to catch), or
it is granted lazily and the read returns the bytes that exist, which the library reports as a short read. The
guard turns both, and every other foreign exception, into one :class:`LogReadError` line naming the file.
``benchmarks/fuzz_logs.py`` (and its slice in ``tests/replay/test_fuzz.py``) checks that no other exception
escapes.
"""

from __future__ import annotations

import contextlib
from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Self

from replay.errors import LogReadError, ReplayError, TopicError
from replay.records import RawMessage, Record
from replay.sources.decode import SUPPORTED_TYPES, to_records


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a log: its name, normalised message type (``pkg/msg/Type``) and message count."""

    name: str
    type: str
    count: int


CORRUPT_LENGTH = "a length field asks for more memory than there is (a corrupt file?)"
"""What a ``MemoryError`` inside a reading library means: it trusted a garbage length (see the module docstring)."""


def one_line(exc: BaseException) -> str:
    """An exception as one line: ``Type: message`` with newlines folded (a ``MemoryError`` says what it means)."""
    text = CORRUPT_LENGTH if isinstance(exc, MemoryError) else " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def as_log_error(path: Path, what: str, exc: Exception) -> LogReadError:
    """The one-line :class:`LogReadError` for a library error ``exc`` while doing ``what`` on ``path``."""
    if isinstance(exc, FileNotFoundError):
        return LogReadError(f"{path}: no such file ({exc.filename or exc})")
    return LogReadError(f"{path}: {what}: {one_line(exc)}")


def guarded(path: Path, items: Iterator[Any]) -> Iterator[Any]:
    """Yield from a reader's message iterator, turning whatever the reader raises into a one-line
    :class:`LogReadError` naming ``path`` (a try per item is free; a context manager per item is not)."""
    while True:
        try:
            item = next(items, None)
        except ReplayError:
            raise
        except Exception as exc:
            raise as_log_error(path, "cannot read messages", exc) from exc
        if item is None:
            return
        yield item


@contextlib.contextmanager
def wrap_errors(path: Path, what: str) -> Iterator[None]:
    """Re-raise any library error as one :class:`LogReadError` line naming ``path`` and ``what`` failed."""
    try:
        yield
    except ReplayError:
        raise
    except Exception as exc:  # library errors are many and unrelated (MemoryError too): report each as one line
        raise as_log_error(path, what, exc) from exc


class LogSource(ABC):
    """A recorded log opened for reading: a context manager with a topic view and lazy iteration.

    Attributes: ``path``; ``format`` ("mcap" | "ros1" | "ros2"); ``storage`` ("mcap" | "sqlite3" | "bag");
    ``backend`` ("rosbags" | "mcap", which library reads it). Messages come in log-time order; nothing is
    read before it is asked for and nothing is kept after it is yielded.
    """

    path: Path
    format: str
    storage: str
    backend: str
    note: str = ""

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    @abstractmethod
    def close(self) -> None:
        """Release the file handles (idempotent)."""

    @property
    @abstractmethod
    def topics(self) -> list[TopicInfo]:
        """The topics, sorted by name, with counts from the log's index."""

    @property
    @abstractmethod
    def start_ns(self) -> int | None:
        """Log time of the first message (int ns), None for an empty log."""

    @property
    @abstractmethod
    def end_ns(self) -> int | None:
        """Log time of the last message (int ns, inclusive), None for an empty log."""

    @abstractmethod
    def raw_messages(
        self, topics: Iterable[str] | None = None, *, start_ns: int | None = None, stop_ns: int | None = None
    ) -> Iterator[RawMessage]:
        """Undecoded messages of ``topics`` (all when None) with ``start_ns <= log_time < stop_ns``."""

    @abstractmethod
    def decode(self, raw: RawMessage) -> Any:
        """The library's decoded message object for ``raw`` (:class:`LogReadError` naming the topic)."""

    def topic(self, name: str) -> TopicInfo:
        """The :class:`TopicInfo` of ``name``; :class:`TopicError` naming the known topics when absent."""
        for info in self.topics:
            if info.name == name:
                return info
        known = ", ".join(t.name for t in self.topics) or "none"
        raise TopicError(f"{self.path}: no topic {name!r} (topics: {known})")

    def messages(
        self, topics: Iterable[str], start_ns: int | None = None, stop_ns: int | None = None
    ) -> Iterator[Record]:
        """Typed records of ``topics`` in log-time order (a TF message yields one record per transform).

        Every topic must exist and have a type replay decodes (else :class:`TopicError`, before reading).
        """
        names = list(dict.fromkeys(topics))
        for name in names:
            info = self.topic(name)
            if info.type not in SUPPORTED_TYPES:
                raise TopicError(
                    f"{self.path}: topic {name} has type {info.type}, which replay does not decode "
                    f"(supported: {', '.join(sorted(SUPPORTED_TYPES))})"
                )
        return self._records(names, start_ns, stop_ns)

    def _records(self, names: list[str], start_ns: int | None, stop_ns: int | None) -> Iterator[Record]:
        for raw in self.raw_messages(names, start_ns=start_ns, stop_ns=stop_ns):
            msg = self.decode(raw)
            try:
                yield from to_records(msg, raw.msgtype, topic=raw.topic, log_time_ns=raw.log_time_ns)
            except LogReadError as exc:
                raise LogReadError(f"{self.path}: {exc}") from exc
