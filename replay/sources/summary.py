"""What a log holds and what replay would use from it (the library side of ``virdo-est inspect``)."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from replay.errors import ReplayError, TopicError
from replay.sources import SUPPORTED_TYPES, open_log
from replay.sources.base import one_line
from replay.topics import TopicOverrideError, TopicOverrides, select_topics

SCENE_UPDATE = "foxglove_msgs/msg/SceneUpdate"
LATENT_STATE = "virdo_est_msgs/msg/LatentState"
ESTIMATE_TYPES = frozenset((SCENE_UPDATE, LATENT_STATE))
"""The toolkit's own output types (an annotated log's ``/virdo_est/mesh`` and ``/virdo_est/state``), which
``inspect`` decodes and summarises (replay does not read them)."""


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
    summary: str = ""
    """What the messages hold, for the toolkit's own estimate topics (see :data:`ESTIMATE_TYPES`)."""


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
        lines.extend(f"  {t.name}: {t.summary}" for t in self.topics if t.summary)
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
        own = {t.name: _EstimateSummary(t.type) for t in log.topics if t.type in ESTIMATE_TYPES}
        for raw in log.raw_messages():
            t = raw.log_time_ns
            if raw.topic not in firsts:
                firsts[raw.topic] = t
            lasts[raw.topic] = max(t, lasts.get(raw.topic, t))
            counts[raw.topic] = counts.get(raw.topic, 0) + 1
            if raw.topic in own:
                own[raw.topic].add(log, raw)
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
                    decodable=info.type in SUPPORTED_TYPES or (info.name in own and own[info.name].error is None),
                    role=roles.get(info.name),
                    summary=own[info.name].text() if info.name in own else "",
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


class _EstimateSummary:
    """Decodes one estimate topic's messages as they pass and sums them up in a line."""

    def __init__(self, msgtype: str) -> None:
        self.msgtype = msgtype
        self.n = 0
        self.flagged = 0
        self.dims: set[int] = set()
        self.statuses: dict[str, int] = {}
        self.tip_max_m = 0.0
        self.vertices = self.triangles = 0
        self.entities: set[str] = set()
        self.error: str | None = None

    def add(self, log: Any, raw: Any) -> None:
        if self.error is not None:
            return
        try:
            msg = log.decode(raw)
            if self.msgtype == LATENT_STATE:
                self.flagged += int(bool(msg.flagged))
                self.dims.add(int(msg.dim))
                self.statuses[str(msg.status)] = self.statuses.get(str(msg.status), 0) + 1
                tip = msg.tip_deflection
                self.tip_max_m = max(self.tip_max_m, float(np.sqrt(tip.x**2 + tip.y**2 + tip.z**2)))
            else:
                self.vertices = self.triangles = 0  # the last update's mesh
                for ent in msg.entities:
                    self.entities.add(str(ent.id))
                    for tri in ent.triangles:
                        n_idx = len(tri.indices)
                        self.vertices += len(tri.points)
                        self.triangles += n_idx // 3 if n_idx else len(tri.points) // 3
        except ReplayError as exc:
            self.error = str(exc).rsplit(": ", 1)[-1]
            return
        except Exception as exc:  # the decoded message lacks the fields of our definition: not ours
            self.error = one_line(exc)
            return
        self.n += 1

    def text(self) -> str:
        if self.error is not None:
            return f"cannot decode after {self.n} messages: {self.error}"
        if self.msgtype == LATENT_STATE:
            status = ", ".join(f"{k} {v}" for k, v in sorted(self.statuses.items()))
            dims = "/".join(str(d) for d in sorted(self.dims)) or "-"
            return (f"{self.n} estimates ({self.flagged} flagged), latent dim {dims}, largest tip deflection "
                    f"{self.tip_max_m * 1e3:.2f} mm; {status}")
        ids = ", ".join(sorted(self.entities)) or "none"
        return (f"{self.n} scene updates (entities: {ids}); last mesh {self.vertices} vertices, "
                f"{self.triangles} triangles")
