"""What a log holds and what replay would use from it (the library side of ``virdo-est inspect``)."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from replay.errors import TopicError
from replay.sources import SUPPORTED_TYPES, open_log
from replay.topics import TopicOverrideError, TopicOverrides, select_topics


@dataclass(frozen=True)
class TopicSummary:
    """One topic: type, message count, first/last log time (int ns, None if empty), mean rate (Hz)."""

    name: str
    type: str
    count: int
    start_ns: int | None
    end_ns: int | None
    rate_hz: float | None
    decodable: bool
    role: str | None


@dataclass(frozen=True)
class LogInspection:
    """The result of :func:`inspect_log`; :meth:`as_dict` is the ``--json`` output."""

    path: str
    format: str
    storage: str
    backend: str
    start_ns: int | None
    end_ns: int | None
    message_count: int
    topics: list[TopicSummary]
    selected: dict[str, Any]
    reasons: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    error: str | None = None
    note: str = ""

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: ``format``, ``start_ns``, ``end_ns``, ``topics`` [{name, type, count, ...}],
        ``selected`` {depth, camera_info, wrench, tf}, plus ``reasons``, ``warnings``, ``error``."""
        return asdict(self)

    def text(self) -> str:
        """A human-readable report."""
        lines = [f"{self.path}: {self.format} log ({self.storage} storage, read with {self.backend})"]
        if self.note:
            lines.append(f"  note: {self.note}")
        if self.start_ns is not None and self.end_ns is not None:
            dur = (self.end_ns - self.start_ns) / 1e9
            lines.append(f"  {self.message_count} messages, {_iso(self.start_ns)} .. {_iso(self.end_ns)} ({dur:.3f} s)")
        else:
            lines.append("  no messages")
        rows = [("topic", "type", "count", "rate Hz", "first", "last", "use")]
        for t in self.topics:
            rows.append(
                (
                    t.name,
                    t.type + ("" if t.decodable else " (not decoded)"),
                    str(t.count),
                    f"{t.rate_hz:.1f}" if t.rate_hz is not None else "-",
                    _iso(t.start_ns, short=True) if t.start_ns is not None else "-",
                    _iso(t.end_ns, short=True) if t.end_ns is not None else "-",
                    t.role or "",
                )
            )
        widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
        for r in rows:
            lines.append("  " + "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
        lines.append("replay would use:")
        if self.error:
            lines.append(f"  nothing: {self.error}")
        else:
            for role in ("depth", "camera_info", "wrench", "tf"):
                value = self.selected.get(role)
                shown = ", ".join(value) if isinstance(value, list) else (value or "-")
                lines.append(f"  {role:<12} {shown}  ({self.reasons.get(role, '')})")
        lines.extend(f"  warning: {w}" for w in self.warnings)
        return "\n".join(lines)


def _iso(t_ns: int, *, short: bool = False) -> str:
    dt = datetime.fromtimestamp(t_ns // 1_000_000_000, tz=UTC)
    frac = f"{t_ns % 1_000_000_000:09d}"[:3]
    return dt.strftime("%H:%M:%S" if short else "%Y-%m-%dT%H:%M:%S") + f".{frac}" + ("" if short else "Z")


def inspect_log(path: str | os.PathLike[str], overrides: TopicOverrides | None = None) -> LogInspection:
    """Topics (type, count, rate, time range) of a log, and the topics replay would use with why.

    Reads every message's log time once (no decoding). A log without usable topics is not an error here:
    the selection is empty and ``error`` says why. Unreadable logs raise :class:`LogReadError`, overrides
    that do not fit the log :class:`~replay.topics.TopicOverrideError`.
    """
    p = Path(path)
    with open_log(p) as log:
        firsts: dict[str, int] = {}
        lasts: dict[str, int] = {}
        counts: dict[str, int] = {}
        for raw in log.raw_messages():
            t = raw.log_time_ns
            if raw.topic not in firsts:
                firsts[raw.topic] = t
            lasts[raw.topic] = max(t, lasts.get(raw.topic, t))
            counts[raw.topic] = counts.get(raw.topic, 0) + 1
        error = None
        selected: dict[str, Any] = {"depth": None, "camera_info": None, "wrench": None, "tf": []}
        reasons: dict[str, str] = {}
        warnings: list[str] = []
        roles: dict[str, str] = {}
        try:
            sel = select_topics(log, overrides, warn=False)
        except TopicOverrideError:
            raise
        except TopicError as exc:
            error = str(exc).removeprefix(f"{p}: ")
        else:
            selected = sel.as_dict()
            reasons = dict(sel.reasons)
            warnings = [w.removeprefix(f"{p}: ") for w in sel.warnings]
            for role in ("depth", "camera_info", "wrench"):
                if selected[role]:
                    roles[selected[role]] = role
            for name in sel.tf:
                roles[name] = "tf"
        topics = []
        for info in log.topics:
            n = counts.get(info.name, 0)
            t0, t1 = firsts.get(info.name), lasts.get(info.name)
            rate = (n - 1) / ((t1 - t0) / 1e9) if t0 is not None and t1 is not None and n > 1 and t1 > t0 else None
            topics.append(
                TopicSummary(
                    name=info.name,
                    type=info.type,
                    count=n,
                    start_ns=t0,
                    end_ns=t1,
                    rate_hz=rate,
                    decodable=info.type in SUPPORTED_TYPES,
                    role=roles.get(info.name),
                )
            )
            if n != info.count:
                warnings.append(f"topic {info.name}: the index says {info.count} messages, {n} were read")
        return LogInspection(
            path=str(p),
            format=log.format,
            storage=log.storage,
            backend=log.backend,
            start_ns=min(firsts.values()) if firsts else None,
            end_ns=max(lasts.values()) if lasts else None,
            message_count=sum(counts.values()),
            topics=topics,
            selected=selected,
            reasons=reasons,
            warnings=warnings,
            error=error,
            note=log.note,
        )
