"""Log sources: one interface over ``.mcap`` files, ROS 1 ``.bag`` files and ROS 2 bag directories.

``open_log(path)`` picks the reader: rosbags' ``AnyReader`` first (ROS 1 bags in every chunk compression,
rosbag2 directories with sqlite3 or MCAP storage, split bags, bare ``.db3``/``.mcap``), and for an MCAP file
rosbags refuses (a profile other than ``ros2``, a schema it cannot parse) the ``mcap`` + ``mcap-ros2-support``
stack, which decodes per channel. Every failure is a :class:`replay.errors.LogReadError` whose one-line
message names the file and the cause.

Example::

    with open_log(Path("run.mcap")) as log:
        print(log.format, [(t.name, t.type, t.count) for t in log.topics])
        for rec in log.messages(["/camera/depth/image_rect_raw"]):
            print(rec.header_stamp_ns, rec.depth_m.shape)
"""

from __future__ import annotations

import os
from pathlib import Path

from replay.errors import LogReadError
from replay.records import CameraInfo, DepthImage, Frame, PointCloud, RawMessage, TransformStamped, WrenchStamped
from replay.sources.base import LogSource, TopicInfo, one_line
from replay.sources.decode import SUPPORTED_TYPES, normalize_type
from replay.sources.mcap_source import McapSource
from replay.sources.rosbags_source import RosbagsSource

__all__ = [
    "SUPPORTED_TYPES",
    "CameraInfo",
    "DepthImage",
    "Frame",
    "LogSource",
    "PointCloud",
    "RawMessage",
    "TopicInfo",
    "TransformStamped",
    "WrenchStamped",
    "detect_format",
    "normalize_type",
    "open_log",
]

MCAP_MAGIC = b"\x89MCAP0\r\n"
BAG_MAGIC = b"#ROSBAG V2.0\n"
SQLITE_MAGIC = b"SQLite format 3\x00"


def _ends_with_magic(path: Path) -> bool:
    with path.open("rb") as f:
        f.seek(0, os.SEEK_END)
        if f.tell() < 2 * len(MCAP_MAGIC):
            return False
        f.seek(-len(MCAP_MAGIC), os.SEEK_END)
        return f.read() == MCAP_MAGIC


def detect_format(path: Path) -> tuple[str, str]:
    """``(format, storage)`` of a log path from its magic bytes (or metadata.yaml for a directory).

    format is "mcap" | "ros1" | "ros2"; storage "mcap" | "bag" | "sqlite3". Raises :class:`LogReadError`.
    """
    if not path.exists():
        raise LogReadError(f"{path}: no such file or directory")
    if path.is_dir():
        meta = path / "metadata.yaml"
        if not meta.is_file():
            raise LogReadError(f"{path}: a directory without metadata.yaml is not a rosbag2 bag")
        text = meta.read_text(errors="replace")
        storage = "sqlite3" if "sqlite3" in text else "mcap"
        return "ros2", storage
    try:
        with path.open("rb") as f:
            head = f.read(16)
    except OSError as exc:
        raise LogReadError(f"{path}: cannot read: {one_line(exc)}") from exc
    if not head:
        raise LogReadError(f"{path}: empty file")
    if head.startswith(MCAP_MAGIC):
        return "mcap", "mcap"
    if head.startswith(BAG_MAGIC):
        return "ros1", "bag"
    if head.startswith(SQLITE_MAGIC):
        return "ros2", "sqlite3"
    if head.startswith(b"#ROSBAG V"):
        raise LogReadError(f"{path}: ROS bag version {head[9:12]!r} is not supported (only V2.0)")
    raise LogReadError(f"{path}: unknown log format (expected an MCAP file, a ROS 1 .bag or a rosbag2 directory)")


def open_log(path: str | os.PathLike[str], *, backend: str = "auto") -> LogSource:
    """Open a recorded log for lazy reading (a context manager; see :class:`LogSource`).

    ``backend``: "auto" reads MCAP files with rosbags when it accepts them and with the mcap library
    otherwise; "rosbags" or "mcap" force one (the mcap library reads ``.mcap`` files only). Raises
    :class:`LogReadError` naming the file and the cause.
    """
    p = Path(path)
    if backend not in ("auto", "rosbags", "mcap"):
        raise LogReadError(f"{p}: unknown reader backend {backend!r} (expected auto, rosbags or mcap)")
    fmt, storage = detect_format(p)
    if backend == "mcap":
        if fmt != "mcap":
            raise LogReadError(f"{p}: the mcap reader reads .mcap files only, this is a {fmt} log")
        return McapSource(p)
    if fmt == "mcap" and backend == "auto":
        try:
            src: LogSource = RosbagsSource(p, fmt="mcap", storage="mcap")
        except LogReadError as first:
            try:
                src = McapSource(p)
            except LogReadError as second:
                if not _ends_with_magic(p):
                    raise LogReadError(
                        f"{p}: truncated or unfinished MCAP file (no end magic; try `mcap recover`)"
                    ) from second
                raise LogReadError(
                    f"{p}: cannot read MCAP: rosbags: {str(first).removeprefix(f'{p}: ')}; "
                    f"mcap: {str(second).removeprefix(f'{p}: ')}"
                ) from second
            src.note = f"rosbags refused the file ({str(first).removeprefix(f'{p}: ')}); read with mcap"
        return src
    return RosbagsSource(p, fmt=fmt, storage=storage)
